//! Runs the mapper over a CARMEN log and scores it against ground-truth relations: the library
//! side of `relax bench slam` (the CLI wires it in).
//!
//! An edge module: it reads files and, in [`bench_dataset`] only, reads the wall clock
//! (`std::time::Instant`) to report throughput. The replay itself ([`run_log`]) is pure.

use super::clf::{ClfError, ClfLog, LaserReading, read_clf};
use super::eval::{EvalError, RelationErrors, evaluate, evaluate_within, read_relations};
use super::map_file::MapImage;
use super::pose::compose;
use super::slam::{Slam, SlamOptions};
use crate::msg::Pose2;
use crate::time::Timestamp;
use nalgebra::Vector2;
use std::path::Path;

/// Benchmark settings.
#[derive(Copy, Clone, Debug, Default, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct BenchOptions {
    /// Mapper settings.
    pub slam: SlamOptions,
    /// Replay only the first this many laser readings (None: all).
    pub max_scans: Option<usize>,
}

/// The figures of one benchmark run.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SlamBenchResult {
    /// Mean translational relation error, metres.
    pub trans_mean_m: f64,
    /// Its standard deviation, metres.
    pub trans_std_m: f64,
    /// Mean rotational relation error, degrees.
    pub rot_mean_deg: f64,
    /// Its standard deviation, degrees.
    pub rot_std_deg: f64,
    /// Relations scored.
    pub relations_used: usize,
    /// Relations without both poses in the replayed part of the log.
    pub relations_missing: usize,
    /// The same metric over the relations spanning at most [`LOCAL_GAP_S`] seconds (local
    /// accuracy, free of the drift that only loop closure removes); None if there are none.
    pub local: Option<RelationErrors>,
    /// Laser readings processed.
    pub scans: usize,
    /// Wall time of the replay (parsing excluded), seconds.
    pub wall_s: f64,
    /// Scans processed per wall-clock second.
    pub scans_per_s: f64,
    /// Log duration (last minus first stamp) over wall time.
    pub realtime_factor: f64,
    /// Robot pose per laser reading: (ipc_timestamp s, pose), file order.
    pub trajectory: Vec<(f64, Pose2)>,
}

/// Largest time gap of a "local" relation, seconds.
pub const LOCAL_GAP_S: f64 = 10.0;

/// Errors of the log tools.
#[derive(Debug, thiserror::Error)]
pub enum MappingError {
    /// The log could not be read.
    #[error(transparent)]
    Clf(#[from] ClfError),
    /// The relations could not be read or scored.
    #[error(transparent)]
    Eval(#[from] EvalError),
    /// The log has no FLASER lines.
    #[error("{0}: no FLASER readings in the log")]
    NoScans(String),
}

/// Beam end points of a reading in the robot frame (returns at or beyond `range_max` dropped).
pub fn reading_points(r: &LaserReading, range_max: f64) -> Vec<Vector2<f64>> {
    let off = r.laser_offset();
    r.ranges
        .iter()
        .enumerate()
        .filter(|(_, d)| **d > 0.0 && **d < range_max)
        .map(|(i, &d)| {
            let b = r.bearing(i);
            let p = compose(
                off,
                Pose2 {
                    x: d * b.cos(),
                    y: d * b.sin(),
                    yaw: 0.0,
                },
            );
            Vector2::new(p.x, p.y)
        })
        .collect()
}

/// Replays the first `max_scans` readings (all if None) through a new mapper; returns it and
/// the robot pose per reading as (stamp in µs, stamp in s, pose), each pose as the final
/// (loop-closed) map has it.
pub fn run_log(
    log: &ClfLog,
    opts: &SlamOptions,
    max_scans: Option<usize>,
) -> (Slam, Vec<(i64, f64, Pose2)>) {
    let mut slam = Slam::new(*opts);
    let n = max_scans.unwrap_or(usize::MAX).min(log.lasers.len());
    let mut traj = Vec::with_capacity(n);
    for r in &log.lasers[..n] {
        let pts = reading_points(r, opts.range_max_m);
        let pose = slam.add_scan(Timestamp::from_secs_f64(r.stamp), &pts, Some(r.odom));
        traj.push((r.stamp_us, r.stamp, pose, slam.anchor()));
    }
    // Each pose as the final map has it: it follows its keyframe through the optimisations.
    let traj = traj
        .into_iter()
        .map(|(us, s, p, a)| (us, s, a.and_then(|a| slam.resolve(a)).unwrap_or(p)))
        .collect();
    (slam, traj)
}

/// Builds a map from a plain-text `.clf` log; returns the finest map and the trajectory.
pub fn build_map_from_log(
    clf: &Path,
    opts: &BenchOptions,
) -> Result<(MapImage, Vec<(f64, Pose2)>), MappingError> {
    let log = read_clf(clf)?;
    if log.lasers.is_empty() {
        return Err(MappingError::NoScans(clf.display().to_string()));
    }
    let (slam, traj) = run_log(&log, &opts.slam, opts.max_scans);
    Ok((
        slam.map_image(),
        traj.into_iter().map(|(_, s, p)| (s, p)).collect(),
    ))
}

/// Maps a plain-text `.clf` log and scores the trajectory against a relations file, timing the
/// replay with `std::time::Instant` (the one clock read in `mapping`, allowed for this bench).
pub fn bench_dataset(
    clf: &Path,
    relations: &Path,
    opts: &BenchOptions,
) -> Result<SlamBenchResult, MappingError> {
    let log = read_clf(clf)?;
    let rel = read_relations(relations)?;
    if log.lasers.is_empty() {
        return Err(MappingError::NoScans(clf.display().to_string()));
    }
    let t0 = std::time::Instant::now();
    let (_slam, traj) = run_log(&log, &opts.slam, opts.max_scans);
    let wall_s = t0.elapsed().as_secs_f64().max(1e-9);
    let keyed: Vec<(i64, Pose2)> = traj.iter().map(|&(us, _, p)| (us, p)).collect();
    let e = evaluate(&keyed, &rel)?;
    let local = evaluate_within(&keyed, &rel, Some((LOCAL_GAP_S * 1e6) as i64)).ok();
    let (first, last) = (
        traj.first().map_or(0.0, |t| t.1),
        traj.last().map_or(0.0, |t| t.1),
    );
    Ok(SlamBenchResult {
        trans_mean_m: e.trans_mean_m,
        trans_std_m: e.trans_std_m,
        rot_mean_deg: e.rot_mean_deg,
        rot_std_deg: e.rot_std_deg,
        relations_used: e.used,
        relations_missing: e.missing,
        local,
        scans: traj.len(),
        wall_s,
        scans_per_s: traj.len() as f64 / wall_s,
        realtime_factor: (last - first).abs() / wall_s,
        trajectory: traj.into_iter().map(|(_, s, p)| (s, p)).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::clf::parse_clf;

    #[test]
    fn reading_points_use_laser_offset_and_drop_max_range() {
        let line = "FLASER 3 1.0 2.0 50.0 1.0 0.0 0.0 0.9 0.0 0.0 1.0 h 1.0\n";
        let log = parse_clf(line.as_bytes(), Path::new("t")).expect("parse");
        let pts = reading_points(&log.lasers[0], 30.0);
        assert_eq!(pts.len(), 2);
        // Beam 0 points right (-90 degrees) from a laser 0.1 m ahead of the robot.
        assert!((pts[0] - Vector2::new(0.1, -1.0)).norm() < 1e-9, "{pts:?}");
        assert!((pts[1] - Vector2::new(2.1, 0.0)).norm() < 1e-9, "{pts:?}");
    }
}
