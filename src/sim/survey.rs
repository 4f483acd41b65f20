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
    let half_diag = map.resolution * std::f64::consts::FRAC_1_SQRT_2;
    let (mut occ, mut occ_ok, mut surf, mut surf_ok) = (0usize, 0usize, 0usize, 0usize);
    let reach = (tolerance_m / map.resolution).ceil() as i64;
    for iy in 0..map.height as i64 {
        for ix in 0..map.width as i64 {
            let (x, y) = map.cell_center(ix, iy);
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

/// Absolute trajectory error (RMS of position differences, metres) of `estimate` against
/// `truth` (both in one frame, truth sampled densely and interpolated linearly at each
/// estimate's time plus `offset_us`), with no alignment: both start in PX4's local frame.
pub fn ate_rms(
    truth: &[(Timestamp, Pose2)],
    estimate: &[(Timestamp, Pose2)],
    offset_us: i64,
) -> Option<f64> {
    if truth.len() < 2 || estimate.is_empty() {
        return None;
    }
    let mut sum = 0.0;
    let mut n = 0usize;
    for (t, p) in estimate {
        let tq = (t.as_micros() as i64 + offset_us).max(0) as u64;
        let k = truth.partition_point(|(tt, _)| tt.as_micros() <= tq);
        if k == 0 || k >= truth.len() {
            continue;
        }
        let (t0, a) = truth[k - 1];
        let (t1, b) = truth[k];
        let f = (tq - t0.as_micros()) as f64 / (t1.as_micros() - t0.as_micros()).max(1) as f64;
        let (x, y) = (a.x + (b.x - a.x) * f, a.y + (b.y - a.y) * f);
        sum += (p.x - x).powi(2) + (p.y - y).powi(2);
        n += 1;
    }
    (n > 0).then(|| (sum / n as f64).sqrt())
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
/// the session-2 speckle filter and shield off, the configuration its figures were measured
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
    /// ATE RMS of the final trajectory, metres ([`ate_rms`], poses at [`SCAN_MIDDLE_US`]).
    pub ate_m: f64,
    /// ATE RMS of the poses as the mapper first estimated them, metres.
    pub online_ate_m: f64,
    /// The final map against the true world (0.1 m tolerance).
    pub map: MapScore,
}

/// Scores the mapping flight `run` over `scenario` (world seed `seed`); `None` without a map or
/// when the trajectories do not overlap the truth.
pub fn score_survey(scenario: &Scenario, seed: u64, run: &LockstepRun) -> Option<SurveyScore> {
    let map = run.map.as_ref()?;
    Some(SurveyScore {
        scans: run.map_trajectory.len(),
        ate_m: ate_rms(&run.truth, &run.map_trajectory, SCAN_MIDDLE_US)?,
        online_ate_m: ate_rms(&run.truth, &run.map_online_trajectory, SCAN_MIDDLE_US)?,
        map: score_map(
            &scenario.world(seed),
            map,
            [scenario.start.x, scenario.start.y],
            0.1,
        ),
    })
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
