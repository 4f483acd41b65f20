//! Planner benchmark: `cargo bench --bench plan`.
//!
//! Runs `planning::bench::run_bench` on the generated 1000 x 1000 maps and on the shared maps in
//! `$RELAX_MAPS` (default the repository's data/maps) when present, prints the table and then the
//! JSON report. `OMPL_JSON=path` merges bench/ompl/run.py's output as the `ompl_py` column;
//! `PLAN_OMPL=1` runs run.py itself on the shared maps (bench/ompl/setup.sh first if needed).
//! `PLAN_SEEDS` overrides the 20 runs per sampling planner; `PLAN_ONLY_SHARED=1` skips the
//! generated maps; `PLAN_MAPS=rects24,rects41` keeps only maps whose name starts with one of
//! the prefixes.

use std::path::Path;

use relax::planning::bench::{
    BenchOptions, MAPS_DIR, load_bench_map, ompl_options_for, run_bench, run_ompl,
};

fn main() {
    // `cargo bench` passes `--bench`; nothing else is parsed.
    let dir = std::env::var("RELAX_MAPS").unwrap_or_else(|_| MAPS_DIR.into());
    let mut opts = BenchOptions::default();
    if let Ok(s) = std::env::var("PLAN_SEEDS") {
        opts.seeds = s.parse().unwrap_or(opts.seeds);
    }
    if std::env::var("PLAN_ONLY_SHARED").is_ok() {
        opts.maps.clear();
    }
    let keep = |name: &str| match std::env::var("PLAN_MAPS") {
        Ok(list) => list
            .split(',')
            .any(|p| !p.is_empty() && name.starts_with(p)),
        Err(_) => true,
    };
    opts.maps.retain(|k| keep(k.name()));
    for name in ["rects24_s1", "rects41_s2", "maze_s3"] {
        if !keep(name) {
            continue;
        }
        let yaml = Path::new(&dir).join(format!("{name}.yaml"));
        if !yaml.exists() {
            continue;
        }
        match load_bench_map(&yaml) {
            Ok(m) => opts.extra_maps.push(m),
            Err(e) => eprintln!("skipping {name}: {e}"),
        }
    }
    let mut report = match run_bench(&opts) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("benchmark failed: {e}");
            std::process::exit(1);
        }
    };
    if let Ok(path) = std::env::var("OMPL_JSON") {
        match std::fs::read_to_string(&path).map(|s| report.clone().with_ompl(&s)) {
            Ok(Ok(r)) => report = r,
            Ok(Err(e)) => eprintln!("{path}: {e}"),
            Err(e) => eprintln!("{path}: {e}"),
        }
    }
    if std::env::var("PLAN_OMPL").is_ok() {
        match run_ompl(&ompl_options_for(&report, &opts, Path::new(&dir))) {
            Ok(e) => report = report.with_ompl_entries(&e),
            Err(e) => eprintln!("OMPL side: {e}"),
        }
    }
    println!("{}", report.table());
    match serde_json::to_string_pretty(&report) {
        Ok(s) => println!("{s}"),
        Err(e) => eprintln!("json: {e}"),
    }
}
