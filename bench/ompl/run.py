#!/usr/bin/env python3
"""OMPL side of the planner benchmark (PyPI `ompl` wheel; run bench/ompl/setup.sh first).

Loads the same maps as `planning::bench` (ROS map_server YAML + P5 PGM), inflates obstacles with
the same rule as `planning::inflate::CostGrid` (a cell is blocked iff the distance between its
centre and the nearest occupied cell centre is <= radius; with radius 0 only occupied cells), uses
the same start and goal (centres of cells (5, 5) and (n-6, n-6)), and runs RRT, RRTConnect and
RRTstar to the first exact solution, `--runs` times each, with a RealVectorStateSpace(2) over the
map, motion checked at one cell (OMPL's discrete checker) and OMPL's default range (20% of the
map diagonal). Prints JSON: per map and planner the median ms, median validity checks and the
time per check. The validity checker is a Python callback, so the time per check includes the
Python call overhead (about a microsecond); compare `us_per_check` before comparing `median_ms`.

OMPL seeds one global generator per process (`--seed`), so the sequence of runs is reproducible
as a whole; each run continues the stream.

Usage: .venv-bench/bin/python bench/ompl/run.py [--maps DIR] [--radius 0.3] [--runs 20]
       [--timeout 60] [--only rects24_s1,rects41_s2] [--planners rrt,rrt-connect,rrt-star]
"""

import argparse
import json
import math
import os
import statistics
import sys
import time

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou


def load_map(yaml_path):
    """Minimal ROS map_server reader: returns (occupied bool array row 0 = bottom, resolution,
    origin)."""
    meta = {}
    with open(yaml_path) as f:
        for line in f:
            if ":" in line:
                k, v = line.split(":", 1)
                meta[k.strip()] = v.strip()
    res = float(meta["resolution"])
    origin = [float(x) for x in meta["origin"].strip("[]").split(",")]
    occ_th = float(meta.get("occupied_thresh", 0.65))
    negate = int(meta.get("negate", 0))
    img = os.path.join(os.path.dirname(yaml_path), meta["image"])
    with open(img, "rb") as f:
        data = f.read()
    # P5 header: magic, comments, width height, maxval, then one whitespace byte.
    tokens, pos = [], 0
    while len(tokens) < 4:
        while data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            while data[pos : pos + 1] not in (b"\n", b""):
                pos += 1
            continue
        start = pos
        while not data[pos : pos + 1].isspace():
            pos += 1
        tokens.append(data[start:pos])
    pos += 1
    w, h, maxval = int(tokens[1]), int(tokens[2]), int(tokens[3])
    pix = np.frombuffer(data, dtype=np.uint8, count=w * h, offset=pos).reshape(h, w)
    p = pix.astype(np.float64) / maxval
    occ_prob = p if negate else 1.0 - p
    occupied = occ_prob > occ_th
    return occupied[::-1].copy(), res, origin  # flip: PGM row 0 is the top


def inflate(occupied, radius_cells):
    """Blocked iff an occupied cell centre lies within radius (the same rule as CostGrid)."""
    blocked = occupied.copy()
    r = int(math.floor(radius_cells + 1e-9))
    h, w = occupied.shape
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if (dx == 0 and dy == 0) or dx * dx + dy * dy > radius_cells * radius_cells + 1e-9:
                continue
            src = occupied[max(0, -dy) : h - max(0, dy), max(0, -dx) : w - max(0, dx)]
            dst = blocked[max(0, dy) : h - max(0, -dy), max(0, dx) : w - max(0, -dx)]
            dst |= src
    return blocked


PLANNERS = {"rrt": og.RRT, "rrt-connect": og.RRTConnect, "rrt-star": og.RRTstar}


def run_map(name, yaml_path, radius, runs, timeout, planners):
    occupied, res, origin = load_map(yaml_path)
    h, w = occupied.shape
    blocked = inflate(occupied, radius / res)
    free = bytes((~blocked).astype(np.uint8).ravel())
    ox, oy = origin[0], origin[1]
    start = (ox + 5.5 * res, oy + 5.5 * res)
    goal = (ox + (w - 5.5) * res, oy + (h - 5.5) * res)
    checks = [0]

    def valid(s):
        checks[0] += 1
        c = int((s[0] - ox) / res)
        r = int((s[1] - oy) / res)
        return 0 <= c < w and 0 <= r < h and free[r * w + c] == 1

    out = []
    for pname in planners:
        space = ob.RealVectorStateSpace(2)
        b = ob.RealVectorBounds(2)
        b.setLow(0, ox)
        b.setHigh(0, ox + w * res)
        b.setLow(1, oy)
        b.setHigh(1, oy + h * res)
        space.setBounds(b)
        times, nchecks, lengths, ok = [], [], [], 0
        for _ in range(runs):
            setup = og.SimpleSetup(space)
            setup.setStateValidityChecker(valid)
            si = setup.getSpaceInformation()
            si.setStateValidityCheckingResolution(res / space.getMaximumExtent())
            s = space.allocState()
            s[0], s[1] = start
            g = space.allocState()
            g[0], g[1] = goal
            setup.setStartAndGoalStates(s, g)
            planner = PLANNERS[pname](si)
            setup.setPlanner(planner)
            pdef = setup.getProblemDefinition()
            if pname == "rrt-star":
                obj = ob.PathLengthOptimizationObjective(si)
                # Any solution satisfies an infinite threshold: stop at the first one.
                obj.setCostThreshold(ob.Cost(float("inf")))
                setup.setOptimizationObjective(obj)
            setup.setup()
            checks[0] = 0
            t0 = time.perf_counter()
            status = setup.solve(timeout)
            dt = time.perf_counter() - t0
            if setup.haveExactSolutionPath():
                ok += 1
                times.append(dt * 1e3)
                nchecks.append(checks[0])
                lengths.append(setup.getSolutionPath().length())
            del status, pdef
        entry = {
            "map": name,
            "planner": pname,
            "radius_m": radius,
            "runs": runs,
            "successes": ok,
            "median_ms": statistics.median(times) if times else None,
            "checks": statistics.median(nchecks) if nchecks else None,
            "us_per_check": (sum(times) * 1e3 / sum(nchecks)) if nchecks and sum(nchecks) else None,
            "length_m": statistics.median(lengths) if lengths else None,
        }
        print(json.dumps(entry), file=sys.stderr)
        out.append(entry)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--maps", default="/work/shared/data/maps")
    ap.add_argument("--radius", type=float, default=0.3)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--timeout", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", default="")
    ap.add_argument("--planners", default="rrt,rrt-connect,rrt-star")
    a = ap.parse_args()
    ou.RNG.setSeed(a.seed)  # before any planner exists
    ou.setLogLevel(ou.LogLevel.LOG_WARN)
    names = sorted(f[:-5] for f in os.listdir(a.maps) if f.endswith(".yaml"))
    if a.only:
        names = [n for n in names if n in a.only.split(",")]
    results = []
    for n in names:
        results += run_map(n, os.path.join(a.maps, n + ".yaml"), a.radius, a.runs, a.timeout,
                           a.planners.split(","))
    print(json.dumps({"ompl": "PyPI wheel (Python validity callback)", "radius_m": a.radius,
                      "runs": a.runs, "results": results}, indent=1))


if __name__ == "__main__":
    main()
