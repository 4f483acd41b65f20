#!/usr/bin/env python3
"""Farm missions against the real PX4 v1.16 SITL, two at a time, and a table of the outcomes.

    RELAX_PX4_DIR=$(scripts/setup-px4.sh) scripts/px4-farm-batch.py --seeds 1-20 --out out/px4-farm

Each seed is `relax sim --autopilot px4 --scenario farm --seed N --json` on its own PX4 instance
(5 and 6) and ground-station port; its JSON line goes to OUT/seedN.json, its output to
OUT/seedN.log. `--config FILE` gives every flight's relaxd that config (`relax sim --config`).
Real time: run it with nothing else busy on the machine, as a CPU-starved PX4
steers late. Exit status 0 when every flight reached its target without a collision.
"""
import argparse
import json
import os
import queue
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def seeds(text):
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out.extend(range(int(a), int(b or a) + 1))
    return out


def fly(relax, seed, slot, out, config=None):
    log = out / f"seed{seed}.log"
    cmd = [relax, "sim", "--autopilot", "px4", "--scenario", "farm", "--seed", str(seed), "--json",
           "--instance", str(5 + slot), "--gcs-port", str(15000 + seed), "--out", str(out / f"seed{seed}")]
    if config:
        cmd += ["--config", config]
    t0 = time.time()
    with open(log, "w") as f:
        p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=f, text=True)
    took = time.time() - t0
    result = None
    for line in reversed(p.stdout.splitlines()):
        try:
            result = json.loads(line)
            break
        except ValueError:
            continue
    if result is None:
        result = {"seed": seed, "outcome": "error", "exit": p.returncode}
    (out / f"seed{seed}.json").write_text(json.dumps(result) + "\n")
    return seed, result, took


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="1-20")
    ap.add_argument("--out", default="out/px4-farm")
    ap.add_argument("--bin", default=os.environ.get("RELAX_BIN", "target/release"))
    ap.add_argument("--config", help="relaxd config for every flight (relax sim --config)")
    args = ap.parse_args()
    if not os.environ.get("RELAX_PX4_DIR"):
        sys.exit("px4-farm-batch: set RELAX_PX4_DIR (RELAX_PX4_DIR=$(scripts/setup-px4.sh))")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    relax = str(Path(args.bin) / "relax")
    todo = seeds(args.seeds)
    # Two slots: a flight takes a free slot's PX4 instance, so two never share one.
    slots = queue.Queue()
    for k in range(2):
        slots.put(k)

    def run(seed):
        slot = slots.get()
        try:
            return fly(relax, seed, slot, out, args.config)
        finally:
            slots.put(slot)

    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(run, todo))
    print("| seed | outcome | collisions | touchdown m | time s | path m |")
    print("|---|---|---|---|---|---|")
    ok = 0
    touch = []
    for seed, r, _ in sorted(results, key=lambda x: x[0]):
        td = r.get("touchdown_m")
        if td is not None:
            touch.append(td)
        reached = r.get("outcome") == "reached" and not r.get("collisions")
        ok += reached
        fmt = lambda v: "-" if v is None else (f"{v:.2f}" if isinstance(v, float) else str(v))
        print(f"| {seed} | {r.get('outcome')} | {fmt(r.get('collisions'))} | {fmt(td)} | "
              f"{fmt(r.get('time_s'))} | {fmt(r.get('path_m'))} |")
    span = f", touchdown {min(touch):.2f}-{max(touch):.2f} m" if touch else ""
    print(f"\n{ok} of {len(results)} reached without a collision{span}")
    return 0 if ok == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
