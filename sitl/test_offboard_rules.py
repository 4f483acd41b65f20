"""PX4's offboard rules, as the real v1.16 firmware keeps them and the stand-in must too: this
script is the companion computer.

- Disarmed, any mode is accepted: Offboard without a setpoint stream is entered, but arming in
  it is then refused (no offboard signal).
- Armed (in Hold, with GPS), Offboard without a stream is refused: judged by the HEARTBEAT,
  since DO_SET_MODE may be ACKed twice, ACCEPTED first and Commander's refusal after.
- With setpoints streaming at 20 Hz, Offboard is entered and the vehicle climbs.
- When the stream stops, PX4's offboard-loss failsafe (COM_OBL_RC_ACT = Land after
  COM_OF_LOSS_T = 1 s, as firmware-config/ sets) lands and disarms.
"""
import time

import pytest

from conftest import (PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_SUB_LAND, PX4_SUB_LOITER, autopilot_args,
                      autopilot_sysid, command_acks, drain, is_armed, mavutil, mode_of, ulog_note,
                      wait_heartbeat)

ACCEPTED = mavutil.mavlink.MAV_RESULT_ACCEPTED
TEMP_REJECTED = mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED
POSITION_MASK = 2552  # position + yaw, as MAVSDK sends
SET_MODE = mavutil.mavlink.MAV_CMD_DO_SET_MODE
ARM = mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM
OFFBOARD = (PX4_MAIN_OFFBOARD, 0)
HOLD = (PX4_MAIN_AUTO, PX4_SUB_LOITER)
LAND = (PX4_MAIN_AUTO, PX4_SUB_LAND)


def setpoint(conn, target, z_ned):
    conn.mav.set_position_target_local_ned_send(0, target[0], target[1], mavutil.mavlink.MAV_FRAME_LOCAL_NED,
                                                POSITION_MASK, 0, 0, z_ned, 0, 0, 0, 0, 0, 0, 0, 0)


def mode_after(conn, sysid, seconds, keep=None):
    """PX4's mode in the heartbeats over `seconds`; the last one seen (`keep` runs meanwhile)."""
    end = time.time() + seconds
    hb = None
    while time.time() < end:
        if keep:
            keep()
        m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.05)
        if m is not None and m.get_srcSystem() == sysid and m.get_srcComponent() == 1:
            hb = m
    assert hb is not None, "no heartbeat"
    return hb


@pytest.mark.parametrize("autopilot,instance", [("standin", 18), ("px4", 2)])
def test_offboard_needs_stream_and_loss_lands(sim_factory, autopilot, instance):
    sim = sim_factory(["sim", "--scenario", "empty", "--serve", "--instance", str(instance),
                       "--gcs-port", str(14680 + instance)] + autopilot_args(autopilot))
    sysid = autopilot_sysid(autopilot, instance)
    target = (sysid, 1)
    comp = mavutil.mavlink_connection(f"udpin:127.0.0.1:{14540 + instance}", source_system=sysid,
                                      source_component=191)
    try:
        wait_heartbeat(comp, timeout=60, sysid=sysid)
        # Latch PX4's onboard link onto us and announce ourselves.
        comp.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                                0, 0, 0)
        # PX4 reports UNINIT until its preflight checks pass (EKF aligned).
        end = time.time() + 40
        while wait_heartbeat(comp, sysid=sysid).system_status != mavutil.mavlink.MAV_STATE_STANDBY:
            assert time.time() < end, "PX4 never reached STANDBY"

        # Disarmed: Offboard is entered even without setpoints ...
        acks = command_acks(comp, target, SET_MODE, 1, PX4_MAIN_OFFBOARD, 0)
        assert ACCEPTED in acks, acks
        assert mode_of(mode_after(comp, sysid, 2.0)) == OFFBOARD
        # ... but arming in it needs the offboard signal.
        assert command_acks(comp, target, ARM, 1) == [TEMP_REJECTED]
        assert not is_armed(mode_after(comp, sysid, 1.2))

        # Armed in Hold, no setpoints ever sent: Offboard is refused, whatever the first ACK says.
        command_acks(comp, target, SET_MODE, 1, PX4_MAIN_AUTO, PX4_SUB_LOITER)
        assert mode_of(mode_after(comp, sysid, 1.2)) == HOLD
        assert command_acks(comp, target, ARM, 1) == [ACCEPTED]
        acks = command_acks(comp, target, SET_MODE, 1, PX4_MAIN_OFFBOARD, 0)
        assert acks and acks[-1] == TEMP_REJECTED, f"offboard without a setpoint stream gave {acks}"
        hb = mode_after(comp, sysid, 1.2)
        assert is_armed(hb) and mode_of(hb) == HOLD, mode_of(hb)

        # Setpoints at 20 Hz for a second: Offboard is entered and the vehicle climbs.
        t0 = time.time()
        while time.time() - t0 < 1.0:
            setpoint(comp, target, -2.5)
            drain(comp)
            time.sleep(0.05)
        acks = command_acks(comp, target, SET_MODE, 1, PX4_MAIN_OFFBOARD, 0,
                            keep=lambda: setpoint(comp, target, -2.5))
        assert acks and acks[-1] == ACCEPTED, acks
        climbed = False
        end = time.time() + 20
        while time.time() < end:
            setpoint(comp, target, -2.5)
            m = comp.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.05)
            if m is not None and m.get_srcSystem() == sysid and m.z < -2.0:
                climbed = True
                break
        assert climbed, "did not climb to 2 m in Offboard"
        hb = wait_heartbeat(comp, sysid=sysid, keepalive=lambda: setpoint(comp, target, -2.5))
        assert mode_of(hb) == OFFBOARD

        # Stop the stream: after COM_OF_LOSS_T (1 s) PX4 switches to Land, lands and disarms.
        stopped = time.time()
        landing_mode_at = None
        while time.time() - stopped < 60:
            hb = comp.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if hb is None or hb.get_srcSystem() != sysid or hb.get_srcComponent() != 1:
                continue
            if landing_mode_at is None and mode_of(hb) == LAND:
                landing_mode_at = time.time() - stopped
            if landing_mode_at is not None and not is_armed(hb):
                break
        assert landing_mode_at is not None, "no Land failsafe after the setpoint stream stopped"
        assert 0.8 <= landing_mode_at <= 3.5, f"Land after {landing_mode_at:.1f} s"
        assert not is_armed(hb), "not disarmed after landing"
    except AssertionError as e:
        sim.stop()
        raise AssertionError(f"{e}{ulog_note(sim.output())}") from e
