"""The GPS-denied localization circuit in real time: GPS off in the autopilot (EKF2_GPS_CTRL 0),
EKF2 on relax's ODOMETRY alone; relaxd localizes in the arena's survey map by scan matching and
flies the square circuit to the target.

Only the stand-in flies it here. Against the real PX4 v1.16 SITL (height from SIH's range
finder, EKF2_HGT_REF 2) the circuit was reached in 6 of 7 runs with the defaults; in the other,
flying beside the east wall, the match slid along the wall with PX4's own drift until the
localization diverged and relaxd landed (BENCHMARKS.md). A flight that fails one run in seven
would fail the suite at random, so it joins once that is mended.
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
    # Measured on this machine, real time: the stand-in RMS 0.131 m, largest 0.42 m over ~37000
    # samples; the real PX4 RMS 0.235-0.265 m, largest 0.64-0.87 m over 35000-50000 samples
    # (four flights), where relax's own poses were 0.14 m RMS from the truth.
    assert err is not None and err["samples"] > 10000, err
    assert err["rms_m"] <= (0.25 if autopilot == "standin" else 0.35), err
    assert "localization diverged" not in out, out[-3000:]
