"""Shared helpers for the pymavlink SITL regression flights.

Each test starts the SITL (`relax sim`) as a subprocess on its own PX4 instance number, so the
tests do not share UDP ports, and talks MAVLink 2 to it with pymavlink. Flights run against both
autopilots: relax's PX4 stand-in and the real PX4 v1.16 firmware as SITL (`--autopilot px4`,
which `scripts/setup-px4.sh` unpacks into .px4/). With the real firmware the system id is the
instance plus one (the stand-in's is always 1), and a failing flight's message names PX4's ULog.
"""
import os
import subprocess
import time

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported: speak MAVLink 2

import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402

PX4_MAIN_POSCTL = 3
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_AUTO = 4
PX4_SUB_LOITER = 3
PX4_SUB_LAND = 6

AUTOPILOTS = ["standin", "px4"]


def autopilot_args(autopilot):
    """`relax sim` arguments that choose the autopilot."""
    return [] if autopilot == "standin" else ["--autopilot", "px4"]


def autopilot_sysid(autopilot, instance):
    """The autopilot's MAVLink system id."""
    return 1 if autopilot == "standin" else instance + 1


def ulog_note(out):
    """Where the real PX4's ULog of a flight is, from `relax sim`'s output (empty otherwise)."""
    lines = [line for line in out.splitlines() if line.startswith("PX4 ULog:")]
    return ("\n" + lines[-1]) if lines else ""


def relax_bin(name="relax"):
    base = os.environ.get("RELAX_BIN", os.path.join(os.path.dirname(__file__), "..", "target", "release"))
    path = os.path.join(base, name)
    if not os.path.exists(path):
        raise RuntimeError(f"{path} not found: build with `cargo build --release --bins` or set RELAX_BIN")
    return path


def main_mode(custom_mode):
    return (custom_mode >> 16) & 0xFF


def sub_mode(custom_mode):
    return (custom_mode >> 24) & 0xFF


def is_armed(hb):
    return bool(hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


class Sim:
    """A `relax sim` subprocess; stopped (and its output kept) at the end."""

    def __init__(self, args, tmp_path):
        self.log_path = tmp_path / "relax-sim.log"
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen([relax_bin()] + args, stdout=self.log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, cwd=tmp_path)

    def output(self):
        if not self.log.closed:
            self.log.flush()
        return self.log_path.read_text()

    def wait(self, timeout):
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


@pytest.fixture
def sim_factory(tmp_path):
    sims = []

    def start(args):
        s = Sim(args, tmp_path)
        sims.append(s)
        return s

    yield start
    for s in sims:
        s.stop()


def gcs_heartbeat(conn):
    conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)


def wait_heartbeat(conn, timeout=15.0, keepalive=None, sysid=1):
    end = time.time() + timeout
    while time.time() < end:
        if keepalive:
            keepalive()
        m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if m is not None and m.get_srcSystem() == sysid and m.get_srcComponent() == 1:
            return m
    raise AssertionError(f"no PX4 heartbeat within {timeout} s")


def drain(conn):
    """Reads everything queued, so the socket buffer never overflows and drops an ACK."""
    while conn.recv_match(blocking=False) is not None:
        pass


def command_acks(conn, target, cmd, *params, wait=1.5, keep=None):
    """One COMMAND_LONG; every COMMAND_ACK for it within `wait` seconds (some PX4 v1.16 builds
    answer DO_SET_MODE twice: ACCEPTED at once, then Commander's result). `keep` runs every
    50 ms meanwhile (a setpoint stream that must not stop)."""
    p = list(params) + [0.0] * (7 - len(params))
    drain(conn)
    conn.mav.command_long_send(target[0], target[1], cmd, 0, *p)
    acks = []
    end = time.time() + wait
    while time.time() < end:
        if keep:
            keep()
        m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.05)
        if m is not None and m.command == cmd:
            acks.append(m.result)
    return acks


def mode_of(hb):
    """(main mode, sub mode) of a PX4 HEARTBEAT."""
    return main_mode(hb.custom_mode), sub_mode(hb.custom_mode)


def pytest_configure(config):
    config.addinivalue_line("markers", "px4: a flight against the real PX4 firmware (SITL, SIH)")


def pytest_collection_modifyitems(config, items):
    """Marks every flight parametrised with the real PX4 as `px4`: the suite flies those on
    fewer workers (`-m px4`), as a CPU-starved PX4 SITL flies worse than the firmware on a
    flight controller would."""
    for item in items:
        spec = getattr(item, "callspec", None)
        if spec is not None and spec.params.get("autopilot") == "px4":
            item.add_marker(pytest.mark.px4)
