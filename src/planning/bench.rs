//! Benchmark maps and the planner benchmark.
//!
//! This is the one module of `planning` that reads a clock: [`run_bench`] times each
//! [`Planner::plan`](super::Planner::plan) call with `std::time::Instant` (wall time around the call only, the grid is
//! inflated once per map beforehand). Everything else here is deterministic. [`run_ompl`] is
//! the one place that spawns a process: the OMPL side (bench/ompl/run.py in the repository's
//! `.venv-bench`, created by bench/ompl/setup.sh when missing).
//!
//! Maps follow data/maps/README.md: square grids at 0.1 m (1000 x 1000 = 100 m by
//! default), random axis-aligned rectangles at about 24% or 41% occupancy, or a perfect maze with
//! 2 m passages and 0.5 m walls; start and goal are the centres of cells (5, 5) and
//! (n-6, n-6), with the corner squares around them kept free.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::api::{PlanOptions, make_planner};
use super::grid::OccGrid;
use super::inflate::{CostGrid, InflateOptions, UnknownPolicy};
use super::smooth::shortcut;
use super::{Budget, PlanError, Point, Problem};

/// Which generated map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum MapKind {
    /// Random rectangles, about 24% occupied.
    Rects24,
    /// Random rectangles, about 41% occupied.
    Rects41,
    /// A perfect maze (one path between any two passages).
    Maze,
}

impl MapKind {
    /// Short name used in reports ("rects24", "rects41", "maze").
    pub fn name(self) -> &'static str {
        match self {
            MapKind::Rects24 => "rects24",
            MapKind::Rects41 => "rects41",
            MapKind::Maze => "maze",
        }
    }
}

/// A benchmark map with its query.
#[derive(Debug, Clone)]
pub struct BenchMap {
    /// Report name, e.g. "rects24_gen7" or "rects24_s1" (a shared map file).
    pub name: String,
    /// The map.
    pub grid: OccGrid,
    /// Start, world m.
    pub start: Point,
    /// Goal, world m.
    pub goal: Point,
}

/// Cell side of generated maps, m.
pub const BENCH_RESOLUTION: f64 = 0.1;

/// A 1000 x 1000 map at 0.1 m of `kind` from `seed`.
pub fn generate_map(kind: MapKind, seed: u64) -> BenchMap {
    generate_map_sized(kind, seed, 1000)
}

/// A `size x size` map (size >= 50 cells) at 0.1 m of `kind` from `seed`, connected at 0.3 m.
pub fn generate_map_sized(kind: MapKind, seed: u64, size: usize) -> BenchMap {
    generate_map_with(kind, seed, size, 0.3)
}

/// A `size x size` map (size >= 50 cells) at 0.1 m of `kind` from `seed` whose start and goal
/// are connected when inflated by `connect_radius_m` (random rectangles are redrawn from the same
/// rng stream, up to 100 times; small dense maps need a small radius).
pub fn generate_map_with(kind: MapKind, seed: u64, size: usize, connect_radius_m: f64) -> BenchMap {
    let n = size.max(50);
    let c0 = 5.5 * BENCH_RESOLUTION;
    let c1 = (n as f64 - 5.5) * BENCH_RESOLUTION;
    let (start, goal) = ([c0, c0], [c1, c1]);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // Random rectangles can close every gap. A maze is always connected.
    let check = InflateOptions {
        vehicle_radius_m: connect_radius_m,
        margin_m: 0.0,
        unknown: UnknownPolicy::Occupied,
    };
    let mut grid = draw(kind, n, &mut rng);
    for _ in 0..100 {
        let connected = CostGrid::new(&grid, &check, None)
            .map(|g| super::validate::connected(&g, start, goal))
            .unwrap_or(false);
        if connected {
            break;
        }
        grid = draw(kind, n, &mut rng);
    }
    BenchMap {
        name: format!("{}_gen{seed}", kind.name()),
        grid,
        start,
        goal,
    }
}

fn draw(kind: MapKind, n: usize, rng: &mut ChaCha8Rng) -> OccGrid {
    let mut occ = vec![false; n * n];
    match kind {
        MapKind::Rects24 | MapKind::Rects41 => {
            let target = if kind == MapKind::Rects24 { 0.24 } else { 0.41 };
            // 1 m .. 8 m on the 100 m map, as in the shared maps.
            let (lo, hi) = ((n / 100).max(3), (n * 8 / 100).max(12));
            let mut filled = 0usize;
            while (filled as f64) < target * (n * n) as f64 {
                let w = rng.random_range(lo..=hi);
                let h = rng.random_range(lo..=hi);
                let x0 = rng.random_range(0..n - w);
                let y0 = rng.random_range(0..n - h);
                for y in y0..y0 + h {
                    for x in x0..x0 + w {
                        let i = y * n + x;
                        if !occ[i] && !in_corner(n, x, y) {
                            occ[i] = true;
                            filled += 1;
                        }
                    }
                }
            }
        }
        MapKind::Maze => maze(&mut occ, n, rng),
    }
    OccGrid::from_occupied(n, n, BENCH_RESOLUTION, [0.0; 3], &occ)
        // n >= 50 and the mask has n*n cells: construction cannot fail.
        .expect("generated grid is well formed")
}

/// The 12 x 12 corner squares around start and goal stay free.
fn in_corner(n: usize, x: usize, y: usize) -> bool {
    (x < 12 && y < 12) || (x + 12 >= n && y + 12 >= n)
}

/// A perfect maze of square rooms with a pitch of 25 cells (20 passage, 5 wall), carved by a
/// seeded depth-first search; no outer wall (the map edge bounds it).
fn maze(occ: &mut [bool], n: usize, rng: &mut ChaCha8Rng) {
    const PITCH: usize = 25;
    const WALL: usize = 5;
    let m = (n / PITCH).max(2);
    // east[i][j] / north[i][j]: wall on that side of room (i, j).
    let mut east = vec![true; m * m];
    let mut north = vec![true; m * m];
    let mut seen = vec![false; m * m];
    let mut stack = vec![(0usize, 0usize)];
    seen[0] = true;
    while let Some(&(i, j)) = stack.last() {
        let mut options = [(0usize, 0usize, 0u8); 4];
        let mut k = 0;
        if i + 1 < m && !seen[j * m + i + 1] {
            options[k] = (i + 1, j, 0);
            k += 1;
        }
        if i > 0 && !seen[j * m + i - 1] {
            options[k] = (i - 1, j, 1);
            k += 1;
        }
        if j + 1 < m && !seen[(j + 1) * m + i] {
            options[k] = (i, j + 1, 2);
            k += 1;
        }
        if j > 0 && !seen[(j - 1) * m + i] {
            options[k] = (i, j - 1, 3);
            k += 1;
        }
        if k == 0 {
            stack.pop();
            continue;
        }
        let (ni, nj, dir) = options[rng.random_range(0..k)];
        match dir {
            0 => east[j * m + i] = false,
            1 => east[j * m + ni] = false,
            2 => north[j * m + i] = false,
            _ => north[nj * m + i] = false,
        }
        seen[nj * m + ni] = true;
        stack.push((ni, nj));
    }
    let mut fill = |x0: usize, x1: usize, y0: usize, y1: usize| {
        for y in y0..y1.min(n) {
            for x in x0..x1.min(n) {
                occ[y * n + x] = true;
            }
        }
    };
    for j in 0..m {
        for i in 0..m {
            let (x0, y0) = (i * PITCH, j * PITCH);
            let last_i = i + 1 == m;
            let last_j = j + 1 == m;
            if !last_i && east[j * m + i] {
                fill(x0 + PITCH - WALL, x0 + PITCH, y0, y0 + PITCH - WALL);
            }
            if !last_j && north[j * m + i] {
                fill(x0, x0 + PITCH - WALL, y0 + PITCH - WALL, y0 + PITCH);
            }
            if !last_i && !last_j {
                fill(x0 + PITCH - WALL, x0 + PITCH, y0 + PITCH - WALL, y0 + PITCH);
            }
        }
    }
}

/// A map file (e.g. data/maps/rects24_s1.yaml) as a benchmark map named after its
/// file stem, with start and goal at the centres of cells (5, 5) and (w-6, h-6) as in the README.
/// Reads the file through [`crate::mapping::map_file::load_map`].
pub fn load_bench_map(yaml: &std::path::Path) -> Result<BenchMap, PlanError> {
    let img = crate::mapping::map_file::load_map(yaml)
        .map_err(|e| PlanError::InvalidGrid(format!("{}: {e}", yaml.display())))?;
    let grid = OccGrid::try_from_map(&img)?;
    let start = grid.cell_center(5, 5);
    let goal = grid.cell_center(grid.width.saturating_sub(6), grid.height.saturating_sub(6));
    Ok(BenchMap {
        name: yaml
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_default(),
        grid,
        start,
        goal,
    })
}

/// CPU time of the calling thread, s (`clock_gettime(CLOCK_THREAD_CPUTIME_ID)`), or None where
/// unavailable. On a shared machine wall time also counts the time other processes held the
/// core; thread CPU time does not, so the bench reports both.
#[cfg(target_os = "linux")]
pub fn thread_cpu_s() -> Option<f64> {
    use std::os::raw::{c_int, c_long};
    // struct timespec on Linux (glibc and musl, 32 and 64 bit): time_t is a C long here.
    #[repr(C)]
    struct Timespec {
        tv_sec: c_long,
        tv_nsec: c_long,
    }
    unsafe extern "C" {
        fn clock_gettime(clk: c_int, ts: *mut Timespec) -> c_int;
    }
    const CLOCK_THREAD_CPUTIME_ID: c_int = 3;
    let mut ts = Timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec to a valid, exclusively borrowed pointer.
    let rc = unsafe { clock_gettime(CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    (rc == 0).then_some(ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9)
}

/// CPU time of the calling thread: not available off Linux.
#[cfg(not(target_os = "linux"))]
pub fn thread_cpu_s() -> Option<f64> {
    None
}

/// Native OMPL medians on the maps of data/maps (Debian's libompl-dev, C++, 2-core VM): (map, radius m, planner, ms).
pub const NATIVE_OMPL_MS: &[(&str, f64, &str, f64)] = &[
    ("rects24_s1", 0.0, "rrt", 1.33),
    ("rects24_s1", 0.0, "rrt-connect", 0.38),
    ("rects24_s1", 0.0, "rrt-star", 8.2),
    ("rects24_s1", 0.3, "rrt", 1.69),
    ("rects24_s1", 0.3, "rrt-connect", 0.73),
    ("rects24_s1", 0.3, "rrt-star", 6.1),
    ("rects41_s2", 0.0, "rrt", 17.6),
    ("rects41_s2", 0.0, "rrt-connect", 7.4),
    ("rects41_s2", 0.0, "rrt-star", 219.0),
    ("rects41_s2", 0.3, "rrt", 118.0),
    ("rects41_s2", 0.3, "rrt-connect", 34.0),
    ("rects41_s2", 0.3, "rrt-star", 704.0),
    ("maze_s3", 0.0, "rrt", 3140.0),
    ("maze_s3", 0.0, "rrt-connect", 3890.0),
    ("maze_s3", 0.0, "rrt-star", 6600.0),
    ("maze_s3", 0.3, "rrt", 3880.0),
    ("maze_s3", 0.3, "rrt-connect", 4350.0),
];

/// Benchmark settings.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// Generated maps to run (each 1000 x 1000 unless `size_cells` says otherwise).
    pub maps: Vec<MapKind>,
    /// Side of generated maps, cells (>= 50).
    pub size_cells: usize,
    /// Seed of the generated maps.
    pub map_seed: u64,
    /// Extra maps (e.g. the shared map files), run like the generated ones.
    pub extra_maps: Vec<BenchMap>,
    /// Planner names (see [`super::api::PLANNER_NAMES`]).
    pub planners: Vec<String>,
    /// Runs per sampling planner (seeds 0..seeds); grid planners run `min(seeds, 3)` times.
    pub seeds: u64,
    /// Inflation radius, m.
    pub radius_m: f64,
    /// Planner settings (step size, budgets).
    pub plan: PlanOptions,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            maps: vec![MapKind::Rects24, MapKind::Rects41, MapKind::Maze],
            size_cells: 1000,
            map_seed: 1,
            extra_maps: Vec::new(),
            planners: [
                "rrt",
                "rrt-connect",
                "rrt-star",
                "astar",
                "theta-star",
                "lazy-theta-star",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect(),
            seeds: 20,
            radius_m: 0.3,
            plan: PlanOptions::default(),
        }
    }
}

/// One (map, planner) result; medians over the successful runs.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BenchRow {
    /// Map name.
    pub map: String,
    /// Planner name.
    pub planner: String,
    /// Inflation radius, m.
    pub radius_m: f64,
    /// Runs attempted.
    pub runs: u64,
    /// Runs that found a path.
    pub successes: u64,
    /// Median wall time to the first solution, ms.
    pub first_solution_ms: f64,
    /// Median thread CPU time to the first solution, ms (NaN where not measurable).
    #[serde(default)]
    pub cpu_ms: f64,
    /// Median raw path length, m.
    pub length_m: f64,
    /// Median length after shortcutting, m.
    pub shortcut_length_m: f64,
    /// Median raw length / A*'s length on the same map (0 if A* was not run).
    pub length_ratio: f64,
    /// Median shortcut length / A*'s length.
    pub shortcut_ratio: f64,
    /// Median cell look-ups by the planner.
    pub checks: f64,
    /// Total planner time / total checks, ns (includes everything else the planner does).
    pub ns_per_check: f64,
    /// OMPL Python-wheel median from bench/ompl/run.py, ms, if merged.
    pub ompl_ms: Option<f64>,
    /// OMPL's median state validity checks, if merged.
    #[serde(default)]
    pub ompl_checks: Option<f64>,
    /// OMPL's total time / total checks, us (includes the Python callback), if merged.
    #[serde(default)]
    pub ompl_us_per_check: Option<f64>,
    /// Native OMPL median from the maps README, ms, if listed.
    pub native_ompl_ms: Option<f64>,
}

/// Benchmark results.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BenchReport {
    /// One row per (map, planner).
    pub rows: Vec<BenchRow>,
    /// Time to inflate each map (two distance transforms), ms: (map, ms).
    pub inflate_ms: Vec<(String, f64)>,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if !n.is_multiple_of(2) {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Runs every planner on every map and returns the medians.
pub fn run_bench(opts: &BenchOptions) -> Result<BenchReport, PlanError> {
    let mut maps: Vec<BenchMap> = opts
        .maps
        .iter()
        .map(|&k| generate_map_with(k, opts.map_seed, opts.size_cells, opts.radius_m))
        .collect();
    maps.extend(opts.extra_maps.iter().cloned());
    let inflate = InflateOptions {
        vehicle_radius_m: opts.radius_m,
        margin_m: 0.0,
        unknown: UnknownPolicy::Occupied,
    };
    let mut rows = Vec::new();
    let mut inflate_ms = Vec::new();
    for m in &maps {
        let t0 = Instant::now();
        let grid = CostGrid::new(&m.grid, &inflate, Some(m.start))?;
        inflate_ms.push((m.name.clone(), t0.elapsed().as_secs_f64() * 1e3));
        let problem = Problem {
            grid: &grid,
            start: m.start,
            goal: m.goal,
        };
        // A disconnected query would only burn every planner's budget.
        let reachable = super::validate::connected(&grid, m.start, m.goal);
        // A*'s length is the reference for the ratios.
        let mut astar_len = None;
        let mut map_rows = Vec::new();
        for name in &opts.planners {
            let mut planner = make_planner(name, &opts.plan)?;
            let deterministic = matches!(
                name.as_str(),
                "astar" | "dijkstra" | "theta-star" | "lazy-theta-star"
            );
            let runs = if deterministic {
                opts.seeds.min(3)
            } else {
                opts.seeds
            };
            let budget = Budget {
                refine_iterations: 0,
                ..opts.plan.budget()
            };
            let (mut ms, mut len, mut slen, mut chk) = (vec![], vec![], vec![], vec![]);
            let mut cpu = vec![];
            let (mut total_s, mut total_checks) = (0.0, 0u64);
            for seed in 0..runs {
                if !reachable {
                    break;
                }
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let c0 = thread_cpu_s();
                let t = Instant::now();
                let r = planner.plan(&problem, &mut rng, &budget);
                let dt = t.elapsed().as_secs_f64();
                let dc = c0.zip(thread_cpu_s()).map(|(a, b)| (b - a) * 1e3);
                if let Ok(p) = r {
                    cpu.extend(dc);
                    let mut n = 0;
                    let s = shortcut(&grid, &p.waypoints, &mut n);
                    ms.push(dt * 1e3);
                    len.push(p.length_m);
                    slen.push(super::polyline_length(&s));
                    chk.push(p.checks as f64);
                    total_s += dt;
                    total_checks += p.checks;
                }
            }
            let successes = ms.len() as u64;
            let row = BenchRow {
                map: m.name.clone(),
                planner: planner.name().to_string(),
                radius_m: opts.radius_m,
                runs,
                successes,
                first_solution_ms: median(&mut ms),
                cpu_ms: median(&mut cpu),
                length_m: median(&mut len),
                shortcut_length_m: median(&mut slen),
                length_ratio: 0.0,
                shortcut_ratio: 0.0,
                checks: median(&mut chk),
                ns_per_check: if total_checks > 0 {
                    total_s * 1e9 / total_checks as f64
                } else {
                    f64::NAN
                },
                ompl_ms: None,
                ompl_checks: None,
                ompl_us_per_check: None,
                native_ompl_ms: NATIVE_OMPL_MS
                    .iter()
                    .find(|(mm, r, p, _)| {
                        *mm == m.name && (*r - opts.radius_m).abs() < 1e-9 && *p == planner.name()
                    })
                    .map(|x| x.3),
            };
            if row.planner == "astar" && successes > 0 {
                astar_len = Some(row.length_m);
            }
            map_rows.push(row);
        }
        if let Some(a) = astar_len {
            for r in &mut map_rows {
                r.length_ratio = r.length_m / a;
                r.shortcut_ratio = r.shortcut_length_m / a;
            }
        }
        rows.extend(map_rows);
    }
    Ok(BenchReport { rows, inflate_ms })
}

/// One entry of bench/ompl/run.py's JSON `results` list.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
pub struct OmplEntry {
    /// Map name (the YAML file stem).
    pub map: String,
    /// Planner name as in [`super::api::PLANNER_NAMES`] ("rrt", "rrt-connect", "rrt-star").
    pub planner: String,
    /// Inflation radius, m.
    pub radius_m: f64,
    /// Runs attempted.
    #[serde(default)]
    pub runs: u64,
    /// Runs with an exact solution.
    #[serde(default)]
    pub successes: u64,
    /// Median time to the first exact solution, ms (None if no run succeeded).
    pub median_ms: Option<f64>,
    /// Median state validity checks.
    #[serde(default)]
    pub checks: Option<f64>,
    /// Total time / total checks, us.
    #[serde(default)]
    pub us_per_check: Option<f64>,
}

#[derive(Debug, Clone, serde::Deserialize)]
struct OmplFile {
    results: Vec<OmplEntry>,
}

/// Parses bench/ompl/run.py's JSON (its stdout).
pub fn parse_ompl_json(json: &str) -> Result<Vec<OmplEntry>, serde_json::Error> {
    serde_json::from_str::<OmplFile>(json).map(|f| f.results)
}

/// Why the OMPL side could not run; each message names the command.
#[derive(Debug, thiserror::Error)]
pub enum OmplError {
    /// A command could not be started (no bash or python, or a missing file).
    #[error("cannot run `{cmd}`: {source} (is python3 installed?)")]
    Spawn {
        /// The command line.
        cmd: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// bench/ompl/setup.sh failed (no python3-venv, no network for pip, no `ompl` wheel).
    #[error(
        "`{cmd}` failed ({status}); it needs python3 with venv and pip access to the `ompl` wheel:\n{stderr}"
    )]
    Setup {
        /// The command line.
        cmd: String,
        /// Exit status.
        status: std::process::ExitStatus,
        /// The end of its stderr.
        stderr: String,
    },
    /// bench/ompl/run.py failed.
    #[error("`{cmd}` failed ({status}):\n{stderr}")]
    Run {
        /// The command line.
        cmd: String,
        /// Exit status.
        status: std::process::ExitStatus,
        /// The end of its stderr.
        stderr: String,
    },
    /// run.py's output is not its JSON.
    #[error("`{cmd}` printed no OMPL bench JSON: {source}")]
    Parse {
        /// The command line.
        cmd: String,
        /// The parse error.
        source: serde_json::Error,
    },
}

/// Settings of the OMPL side.
#[derive(Debug, Clone)]
pub struct OmplOptions {
    /// Repository root: holds bench/ompl/ and (after setup) .venv-bench/.
    pub repo_root: PathBuf,
    /// Folder of map YAML files (the shared maps).
    pub maps_dir: PathBuf,
    /// Map names (file stems) to run; empty = every YAML in `maps_dir`.
    pub only: Vec<String>,
    /// Planners: "rrt", "rrt-connect", "rrt-star".
    pub planners: Vec<String>,
    /// Runs per (map, planner).
    pub runs: u64,
    /// Inflation radius, m.
    pub radius_m: f64,
    /// Time limit per run, s.
    pub timeout_s: f64,
}

/// The repository's benchmark maps (data/maps), as built into this binary.
pub const MAPS_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/data/maps");

impl Default for OmplOptions {
    fn default() -> Self {
        OmplOptions {
            repo_root: PathBuf::from(env!("CARGO_MANIFEST_DIR")),
            maps_dir: PathBuf::from(MAPS_DIR),
            only: Vec::new(),
            planners: ["rrt", "rrt-connect", "rrt-star"]
                .iter()
                .map(|s| s.to_string())
                .collect(),
            runs: 20,
            radius_m: 0.3,
            timeout_s: 60.0,
        }
    }
}

fn command_line(c: &Command) -> String {
    std::iter::once(c.get_program())
        .chain(c.get_args())
        .map(|a| a.to_string_lossy().into_owned())
        .collect::<Vec<_>>()
        .join(" ")
}

/// The last 2000 bytes of a process's stderr, lossily decoded.
fn tail(bytes: &[u8]) -> String {
    let s = String::from_utf8_lossy(bytes);
    let cut = s.len().saturating_sub(2000);
    let cut = (cut..s.len())
        .find(|&i| s.is_char_boundary(i))
        .unwrap_or(s.len());
    s[cut..].trim_end().to_string()
}

/// Runs the OMPL side: bench/ompl/setup.sh first if `.venv-bench/bin/python` is missing, then
/// bench/ompl/run.py on `opts.maps_dir` (its progress lines go to our stderr). Returns its JSON
/// entries. Blocks until run.py ends (minutes on the maze).
pub fn run_ompl(opts: &OmplOptions) -> Result<Vec<OmplEntry>, OmplError> {
    let root = &opts.repo_root;
    let python = root.join(".venv-bench/bin/python");
    if !python.exists() {
        let mut c = Command::new("bash");
        c.arg(root.join("bench/ompl/setup.sh"));
        let cmd = command_line(&c);
        eprintln!("{} missing: running `{cmd}`", python.display());
        // setup.sh's own output goes to our stderr: stdout carries the table and JSON.
        let out = c
            .stdin(Stdio::null())
            .stdout(Stdio::from(std::io::stderr()))
            .stderr(Stdio::piped())
            .output()
            .map_err(|source| OmplError::Spawn {
                cmd: cmd.clone(),
                source,
            })?;
        if !out.status.success() || !python.exists() {
            return Err(OmplError::Setup {
                cmd,
                status: out.status,
                stderr: tail(&out.stderr),
            });
        }
    }
    let mut c = Command::new(&python);
    c.arg(root.join("bench/ompl/run.py"))
        .arg("--maps")
        .arg(&opts.maps_dir)
        .arg("--radius")
        .arg(opts.radius_m.to_string())
        .arg("--runs")
        .arg(opts.runs.to_string())
        .arg("--timeout")
        .arg(opts.timeout_s.to_string())
        .arg("--planners")
        .arg(opts.planners.join(","));
    if !opts.only.is_empty() {
        c.arg("--only").arg(opts.only.join(","));
    }
    let cmd = command_line(&c);
    eprintln!("running `{cmd}`");
    // stderr is both shown (progress) and kept for the error message: pipe it and echo.
    let mut child = c
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|source| OmplError::Spawn {
            cmd: cmd.clone(),
            source,
        })?;
    let echo = child.stderr.take().map(|mut err| {
        std::thread::spawn(move || {
            use std::io::{Read, Write};
            let mut kept = Vec::new();
            let mut buf = [0u8; 4096];
            while let Ok(n) = err.read(&mut buf) {
                if n == 0 {
                    break;
                }
                let _ = std::io::stderr().write_all(&buf[..n]);
                kept.extend_from_slice(&buf[..n]);
            }
            kept
        })
    });
    let out = child
        .wait_with_output()
        .map_err(|source| OmplError::Spawn {
            cmd: cmd.clone(),
            source,
        })?;
    let stderr = echo.and_then(|h| h.join().ok()).unwrap_or_default();
    if !out.status.success() {
        return Err(OmplError::Run {
            cmd,
            status: out.status,
            stderr: tail(&stderr),
        });
    }
    parse_ompl_json(&String::from_utf8_lossy(&out.stdout))
        .map_err(|source| OmplError::Parse { cmd, source })
}

/// The OMPL options matching `opts` for the maps of `report` found as YAML files in `maps_dir`.
pub fn ompl_options_for(report: &BenchReport, opts: &BenchOptions, maps_dir: &Path) -> OmplOptions {
    let mut only: Vec<String> = Vec::new();
    for r in &report.rows {
        if maps_dir.join(format!("{}.yaml", r.map)).exists() && !only.contains(&r.map) {
            only.push(r.map.clone());
        }
    }
    OmplOptions {
        maps_dir: maps_dir.to_path_buf(),
        only,
        planners: opts
            .planners
            .iter()
            .filter(|p| matches!(p.as_str(), "rrt" | "rrt-connect" | "rrt-star"))
            .cloned()
            .collect(),
        runs: opts.seeds,
        radius_m: opts.radius_m,
        ..OmplOptions::default()
    }
}

impl BenchReport {
    /// Merges bench/ompl/run.py's JSON: rows with the same map, planner and radius get `ompl_ms`.
    pub fn with_ompl(self, json: &str) -> Result<Self, serde_json::Error> {
        Ok(self.with_ompl_entries(&parse_ompl_json(json)?))
    }

    /// Merges parsed OMPL entries (see [`BenchReport::with_ompl`]).
    pub fn with_ompl_entries(mut self, entries: &[OmplEntry]) -> Self {
        for r in &mut self.rows {
            if let Some(e) = entries.iter().find(|e| {
                e.map == r.map && e.planner == r.planner && (e.radius_m - r.radius_m).abs() < 1e-9
            }) {
                r.ompl_ms = e.median_ms;
                r.ompl_checks = e.checks;
                r.ompl_us_per_check = e.us_per_check;
            }
        }
        self
    }

    /// A fixed-width text table. With OMPL results merged, five more columns: OMPL's checks and
    /// us per check, our wall time over the wheel's (`t_rat`), our CPU time over native OMPL's
    /// published time (`cpu_rat_n`) and our checks over the wheel's (`c_rat`); < 1 = ours less.
    pub fn table(&self) -> String {
        let with_ompl = self.rows.iter().any(|r| r.ompl_ms.is_some());
        let mut s = format!(
            "{:<14} {:<11} {:>5} {:>5} {:>10} {:>10} {:>9} {:>9} {:>6} {:>6} {:>10} {:>7} {:>9} {:>9}",
            "map",
            "planner",
            "r_m",
            "ok",
            "first_ms",
            "cpu_ms",
            "len_m",
            "short_m",
            "ratio",
            "s_rat",
            "checks",
            "ns/chk",
            "ompl_py",
            "ompl_nat"
        );
        if with_ompl {
            s += &format!(
                " {:>10} {:>8} {:>7} {:>7} {:>7}",
                "ompl_chk", "us/chk_o", "t_rat", "cpu_rat_n", "c_rat"
            );
        }
        s += "\n";
        let opt = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.2}"));
        let ratio = |a: f64, b: Option<f64>| {
            b.filter(|b| *b > 0.0 && a.is_finite())
                .map_or("-".to_string(), |b| format!("{:.3}", a / b))
        };
        for r in &self.rows {
            s += &format!(
                "{:<14} {:<11} {:>5.2} {:>2}/{:<2} {:>10.3} {:>10.3} {:>9.2} {:>9.2} {:>6.3} {:>6.3} {:>10.0} {:>7.1} {:>9} {:>9}",
                r.map,
                r.planner,
                r.radius_m,
                r.successes,
                r.runs,
                r.first_solution_ms,
                r.cpu_ms,
                r.length_m,
                r.shortcut_length_m,
                r.length_ratio,
                r.shortcut_ratio,
                r.checks,
                r.ns_per_check,
                opt(r.ompl_ms),
                opt(r.native_ompl_ms)
            );
            if with_ompl {
                s += &format!(
                    " {:>10} {:>8} {:>7} {:>7} {:>7}",
                    r.ompl_checks.map_or("-".to_string(), |c| format!("{c:.0}")),
                    opt(r.ompl_us_per_check),
                    ratio(r.first_solution_ms, r.ompl_ms),
                    ratio(r.cpu_ms, r.native_ompl_ms),
                    ratio(r.checks, r.ompl_checks)
                );
            }
            s += "\n";
        }
        for (m, ms) in &self.inflate_ms {
            s += &format!("inflate {m}: {ms:.1} ms\n");
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::grid::CellClass;

    #[test]
    fn generated_maps_hit_their_occupancy_and_keep_corners_free() {
        for (kind, lo, hi) in [
            (MapKind::Rects24, 0.235, 0.26),
            (MapKind::Rects41, 0.405, 0.43),
            (MapKind::Maze, 0.15, 0.25),
        ] {
            let m = generate_map_with(kind, 3, 200, 0.1);
            let f = m.grid.occupied_fraction();
            assert!((lo..=hi).contains(&f), "{kind:?} {f}");
            assert_eq!(m.grid.cell_of(m.start), Some((5, 5)));
            assert_eq!(m.grid.cell_of(m.goal), Some((194, 194)));
            let opts = InflateOptions {
                vehicle_radius_m: 0.1,
                ..InflateOptions::default()
            };
            let g = CostGrid::new(&m.grid, &opts, None).unwrap();
            assert!(
                crate::planning::validate::connected(&g, m.start, m.goal),
                "{kind:?}"
            );
            for p in [m.start, m.goal] {
                let (c, r) = m.grid.cell_of(p).unwrap();
                assert_eq!(m.grid.cells[m.grid.index(c, r)], CellClass::Free);
            }
        }
        // Deterministic by seed.
        assert_eq!(
            generate_map_sized(MapKind::Maze, 9, 100).grid,
            generate_map_sized(MapKind::Maze, 9, 100).grid
        );
    }

    #[test]
    fn parses_run_py_output_and_merges_it() {
        // Verbatim shape of bench/ompl/run.py's stdout (one entry with no success).
        let out = r#"{
 "ompl": "PyPI wheel (Python validity callback)",
 "radius_m": 0.3,
 "runs": 3,
 "results": [
  {"map": "rects24_s1", "planner": "rrt-connect", "radius_m": 0.3, "runs": 3, "successes": 3,
   "median_ms": 11.56, "checks": 3107, "us_per_check": 3.71, "length_m": 203.2},
  {"map": "maze_s3", "planner": "rrt-star", "radius_m": 0.3, "runs": 3, "successes": 0,
   "median_ms": null, "checks": null, "us_per_check": null, "length_m": null}
 ]
}"#;
        let e = parse_ompl_json(out).unwrap();
        assert_eq!(e.len(), 2);
        assert_eq!(e[0].map, "rects24_s1");
        assert_eq!(e[0].checks, Some(3107.0));
        assert_eq!(e[0].us_per_check, Some(3.71));
        assert_eq!((e[1].successes, e[1].median_ms), (0, None));
        assert!(parse_ompl_json("Traceback (most recent call last):").is_err());
        let row = |map: &str, planner: &str| BenchRow {
            map: map.into(),
            planner: planner.into(),
            radius_m: 0.3,
            runs: 3,
            successes: 3,
            first_solution_ms: 0.5,
            cpu_ms: 0.4,
            length_m: 200.0,
            shortcut_length_m: 190.0,
            length_ratio: 1.3,
            shortcut_ratio: 1.2,
            checks: 1000.0,
            ns_per_check: 500.0,
            ompl_ms: None,
            ompl_checks: None,
            ompl_us_per_check: None,
            native_ompl_ms: Some(0.73),
        };
        let rep = BenchReport {
            rows: vec![row("rects24_s1", "rrt-connect"), row("rects24_s1", "rrt")],
            inflate_ms: vec![],
        };
        let rep = rep.with_ompl_entries(&e);
        assert_eq!(rep.rows[0].ompl_ms, Some(11.56));
        assert_eq!(rep.rows[1].ompl_ms, None);
        let t = rep.table();
        let line = t.lines().nth(1).unwrap();
        // ratios: time 0.5 / 11.56, CPU vs native 0.4 / 0.73, checks 1000 / 3107.
        for want in ["3107", "3.71", "0.043", "0.548", "0.322"] {
            assert!(line.contains(want), "{want} in {line}");
        }
        assert!(t.lines().next().unwrap().contains("t_rat"));
        // A bad repository root names the command that failed.
        let err = run_ompl(&OmplOptions {
            repo_root: PathBuf::from("/nonexistent/relax"),
            ..OmplOptions::default()
        })
        .unwrap_err();
        assert!(err.to_string().contains("setup.sh"), "{err}");
    }

    #[test]
    fn small_bench_runs_and_merges_ompl() {
        let opts = BenchOptions {
            size_cells: 150,
            seeds: 2,
            radius_m: 0.1,
            plan: PlanOptions {
                max_iterations: 200_000,
                ..PlanOptions::default()
            },
            ..BenchOptions::default()
        };
        let rep = run_bench(&opts).unwrap();
        assert_eq!(rep.rows.len(), 3 * 6);
        for r in &rep.rows {
            assert_eq!(r.successes, r.runs, "{r:?}");
            assert!(r.length_ratio >= 0.9, "{r:?}");
        }
        let js =
            r#"{"results":[{"map":"maze_gen1","planner":"rrt","radius_m":0.1,"median_ms":12.5}]}"#;
        let rep = rep.with_ompl(js).unwrap();
        assert!(rep.rows.iter().any(|r| r.ompl_ms == Some(12.5)));
        assert!(rep.table().contains("rrt-connect"));
        let v = serde_json::to_value(&rep).unwrap();
        for k in [
            "first_solution_ms",
            "cpu_ms",
            "length_m",
            "length_ratio",
            "checks",
        ] {
            assert!(v["rows"][0].get(k).is_some(), "{k}");
        }
    }
}
