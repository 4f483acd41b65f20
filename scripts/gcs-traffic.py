#!/usr/bin/env python3
"""Counts what arrives at a ground-station port: messages and bytes per second for each message
type and sender component, the way a telemetry radio would carry them.

Listens on udpin:127.0.0.1:PORT, sends a GCS heartbeat each second (PX4 streams to a link only
once it hears a ground station) and, with --run, starts that command (e.g. `relax sim ...
--gcs-port PORT`) and counts until it exits. Bytes are whole MAVLink frames (header, payload,
checksum), as on the wire.

    .venv/bin/python scripts/gcs-traffic.py --port 14780 --run -- \
        target/release/relax sim --scenario farm --seed 5 --instance 28 --gcs-port 14780 \
        --json --out /tmp/unit-farm
"""
import argparse
import collections
import json
import subprocess
import sys
import time

from pymavlink import mavutil

# MAV_COMP_ID_ONBOARD_COMPUTER: relaxd's component.
COMPANION = 191


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--seconds", type=float, default=600.0, help="stop after this long at most")
    ap.add_argument("--json", action="store_true", help="print the table as JSON")
    ap.add_argument("--run", action="store_true", help="run the command after -- while counting")
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)
    args = ap.parse_args(argv[:split])
    cmd = argv[split + 1:] if args.run else None
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{args.port}", source_system=255,
                                     source_component=190)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True) if cmd else None
    counts = collections.Counter()
    sizes = collections.Counter()
    first = last = None
    next_hb = 0.0
    deadline = time.time() + args.seconds
    while time.time() < deadline and (proc is None or proc.poll() is None):
        if time.time() >= next_hb:
            gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                                   0, 0, 0)
            next_hb = time.time() + 1.0
        m = gcs.recv_match(blocking=True, timeout=0.2)
        if m is None or m.get_type() == "BAD_DATA":
            continue
        now = time.time()
        first = first or now
        last = now
        who = "companion" if m.get_srcComponent() == COMPANION else f"comp{m.get_srcComponent()}"
        key = (m.get_type(), who)
        counts[key] += 1
        sizes[key] += len(m.get_msgbuf())
    result = proc.communicate()[0] if proc else ""
    span = (last - first) if first and last and last > first else 1.0
    rows = [{"type": t, "from": who, "count": counts[(t, who)], "per_s": counts[(t, who)] / span,
             "bytes_per_s": sizes[(t, who)] / span}
            for (t, who) in sorted(counts, key=lambda k: -sizes[k])]
    total = sum(sizes.values()) / span
    companion = sum(v for (t, who), v in sizes.items() if who == "companion") / span
    if args.json:
        print(json.dumps({"seconds": span, "bytes_per_s": total, "companion_bytes_per_s": companion,
                          "rows": rows}))
    else:
        print(f"{span:.1f} s at the GCS port: {total:.0f} B/s, of which relaxd's {companion:.0f} B/s")
        print(f"{'message':<32} {'from':<10} {'count':>7} {'msg/s':>8} {'B/s':>9}")
        for r in rows:
            print(f"{r['type']:<32} {r['from']:<10} {r['count']:>7} {r['per_s']:>8.2f} "
                  f"{r['bytes_per_s']:>9.1f}")
    if result:
        print("run:", result.strip().splitlines()[-1], file=sys.stderr)
    return proc.returncode if proc else 0


if __name__ == "__main__":
    sys.exit(main())
