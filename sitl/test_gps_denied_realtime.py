"""The GPS-denied localization circuit in real time: GPS off in the autopilot (EKF2_GPS_CTRL 0),
EKF2 on relax's ODOMETRY alone; relaxd localizes in the arena's survey map by scan matching and
flies the square circuit to the target.

Against the stand-in the circuit must be reached. Against the real PX4 v1.16 SITL (height from
SIH's range finder, EKF2_HGT_REF 2) it was reached in 4 of 7 runs with the defaults
(BENCHMARKS.md): in two the match lost the map in flight, relaxd said "localization diverged"
and landed the vehicle; in one PX4's own drift in Land put the touchdown just outside the reach
radius. So against real PX4 this flight checks what must hold every time: nothing is hit, the
vehicle ends landed and disarmed, a lost match lands it (exit 3), and a flight relaxd calls
reached touched down near the target with EKF2 close to the truth.
"""
import json

import pytest

from conftest import autopilot_args, ulog_note

# Reach radius plus the real PX4's landing spread measured on this circuit: its Land drifts on
# EKF2's velocity error (one touchdown 1.02 m off in seven).
PX4_TOUCHDOWN_BOUND_M = 1.5


# The real PX4's instance 5 is also the landing takeover's: one worker flies both in turn.
@pytest.mark.parametrize("autopilot,instance,gcs_port", [
    ("standin", 21, 14615),
    pytest.param("px4", 5, 14870, marks=pytest.mark.xdist_group("px4-instance-5")),
])
def test_gps_denied_circuit_reaches_on_relax_odometry(sim_factory, autopilot, instance, gcs_port):
    sim = sim_factory(["sim", "--gps-denied", "--json", "--instance", str(instance), "--gcs-port",
                       str(gcs_port), "--out", "out"] + autopilot_args(autopilot))
    code = sim.wait(330)
    out = sim.output()
    note = ulog_note(out)
    assert code is not None, f"relax sim --gps-denied did not end:\n{out[-4000:]}{note}"
    result = json.loads(out.strip().splitlines()[-1])
    assert result["collisions"] == 0, out[-3000:] + note
    err = result["px4_estimate_error"]
    print("outcome:", result["outcome"], "touchdown:", result["touchdown_m"], "EKF2 against the truth:", err)
    if autopilot == "px4" and result["relaxd_exit"] != 0:
        # A lost match must land the vehicle, said and counted as aborted.
        assert result["relaxd_exit"] == 3, out[-3000:] + note
        assert "localization diverged" in out, out[-3000:] + note
        assert "landed and disarmed" in out, out[-3000:] + note
        return
    assert result["relaxd_exit"] == 0, out[-3000:] + note
    assert "landed and disarmed" in out, out[-3000:] + note
    if autopilot == "standin":
        assert code == 0, f"relax sim --gps-denied exited with {code}:\n{out[-4000:]}{note}"
        assert result["outcome"] == "reached", out[-4000:] + note
        assert result["touchdown_m"] is not None and result["touchdown_m"] <= 1.0, result
    else:
        assert result["touchdown_m"] is not None and result["touchdown_m"] <= PX4_TOUCHDOWN_BOUND_M, result
    # Measured on this machine, real time: the stand-in RMS 0.131 m, largest 0.42 m over ~37000
    # samples; the real PX4 RMS 0.235-0.28 m, largest 0.64-0.87 m over 35000-50000 samples,
    # where relax's own poses were 0.14-0.21 m RMS from the truth.
    assert err is not None and err["samples"] > 10000, err
    assert err["rms_m"] <= (0.25 if autopilot == "standin" else 0.35), err
    assert "localization diverged" not in out, out[-3000:]
