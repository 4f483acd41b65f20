//! The survey map a pilot's circuit would have produced: the scenario's surveyed obstacles (not
//! the random bars) rasterised into a ROS map at a given resolution. It stands in for the map
//! constructor's output when a mission is flown in the SITL without a mapping flight first.
//!
//! Also the SITL survey itself ([`arena_survey`]): a mapping flight whose map and trajectory
//! the ground truth scores ([`score_survey`]).

use super::lockstep::{LockstepOptions, LockstepRun};
use super::px4::Px4Sim;
use super::scenario::Scenario;
use super::world::World;
use crate::config::Config;
use crate::mapping::map_file::{Cell, MapImage};
use crate::msg::Pose2;
use crate::time::Timestamp;

/// How a built map compares with the true world.
#[derive(Copy, Clone, Debug, PartialEq, serde::Serialize)]
pub struct MapScore {
    /// Occupied cells of the map that lie within `tolerance_m` of a true surface.
    pub precision: f64,
    /// True surface cells the map observed (known, not unknown) that the map has occupied
    /// within `tolerance_m`.
    pub recall: f64,
    /// Occupied cells in the map.
    pub occupied_cells: usize,
    /// Observed true surface cells.
    pub observed_surface_cells: usize,
}

/// Scores `map` (in the world frame shifted by `map_origin_in_world`) against `world`.
///
/// A true surface cell is a map cell whose centre lies within half a cell diagonal of an
/// obstacle's surface (the rasterisation of [`survey_map`]); it counts as observed when the map
/// does not mark it unknown. Tolerance: `tolerance_m` around either side.
pub fn score_map(
    world: &World,
    map: &MapImage,
    map_origin_in_world: [f64; 2],
    tolerance_m: f64,
) -> MapScore {
    score_map_in_frame(
        world,
        map,
        map_origin_in_world,
        Pose2::default(),
        tolerance_m,
    )
}

/// [`score_map`] with the map first moved by `frame` (a rotation about the map origin, then a
/// shift): the map scored in the frame that best lays the survey's trajectory onto the truth
/// ([`ClockedAte::frame`]), so that the heading PX4 gave the map frame is not counted against
/// the map's shape.
pub fn score_map_in_frame(
    world: &World,
    map: &MapImage,
    map_origin_in_world: [f64; 2],
    frame: Pose2,
    tolerance_m: f64,
) -> MapScore {
    let (fs, fc) = frame.yaw.sin_cos();
    let half_diag = map.resolution * std::f64::consts::FRAC_1_SQRT_2;
    let (mut occ, mut occ_ok, mut surf, mut surf_ok) = (0usize, 0usize, 0usize, 0usize);
    let reach = (tolerance_m / map.resolution).ceil() as i64;
    for iy in 0..map.height as i64 {
        for ix in 0..map.width as i64 {
            let (x, y) = map.cell_center(ix, iy);
            let (x, y) = (fc * x - fs * y + frame.x, fs * x + fc * y + frame.y);
            let p = [x + map_origin_in_world[0], y + map_origin_in_world[1]];
            let cell = map.get(ix, iy);
            let d = world.clearance(p).0.abs();
            if cell == Some(Cell::Occupied) {
                occ += 1;
                if d <= tolerance_m + half_diag {
                    occ_ok += 1;
                }
            }
            if d <= half_diag && cell != Some(Cell::Unknown) {
                surf += 1;
                let hit = (-reach..=reach).any(|dy| {
                    (-reach..=reach).any(|dx| map.get(ix + dx, iy + dy) == Some(Cell::Occupied))
                });
                if hit {
                    surf_ok += 1;
                }
            }
        }
    }
    let ratio = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    MapScore {
        precision: ratio(occ_ok, occ),
        recall: ratio(surf_ok, surf),
        occupied_cells: occ,
        observed_surface_cells: surf,
    }
}

/// Each estimated position beside the true one at its time plus `offset_us` (truth sampled
/// densely and interpolated linearly); estimates outside the truth's time span are left out.
fn matched_positions(
    truth: &[(Timestamp, Pose2)],
    estimate: &[(Timestamp, Pose2)],
    offset_us: i64,
) -> Vec<([f64; 2], [f64; 2])> {
    if truth.len() < 2 {
        return Vec::new();
    }
    let mut out = Vec::with_capacity(estimate.len());
    for (t, p) in estimate {
        let tq = (t.as_micros() as i64 + offset_us).max(0) as u64;
        let k = truth.partition_point(|(tt, _)| tt.as_micros() <= tq);
        if k == 0 || k >= truth.len() {
            continue;
        }
        let (t0, a) = truth[k - 1];
        let (t1, b) = truth[k];
        let f = (tq - t0.as_micros()) as f64 / (t1.as_micros() - t0.as_micros()).max(1) as f64;
        out.push(([p.x, p.y], [a.x + (b.x - a.x) * f, a.y + (b.y - a.y) * f]));
    }
    out
}

/// Absolute trajectory error (RMS of position differences, metres) of `estimate` against
/// `truth` (both in one frame, truth interpolated at each estimate's time plus `offset_us`),
/// with no alignment: both start in PX4's local frame, so an error in the heading the mapper
/// started from counts along the whole trajectory.
pub fn ate_rms(
    truth: &[(Timestamp, Pose2)],
    estimate: &[(Timestamp, Pose2)],
    offset_us: i64,
) -> Option<f64> {
    let pairs = matched_positions(truth, estimate, offset_us);
    let n = pairs.len();
    let sum: f64 = pairs
        .iter()
        .map(|(p, q)| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2))
        .sum();
    (n > 0).then(|| (sum / n as f64).sqrt())
}

/// The ATE as the TUM RGB-D benchmark defines it: the RMS after the rigid motion (rotation and
/// translation, no scale; Horn's closed form in 2D) that best lays `estimate` onto `truth`.
/// Returns the RMS, metres, and that motion (applied to the estimate). This scores the
/// trajectory's shape; [`ate_rms`] also scores the frame it was built in.
pub fn ate_rms_aligned(
    truth: &[(Timestamp, Pose2)],
    estimate: &[(Timestamp, Pose2)],
    offset_us: i64,
) -> Option<(f64, Pose2)> {
    let pairs = matched_positions(truth, estimate, offset_us);
    if pairs.len() < 2 {
        return None;
    }
    let n = pairs.len() as f64;
    let mean = |f: fn(&([f64; 2], [f64; 2])) -> f64| pairs.iter().map(f).sum::<f64>() / n;
    let (pcx, pcy, qcx, qcy) = (
        mean(|(p, _)| p[0]),
        mean(|(p, _)| p[1]),
        mean(|(_, q)| q[0]),
        mean(|(_, q)| q[1]),
    );
    // The rotation maximising sum q' . R p' over the centred points.
    let (mut s_cos, mut s_sin) = (0.0, 0.0);
    for (p, q) in &pairs {
        let (px, py, qx, qy) = (p[0] - pcx, p[1] - pcy, q[0] - qcx, q[1] - qcy);
        s_cos += px * qx + py * qy;
        s_sin += px * qy - py * qx;
    }
    let yaw = s_sin.atan2(s_cos);
    let (s, c) = yaw.sin_cos();
    let (tx, ty) = (qcx - (c * pcx - s * pcy), qcy - (s * pcx + c * pcy));
    let sum: f64 = pairs
        .iter()
        .map(|(p, q)| {
            let (x, y) = (c * p[0] - s * p[1] + tx, s * p[0] + c * p[1] + ty);
            (x - q[0]).powi(2) + (y - q[1]).powi(2)
        })
        .sum();
    Some(((sum / n).sqrt(), Pose2 { x: tx, y: ty, yaw }))
}

/// The ATE of a trajectory stamped on another clock than the truth (relaxd's own clock in a
/// real-time SITL run: both count wall time, from different starts): the clock offset is the
/// one within `window_us` (truth time = estimate stamp + offset) that minimises
/// [`ate_rms_aligned`] (a search every 10 ms, then every 1 ms around the best), as the TUM
/// benchmark's tools associate unsynchronised stamps.
pub fn ate_unsynchronised(
    truth: &[(Timestamp, Pose2)],
    estimate: &[(Timestamp, Pose2)],
    window_us: (i64, i64),
) -> Option<ClockedAte> {
    // (aligned RMS, alignment, offset) of the best offset in from..=to.
    let best_in = |from: i64, to: i64, step: usize| {
        (from..=to)
            .step_by(step)
            .filter_map(|off| ate_rms_aligned(truth, estimate, off).map(|(e, f)| (e, f, off)))
            .min_by(|a, b| a.0.total_cmp(&b.0))
    };
    let (_, _, coarse) = best_in(window_us.0, window_us.1, 10_000)?;
    let (aligned_m, frame, offset_us) = best_in(coarse - 10_000, coarse + 10_000, 1_000)?;
    Some(ClockedAte {
        ate_m: ate_rms(truth, estimate, offset_us)?,
        ate_aligned_m: aligned_m,
        frame_yaw_deg: frame.yaw.to_degrees(),
        frame_shift_m: [frame.x, frame.y],
        offset_us,
        poses: matched_positions(truth, estimate, offset_us).len(),
    })
}

/// [`ate_unsynchronised`]'s answer.
#[derive(Copy, Clone, Debug, PartialEq, serde::Serialize)]
pub struct ClockedAte {
    /// [`ate_rms`] at the offset found, metres.
    pub ate_m: f64,
    /// [`ate_rms_aligned`] at the offset found, metres.
    pub ate_aligned_m: f64,
    /// The alignment's rotation, degrees.
    pub frame_yaw_deg: f64,
    /// The alignment's translation (applied after the rotation), metres.
    pub frame_shift_m: [f64; 2],
    /// The clock offset found, microseconds (truth time = estimate stamp + offset).
    pub offset_us: i64,
    /// Estimated poses inside the truth's time span at that offset.
    pub poses: usize,
}

impl ClockedAte {
    /// The alignment as a pose: the estimate's frame in the truth's.
    pub fn frame(&self) -> Pose2 {
        Pose2 {
            x: self.frame_shift_m[0],
            y: self.frame_shift_m[1],
            yaw: self.frame_yaw_deg.to_radians(),
        }
    }
}

/// The survey circuit relax's navigator flies in mapping mode over the `arena` scenario: out
/// from the start, round the arena, and back past the first leg so the mapper can close the loop.
pub const ARENA_CIRCUIT: [[f64; 2]; 5] = [
    [2.0, -14.0],
    [14.0, -14.0],
    [14.0, 14.0],
    [-14.0, 14.0],
    [-14.0, -14.0],
];

/// The circuit the scripted manual pilot flies over the `arena` scenario (PX4's local frame), by
/// stick: [`ARENA_CIRCUIT`]'s square, but with the legs 1.5 m further out where a pole, the tree
/// or the container stands on them (relax's navigator flies round those by itself; a pilot's
/// straight legs would hit them), first south past the container, and back to the first leg's
/// start to close the loop.
pub const ARENA_PILOT_CIRCUIT: [[f64; 2]; 6] = [
    [0.0, -14.0],
    [15.5, -14.0],
    [15.5, 15.5],
    [-15.5, 15.5],
    [-15.5, -15.5],
    [0.0, -14.0],
];

/// Mapping poses are referred to the middle of their revolution, about this long after its
/// first sample (an A1 revolution takes about 182 ms), microseconds.
pub const SCAN_MIDDLE_US: i64 = 91_000;

/// PX4's estimator heading error in the survey runs: a 0.01 rad (0.6 degree) Gauss-Markov wander
/// with a 60 s correlation time, no constant bias (a constant bias only rotates the whole map,
/// and the ATE is measured without alignment).
pub fn survey_heading_error() -> Px4Sim {
    Px4Sim {
        yaw_error_sigma_rad: 0.01,
        yaw_error_tau_s: 60.0,
        ..Px4Sim::default()
    }
}

/// The SITL survey of `relax bench slam` and `tests/sim_survey.rs`: the arena with its target
/// at the circuit's start, relax in mapping mode at 0.05 m cells flying [`ARENA_CIRCUIT`] (with
/// the speckle filter and shield off, the configuration its figures were measured
/// on), and PX4's heading wander ([`survey_heading_error`]).
pub fn arena_survey() -> (Scenario, Config, LockstepOptions) {
    let mut sc = Scenario::builtin("arena").expect("the arena is built in");
    sc.time_limit_s = 240.0;
    sc.target.x = 0.0;
    sc.target.y = -14.0;
    let mut cfg = Config::default();
    cfg.navigator.shield_m = 0.0;
    cfg.navigator.speckle_below_m = 0.0;
    cfg.mapping.enabled = true;
    cfg.mapping.slam.resolution_m = 0.05;
    cfg.mission.waypoints_m = ARENA_CIRCUIT.to_vec();
    let opts = LockstepOptions {
        px4_sim: survey_heading_error(),
        ..Default::default()
    };
    (sc, cfg, opts)
}

/// A mapping flight scored against the SITL's ground truth.
#[derive(Copy, Clone, Debug, PartialEq, serde::Serialize)]
pub struct SurveyScore {
    /// Poses in the mapper's final (optimised) trajectory.
    pub scans: usize,
    /// ATE RMS of the final trajectory, metres ([`ate_rms`], poses at [`SCAN_MIDDLE_US`]):
    /// no alignment, so PX4's heading error at the start counts.
    pub ate_m: f64,
    /// ATE RMS of the final trajectory after the best rigid alignment, metres
    /// ([`ate_rms_aligned`], the TUM benchmark's definition).
    pub ate_aligned_m: f64,
    /// The rotation of that alignment, degrees: how far the map's frame is turned from the
    /// true one.
    pub frame_yaw_deg: f64,
    /// ATE RMS of the poses as the mapper first estimated them, metres.
    pub online_ate_m: f64,
    /// The final map against the true world (0.1 m tolerance).
    pub map: MapScore,
}

/// Scores the mapping flight `run` over `scenario` (world seed `seed`); `None` without a map or
/// when the trajectories do not overlap the truth.
pub fn score_survey(scenario: &Scenario, seed: u64, run: &LockstepRun) -> Option<SurveyScore> {
    let map = run.map.as_ref()?;
    let (ate_aligned_m, frame) = ate_rms_aligned(&run.truth, &run.map_trajectory, SCAN_MIDDLE_US)?;
    Some(SurveyScore {
        scans: run.map_trajectory.len(),
        ate_m: ate_rms(&run.truth, &run.map_trajectory, SCAN_MIDDLE_US)?,
        ate_aligned_m,
        frame_yaw_deg: frame.yaw.to_degrees(),
        online_ate_m: ate_rms(&run.truth, &run.map_online_trajectory, SCAN_MIDDLE_US)?,
        map: score_map(
            &scenario.world(seed),
            map,
            [scenario.start.x, scenario.start.y],
            0.1,
        ),
    })
}

/// The localization flight: relax in localization mode in the arena's survey map (0.05 m
/// cells, [`survey_map`]), flying the arena's square circuit with the default policy and
/// landing at (0, -14). `px4` sets the autopilot's parameters ([`gps_denied`] or GPS).
/// Flown by `relax bench slam` over seeds and by the GPS-denied and localization tests.
pub fn arena_localization(px4: super::px4::Px4Params) -> (Scenario, Config, LockstepOptions) {
    let mut sc = Scenario::builtin("arena").expect("the arena is built in");
    sc.time_limit_s = 240.0;
    sc.target.x = 0.0;
    sc.target.y = -14.0;
    let mut cfg = Config::default();
    cfg.localization.enabled = true;
    cfg.planning.map_origin_in_local_m = [-sc.start.x, -sc.start.y];
    cfg.mission.waypoints_m = vec![[14.0, -14.0], [14.0, 14.0], [-14.0, 14.0], [-14.0, -14.0]];
    let opts = LockstepOptions {
        localization_map: Some(survey_map(&sc, 0.05)),
        px4,
        ..Default::default()
    };
    (sc, cfg, opts)
}

/// PX4's parameters for an indoor flight on external vision: no GPS (EKF2_GPS_CTRL 0), vision
/// position fused (EKF2_EV_CTRL 1).
pub fn gps_denied() -> super::px4::Px4Params {
    super::px4::Px4Params {
        EKF2_GPS_CTRL: 0,
        EKF2_EV_CTRL: 1,
        // A height without GPS: the range finder, as the real-PX4 circuit sets.
        EKF2_HGT_REF: 2,
        ..super::px4::Px4Params::default()
    }
}

/// How PX4's own estimate followed the truth over a flight.
#[derive(Copy, Clone, Debug, PartialEq, serde::Serialize)]
pub struct EstimateScore {
    /// The mission reached its target (the truth came within its reach radius), landed and hit
    /// nothing, and PX4 never failed safe.
    pub flown: bool,
    /// PX4's horizontal estimate error, RMS over the airborne samples, metres.
    pub rms_m: f64,
    /// Its largest airborne value, metres.
    pub max_m: f64,
    /// Airborne samples: from 10 s on, and up to 15 s before the flight ended (the landing).
    pub samples: usize,
    /// Vision positions PX4 fused (0 with GPS).
    pub vision_fused: u64,
    /// Vision positions its gate refused.
    pub vision_rejected: u64,
}

/// PX4's horizontal estimate error against the truth at each logged instant in `[from, to)` s.
pub fn estimate_errors(run: &LockstepRun, from: f64, to: f64) -> Vec<(f64, f64)> {
    run.truth
        .iter()
        .zip(&run.px4_estimate)
        .filter(|((t, _), _)| (from..to).contains(&t.as_secs_f64()))
        .map(|((t, q), (_, e))| (t.as_secs_f64(), (e.x - q.x).hypot(e.y - q.y)))
        .collect()
}

/// Scores PX4's estimate over `run` (see [`EstimateScore`]).
pub fn score_estimate(run: &LockstepRun) -> EstimateScore {
    let airborne = estimate_errors(run, 10.0, run.report.time_s - 15.0);
    let n = airborne.len();
    let rms_m = (airborne.iter().map(|(_, v)| v * v).sum::<f64>() / n.max(1) as f64).sqrt();
    let max_m = airborne.iter().map(|(_, v)| *v).fold(0.0, f64::max);
    let vision = run.px4_vision.unwrap_or_default();
    let r = &run.report;
    EstimateScore {
        flown: r.outcome == super::report::SimOutcome::Reached
            && r.landed
            && r.collisions.is_empty()
            && !run.px4_states.iter().any(|s| s.2),
        rms_m,
        max_m,
        samples: n,
        vision_fused: vision.fused,
        vision_rejected: vision.rejected,
    }
}

/// Rasterises `scenario.survey_world()`: a cell is occupied when an obstacle's surface is within
/// half a cell diagonal of its centre (so a 1 cm wire still marks its cells), free otherwise.
pub fn survey_map(scenario: &Scenario, resolution: f64) -> MapImage {
    let world = scenario.survey_world();
    let (min, max) = (scenario.bounds.min, scenario.bounds.max);
    let w = ((max[0] - min[0]) / resolution).ceil().max(1.0) as u32;
    let h = ((max[1] - min[1]) / resolution).ceil().max(1.0) as u32;
    let mut img = MapImage::new(w, h, resolution, [min[0], min[1], 0.0], Cell::Free);
    let touch = resolution * std::f64::consts::FRAC_1_SQRT_2;
    for iy in 0..h as i64 {
        for ix in 0..w as i64 {
            let (x, y) = img.cell_center(ix, iy);
            if world.clearance([x, y]).0 <= touch {
                img.set(ix, iy, Cell::Occupied);
            }
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unsynchronised_ate_finds_the_clock_offset() {
        // GIVEN a true ellipse sampled every 20 ms (a circle would not do: turning it is the
        // same as shifting its time) and an estimate of it stamped 2.345 s early on its own
        // clock, shifted 0.1 m east
        let at = |k: u64| {
            let a = k as f64 * 0.002;
            Pose2 {
                x: 10.0 * a.cos(),
                y: 4.0 * a.sin(),
                yaw: 0.0,
            }
        };
        let truth: Vec<(Timestamp, Pose2)> = (0..3000)
            .map(|k| (Timestamp::from_micros(k * 20_000), at(k)))
            .collect();
        let estimate: Vec<(Timestamp, Pose2)> = (200..2800)
            .step_by(9)
            .map(|k| {
                let p = at(k);
                let stamp = Timestamp::from_micros(k * 20_000 - 2_345_000);
                (stamp, Pose2 { x: p.x + 0.1, ..p })
            })
            .collect();
        // WHEN the offset is searched within +-5 s
        let a = ate_unsynchronised(&truth, &estimate, (-5_000_000, 5_000_000)).expect("overlap");
        // THEN it is found to the millisecond; aligned the error is gone, unaligned it is 0.1 m
        assert_eq!(a.offset_us, 2_345_000);
        assert!(a.ate_aligned_m < 1e-6, "{a:?}");
        assert!((a.ate_m - 0.1).abs() < 1e-6, "{a:?}");
        assert_eq!(a.poses, estimate.len());
    }

    #[test]
    fn ate_of_a_turned_and_shifted_copy_is_its_offset_unaligned_and_zero_aligned() {
        // GIVEN a true L-shaped path sampled every 0.1 s
        let truth: Vec<(Timestamp, Pose2)> = (0..=200)
            .map(|k| {
                let (x, y) = if k <= 100 {
                    (k as f64 * 0.1, 0.0)
                } else {
                    (10.0, (k - 100) as f64 * 0.1)
                };
                (
                    Timestamp::from_micros(k * 100_000),
                    Pose2 { x, y, yaw: 0.0 },
                )
            })
            .collect();
        // AND an estimate that is the truth moved by 0.3 m east
        let shifted: Vec<(Timestamp, Pose2)> = truth
            .iter()
            .map(|&(t, p)| (t, Pose2 { x: p.x + 0.3, ..p }))
            .collect();
        // THEN unaligned the error is 0.3 m everywhere, aligned it is gone
        assert!((ate_rms(&truth, &shifted, 0).unwrap() - 0.3).abs() < 1e-9);
        let (rms, m) = ate_rms_aligned(&truth, &shifted, 0).unwrap();
        assert!(rms < 1e-9 && (m.x + 0.3).abs() < 1e-9 && m.y.abs() < 1e-9 && m.yaw.abs() < 1e-12);
        // AND an estimate turned by 2 degrees about the origin, then pushed 0.05 m north
        // every other pose, keeps exactly that 0.05 m zig-zag after alignment
        let a = 2f64.to_radians();
        let turned: Vec<(Timestamp, Pose2)> = truth
            .iter()
            .enumerate()
            .map(|(k, &(t, p))| {
                let (s, c) = a.sin_cos();
                let wiggle = if k % 2 == 0 { 0.05 } else { -0.05 };
                (
                    t,
                    Pose2 {
                        x: c * p.x - s * p.y,
                        y: s * p.x + c * p.y + wiggle,
                        yaw: 0.0,
                    },
                )
            })
            .collect();
        let (rms, m) = ate_rms_aligned(&truth, &turned, 0).unwrap();
        assert!((m.yaw + a).abs() < 1e-3, "{m:?}");
        assert!((rms - 0.05).abs() < 2e-3, "{rms}");
        assert!(ate_rms(&truth, &turned, 0).unwrap() > 0.15);
        // AND too few matched poses give no answer
        assert!(ate_rms_aligned(&truth, &turned[..1], 0).is_none());
    }

    #[test]
    fn farm_survey_has_fences_but_no_bars() {
        // GIVEN the farm, whose random bars are not surveyed
        let sc = Scenario::builtin("farm").unwrap();
        let img = survey_map(&sc, 0.2);
        // THEN the start and target cells are free, some cells are occupied (fences, house)
        let start = img.world_to_cell(sc.start.x, sc.start.y).unwrap();
        let target = img.world_to_cell(sc.target.x, sc.target.y).unwrap();
        assert_eq!(img.get(start.0 as i64, start.1 as i64), Some(Cell::Free));
        assert_eq!(img.get(target.0 as i64, target.1 as i64), Some(Cell::Free));
        let occupied = img.cells.iter().filter(|c| **c == Cell::Occupied).count();
        assert!(occupied > 100, "{occupied}");
        // AND no random bar is on it: every occupied cell is near a surveyed obstacle
        let survey = sc.survey_world();
        for iy in 0..img.height as i64 {
            for ix in 0..img.width as i64 {
                if img.get(ix, iy) == Some(Cell::Occupied) {
                    let (x, y) = img.cell_center(ix, iy);
                    assert!(survey.clearance([x, y]).0 <= 0.15);
                }
            }
        }
    }
}
