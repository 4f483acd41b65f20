#!/usr/bin/env python3
"""BENCHMARKS.md's tables that `relax ... --json` measures, rendered from the JSON it printed.

Each such table sits in BENCHMARKS.md between `<!-- table: NAME -->` and `<!-- end -->`. Its
source is one file under benchmarks/, which is exactly what the command printed on stdout (one
JSON document on one line). The command line and the machine note stay above the marker,
written by hand.

    python3 scripts/benchmarks.py            # rewrite the tables from benchmarks/*.json
    python3 scripts/benchmarks.py --check    # exit 1, naming each table that differs
    python3 scripts/benchmarks.py --list     # each table, its JSON file and its command

To measure a table again: run its command (`--list`) with its stdout into its file, then run
this script and commit both. tests/benchmarks_doc.rs runs `--check`, so a table edited by hand
or a JSON file changed without its table fails `cargo test`.

Tables that stay hand-written, and why:

- "Against the real PX4 v1.16 firmware": real-PX4 flights (`relax sim --autopilot px4`), run
  by the lead on an otherwise idle machine; their results are read off several flights.
- "The main job": real-time `relax sim` flights and a pymavlink one, beside one lockstep row.
- The fresh-noise evaluation rows and "Slower re-plans": 1000-episode and 5 x 200-episode
  `relax eval` runs whose JSON was not kept (45 min and more here); they predate the stand-in
  as it is now, as the text there says.
- "Flight recorder": file sizes, `/proc` samples of a real-time relaxd, several alternating runs.
- "Policy inference" and "The simulator": criterion (`cargo bench`), not `relax --json`.
- "The SITL survey" over six lidar salts, its error breakdown and its real-time row, and the
  first table of "Localization": test output, sweeps outside `relax bench`, and `relax bench
  slam` runs on other lidar salts whose JSON was not kept.
- The OMPL wheel comparison in "Path planning" (`relax bench plan --ompl`, a Python venv).
- "The ground-station link": scripts/gcs-traffic.py around a real-time flight.
- "The test suite": `.ci/run`'s phase times on a fresh clone.
"""

import argparse
import difflib
import json
import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OPEN = re.compile(r"^<!-- table: ([a-z0-9-]+) -->$")
CLOSE = "<!-- end -->"


class TableError(Exception):
    """A table whose JSON is missing, unreadable or not the shape its command prints."""


def pct(rate):
    return f"{100.0 * rate:.1f}%"


def ms(v):
    """Milliseconds with three significant figures or so."""
    if v is None:
        return "-"
    if v >= 100:
        return f"{v:.0f}"
    if v >= 10:
        return f"{v:.1f}"
    return f"{v:.2f}"


def table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines


def verdict(value, target, higher_is_better):
    """The target line's verdict, as `relax bench` words it."""
    if higher_is_better:
        met, ratio = value >= target, target / value
    else:
        met, ratio = value <= target, value / target
    return "met" if met else f"missed by {ratio:.1f}x"


# relax eval --rows paper: each row's name in the JSON and its label here.
PAPER_ROWS = {
    "planned-path-only": "Theta* plan, no re-planner (`planned-path-only`)",
    "reactive-baseline": "Theta* plan + classical baseline",
    "onnx:dqn": "Theta* plan + DQN (ONNX, no shield)",
    "onnx:d3qn": "Theta* plan + D3QN (ONNX, no shield)",
    "onnx:d3qn + shield": "**Theta* plan + D3QN + shield**",
}


def eval_paper(rows):
    out = []
    for r in rows:
        label = PAPER_ROWS.get(r["name"])
        if label is None:
            raise TableError(f"row {r['name']!r} is not one of the paper rows")
        bold = label.startswith("**")
        success, collision = pct(r["success_rate"]), pct(r["collision_rate"])
        if bold:
            success, collision = f"**{success}**", f"**{collision}**"
        out.append(
            [
                label,
                r["episodes"],
                success,
                collision,
                pct(r["missed_rate"]),
                pct(r["timeout_rate"]),
                f"{r['mean_time_s']:.1f}",
                f"{r['path_ratio']:.2f}",
                f"{r['infer_p50_us']:.2f}",
                f"{r['infer_p99_us']:.2f}",
            ]
        )
    return table(
        [
            "route + re-planner",
            "episodes",
            "success",
            "collision",
            "missed",
            "timeout",
            "mean time (s)",
            "path / optimal",
            "infer p50 (us)",
            "infer p99 (us)",
        ],
        out,
    )


def decision(d):
    lines = table(
        ["what", "count", "p50", "p99", "max"],
        [
            [
                "scan -> setpoint (baseline, farm)",
                d["decisions"],
                f"{d['p50_us']:.1f} us",
                f"{d['p99_us']:.1f} us",
                f"{d['max_us'] / 1e3:.1f} ms",
            ],
            [
                "in-flight re-plan (theta-star, farm)",
                d["replans"],
                f"{ms(d['replan_p50_ms'])} ms",
                f"{ms(d['replan_p99_ms'])} ms",
                f"{ms(d['replan_max_ms'])} ms",
            ],
        ],
    )
    p99 = d["replan_p99_ms"]
    lines += ["", f"Target: re-plan p99 at most 5 ms: {ms(p99)} ms, {verdict(p99, 5.0, False)}."]
    return lines


def env(rows):
    out = []
    for r in rows:
        best, target = r["best_steps_per_cpu_s"], r["target_steps_per_s"]
        if best >= target:
            vs = "met"
        else:
            vs = f"missed, {target / best:.2f}x short"
        out.append(
            [
                r["beams"],
                r["steps"],
                r["runs"],
                f"{best / 1e3:.1f}k",
                f"{r['median_steps_per_cpu_s'] / 1e3:.1f}k",
                f"{r['median_steps_per_wall_s'] / 1e3:.1f}k",
                f"{1e6 / best:.2f}",
                f"{target / 1e3:.0f}k: {vs}",
                f"`{r['fingerprint']}`",
            ]
        )
    return table(
        [
            "beams",
            "steps per run",
            "runs",
            "best steps/CPU-s",
            "median steps/CPU-s",
            "median steps/s (wall)",
            "us/step (best)",
            "target per core",
            "fingerprint (first run)",
        ],
        out,
    )


def pm(mean, std, digits):
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def published(label, system, p, trans_digits, rot_digits, realtime):
    """A published system's row of the logs table: its figures with the digits it gave."""
    return [
        label,
        f"{system} (published)",
        pm(p["trans_mean_m"], p["trans_std_m"], trans_digits),
        pm(p["rot_mean_deg"], p["rot_std_deg"], rot_digits),
        "",
        "",
        realtime,
        "",
    ]


def slam_logs(d):
    out = []
    for name, label in (("aces", "ACES"), ("fr079", "fr079")):
        r = d.get(name)
        if r is None:
            raise TableError(f"no {name!r} entry (was the log in --data?)")
        local = "-"
        if r.get("local_trans_mean_m") is not None:
            local = pm(r["local_trans_mean_m"], r["local_trans_std_m"], 4)
        peak = r.get("peak_rss_mib")
        out.append(
            [
                label,
                r["system"],
                pm(r["trans_mean_m"], r["trans_std_m"], 4),
                pm(r["rot_mean_deg"], r["rot_std_deg"], 3),
                local,
                f"{r['scans_per_s']:.0f}",
                f"{r['realtime_factor']:.0f}x",
                "-" if peak is None else f"{peak:.1f}",
            ]
        )
        c, g = r["published"]["cartographer"], r["published"]["graph_mapping"]
        out.append(published(label, "Cartographer", c, 4, 3, f"{c['realtime_factor']:.0f}x"))
        out.append(published(label, "Graph Mapping", g, 3, 1, ""))
    lines = table(
        [
            "dataset",
            "system",
            "translation (m)",
            "rotation (deg)",
            "relations <= 10 s apart (m)",
            "scans/s",
            "real-time factor",
            "peak memory (MiB)",
        ],
        out,
    )
    rt = d["aces"]["realtime_factor"]
    lines += [
        "",
        f"Target: ACES at least 100x real time on one core: {rt:.0f}x, "
        f"{verdict(rt, 100.0, True)}.",
    ]
    return lines


def slam_survey(d):
    s = d["sitl_survey_seeds"]
    out = []
    for k, r in enumerate(s["seeds"]):
        out.append(
            [
                f"seed {k + 1}",
                r["scans"],
                f"{r['ate_aligned_m']:.3f}",
                f"{r['frame_yaw_deg']:.2f}",
                f"{r['ate_m']:.3f}",
                f"{r['online_ate_m']:.3f}",
                f"{r['map']['precision']:.3f}",
                f"{r['map']['recall']:.3f}",
            ]
        )
    n = len(s["seeds"])
    online = sum(r["online_ate_m"] for r in s["seeds"]) / n
    out.append(
        [
            f"**mean of {n} seeds**",
            "",
            f"**{s['ate_aligned_mean_m']:.3f}**",
            "",
            f"**{s['ate_mean_m']:.3f}**",
            f"{online:.3f}",
            f"{s['precision_mean']:.3f}",
            f"{s['recall_mean']:.3f}",
        ]
    )
    lines = table(
        [
            "seed",
            "scans",
            "ATE RMS, aligned (m)",
            "map frame turned (deg)",
            "ATE RMS, PX4's frame (m)",
            "online ATE RMS, PX4's frame (m)",
            "map precision",
            "map recall",
        ],
        out,
    )
    a, p = s["ate_aligned_mean_m"], s["ate_mean_m"]
    lines += [
        "",
        f"Target: 5 cm ATE: aligned {verdict(a, 0.05, False)}, "
        f"in PX4's frame {verdict(p, 0.05, False)}.",
    ]
    return lines


def slam_gps_denied(d):
    g = d["sitl_gps_denied"]
    failed = [k + 1 for k, f in enumerate(g["flights"]) if not f["flown"]]
    return table(
        [
            "seeds",
            "flown (reached, no failsafe)",
            "PX4's error RMS, median (m)",
            "PX4's error max, median (m)",
            "worst max (m)",
            "not flown",
        ],
        [
            [
                f"1-{g['seeds']}",
                f"{g['flown']} ({pct(g['flown'] / g['seeds'])})",
                f"{g['rms_median_m']:.3f}",
                f"{g['max_median_m']:.3f}",
                f"{g['max_worst_m']:.3f}",
                ", ".join(f"seed {s}" for s in failed) or "none",
            ]
        ],
    )


def plan_rows(report):
    rows = {}
    for r in report["rows"]:
        rows[(r["map"], r["planner"])] = r
    maps = list(dict.fromkeys(r["map"] for r in report["rows"]))
    return rows, maps


def plan_sampling(report):
    rows, maps = plan_rows(report)

    def cell(r):
        if r is None or r["successes"] == 0:
            return "-"
        s = f"{ms(r['first_solution_ms'])} / {ms(r['cpu_ms'])}"
        if r["successes"] < r["runs"]:
            s += f" ({r['successes']}/{r['runs']} found)"
        return s

    out = []
    planners = ("rrt", "rrt-connect", "rrt-star")
    for m in maps:
        native = [rows.get((m, p), {}).get("native_ompl_ms") for p in planners]
        native = "-" if all(v is None for v in native) else " / ".join(ms(v) for v in native)
        runs = max(rows.get((m, p), {}).get("runs", 0) for p in planners)
        out.append([m, runs] + [cell(rows.get((m, p))) for p in planners] + [native])
    return table(
        [
            "map",
            "runs",
            "RRT wall / CPU",
            "RRT-Connect wall / CPU",
            "RRT* wall / CPU",
            "native OMPL RRT / RRT-Connect / RRT* (published)",
        ],
        out,
    )


def plan_theta(report):
    rows, maps = plan_rows(report)
    out = []
    for m in maps:
        t, z = rows.get((m, "theta-star")), rows.get((m, "lazy-theta-star"))
        if t is None or z is None:
            continue
        out.append(
            [
                m,
                ms(t["first_solution_ms"]),
                ms(z["first_solution_ms"]),
                f"{t['length_m']:.2f} / {z['length_m']:.2f}",
                f"{t['checks'] / 1e6:.2f}M / {z['checks'] / 1e6:.2f}M",
            ]
        )
    return table(
        [
            "map",
            "Theta* (ms)",
            "Lazy Theta* (ms)",
            "length, Theta* / Lazy (m)",
            "cell look-ups, Theta* / Lazy",
        ],
        out,
    )


def plan_lengths(report):
    rows, maps = plan_rows(report)
    planners = ("rrt", "rrt-connect", "rrt-star", "theta-star", "lazy-theta-star")
    out = []
    for m in maps:
        if (m, "astar") not in rows:
            continue
        cells = []
        for p in planners:
            r = rows.get((m, p))
            if r is None or r["successes"] == 0:
                cells.append("-")
            elif p.startswith("rrt"):
                cells.append(f"{r['length_ratio']:.2f} / {r['shortcut_ratio']:.2f}")
            else:
                cells.append(f"{r['length_ratio']:.3f}")
        out.append([m, f"{rows[(m, 'astar')]['length_m']:.1f}"] + cells)
    return table(
        [
            "map",
            "A* (m)",
            "RRT raw / shortcut",
            "RRT-Connect raw / shortcut",
            "RRT* raw / shortcut",
            "Theta*",
            "Lazy Theta*",
        ],
        out,
    )


# relax train: each run's label in the table (the command that trained the committed model).
TRAIN_LABELS = [
    "`relax train --algorithm d3qn --episodes 12000 --finetune-episodes 4000 --seed 6 "
    "--out models/d3qn.onnx --eval-episodes 300`",
    "the same with `--algorithm dqn --out models/dqn.onnx`",
]


def train(runs):
    out = []
    for command, d in zip(TRAIN_LABELS, (d for _, d in runs)):
        e = d["eval"]
        out.append(
            [
                command,
                f"{d['seconds']:.0f} s",
                f"{d['steps']:,}",
                f"{pct(e['success_rate'])} reached, {pct(e['collision_rate'])} collisions, "
                f"{pct(e['timeout_rate'])} timeouts",
            ]
        )
    return table(
        [
            "command",
            "time",
            "steps",
            "greedy in `finetune` (300 episodes, behind the shield)",
        ],
        out,
    )


TRAIN = (
    "relax train --algorithm {0} --episodes 12000 --finetune-episodes 4000 --seed 6 "
    "--out /tmp/{0}.onnx --eval-episodes 300 --json"
)
SLAM = "relax bench slam --loc-seeds 320 --json --png benchmarks/gps-denied.png"
PLAN = "relax bench plan --seeds 5 --json"

# name -> (JSON files under benchmarks/, the command that printed each, renderer). A renderer
# takes the parsed document (or, with several files, a list of (command, document)) and
# returns the table's lines.
TABLES = {
    "eval-paper": (
        ["eval-paper-200.json"],
        ["relax eval --scenario farm --rows paper --episodes 200 --threads 2 --json"],
        eval_paper,
    ),
    "decision": (
        ["decision.json"],
        [
            "relax bench decision --scenario farm --episodes 5 --json "
            "--png benchmarks/decision.png"
        ],
        decision,
    ),
    "env": (
        ["env.json"],
        ["relax bench env --beams 8,36,90,180,360 --json --png benchmarks/env.png"],
        env,
    ),
    "slam-logs": (["slam.json"], [SLAM], slam_logs),
    "slam-survey": (["slam.json"], [SLAM], slam_survey),
    "slam-gps-denied": (["slam.json"], [SLAM], slam_gps_denied),
    "plan-sampling": (["plan.json"], [PLAN], plan_sampling),
    "plan-theta": (["plan.json"], [PLAN], plan_theta),
    "plan-lengths": (["plan.json"], [PLAN], plan_lengths),
    "train": (
        ["train-d3qn.json", "train-dqn.json"],
        [TRAIN.format("d3qn"), TRAIN.format("dqn")],
        train,
    ),
}


def load(directory, name):
    path = os.path.join(directory, name)
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except OSError as e:
        raise TableError(f"cannot read {path}: {e.strerror}") from e
    except json.JSONDecodeError as e:
        raise TableError(f"{path}: not JSON: {e}") from e


def render(name, directory):
    files, commands, renderer = TABLES[name]
    docs = [load(directory, f) for f in files]
    arg = docs[0] if len(docs) == 1 else list(zip(commands, docs))
    try:
        return renderer(arg)
    except (KeyError, TypeError, IndexError, ValueError, ZeroDivisionError) as e:
        raise TableError(
            f"{', '.join(files)}: not what `{commands[0]}` prints ({type(e).__name__}: {e})"
        ) from e


def blocks(lines, doc):
    """The tables in `lines`: (name, first line inside, line of the end marker)."""
    found, open_at = [], None
    for i, line in enumerate(lines):
        m = OPEN.match(line)
        if m:
            if open_at is not None:
                raise TableError(f"{doc}:{i + 1}: table {m.group(1)!r} opens inside {open_at[0]!r}")
            open_at = (m.group(1), i + 1)
        elif line == CLOSE and open_at is not None:
            found.append((open_at[0], open_at[1], i))
            open_at = None
    if open_at is not None:
        raise TableError(f"{doc}: table {open_at[0]!r} has no {CLOSE}")
    return found


def rewrite(text, directory, doc):
    """`text` with every table rendered, and the names of those that changed."""
    lines = text.split("\n")
    found = blocks(lines, doc)
    names = [n for n, _, _ in found]
    for n in names:
        if n not in TABLES:
            raise TableError(f"{doc}: unknown table {n!r} (known: {', '.join(TABLES)})")
        if names.count(n) > 1:
            raise TableError(f"{doc}: table {n!r} appears {names.count(n)} times")
    missing = [n for n in TABLES if n not in names]
    if missing:
        raise TableError(f"{doc}: no marker for table(s) {', '.join(missing)}")
    changed, out, pos = [], [], 0
    for name, start, end in found:
        want = render(name, directory)
        if lines[start:end] != want:
            changed.append((name, lines[start:end], want))
        out += lines[pos:start] + want
        pos = end
    out += lines[pos:]
    return "\n".join(out), changed


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="do not write; exit 1 if a table differs")
    ap.add_argument("--list", action="store_true", help="each table, its JSON and its command")
    ap.add_argument("--doc", default=os.path.join(ROOT, "BENCHMARKS.md"), help="the page")
    ap.add_argument("--dir", default=os.path.join(ROOT, "benchmarks"), help="the JSON files")
    args = ap.parse_args()
    if args.list:
        for name, (files, commands, _) in TABLES.items():
            for f, c in zip(files, commands):
                print(f"{name}: {c} > benchmarks/{f}")
        return 0
    try:
        with open(args.doc, encoding="utf-8") as f:
            text = f.read()
        new, changed = rewrite(text, args.dir, args.doc)
    except (OSError, TableError) as e:
        print(f"benchmarks.py: {e}", file=sys.stderr)
        return 1
    if args.check:
        for name, got, want in changed:
            files = ", ".join(f"benchmarks/{f}" for f in TABLES[name][0])
            print(f"{args.doc}: table {name} differs from {files}:", file=sys.stderr)
            diff = difflib.unified_diff(got, want, "BENCHMARKS.md", files, lineterm="", n=0)
            for line in list(diff)[2:]:
                print(f"  {line}", file=sys.stderr)
        if changed:
            print("run python3 scripts/benchmarks.py to rewrite them", file=sys.stderr)
            return 1
        return 0
    if new != text:
        with open(args.doc, "w", encoding="utf-8") as f:
            f.write(new)
    for name, _, _ in changed:
        print(f"rewrote table {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
