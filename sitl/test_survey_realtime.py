"""The SITL survey in real time over the wire protocols: `relax sim --survey` starts the SITL and
relaxd (mapping mode, no mission: a passenger), and flies the arena circuit with the scripted
manual pilot on the ground-station port, by stick in Position mode, as a person with
QGroundControl and a joystick would. relaxd must build the map from the lidar on its pty and save
it on the disarm; the SITL's ground truth then scores the saved ROS map.

This script checks what a user would: the pilot flew the whole circuit and the vehicle is down
and disarmed, relaxd never took control (no Offboard), the map files exist and load, relaxd said
it saved on the disarm, and the map and relaxd's trajectory match the true world.
"""
import json

import pytest

from conftest import autopilot_args, ulog_note
from yaml_free_check import assert_map_files


# Against the real PX4 (`("px4", 4, 14730)`) the flight is flown, but the map is not yet good
# enough to test: PX4's EKF heading wanders 10-33 degrees from SIH's truth, and in two runs the
# map's aligned precision was 0.546 and 0.270 (BENCHMARKS.md). Stand-in only until then.
@pytest.mark.parametrize("autopilot,instance,gcs_port", [("standin", 19, 14690)])
def test_realtime_survey_maps_the_arena_and_saves_on_disarm(sim_factory, tmp_path, autopilot, instance, gcs_port):
    sim = sim_factory(["sim", "--scenario", "arena", "--seed", "1", "--survey", "--instance", str(instance),
                       "--gcs-port", str(gcs_port), "--json", "--out", "out"] + autopilot_args(autopilot))
    code = sim.wait(420)
    out = sim.output()
    note = ulog_note(out)
    assert code == 0, f"relax sim --survey exited with {code}:\n{out[-4000:]}{note}"
    result = json.loads(out.strip().splitlines()[-1])
    assert result["pilot"] == "Done", out[-4000:] + note
    assert result["collisions"] == 0
    # relaxd, a passenger, stops cleanly on the SIGTERM after the flight
    assert result["relaxd_exit"] == 0, out[-3000:]
    score = result["map_score"]
    print("map score:", score, "ATE:", result["ate"])
    # Measured on this machine (seed 1, real time), three runs (two of them side by side):
    # precision 0.60-0.76, recall 0.96-1.00 over 3400-5200 observed surface cells. Real time
    # jitters with the CPU: with it shared (flights side by side in CI, or busy loops on both
    # cores) the figures sit at the low end. The bounds are loose for that jitter: a map built
    # in a turned or shifted frame, or from smeared scans, falls far below them.
    assert score["observed_surface_cells"] > 2500, score
    if autopilot == "px4":
        # The real PX4's EKF heading (magnetometer) sits a few degrees off the truth and the map
        # is built in PX4's frame: its shape is scored in the frame that lays the trajectory onto
        # the truth (one run here turned 2.8 deg: precision 0.23 unaligned).
        score = result["map_score_aligned"]
        print("aligned map score:", score)
    assert score["precision"] > 0.35, score
    assert score["recall"] > 0.45, score
    # relaxd's trajectory (saved beside the map) against the truth, relaxd's clock offset
    # searched, three runs: 0.11-0.17 m after rigid alignment, 0.36-0.41 m without, ~790 poses.
    ate = result["ate"]
    assert ate is not None and ate["poses"] > 500, ate
    if autopilot == "standin":
        assert ate["ate_aligned_m"] < 0.35, ate
        assert ate["ate_m"] < 0.8, ate
    else:
        # PX4's own EKF heading wandered 10-30 deg from SIH's truth in these flights (its ULog's
        # vehicle_attitude against vehicle_attitude_groundtruth), and relaxd's mapper starts from
        # it: one run's trajectory, aligned, was 0.44 m RMS off the truth.
        assert ate["ate_aligned_m"] < 0.6, ate
    assert (tmp_path / "out" / "survey-arena-seed1.trajectory.csv").exists()
    assert_map_files(tmp_path / "out" / "survey-arena-seed1.yaml")
    logs = "".join(p.read_text() for p in (tmp_path / "out").glob("relaxd-*.log"))
    assert "reason=Disarmed" in logs, logs[-3000:]
    assert "Offboard" not in out, "relaxd took control during a manual survey"
