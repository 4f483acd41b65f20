"""Slamtec's own SDK (the C++ driver inside rplidar_ros, wrapped by PyPI's `pyrplidarsdk`) reads
the simulated A1 of `relax sim --serve` in every scan mode the device advertises.

Each mode is read in a child process: the SDK is C++ in this process's address space, and a
crash there (an empty GET_LIDAR_CONF reply makes it read through a null pointer) must fail this
test, not take the pytest worker and the SITL's cleanup with it.

The SDK starts its typical scan mode: it asks GET_LIDAR_CONF for the typical mode id, then
sends EXPRESS_SCAN with that id as working mode (SCAN when the mode's answer type is 0x81), and
`pyrplidarsdk` can start nothing else. So the SDK talks to the device through a relay
pseudo-terminal that passes every byte through, records the requests, and for the other modes
answers the typical-mode entry (0x7C) itself with the mode id under test. Everything else (mode
enumeration, scan request, the data format of each mode) is the device's and the SDK's own.

The arena (walls 20 m away, beyond the A1's 12 m) from its centre: returns only from the crates,
the container and the poles within 12 m, the nearest a crate face about 6.9 m off.
"""
import math
import multiprocessing
import os
import select
import time
import tty

import pyrplidarsdk

INSTANCE = 3  # its own PX4 instance: the SITL tests run side by side
GCS_PORT = 14630
ROTATION_HZ = 5.5  # the simulated A1's head
TYPICAL_MODE = 3  # Sensitivity, as an A1M8 with firmware 1.29 reports
CMD_SCAN = 0x20
CMD_EXPRESS_SCAN = 0x82
CMD_GET_LIDAR_CONF = 0x84
CONF_TYPICAL = 0x7C
# Crate 1 at (8, 3), 1.5 m x 1 m half extents, turned 0.3 rad: its near face lies 6.9-7.3 m off,
# from 330 to 347 degrees clockwise (the sensor's frame). The model's spurious short readings
# (0.2-2 m, 0.5 % of samples) are the only returns nearer.
FACE_M = (2.5, 7.3)


class Relay:
    """A pseudo-terminal for the SDK in front of the simulated A1's, pumped by a child process
    (the SDK's calls block holding the GIL, so a thread would stall with them). Requests are
    framed (`A5 CMD [LEN PAYLOAD CHK]`) and reported back; with `typical` set, GET_LIDAR_CONF
    0x7C is answered here with that mode id instead of being forwarded."""

    def __init__(self, device_path, typical=None):
        master, self.slave = os.openpty()
        tty.setraw(self.slave)  # kept open here: the pty outlives the SDK's close
        self.path = os.ttyname(self.slave)
        log_r, log_w = os.pipe()
        self.log = log_r
        owner = os.getpid()
        self.pid = os.fork()
        if self.pid == 0:  # the pump
            try:
                os.close(log_r)
                dev = os.open(device_path, os.O_RDWR | os.O_NOCTTY)
                tty.setraw(dev)
                _pump(master, dev, log_w, typical, owner)
            finally:
                os._exit(0)
        os.close(master)
        os.close(log_w)

    def close(self):
        """Stops the pump; returns the requests it saw as (command, payload)."""
        os.kill(self.pid, 9)
        os.waitpid(self.pid, 0)
        data = b""
        while chunk := os.read(self.log, 65536):
            data += chunk
        os.close(self.log)
        os.close(self.slave)
        reqs = [bytes.fromhex(line) for line in data.decode().split()]
        return [(r[1], r[3:-1] if r[1] & 0x80 else b"") for r in reqs]


def _pump(master, dev, log, typical, owner):
    pending = b""
    while os.getppid() == owner:  # ends with the process that started it, however it ends
        ready, _, _ = select.select([master, dev], [], [], 0.2)
        if master in ready:
            pending += os.read(master, 4096)
            fwd = b""
            while pending:
                if pending[0] != 0xA5:
                    fwd, pending = fwd + pending[:1], pending[1:]
                    continue
                if len(pending) < 2:
                    break
                cmd = pending[1]
                n = 2
                if cmd & 0x80:
                    if len(pending) < 3 or len(pending) < 4 + pending[2]:
                        break
                    n = 4 + pending[2]
                packet, pending = pending[:n], pending[n:]
                os.write(log, packet.hex().encode() + b"\n")
                conf = int.from_bytes(packet[3:7], "little") if cmd == CMD_GET_LIDAR_CONF else None
                if conf == CONF_TYPICAL and typical is not None:
                    # Descriptor (6 bytes, single reply, type 0x20), the type echoed, a u16.
                    reply = bytes([0xA5, 0x5A, 6, 0, 0, 0, 0x20]) + packet[3:7] + typical.to_bytes(2, "little")
                    os.write(master, reply)
                else:
                    fwd += packet
            if fwd:
                os.write(dev, fwd)
        if dev in ready:
            # Nobody reading the SDK's side fills its pty: a UART's bytes are lost the same way.
            data = os.read(dev, 4096)
            os.set_blocking(master, False)
            try:
                os.write(master, data)
            except BlockingIOError:
                pass
            os.set_blocking(master, True)


def read_revolutions(path, count):
    """Connects the SDK, starts its typical scan and returns `count` revolutions as
    (angles_rad, ranges_m, timestamp_ns)."""
    drv = pyrplidarsdk.RplidarDriver(port=path, baudrate=115200)
    assert drv.connect(), "SDK connect"
    try:
        info = drv.get_device_info()
        assert info is not None and info.model == 0x18, info  # A1M8
        assert info.firmware_version == (1 << 8) | 29, info
        health = drv.get_health()
        assert health is not None and health.error_code == 0, health
        assert drv.start_scan(), "SDK start_scan"
        revs = []
        end = time.time() + 10
        while len(revs) < count and time.time() < end:
            got = drv.get_scan_data_with_timestamp()
            if got is not None:
                angles, ranges, _qualities, ts = got
                revs.append((angles, ranges, ts))
        drv.stop_scan()
        return revs
    finally:
        drv.disconnect()


def _read_mode_child(conn, device_path, typical):
    try:
        relay = Relay(device_path, typical)
        try:
            revs = read_revolutions(relay.path, 4)
        finally:
            requests = relay.close()
        conn.send(("ok", revs, requests))
    except Exception as e:  # reported to the test, which fails on it
        conn.send(("error", repr(e), None))


def read_mode(device_path, typical, timeout=30):
    """`read_revolutions` through a `Relay`, in a child process; returns (revolutions,
    requests)."""
    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_read_mode_child, args=(send, device_path, typical))
    child.start()
    send.close()
    got = None
    try:
        if recv.poll(timeout):
            got = recv.recv()
    except EOFError:
        pass
    child.join(5)
    if child.is_alive():
        child.kill()
        child.join()
    assert got is not None, (f"the SDK's process ended with {child.exitcode} and no result "
                             "(negative: killed by that signal)")
    status, revs, requests = got
    assert status == "ok", revs
    return revs, requests


def face_bearing_deg(revs):
    """Median bearing (clockwise degrees) of the returns from the nearest crate's face."""
    face = sorted(a * 180.0 / math.pi for angles, ranges, _ in revs
                  for a, r in zip(angles, ranges) if FACE_M[0] < r < FACE_M[1])
    assert len(face) > 20, f"{len(face)} returns from the crate face"
    return face[len(face) // 2]


# (forced typical mode or None for the device's own, the request that must start it, its
# samples per second)
MODES = {
    "sensitivity (typical)": (None, (CMD_EXPRESS_SCAN, TYPICAL_MODE), 8000),
    "standard": (0, (CMD_SCAN, None), 2000),
    "express": (1, (CMD_EXPRESS_SCAN, 1), 4000),
    "boost": (2, (CMD_EXPRESS_SCAN, 2), 8000),
}


def test_slamtec_sdk_reads_every_advertised_mode(sim_factory, tmp_path):
    t0 = time.time()
    link = tmp_path / "rplidar"
    sim = sim_factory(["sim", "--scenario", "arena", "--serve", "--instance", str(INSTANCE),
                       "--gcs-port", str(GCS_PORT), "--lidar-link", str(link)])
    end = time.time() + 20
    while not link.exists():
        assert sim.proc.poll() is None, sim.output()
        assert time.time() < end, "no lidar link:\n" + sim.output()
        time.sleep(0.05)

    bearing = {}
    for name, (typical, (cmd, working_mode), rate) in MODES.items():
        revs, requests = read_mode(str(link), typical)
        # The SDK asked for this mode the way it asks a real A1 for it.
        starts = [(c, p[0] if p else None) for c, p in requests if c in (CMD_SCAN, CMD_EXPRESS_SCAN)]
        assert starts[-1:] == [(cmd, working_mode)], f"{name}: {starts}"
        assert len(revs) >= 3, f"{name}: {len(revs)} revolutions"
        stamps = [ts for _, _, ts in revs]
        periods = [(b - a) / 1e9 for a, b in zip(stamps, stamps[1:])]
        for p in periods:
            assert 0.7 / ROTATION_HZ < p < 1.3 / ROTATION_HZ, f"{name}: revolutions {periods} s apart"
        per_rev = rate / ROTATION_HZ
        for angles, ranges, _ in revs:
            assert ranges and all(0.15 <= r <= 12.0 for r in ranges), f"{name}: ranges {min(ranges)}..{max(ranges)}"
            assert all(0.0 <= a < 2 * math.pi for a in angles), name
            # About a fifth of the circle has something within 12 m (measured 22 %): fewer means
            # lost samples, more a mode sending at another rate than it advertises.
            assert 0.12 * per_rev < len(ranges) < 0.35 * per_rev, f"{name}: {len(ranges)} returns"
        pool = sorted(r for _, ranges, _ in revs for r in ranges)
        p10 = pool[len(pool) // 10]
        assert 6.8 < p10 < 7.3, f"{name}: 10th percentile range {p10} m (measured 7.05)"
        bearing[name] = face_bearing_deg(revs)
        assert 336.0 < bearing[name] < 342.0, f"{name}: crate face at {bearing[name]} deg (measured 339)"
        print(f"{name}: {len(revs)} revolutions, {[len(r) for _, r, _ in revs]} returns, "
              f"10th percentile {p10:.2f} m, crate face at {bearing[name]:.2f} deg, "
              f"{time.time() - t0:.1f} s")
    # Every mode puts the crate face at the same bearing (measured within 0.5 degrees): the
    # ultra capsules' angles are the host's reconstruction, a parallax error there turns it by
    # degrees.
    assert max(bearing.values()) - min(bearing.values()) < 1.5, bearing
    print(f"total {time.time() - t0:.1f} s")
