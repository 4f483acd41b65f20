"""The GPS-denied localization circuit in real time: GPS off in the autopilot (EKF2_GPS_CTRL 0),
EKF2 on relax's ODOMETRY alone; relaxd localizes in the arena's survey map by scan matching and
flies the square circuit to the target.

Only the stand-in flies it here: against the real PX4 v1.16 SITL the localization still loses
the match on the circuit's north leg (BENCHMARKS.md, "Localization"), so that flight is not part
of the suite yet.
"""
import json

import pytest

from conftest import autopilot_args, ulog_note


@pytest.mark.parametrize("autopilot,instance,gcs_port", [("standin", 21, 14615)])
def test_gps_denied_circuit_reaches_on_relax_odometry(sim_factory, autopilot, instance, gcs_port):
    sim = sim_factory(["sim", "--gps-denied", "--json", "--instance", str(instance), "--gcs-port",
                       str(gcs_port), "--out", "out"] + autopilot_args(autopilot))
    code = sim.wait(330)
    out = sim.output()
    note = ulog_note(out)
    assert code == 0, f"relax sim --gps-denied exited with {code}:\n{out[-4000:]}{note}"
    result = json.loads(out.strip().splitlines()[-1])
    assert result["outcome"] == "reached", out[-4000:] + note
    assert result["relaxd_exit"] == 0, out[-3000:] + note
    assert result["collisions"] == 0, out[-3000:] + note
    assert result["touchdown_m"] is not None and result["touchdown_m"] <= 1.0, result
    err = result["px4_estimate_error"]
    print("EKF2 against the truth:", err)
    # Measured on this machine, real time: RMS 0.131 m, largest 0.42 m over ~37000 samples.
    assert err is not None and err["samples"] > 10000, err
    assert err["rms_m"] <= 0.25, err
    assert "localization diverged" not in out, out[-3000:]
