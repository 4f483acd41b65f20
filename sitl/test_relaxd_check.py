"""`relaxd check`, the preflight check, against `relax sim --serve`: the PX4 stand-in on UDP and
the simulated A1 on a pseudo-terminal (the arena: crates and poles within the A1's 12 m).

With everything in place the check exits 0 with OK (and at most WARN) lines. Then one thing is
broken at a time, each a FAIL line naming it and exit status 1: a config whose map file is
missing, a config value out of range, a parameter rule PX4's value breaks, a serial path that
does not exist, a MAVLink port nobody sends to.

No pymavlink here: relaxd's check is the only MAVLink peer besides the simulator. The two tests
run on their own instances (26 and 27, ground-station ports 14770 and 14775), so they can run
side by side. A third runs the check against the real PX4 v1.16 firmware (instance 4, port 14800).
"""
import os
import re
import socket
import subprocess
import time

import pytest

CHECK_TIMEOUT_S = 30  # one check: at most 5 s per wait, plus the 2 s lidar measurement


def binary(name):
    base = os.environ.get("RELAX_BIN", os.path.join(os.path.dirname(__file__), "..", "target", "release"))
    path = os.path.join(base, name)
    if not os.path.exists(path):
        raise RuntimeError(f"{path} not found: build with `cargo build --release --bins` or set RELAX_BIN")
    return path


class Served:
    """`relax sim --serve` on one instance: the lidar's pty and the companion's UDP port."""

    def __init__(self, tmp_path, instance, gcs_port, autopilot=()):
        self.tmp = tmp_path
        self.log_path = tmp_path / "relax-sim.log"
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            [binary("relax"), "sim", "--scenario", "arena", "--serve", "--instance", str(instance),
             "--gcs-port", str(gcs_port), "--out", str(tmp_path / "out"), *autopilot],
            stdout=self.log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=tmp_path)
        end = time.time() + (90 if autopilot else 30)
        self.lidar = self.port = None
        while self.lidar is None or self.port is None:
            assert self.proc.poll() is None, "relax sim ended:\n" + self.output()
            assert time.time() < end, "relax sim printed no lidar and mavlink lines:\n" + self.output()
            time.sleep(0.1)
            out = self.output()
            m = re.search(r"^lidar: (\S+)$", out, re.M)
            self.lidar = m.group(1) if m else None
            m = re.search(r"^mavlink onboard: udp \S+ -> 127\.0\.0\.1:(\d+)$", out, re.M)
            self.port = int(m.group(1)) if m else None
        # The stand-in's EKF aligns 2 s after start: then it has a local position and home.
        time.sleep(2.5)

    def output(self):
        self.log.flush()
        return self.log_path.read_text()

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()

    def check(self, *args, serial=None, mavlink=None, config=""):
        """Runs `relaxd check` against this simulator with a config file of `config`; returns
        (exit status, stdout lines, stderr, seconds)."""
        cfg = self.tmp / f"check-{time.monotonic_ns()}.toml"
        cfg.write_text(config)
        cmd = [binary("relaxd"), "check", "--config", str(cfg),
               "--serial", serial or self.lidar,
               "--mavlink", mavlink or f"udpin:127.0.0.1:{self.port}", "--log", "text"] + list(args)
        t0 = time.time()
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=CHECK_TIMEOUT_S, cwd=self.tmp)
        took = time.time() - t0
        lines = r.stdout.splitlines()
        print(f"$ {' '.join(cmd)}\n{r.stdout}{r.stderr}({took:.1f} s, exit {r.returncode})")
        return r.returncode, lines, r.stderr, took


@pytest.fixture
def served(tmp_path):
    sims = []

    def start(instance, gcs_port, autopilot=()):
        s = Served(tmp_path, instance, gcs_port, autopilot)
        sims.append(s)
        return s

    yield start
    for s in sims:
        s.stop()


def line(lines, prefix):
    """The one line starting with `prefix`."""
    found = [x for x in lines if x.startswith(prefix)]
    assert len(found) == 1, f"{prefix!r} in\n" + "\n".join(lines)
    return found[0]


def assert_tagged(lines):
    for x in lines:
        assert re.match(r"^(OK  |WARN|FAIL) [a-zA-Z0-9_ ]+: ", x), f"not an item line: {x!r}"


def free_udp_port():
    """A UDP port nobody has bound (the OS's pick, released again)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_check_passes_then_fails_on_a_missing_map_and_a_bad_value(served, tmp_path):
    sim = served(26, 14770)
    # Everything in place: exit 0, every item OK or WARN.
    code, lines, err, took = sim.check()
    assert code == 0, "\n".join(lines) + err + sim.output()
    assert_tagged(lines)
    assert not [x for x in lines if x.startswith("FAIL")], lines
    assert line(lines, "OK   lidar: RPLIDAR A1 (model 0x18)").endswith(f"on {sim.lidar}")
    assert line(lines, "OK   lidar health:") == "OK   lidar health: Good"
    rate = float(re.search(r"([\d.]+) Hz", line(lines, "OK   lidar scan rate:")).group(1))
    assert 4.5 < rate < 6.5, f"the simulated A1 turns at 5.5 Hz, measured {rate}"
    valid = int(re.search(r"returns: (\d+) valid", line(lines, "OK   lidar returns:")).group(1))
    assert valid > 20, "the arena's crates and poles are within 12 m"
    assert "nearest ahead" in line(lines, "OK   lidar mount: upright")
    assert f"on udpin:127.0.0.1:{sim.port}" in line(lines, "OK   autopilot: PX4, system 1 component 1")
    assert line(lines, "OK   autopilot version:") == "OK   autopilot version: PX4 v1.16.0 (release), custom version relaxsim"
    assert line(lines, "OK   param COM_OF_LOSS_T:") == "OK   param COM_OF_LOSS_T: 1 s"
    line(lines, "OK   param COM_OBL_RC_ACT: 4 (Land mode")
    line(lines, "OK   local position:")
    assert "GPS 3D fix" in line(lines, "OK   global position:")
    assert line(lines, "OK   armed:") == "OK   armed: disarmed, on the ground"
    line(lines, "OK   map: none configured")
    line(lines, "OK   model: none needed")
    assert "a flight could start" in err
    assert took < CHECK_TIMEOUT_S

    # The config names a map file that is not there.
    missing = tmp_path / "no-such-map.yaml"
    code, lines, err, _ = sim.check(config=f'[planning]\nmap = "{missing}"\n')
    assert code == 1, lines
    assert str(missing) in line(lines, "FAIL map:")
    assert [x for x in lines if x.startswith("FAIL")] == [line(lines, "FAIL map:")], lines
    assert "no flight: 1 FAIL" in err

    # A value out of range: the config fails, naming the key; the valid sections are still checked.
    code, lines, _, _ = sim.check(config="[mission]\naltitude_m = 100.0\n")
    assert code == 1, lines
    assert "mission.altitude_m" in line(lines, "FAIL config:")
    line(lines, "OK   lidar: RPLIDAR A1")
    line(lines, "OK   autopilot: PX4")


def test_check_fails_on_a_wrong_serial_path_a_silent_port_and_a_refused_parameter(served):
    sim = served(27, 14775)
    # A serial path that does not exist: the lidar fails naming it; PX4 is still checked.
    code, lines, _, _ = sim.check(serial="/dev/relax-check-no-such-tty")
    assert code == 1, lines
    fail = line(lines, "FAIL lidar:")
    assert "/dev/relax-check-no-such-tty" in fail, fail
    assert not [x for x in lines if x.startswith("OK   lidar")], lines
    line(lines, "OK   autopilot: PX4")

    # A MAVLink port nobody sends to: no heartbeat, naming the connection, within the wait.
    silent = f"udpin:127.0.0.1:{free_udp_port()}"
    code, lines, _, took = sim.check(mavlink=silent)
    assert code == 1, lines
    assert line(lines, "FAIL autopilot:").startswith(f"FAIL autopilot: no heartbeat on {silent} within 5 s"), lines
    line(lines, "OK   lidar: RPLIDAR A1")
    assert took < 15, f"the heartbeat wait is 5 s, the check took {took:.1f} s"

    # PX4's COM_OF_LOSS_T (1 s) above what this config accepts: that parameter fails.
    code, lines, _, _ = sim.check(config="[autopilot.params]\nmax_offboard_loss_s = 0.5\n")
    assert code == 1, lines
    fail = line(lines, "FAIL param COM_OF_LOSS_T:")
    assert "COM_OF_LOSS_T is 1.0 s" in fail and "max_offboard_loss_s" in fail, fail
    assert [x for x in lines if x.startswith("FAIL")] == [fail], lines


@pytest.mark.parametrize("autopilot", ["px4"])
def test_check_against_the_real_px4_firmware(served, autopilot):
    sim = served(4, 14800, ("--autopilot", "px4"))
    # PX4 needs its GPS fix and EKF2's alignment first: the check only reads, so it is simply
    # run again until the estimator is ready (or the wait is over).
    end = time.time() + 60
    while True:
        code, lines, err, _ = sim.check()
        if code == 0 or time.time() > end:
            break
        time.sleep(3)
    assert code == 0, "\n".join(lines) + err + sim.output()
    assert_tagged(lines)
    assert line(lines, "OK   autopilot version:").startswith("OK   autopilot version: PX4 v1.16.0"), lines
    assert line(lines, "OK   param COM_OF_LOSS_T:") == "OK   param COM_OF_LOSS_T: 1 s"
    line(lines, "OK   param COM_OBL_RC_ACT:")
    line(lines, "OK   local position:")
    assert "GPS" in line(lines, "OK   global position:")
    assert line(lines, "OK   armed:") == "OK   armed: disarmed, on the ground"
    # A parameter rule PX4's own value breaks: named, exit 1.
    code, lines, _, _ = sim.check(config="[autopilot.params]\nmax_offboard_loss_s = 0.5\n")
    assert code == 1, lines
    fail = line(lines, "FAIL param COM_OF_LOSS_T:")
    assert "max_offboard_loss_s" in fail, fail
