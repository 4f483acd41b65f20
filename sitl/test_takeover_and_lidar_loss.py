"""The pilot's mode switch is final, and a lidar lost in flight lands the vehicle: against the
stand-in and the real PX4 v1.16 firmware.

Takeover: relaxd flies the empty field; once it says it is cruising, this ground station
switches PX4 to Hold (DO_SET_MODE, AUTO.LOITER). relaxd must hand back (exit status 4) and
never put the vehicle in Offboard again; the ground station then lands it with NAV_LAND.

Lidar lost: the simulated A1 goes silent 15 s after arming (`--lidar-fail-after 15`). relaxd
must hold, then say "lidar lost: landing", land the vehicle itself and exit with status 3
(aborted), and nothing is hit.
"""
import json
import time

import pytest

from conftest import (PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_SUB_LAND, PX4_SUB_LOITER, autopilot_args,
                      autopilot_sysid, command_acks, gcs_heartbeat, main_mode, mavutil, mode_of,
                      ulog_note)


class Watch:
    """The ground station's view of one flight: heartbeats, texts, landed states, truth."""

    def __init__(self, gcs, sysid):
        self.gcs, self.sysid = gcs, sysid
        self.texts, self.landed = [], []
        self.hb = None
        self.max_coll = 0
        self.offboard_after_takeover = False
        self.land_after_takeover = False
        self.took_over = False
        self.pilot_landing = False
        self.next_hb = 0.0

    def step(self):
        if time.time() >= self.next_hb:
            gcs_heartbeat(self.gcs)
            self.next_hb = time.time() + 1.0
        m = self.gcs.recv_match(blocking=True, timeout=0.2)
        if m is None:
            return
        t = m.get_type()
        if t == "HEARTBEAT" and m.get_srcSystem() == self.sysid and m.get_srcComponent() == 1:
            self.hb = m
            if self.took_over and main_mode(m.custom_mode) == PX4_MAIN_OFFBOARD:
                self.offboard_after_takeover = True
            if self.took_over and not self.pilot_landing and mode_of(m) == (PX4_MAIN_AUTO, PX4_SUB_LAND):
                self.land_after_takeover = True
        elif t == "STATUSTEXT":
            self.texts.append(m.text)
        elif t == "EXTENDED_SYS_STATE":
            if not self.landed or self.landed[-1] != m.landed_state:
                self.landed.append(m.landed_state)
        elif t == "NAMED_VALUE_FLOAT" and m.name == "gt_coll":
            self.max_coll = max(self.max_coll, int(m.value))

    def said(self, fragment):
        # A long STATUSTEXT arrives in 50-character chunks, one after another.
        return fragment in "".join(self.texts)


def start(sim_factory, autopilot, instance, gcs_port, extra):
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
    args = ["sim", "--scenario", "empty", "--seed", "1", "--instance", str(instance),
            "--gcs-port", str(gcs_port), "--json", "--out", "out"] + autopilot_args(autopilot) + extra
    return gcs, sim_factory(args)


def result_of(sim):
    code = sim.wait(60)
    out = sim.output()
    assert code is not None, f"relax sim did not end:\n{out}"
    return code, json.loads(out.strip().splitlines()[-1]), out


@pytest.mark.parametrize("autopilot,instance,gcs_port", [("standin", 22, 14620), ("px4", 6, 14740)])
def test_pilot_takeover_is_final(sim_factory, autopilot, instance, gcs_port):
    gcs, sim = start(sim_factory, autopilot, instance, gcs_port, [])
    sysid = autopilot_sysid(autopilot, instance)
    w = Watch(gcs, sysid)
    deadline = time.time() + 150
    while time.time() < deadline and sim.proc.poll() is None and not w.said("relax: cruising"):
        w.step()
    assert w.said("relax: cruising"), f"relaxd never cruised: {w.texts}\n{sim.output()}"
    take_over_and_land(gcs, sim, sysid, w)
    code, result, out = result_of(sim)
    note = ulog_note(out)
    assert result["relaxd_exit"] == 4, f"relaxd exit {result['relaxd_exit']}, not 4 (handed back):\n{out}{note}"
    assert result["collisions"] == 0 and w.max_coll == 0, out + note
    assert not w.offboard_after_takeover, "Offboard again after the pilot's Hold" + note
    assert "landed and disarmed" in out, "not landed and disarmed at the end:\n" + out[-2000:] + note


def take_over_and_land(gcs, sim, sysid, w):
    """The pilot switches to Hold (sent until PX4's heartbeat shows it), holds for 8 s while
    relaxd must let go and stay out, then lands the vehicle with NAV_LAND."""
    base = mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    for _ in range(5):
        command_acks(gcs, (sysid, 1), mavutil.mavlink.MAV_CMD_DO_SET_MODE, base, PX4_MAIN_AUTO,
                     PX4_SUB_LOITER, wait=1.0)
        w.took_over = True
        end = time.time() + 2.0
        while time.time() < end:
            w.step()
        if w.hb is not None and mode_of(w.hb) == (PX4_MAIN_AUTO, PX4_SUB_LOITER):
            break
    assert mode_of(w.hb) == (PX4_MAIN_AUTO, PX4_SUB_LOITER)
    end = time.time() + 8.0
    while time.time() < end:
        w.step()
    assert w.said("handed back"), f"relaxd did not hand back: {w.texts}"
    assert not w.offboard_after_takeover, "Offboard again after the pilot's Hold"
    assert not w.land_after_takeover, "Land again after the pilot's Hold, before the pilot's own"
    w.pilot_landing = True
    for _ in range(5):
        if mavutil.mavlink.MAV_RESULT_ACCEPTED in command_acks(gcs, (sysid, 1), mavutil.mavlink.MAV_CMD_NAV_LAND,
                                                                wait=1.0):
            break
    # The simulator ends on the disarm.
    deadline = time.time() + 60
    while time.time() < deadline and sim.proc.poll() is None:
        w.step()


# The real PX4's instance 5 is also the GPS-denied circuit's: one worker flies both in turn.
@pytest.mark.parametrize("autopilot,instance,gcs_port", [
    ("standin", 31, 14850),
    pytest.param("px4", 5, 14860, marks=pytest.mark.xdist_group("px4-instance-5")),
])
def test_pilot_takeover_during_relax_landing_is_final(sim_factory, autopilot, instance, gcs_port):
    """The lidar is lost, relaxd lands the vehicle; the pilot takes it out of that Land (Hold).
    relaxd must hand back (exit 4) and not ask for Land again: the pilot decides now."""
    gcs, sim = start(sim_factory, autopilot, instance, gcs_port, ["--lidar-fail-after", "15"])
    sysid = autopilot_sysid(autopilot, instance)
    w = Watch(gcs, sysid)
    deadline = time.time() + 150

    def in_land():
        return w.hb is not None and mode_of(w.hb) == (PX4_MAIN_AUTO, PX4_SUB_LAND)

    while time.time() < deadline and sim.proc.poll() is None and not (w.said("lidar lost: landing") and in_land()):
        w.step()
    assert w.said("lidar lost: landing") and in_land(), f"relaxd never landed the vehicle: {w.texts}\n{sim.output()}"
    assert w.landed and w.landed[-1] in (mavutil.mavlink.MAV_LANDED_STATE_IN_AIR,
                                         mavutil.mavlink.MAV_LANDED_STATE_LANDING), \
        f"not in the air when the pilot takes over: {w.landed}"
    take_over_and_land(gcs, sim, sysid, w)
    code, result, out = result_of(sim)
    note = ulog_note(out)
    assert w.said("taken out of the landing"), f"relaxd's hand-back does not say why: {w.texts}{note}"
    assert result["relaxd_exit"] == 4, f"relaxd exit {result['relaxd_exit']}, not 4 (handed back):\n{out}{note}"
    assert result["collisions"] == 0 and w.max_coll == 0, out + note
    assert not w.offboard_after_takeover, "Offboard again after the pilot's Hold" + note
    assert "landed and disarmed" in out, "not landed and disarmed at the end:\n" + out[-2000:] + note


@pytest.mark.parametrize("autopilot,instance,gcs_port", [("standin", 23, 14640), ("px4", 7, 14755)])
def test_lidar_lost_in_flight_lands(sim_factory, autopilot, instance, gcs_port):
    gcs, sim = start(sim_factory, autopilot, instance, gcs_port, ["--lidar-fail-after", "15"])
    w = Watch(gcs, autopilot_sysid(autopilot, instance))
    deadline = time.time() + 150
    while time.time() < deadline and sim.proc.poll() is None:
        w.step()
    code, result, out = result_of(sim)
    note = ulog_note(out)
    assert w.said("no scan for"), f"relaxd did not hold on the lost lidar: {w.texts}\n{out}{note}"
    assert w.said("lidar lost: landing"), f"relaxd did not land on the lost lidar: {w.texts}\n{out}{note}"
    assert result["relaxd_exit"] == 3, f"relaxd exit {result['relaxd_exit']}, not 3 (aborted):\n{out}{note}"
    assert result["collisions"] == 0 and w.max_coll == 0, out + note
    assert mavutil.mavlink.MAV_LANDED_STATE_IN_AIR in w.landed, w.landed
    assert "landed and disarmed" in out, "not landed and disarmed at the end:\n" + out[-2000:] + note
