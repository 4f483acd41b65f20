"""A whole mission watched from the ground-station port.

`relax sim --scenario empty` runs the SITL and relaxd as a child process (lidar over a pty,
MAVLink over UDP, real time). This script is the ground station: it sends GCS heartbeats (PX4
sends STATUSTEXT only to links with a GCS) and checks, from PX4's own telemetry and the SITL's
ground truth, that the vehicle armed, entered Offboard, never collided, reached the target, landed
and disarmed.
"""
import json
import time

from conftest import PX4_MAIN_OFFBOARD, gcs_heartbeat, is_armed, main_mode, mavutil

INSTANCE = 5
GCS_PORT = 14650


def test_empty_mission_end_to_end(sim_factory):
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{GCS_PORT}", source_system=255, source_component=190)
    sim = sim_factory(["sim", "--scenario", "empty", "--seed", "1", "--instance", str(INSTANCE),
                       "--gcs-port", str(GCS_PORT), "--json", "--out", "out"])
    seen_armed = seen_offboard = False
    landed_states = []
    texts = []
    min_dist = float("inf")
    max_coll = 0
    last_hb = None
    next_hb = 0.0
    deadline = time.time() + 150
    while time.time() < deadline and sim.proc.poll() is None:
        if time.time() >= next_hb:
            gcs_heartbeat(gcs)
            next_hb = time.time() + 1.0
        m = gcs.recv_match(blocking=True, timeout=0.2)
        if m is None:
            continue
        t = m.get_type()
        if t == "HEARTBEAT" and m.get_srcSystem() == 1 and m.get_srcComponent() == 1:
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
    assert code == 0, f"relax sim exited with {code}:\n{out}"
    result = json.loads(out.strip().splitlines()[-1])
    assert result["outcome"] == "reached", out
    assert result["collisions"] == 0
    assert seen_armed, "never saw an armed heartbeat"
    assert seen_offboard, "never saw Offboard mode while armed"
    assert max_coll == 0, "ground truth reported a collision"
    assert min_dist <= 1.5, f"closest approach {min_dist:.2f} m"
    assert mavutil.mavlink.MAV_LANDED_STATE_IN_AIR in landed_states, landed_states
    assert landed_states[-1] == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND, landed_states
    assert last_hb is not None and not is_armed(last_hb), "vehicle still armed at the end"
    assert any("relax:" in x for x in texts), f"no relaxd STATUSTEXT forwarded: {texts}"
