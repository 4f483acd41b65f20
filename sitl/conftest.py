"""Shared helpers for the pymavlink SITL regression flights.

Each test starts the SITL (`relax sim`) as a subprocess on its own PX4 instance number, so the
tests do not share UDP ports, and talks MAVLink 2 to it with pymavlink.
"""
import os
import subprocess
import time

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported: speak MAVLink 2

import pytest  # noqa: E402
from pymavlink import mavutil  # noqa: E402

PX4_MAIN_OFFBOARD = 6
PX4_MAIN_AUTO = 4
PX4_SUB_LAND = 6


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


def wait_heartbeat(conn, timeout=15.0, keepalive=None):
    end = time.time() + timeout
    while time.time() < end:
        if keepalive:
            keepalive()
        m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if m is not None and m.get_srcSystem() == 1 and m.get_srcComponent() == 1:
            return m
    raise AssertionError(f"no PX4 heartbeat within {timeout} s")
