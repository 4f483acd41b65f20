"""Conformance: the same MAVLink sequence sent to the PX4 stand-in and to the real PX4 v1.16
firmware, as a companion computer on the onboard link; the modes, ACKs, arming states and
parameter answers they give must be the same.

Run alone it prints both transcripts side by side:
    RELAX_BIN=target/release .venv/bin/python sitl/test_conformance.py
"""
import concurrent.futures
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import pytest  # noqa: E402

from conftest import (PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_SUB_LOITER, Sim, autopilot_args,  # noqa: E402
                      autopilot_sysid, command_acks, is_armed, mavutil, mode_of, ulog_note,
                      wait_heartbeat)

SET_MODE = mavutil.mavlink.MAV_CMD_DO_SET_MODE
ARM = mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM
CUSTOM = mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
INSTANCES = {"standin": 25, "px4": 3}


def last_heartbeat(conn, sysid, seconds):
    end = time.time() + seconds
    hb = None
    while time.time() < end:
        m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.05)
        if m is not None and m.get_srcSystem() == sysid and m.get_srcComponent() == 1:
            hb = m
    assert hb is not None, "no heartbeat"
    return hb


def read_param(conn, sysid, name):
    conn.mav.param_request_read_send(sysid, 1, name.encode(), -1)
    end = time.time() + 3.0
    while time.time() < end:
        m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.1)
        if m is not None and m.param_id == name:
            return {"type": m.param_type, "value": round(m.param_value, 3)}
    return None


def transcript(autopilot, tmp_path):
    """The answers of one autopilot to the sequence, as plain data."""
    instance = INSTANCES[autopilot]
    sim = Sim(["sim", "--scenario", "empty", "--serve", "--instance", str(instance),
               "--gcs-port", str(14800 + instance)] + autopilot_args(autopilot), tmp_path)
    sysid = autopilot_sysid(autopilot, instance)
    target = (sysid, 1)
    comp = mavutil.mavlink_connection(f"udpin:127.0.0.1:{14540 + instance}", source_system=sysid,
                                      source_component=191)
    steps = []

    def step(name, acks, seconds=1.5):
        hb = last_heartbeat(comp, sysid, seconds)
        steps.append({"step": name, "acks": acks, "mode": list(mode_of(hb)), "armed": is_armed(hb)})

    try:
        wait_heartbeat(comp, timeout=60, sysid=sysid)
        comp.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        end = time.time() + 40
        while wait_heartbeat(comp, sysid=sysid).system_status != mavutil.mavlink.MAV_STATE_STANDBY:
            assert time.time() < end, "never reached STANDBY"
        step("start", [])
        step("offboard, disarmed, no stream", command_acks(comp, target, SET_MODE, CUSTOM, PX4_MAIN_OFFBOARD, 0))
        step("arm in offboard, no stream", command_acks(comp, target, ARM, 1))
        step("hold", command_acks(comp, target, SET_MODE, CUSTOM, PX4_MAIN_AUTO, PX4_SUB_LOITER))
        step("arm in hold", command_acks(comp, target, ARM, 1))
        step("offboard, armed, no stream", command_acks(comp, target, SET_MODE, CUSTOM, PX4_MAIN_OFFBOARD, 0))
        step("disarm", command_acks(comp, target, ARM, 0))
        # A command PX4's SITL has no handler for (DO_SET_SERVO, without servos): UNSUPPORTED.
        step("unsupported command", command_acks(comp, target, mavutil.mavlink.MAV_CMD_DO_SET_SERVO, 1, 1500))
        params = {n: read_param(comp, sysid, n) for n in
                  ["COM_OF_LOSS_T", "COM_OBL_RC_ACT", "EKF2_EV_CTRL", "MAV_1_MODE", "NO_SUCH_PARAM"]}
        steps.append({"step": "parameters", "params": params})
    finally:
        sim.stop()
    return steps, ulog_note(sim.output())


def differences(a, b):
    out = []
    for x, y in zip(a, b):
        if x != y:
            out.append(f"{x['step']}: stand-in {json.dumps(x)} / PX4 {json.dumps(y)}")
    if len(a) != len(b):
        out.append(f"{len(a)} steps against {len(b)}")
    return out


@pytest.mark.px4
def test_standin_answers_as_px4(tmp_path):
    (tmp_path / "standin").mkdir()
    (tmp_path / "px4").mkdir()
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        s = pool.submit(transcript, "standin", tmp_path / "standin")
        p = pool.submit(transcript, "px4", tmp_path / "px4")
        (standin, _), (px4, note) = s.result(), p.result()
    diff = differences(standin, px4)
    assert not diff, "\n".join(diff) + note


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as d:
        for who in ["standin", "px4"]:
            Path(d, who).mkdir()
        a, _ = transcript("standin", Path(d, "standin"))
        b, note = transcript("px4", Path(d, "px4"))
        for x, y in zip(a, b):
            mark = "  " if x == y else "!="
            print(f"{mark} {x['step']}\n     stand-in {json.dumps(x)}\n     PX4      {json.dumps(y)}")
        print(note)
