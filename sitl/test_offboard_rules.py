"""The SITL's PX4 stand-in refuses Offboard without a setpoint stream and lands after the stream
stops (COM_OBL_RC_ACT = Land), as PX4 does. This script is the companion computer."""
import time

from conftest import (PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_SUB_LAND, is_armed, main_mode, mavutil,
                      sub_mode, wait_heartbeat)

INSTANCE = 8  # its own PX4 instance: the flights run side by side
ACCEPTED = mavutil.mavlink.MAV_RESULT_ACCEPTED
TEMP_REJECTED = mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED
POSITION_MASK = 2552  # position + yaw, as MAVSDK sends


def drain(conn):
    """Reads everything queued, so the socket buffer never overflows and drops an ACK."""
    while conn.recv_match(blocking=False) is not None:
        pass


def command(conn, cmd, *params, timeout=1.5, attempts=3):
    """COMMAND_LONG with MAVLink's retry rule: resend with confirmation + 1 when no ACK came."""
    p = list(params) + [0.0] * (7 - len(params))
    drain(conn)
    for confirmation in range(attempts):
        conn.mav.command_long_send(1, 1, cmd, confirmation, *p)
        end = time.time() + timeout
        while time.time() < end:
            m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
            if m is not None and m.command == cmd:
                return m.result
    raise AssertionError(f"no COMMAND_ACK for {cmd} after {attempts} attempts")


def setpoint(conn, z_ned):
    conn.mav.set_position_target_local_ned_send(0, 1, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, POSITION_MASK,
                                                0, 0, z_ned, 0, 0, 0, 0, 0, 0, 0, 0)


def latest(conn, mtype, timeout=1.0):
    m = conn.recv_match(type=mtype, blocking=True, timeout=timeout)
    assert m is not None, f"no {mtype}"
    return m


def test_offboard_needs_stream_and_loss_lands(sim_factory):
    sim = sim_factory(["sim", "--scenario", "empty", "--serve", "--instance", str(INSTANCE),
                       "--gcs-port", "14680"])
    comp = mavutil.mavlink_connection(f"udpin:127.0.0.1:{14540 + INSTANCE}", source_system=1, source_component=191)
    wait_heartbeat(comp, timeout=20)
    # Latch PX4's onboard link onto us and announce ourselves.
    comp.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    # PX4 reports UNINIT until its preflight checks pass (EKF aligned); arm only after STANDBY.
    end = time.time() + 20
    while wait_heartbeat(comp).system_status != mavutil.mavlink.MAV_STATE_STANDBY:
        assert time.time() < end, "PX4 never reached STANDBY"
    assert command(comp, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    # Armed, no setpoints ever sent: Offboard must be refused.
    r = command(comp, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_OFFBOARD, 0)
    assert r == TEMP_REJECTED, f"offboard without a setpoint stream gave {r}"

    # Stream setpoints (20 Hz) for a second, then Offboard is accepted and the vehicle climbs.
    t0 = time.time()
    while time.time() - t0 < 1.0:
        setpoint(comp, -2.5)
        drain(comp)
        time.sleep(0.05)
    assert command(comp, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_OFFBOARD, 0) == ACCEPTED
    climbed = False
    end = time.time() + 15
    while time.time() < end:
        setpoint(comp, -2.5)
        m = comp.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.05)
        if m is not None and m.z < -2.0:
            climbed = True
            break
    assert climbed, "did not climb to 2 m in Offboard"
    hb = wait_heartbeat(comp)
    assert main_mode(hb.custom_mode) == PX4_MAIN_OFFBOARD

    # Stop the stream: after COM_OF_LOSS_T (1 s) PX4 switches to Land, lands and disarms.
    stopped = time.time()
    landing_mode_at = None
    while time.time() - stopped < 40:
        hb = comp.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if hb is None or hb.get_srcComponent() != 1:
            continue
        if landing_mode_at is None and main_mode(hb.custom_mode) == PX4_MAIN_AUTO \
                and sub_mode(hb.custom_mode) == PX4_SUB_LAND:
            landing_mode_at = time.time() - stopped
        if landing_mode_at is not None and not is_armed(hb):
            break
    assert landing_mode_at is not None, "no Land failsafe after the setpoint stream stopped"
    assert 0.8 <= landing_mode_at <= 3.5, f"Land after {landing_mode_at:.1f} s"
    assert not is_armed(hb), "not disarmed after landing"
