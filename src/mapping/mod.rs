//! Occupancy mapping: map files (ROS `map_server` PGM + YAML), the log-odds grid, the
//! multi-resolution map, the Hector-style Gauss-Newton scan matcher, the mapper, and the tools
//! to run it on CARMEN logs and score it with the Kuemmerle relations metric.
//!
//! Everything here is pure synchronous Rust except [`map_file`], [`clf`], [`eval`] readers and
//! [`bench`](mod@bench), whose job is file I/O (and, in `bench`, timing the run).

pub mod bench;
pub mod clf;
pub mod correlative;
pub mod eval;
pub mod graph;
pub mod grid;
pub mod live;
pub mod localizer;
pub mod map_file;
pub mod matcher;
pub mod pose;
pub mod pyramid;
pub mod slam;
pub mod static_grid;

pub use bench::{BenchOptions, MappingError, SlamBenchResult, bench_dataset, build_map_from_log};
pub use map_file::{Cell, MapFileError, MapGeo, MapImage, load_map, save_map};
pub use slam::{LoopClosureOptions, Slam, SlamOptions};

/// Settings checks: a problem for each of `fields` (name, value) under `key` that `ok` refuses,
/// saying what it must be.
pub(crate) fn check_each(
    problems: &mut Vec<String>,
    key: &str,
    fields: &[(&str, f64)],
    ok: fn(f64) -> bool,
    must_be: &str,
) {
    for &(name, v) in fields {
        if !ok(v) {
            problems.push(format!("{key}.{name} must be {must_be}, got {v}"));
        }
    }
}

/// For [`check_each`]: finite and `>= 0`.
pub(crate) fn non_negative(v: f64) -> bool {
    v.is_finite() && v >= 0.0
}

/// For [`check_each`]: finite and `> 0`.
pub(crate) fn positive(v: f64) -> bool {
    v.is_finite() && v > 0.0
}
