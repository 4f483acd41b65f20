"""A whole mission watched from the ground-station port, flown by the classical baseline and by
the trained D3QN (models/d3qn.onnx, run with tract inside relaxd, behind the safety shield): the
empty field with both, and the farm (20 random bars the survey map lacks, seed 1) with the D3QN;
the empty field and the farm against the real PX4 v1.16 firmware too. A mission is reached where
the vehicle touches down: within the reach radius.

`relax sim --scenario SCENARIO` runs the SITL and relaxd as a child process (lidar over a pty,
MAVLink over UDP, real time). This script is the ground station: it sends GCS heartbeats (PX4
sends STATUSTEXT only to links with a GCS) and checks, from PX4's own telemetry and the SITL's
ground truth, that the vehicle armed, entered Offboard, never collided, reached the target, landed
and disarmed.
"""
import json
import os
import time

import pytest

from conftest import (PX4_MAIN_OFFBOARD, autopilot_args, autopilot_sysid, gcs_heartbeat, is_armed,
                      main_mode, mavutil, ulog_note)

MODELS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "models")


@pytest.mark.parametrize(
    "autopilot,scenario,policy,instance,gcs_port,budget_s",
    [("standin", "empty", "baseline", 15, 14650, 150), ("standin", "empty", "onnx", 16, 14660, 150),
     ("standin", "farm", "onnx", 17, 14670, 280),
     ("px4", "empty", "baseline", 0, 14700, 180), ("px4", "farm", "onnx", 1, 14710, 320)],
)
def test_mission_end_to_end(sim_factory, tmp_path, autopilot, scenario, policy, instance, gcs_port, budget_s):
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
    sysid = autopilot_sysid(autopilot, instance)
    args = ["sim", "--scenario", scenario, "--seed", "1", "--instance", str(instance),
            "--gcs-port", str(gcs_port), "--json", "--out", "out"] + autopilot_args(autopilot)
    if policy == "onnx":
        model = os.path.join(MODELS, "d3qn.onnx")
        cfg = tmp_path / "relaxd.toml"
        cfg.write_text(f'[policy]\nkind = "onnx"\nmodel = "{model}"\n')
        args += ["--config", str(cfg)]
    sim = sim_factory(args)
    seen_armed = seen_offboard = False
    landed_states = []
    texts = []
    min_dist = float("inf")
    max_coll = 0
    last_hb = None
    next_hb = 0.0
    deadline = time.time() + budget_s
    while time.time() < deadline and sim.proc.poll() is None:
        if time.time() >= next_hb:
            gcs_heartbeat(gcs)
            next_hb = time.time() + 1.0
        m = gcs.recv_match(blocking=True, timeout=0.2)
        if m is None:
            continue
        t = m.get_type()
        if t == "HEARTBEAT" and m.get_srcSystem() == sysid and m.get_srcComponent() == 1:
            last_hb = m
            seen_armed |= is_armed(m)
            seen_offboard |= is_armed(m) and main_mode(m.custom_mode) == PX4_MAIN_OFFBOARD
        elif t == "EXTENDED_SYS_STATE":
            if not landed_states or landed_states[-1] != m.landed_state:
                landed_states.append(m.landed_state)
        elif t == "STATUSTEXT":
            texts.append(m.text)
        elif t == "NAMED_VALUE_FLOAT":
            if m.name == "gt_dist":
                min_dist = min(min_dist, m.value)
            elif m.name == "gt_coll":
                max_coll = max(max_coll, int(m.value))
    code = sim.wait(30)
    out = sim.output()
    note = ulog_note(out)
    assert code == 0, f"relax sim exited with {code}:\n{out}{note}"
    result = json.loads(out.strip().splitlines()[-1])
    assert result["outcome"] == "reached", out + note
    assert result["touchdown_m"] is not None and result["touchdown_m"] <= 1.0, out + note
    assert result["collisions"] == 0
    assert seen_armed, "never saw an armed heartbeat"
    assert seen_offboard, "never saw Offboard mode while armed"
    assert max_coll == 0, "ground truth reported a collision" + note
    assert min_dist <= 1.5, f"closest approach {min_dist:.2f} m"
    assert mavutil.mavlink.MAV_LANDED_STATE_IN_AIR in landed_states, landed_states
    assert landed_states[-1] == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND, landed_states
    assert last_hb is not None and not is_armed(last_hb), "vehicle still armed at the end"
    assert any("relax:" in x for x in texts), f"no relaxd STATUSTEXT forwarded: {texts}"
    if scenario == "farm":
        # The bars on the route are re-planned around in flight, off relaxd's decision loop.
        assert any("re-planned (" in x for x in texts), f"no in-flight re-plan reported: {texts}"
    if policy == "onnx":
        logs = "".join(p.read_text() for p in (tmp_path / "out").glob("relaxd-*.log"))
        assert "onnx:d3qn" in logs, f"relaxd did not report flying the ONNX policy:\n{logs[-2000:]}"
