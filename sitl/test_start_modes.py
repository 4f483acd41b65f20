"""Nothing flies without the operator's go.

`--start pilot` (relaxd's default): relaxd streams setpoints and waits; the vehicle stays
disarmed until the ground station (the pilot's stand-in here) switches PX4 to Offboard and arms
it, and then relaxd flies the mission. Flown against the real PX4 v1.16 firmware.

`--start command`: the vehicle stays disarmed until a ground station sends MAV_CMD_MISSION_START
to relaxd's component (191); relaxd answers ACCEPTED and then arms and flies. Flown against both.
"""
import json
import time

import pytest

from conftest import (PX4_MAIN_OFFBOARD, autopilot_args, autopilot_sysid, command_acks,
                      gcs_heartbeat, is_armed, main_mode, mavutil, ulog_note)

RELAX_COMPONENT = 191


def watch(gcs, sysid, seconds, state):
    """Reads the ground-station link for `seconds`; keeps the last heartbeat and the texts."""
    end = time.time() + seconds
    while time.time() < end:
        if time.time() >= state.get("next_hb", 0.0):
            gcs_heartbeat(gcs)
            state["next_hb"] = time.time() + 1.0
        m = gcs.recv_match(blocking=True, timeout=0.2)
        if m is None:
            continue
        t = m.get_type()
        if t == "HEARTBEAT" and m.get_srcSystem() == sysid and m.get_srcComponent() == 1:
            state["hb"] = m
            state["ever_armed"] = state.get("ever_armed", False) or is_armed(m)
        elif t == "STATUSTEXT":
            state.setdefault("texts", []).append(m.text)


def fly_to_the_end(sim, gcs, sysid, state, budget_s):
    end = time.time() + budget_s
    while time.time() < end and sim.proc.poll() is None:
        watch(gcs, sysid, 1.0, state)
    code = sim.wait(60)
    out = sim.output()
    assert code is not None, f"relax sim did not end:\n{out}"
    return code, json.loads(out.strip().splitlines()[-1]), out


def start(sim_factory, autopilot, instance, gcs_port, mode):
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
    args = ["sim", "--scenario", "empty", "--seed", "1", "--instance", str(instance), "--gcs-port",
            str(gcs_port), "--json", "--out", "out", "--start", mode] + autopilot_args(autopilot)
    return gcs, sim_factory(args)


@pytest.mark.parametrize("autopilot,instance,gcs_port", [("px4", 8, 14760)])
def test_pilot_start_waits_for_the_pilot(sim_factory, autopilot, instance, gcs_port):
    gcs, sim = start(sim_factory, autopilot, instance, gcs_port, "pilot")
    sysid = autopilot_sysid(autopilot, instance)
    state = {}
    # Long past the point where relaxd is ready: it must still be waiting, disarmed.
    end = time.time() + 60
    while time.time() < end and not any("waiting for the pilot" in x for x in state.get("texts", [])):
        watch(gcs, sysid, 1.0, state)
    watch(gcs, sysid, 15.0, state)
    texts = state.get("texts", [])
    assert any("waiting for the pilot" in x for x in texts), f"relaxd never said it waits: {texts}\n{sim.output()}"
    assert not state.get("ever_armed"), "armed without the pilot's go"
    assert sim.proc.poll() is None, sim.output()
    # The pilot's go: Offboard (relaxd's setpoints are streaming), then arm.
    base = mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    for _ in range(5):
        acks = command_acks(gcs, (sysid, 1), mavutil.mavlink.MAV_CMD_DO_SET_MODE, base, PX4_MAIN_OFFBOARD, wait=1.0)
        watch(gcs, sysid, 1.5, state)
        if state.get("hb") is not None and main_mode(state["hb"].custom_mode) == PX4_MAIN_OFFBOARD:
            break
    assert main_mode(state["hb"].custom_mode) == PX4_MAIN_OFFBOARD, f"PX4 refused Offboard: {acks}"
    for _ in range(5):
        command_acks(gcs, (sysid, 1), mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, wait=1.0)
        watch(gcs, sysid, 1.5, state)
        if state.get("ever_armed"):
            break
    code, result, out = fly_to_the_end(sim, gcs, sysid, state, 150)
    note = ulog_note(out)
    assert state.get("ever_armed"), "never armed after the pilot's go" + note
    # The mission was flown to its end; how close the touchdown came is the mission flights'
    # business (test_mission_gcs.py): here PX4's GPS estimate, 0.3-0.9 m off the truth in SIH,
    # may put it just outside the reach radius.
    assert "relax: done: target reached" in out or "relax: done: aborted: touched down" in out, out + note
    assert "landed and disarmed" in out, out + note
    assert result["collisions"] == 0, out + note


@pytest.mark.parametrize("autopilot,instance,gcs_port", [("standin", 24, 14745), ("px4", 9, 14765)])
def test_command_start_needs_mission_start(sim_factory, autopilot, instance, gcs_port):
    gcs, sim = start(sim_factory, autopilot, instance, gcs_port, "command")
    sysid = autopilot_sysid(autopilot, instance)
    state = {}
    end = time.time() + 60
    while time.time() < end and not any("MISSION_START" in x for x in state.get("texts", [])):
        watch(gcs, sysid, 1.0, state)
    watch(gcs, sysid, 10.0, state)
    texts = state.get("texts", [])
    assert any("MISSION_START" in x for x in texts), f"relaxd never said what it waits for: {texts}\n{sim.output()}"
    assert not state.get("ever_armed"), "armed without MISSION_START"
    acks = []
    for _ in range(5):
        acks = command_acks(gcs, (sysid, RELAX_COMPONENT), mavutil.mavlink.MAV_CMD_MISSION_START, wait=1.0)
        if acks:
            break
    assert acks and acks[0] == mavutil.mavlink.MAV_RESULT_ACCEPTED, f"MISSION_START answered {acks}"
    code, result, out = fly_to_the_end(sim, gcs, sysid, state, 150)
    note = ulog_note(out)
    assert state.get("ever_armed"), "never armed after MISSION_START" + note
    assert result["collisions"] == 0, out + note
    if autopilot == "standin":
        assert result["outcome"] == "reached", out + note
        assert result["relaxd_exit"] == 0, out + note
    else:
        # As in the pilot start: flown to its end; the touchdown's precision is tested elsewhere.
        assert "relax: done: target reached" in out or "relax: done: aborted: touched down" in out, out + note
        assert "landed and disarmed" in out, out + note
