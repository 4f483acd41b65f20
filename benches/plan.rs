//! Planner benchmark: `cargo bench --bench plan`.
//!
//! Runs `planning::bench::run_bench` on the generated 1000 x 1000 maps and on the shared maps in
//! `$RELAX_MAPS` (default /work/shared/data/maps) when present, prints the table and then the
//! JSON report. `OMPL_JSON=path` merges bench/ompl/run.py's output as the `ompl_py` column.
//! `PLAN_SEEDS` overrides the 20 runs per sampling planner; `PLAN_ONLY_SHARED=1` skips the
//! generated maps.

use std::path::Path;

use relax::planning::bench::{BenchMap, BenchOptions, run_bench};
use relax::planning::grid::{CellClass, OccGrid};

/// Minimal ROS map_server reader (YAML + binary PGM), enough for the benchmark maps.
fn load_ros_map(yaml: &Path) -> Result<OccGrid, String> {
    let text = std::fs::read_to_string(yaml).map_err(|e| format!("{}: {e}", yaml.display()))?;
    let field = |k: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(k).and_then(|r| r.strip_prefix(':')))
            .map(|v| v.trim().to_string())
            .ok_or_else(|| format!("{}: no field {k}", yaml.display()))
    };
    let res: f64 = field("resolution")?.parse().map_err(|e| format!("resolution: {e}"))?;
    let origin: Vec<f64> = field("origin")?
        .trim_matches(|c| c == '[' || c == ']')
        .split(',')
        .map(|s| s.trim().parse::<f64>().map_err(|e| format!("origin: {e}")))
        .collect::<Result<_, _>>()?;
    let occ_th: f64 = field("occupied_thresh")?.parse().map_err(|e| format!("occupied_thresh: {e}"))?;
    let free_th: f64 = field("free_thresh")?.parse().map_err(|e| format!("free_thresh: {e}"))?;
    let negate = field("negate")? == "1";
    let img = yaml.with_file_name(field("image")?);
    let data = std::fs::read(&img).map_err(|e| format!("{}: {e}", img.display()))?;
    // P5 header: four whitespace-separated tokens, '#' comments, one whitespace byte.
    let mut tokens = Vec::new();
    let mut pos = 0;
    while tokens.len() < 4 {
        while pos < data.len() && data[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if pos < data.len() && data[pos] == b'#' {
            while pos < data.len() && data[pos] != b'\n' {
                pos += 1;
            }
            continue;
        }
        let start = pos;
        while pos < data.len() && !data[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if start == pos {
            return Err(format!("{}: truncated header", img.display()));
        }
        tokens.push(String::from_utf8_lossy(&data[start..pos]).to_string());
    }
    pos += 1;
    if tokens[0] != "P5" {
        return Err(format!("{}: not a binary PGM", img.display()));
    }
    let w: usize = tokens[1].parse().map_err(|e| format!("width: {e}"))?;
    let h: usize = tokens[2].parse().map_err(|e| format!("height: {e}"))?;
    let maxval: f64 = tokens[3].parse().map_err(|e| format!("maxval: {e}"))?;
    let pix = data.get(pos..pos + w * h).ok_or_else(|| format!("{}: short pixel data", img.display()))?;
    let mut cells = vec![CellClass::Unknown; w * h];
    for r in 0..h {
        for c in 0..w {
            let p = pix[r * w + c] as f64 / maxval;
            let occ = if negate { p } else { 1.0 - p };
            // PGM row 0 is the top; grid row 0 is the bottom.
            cells[(h - 1 - r) * w + c] = if occ > occ_th {
                CellClass::Occupied
            } else if occ < free_th {
                CellClass::Free
            } else {
                CellClass::Unknown
            };
        }
    }
    OccGrid::new(w, h, res, [origin[0], origin[1], origin.get(2).copied().unwrap_or(0.0)], cells)
        .map_err(|e| e.to_string())
}

fn main() {
    // `cargo bench` passes `--bench`; nothing else is parsed.
    let dir = std::env::var("RELAX_MAPS").unwrap_or_else(|_| "/work/shared/data/maps".into());
    let mut opts = BenchOptions::default();
    if let Ok(s) = std::env::var("PLAN_SEEDS") {
        opts.seeds = s.parse().unwrap_or(opts.seeds);
    }
    if std::env::var("PLAN_ONLY_SHARED").is_ok() {
        opts.maps.clear();
    }
    for name in ["rects24_s1", "rects41_s2", "maze_s3"] {
        let yaml = Path::new(&dir).join(format!("{name}.yaml"));
        if !yaml.exists() {
            continue;
        }
        match load_ros_map(&yaml) {
            Ok(grid) => {
                let (w, h, res) = (grid.width as f64, grid.height as f64, grid.resolution);
                let (ox, oy) = (grid.origin[0], grid.origin[1]);
                opts.extra_maps.push(BenchMap {
                    name: name.to_string(),
                    start: [ox + 5.5 * res, oy + 5.5 * res],
                    goal: [ox + (w - 5.5) * res, oy + (h - 5.5) * res],
                    grid,
                });
            }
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
    println!("{}", report.table());
    match serde_json::to_string_pretty(&report) {
        Ok(s) => println!("{s}"),
        Err(e) => eprintln!("json: {e}"),
    }
}
