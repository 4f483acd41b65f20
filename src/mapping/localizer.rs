//! Localization in a saved map: the map is loaded once into a static [`MapPyramid`] (never
//! updated in flight) and every scan is matched against it with the Gauss-Newton matcher.
//!
//! # Start pose
//! Either [`Localizer::set_pose`] (the takeoff point, known from the mission) or
//! [`Localizer::global_search`]: an exhaustive search over free cells and headings scored on a
//! distance field of the map's walls, whose best few distinct candidates are refined by
//! [`match_scan`]; the candidate with the best fit wins.
//!
//! # Divergence rules
//! An update is *bad* if any of these holds (all thresholds in [`LocalizerOptions`]):
//! - fewer than `min_points` scan points;
//! - matcher score (mean map probability at the points) below `min_score`;
//! - fit (fraction of points within `inlier_distance_m` of a mapped wall) below
//!   `min_inlier_fraction`; this catches scans of walls that are not on the map, whose points
//!   fall into free or unknown space;
//! - position covariance trace (`xx + yy`) above `max_position_variance_m2` or yaw variance
//!   above `max_yaw_variance_rad2`;
//! - a jump from the prediction (motion hint, else the last pose) beyond `max_jump_m` or
//!   `max_jump_rad`.
//!
//! Right after [`Localizer::set_pose`], until the first good update, a start pose the matcher
//! alone does not fix is searched for within `init_search_radius_m` and
//! `init_search_range_rad` of the prediction, and the jump limits widen to match.
//!
//! A bad update keeps the prediction instead of the match and reports [`LocStatus::Degraded`];
//! `diverge_after` bad updates in a row report [`LocStatus::Diverged`], which is sticky: it stays
//! until [`Localizer::set_pose`] or a successful [`Localizer::global_search`] re-initialises
//! the pose (each re-initialisation increments `reset_counter`, for `ODOMETRY.reset_counter`).
//! Only [`LocStatus::Tracking`] updates carry a non-zero `quality`: a degraded pose is the
//! autopilot's own dead reckoning fed back, which adds no information.
//!
//! # Between scans
//! Scans come at 5-10 Hz, ODOMETRY should go at 30 Hz: the daemon sends
//! `propagate(last.pose, relative(autopilot_pose_at_scan, autopilot_pose_now))`, the map pose
//! moved by the autopilot's own motion since the scan (see [`propagate`], [`relative`]); a jump
//! of the autopilot's position that its velocity does not explain (an estimator reset) is
//! left out of that motion (`crate::localization::RESET_JUMP_M`).

use super::grid::{LogOddsGrid, log_odds};
use super::map_file::{Cell, MapImage};
use super::matcher::{MatchResult, MatcherOptions, match_scan};
use super::pose::wrap;
use super::pyramid::MapPyramid;
use super::static_grid::StaticGrid;
use crate::msg::Pose2;
use crate::planning::distance::CodedDistances;
use crate::time::Timestamp;
use nalgebra::{Matrix3, Vector2};
use std::f64::consts::{PI, TAU};

/// Localizer settings.
#[derive(Copy, Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct LocalizerOptions {
    /// Pyramid levels built from the map (level k has cells 2^k times the map's), 1-6.
    pub levels: usize,
    /// Scan matcher settings. The default pulls toward the prediction ten times more weakly
    /// than the mapper's (`prior_weight_translation` 0.1, not 1): the prediction is the
    /// autopilot's own estimate moved on, which is fed by these matches, so a strong pull lets
    /// the pose drift with the autopilot wherever the scan leaves a direction weakly held
    /// (one long wall in range). Over 160 seeds of the SITL's GPS-denied arena circuit, 157
    /// flights passed against 138 at 1 (158 with the covariance limit below), with PX4's error
    /// RMS 0.105 m against 0.151 m (medians) and its worst 0.51 m against 5.6 m.
    pub matcher: MatcherOptions,
    /// Occupancy probability given to occupied map cells, in (0.5, 1).
    pub occupied_probability: f64,
    /// Occupancy probability given to free map cells, in (0, 0.5). Unknown cells get 0.5.
    pub free_probability: f64,
    /// Fewest scan points an update or a global search needs, >= 3.
    pub min_points: usize,
    /// Largest accepted translation between the prediction and the match per update, metres, > 0.
    pub max_jump_m: f64,
    /// Largest accepted heading change between the prediction and the match, radians, > 0.
    pub max_jump_rad: f64,
    /// Lowest accepted matcher score (mean map probability at the matched points), 0..1.
    pub min_score: f64,
    /// A point within this distance of an occupied map cell centre is an inlier, metres, > 0.
    pub inlier_distance_m: f64,
    /// Lowest accepted fraction of inliers, 0..1.
    pub min_inlier_fraction: f64,
    /// Inlier fraction that earns full quality, in (`min_inlier_fraction`, 1].
    pub full_quality_inlier_fraction: f64,
    /// Largest accepted position covariance trace (`xx + yy`), m^2, > 0. Default 1e-2: no
    /// axis then has a standard deviation over 10 cm, the least vision noise PX4 assumes
    /// (EKF2_EVP_NOISE 0.1 m), so a match within it is one PX4 fuses at full weight anyway.
    /// With the weaker prior (see `matcher`) the trace shows where the scan holds a direction
    /// only weakly: beside the arena's north wall with one pole in range, good matches (fit
    /// 0.98) had 2-7e-3, and at 2e-3 runs of them were refused until the localizer declared
    /// divergence and landed. SITL, GPS-denied arena circuit, seeds 1-160: 158 pass at 1e-2,
    /// 159 at 5e-3, 157 at 2e-3; seeds 161-320: 160 at 1e-2, 159 at 5e-3. With GPS on (40
    /// seeds) the Degraded spells number 24 at 1e-2 and 132 at 5e-3.
    pub max_position_variance_m2: f64,
    /// Largest accepted yaw variance, rad^2, > 0.
    pub max_yaw_variance_rad2: f64,
    /// Bad updates in a row before the status turns to `Diverged`, >= 1.
    pub diverge_after: u32,
    /// After `set_pose`, until the first good update: radius around the prediction searched
    /// (as the global search does, over free cells) for a start pose that is off, metres, >= 0.
    pub init_search_radius_m: f64,
    /// After `set_pose`: heading range searched either side of the prediction, radians, >= 0.
    pub init_search_range_rad: f64,
    /// Global search: position grid step, metres, > 0 (grown if the candidate cap is hit).
    pub search_step_m: f64,
    /// Global search: heading step, radians, in (0, pi].
    pub search_step_rad: f64,
    /// Global search: largest number of (position, heading) candidates scored, >= 1.
    pub search_max_candidates: usize,
    /// Global search: scan points used to score candidates (the scan is thinned to this), >= 3.
    pub search_points: usize,
    /// Global search: distance at which a point's candidate score drops to 0, metres, > 0.
    pub search_sigma_m: f64,
    /// Global search: best distinct candidates refined by the matcher, >= 1.
    pub search_refine: usize,
}

impl Default for LocalizerOptions {
    fn default() -> Self {
        LocalizerOptions {
            levels: 3,
            matcher: MatcherOptions {
                prior_weight_translation: 0.1,
                ..MatcherOptions::default()
            },
            occupied_probability: 0.95,
            free_probability: 0.05,
            min_points: 20,
            max_jump_m: 0.5,
            max_jump_rad: 0.35,
            min_score: 0.35,
            inlier_distance_m: 0.1,
            min_inlier_fraction: 0.5,
            full_quality_inlier_fraction: 0.9,
            max_position_variance_m2: 1e-2,
            max_yaw_variance_rad2: 1e-3,
            diverge_after: 5,
            init_search_radius_m: 1.0,
            init_search_range_rad: 0.35,
            search_step_m: 0.3,
            search_step_rad: 0.1,
            search_max_candidates: 300_000,
            search_points: 72,
            search_sigma_m: 0.4,
            search_refine: 10,
        }
    }
}

/// Why a localizer could not be built.
#[derive(Debug, thiserror::Error)]
pub enum LocalizerError {
    /// The map's cell count, resolution or origin is unusable.
    #[error("map unusable: {0}")]
    BadMap(String),
    /// A rotated map origin (yaw != 0) is not supported.
    #[error("map origin yaw {0} rad is not supported (only 0)")]
    RotatedMap(f64),
    /// The map has no occupied cell to match against.
    #[error("map has no occupied cells")]
    NoWalls,
    /// An option is out of its range.
    #[error("localizer option {field} = {value} is out of range")]
    BadOption {
        /// Option name.
        field: &'static str,
        /// Its value.
        value: f64,
    },
}

/// How far the localizer trusts its pose.
#[derive(Copy, Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum LocStatus {
    /// The last scan matched well.
    Tracking,
    /// The last scan (fewer than `diverge_after` in a row) matched badly: the pose is the
    /// prediction.
    Degraded,
    /// Lost (or never initialised): needs `set_pose` or a global search.
    Diverged,
}

/// One localization output.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Localization {
    /// Stamp of the scan.
    pub stamp: Timestamp,
    /// Pose in the map frame (ENU, metres, radians CCW from east).
    pub pose: Pose2,
    /// Pose covariance over `(x, y, yaw)`, m^2 / rad^2. After a bad update it is the last
    /// covariance grown by one maximal jump per bad update.
    pub covariance: [[f64; 3]; 3],
    /// 0-100 (MAVLink ODOMETRY.quality: 0 invalid): fit and covariance; 0 unless `Tracking`.
    pub quality: u8,
    /// Trust in the pose.
    pub status: LocStatus,
    /// Translation between the prediction and the match, metres (0 if nothing was matched).
    pub jump_m: f64,
    /// Increments (wrapping) every time the pose is re-initialised.
    pub reset_counter: u8,
    /// Matcher score of this scan, 0..1 (0 if nothing was matched).
    pub score: f64,
    /// Fraction of scan points within `inlier_distance_m` of a wall, 0..1.
    pub inlier_fraction: f64,
}

/// The map pose `pose_at_scan` moved by `delta`, a motion expressed in the body frame at
/// `pose_at_scan` (pose composition `pose_at_scan ⊕ delta`).
pub fn propagate(pose_at_scan: Pose2, delta: Pose2) -> Pose2 {
    super::pose::compose(pose_at_scan, delta)
}

/// The motion from `from` to `to` in the body frame at `from` (`from⁻¹ ⊕ to`), so that
/// `propagate(from, relative(from, to)) == to`. Feed it two poses of the autopilot's own
/// estimate (any frame) to move a map pose by the autopilot's motion.
pub fn relative(from: Pose2, to: Pose2) -> Pose2 {
    let (s, c) = from.yaw.sin_cos();
    let dx = to.x - from.x;
    let dy = to.y - from.y;
    Pose2 {
        x: c * dx + s * dy,
        y: -s * dx + c * dy,
        yaw: wrap(to.yaw - from.yaw),
    }
}

/// Distance from each map cell centre to the nearest occupied cell centre, metres (chamfer), up
/// to a limit: farther cells read as infinitely far, which is all the localizer asks of them.
#[derive(Clone, Debug)]
struct DistanceField {
    width: usize,
    height: usize,
    resolution: f64,
    origin: Vector2<f64>,
    /// The chamfer distances within a few cells of a wall take only a few dozen distinct
    /// values: a byte a cell names them.
    dist: CodedDistances<u8>,
}

impl DistanceField {
    /// The field of `map`'s occupied cells, exact up to `limit_m`.
    fn new(map: &MapImage, limit_m: f64) -> Self {
        let (w, h) = (map.width as usize, map.height as usize);
        let mut d: Vec<f32> = map
            .cells
            .iter()
            .map(|c| {
                if *c == Cell::Occupied {
                    0.0
                } else {
                    f32::INFINITY
                }
            })
            .collect();
        let r = map.resolution as f32;
        let diag = r * std::f32::consts::SQRT_2;
        // Two-pass 3x3 chamfer distance transform.
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let mut v = d[i];
                if x > 0 {
                    v = v.min(d[i - 1] + r);
                }
                if y > 0 {
                    v = v.min(d[i - w] + r);
                    if x > 0 {
                        v = v.min(d[i - w - 1] + diag);
                    }
                    if x + 1 < w {
                        v = v.min(d[i - w + 1] + diag);
                    }
                }
                d[i] = v;
            }
        }
        for y in (0..h).rev() {
            for x in (0..w).rev() {
                let i = y * w + x;
                let mut v = d[i];
                if x + 1 < w {
                    v = v.min(d[i + 1] + r);
                }
                if y + 1 < h {
                    v = v.min(d[i + w] + r);
                    if x + 1 < w {
                        v = v.min(d[i + w + 1] + diag);
                    }
                    if x > 0 {
                        v = v.min(d[i + w - 1] + diag);
                    }
                }
                d[i] = v;
            }
        }
        DistanceField {
            width: w,
            height: h,
            resolution: map.resolution,
            origin: Vector2::new(map.origin[0], map.origin[1]),
            dist: {
                let limit = limit_m as f32;
                CodedDistances::from_fn(
                    d.len(),
                    |i| {
                        if d[i] > limit { f32::INFINITY } else { d[i] }
                    },
                )
            },
        }
    }

    /// Distance at world point `(x, y)`; infinite outside the map.
    #[inline]
    fn at(&self, x: f64, y: f64) -> f32 {
        match self.index(x, y) {
            Some(i) => self.dist.get(i),
            None => f32::INFINITY,
        }
    }

    /// The cell of world point `(x, y)`; `None` outside the map.
    #[inline]
    fn index(&self, x: f64, y: f64) -> Option<usize> {
        let fx = ((x - self.origin.x) / self.resolution).floor();
        let fy = ((y - self.origin.y) / self.resolution).floor();
        if fx < 0.0 || fy < 0.0 || fx >= self.width as f64 || fy >= self.height as f64 {
            return None;
        }
        Some(fy as usize * self.width + fx as usize)
    }
}

/// Localization against a static saved map.
#[derive(Clone, Debug)]
pub struct Localizer {
    opts: LocalizerOptions,
    /// The map's levels, finest (the map itself) first.
    pyramid: MapPyramid<StaticGrid>,
    field: DistanceField,
    pose: Option<Pose2>,
    covariance: Matrix3<f64>,
    bad_in_row: u32,
    diverged: bool,
    /// Set by a re-initialisation from outside, cleared by the first good update.
    converging: bool,
    reset_counter: u8,
}

fn check_options(o: &LocalizerOptions) -> Result<(), LocalizerError> {
    match o.violations().into_iter().next() {
        Some((field, value, _)) => Err(LocalizerError::BadOption { field, value }),
        None => Ok(()),
    }
}

impl LocalizerOptions {
    /// Problems with the values, each naming its key under `key` (e.g.
    /// `localization.localizer`): a localizer is only built on options without any.
    pub fn problems(&self, key: &str) -> Vec<String> {
        let mut p: Vec<String> = self
            .violations()
            .into_iter()
            .map(|(field, value, why)| format!("{key}.{field} must be {why}, got {value}"))
            .collect();
        p.extend(self.matcher.problems(&format!("{key}.matcher")));
        p
    }

    /// Every field out of its range: (field, value, the range in words).
    fn violations(&self) -> Vec<(&'static str, f64, &'static str)> {
        let o = self;
        let mut out = Vec::new();
        let mut check = |ok: bool, field: &'static str, value: f64, why: &'static str| {
            if !ok {
                out.push((field, value, why));
            }
        };
        check(
            (1..=6).contains(&o.levels),
            "levels",
            o.levels as f64,
            "within 1..=6",
        );
        check(
            o.occupied_probability > 0.5 && o.occupied_probability < 1.0,
            "occupied_probability",
            o.occupied_probability,
            "in (0.5, 1)",
        );
        check(
            o.free_probability > 0.0 && o.free_probability < 0.5,
            "free_probability",
            o.free_probability,
            "in (0, 0.5)",
        );
        check(o.min_points >= 3, "min_points", o.min_points as f64, ">= 3");
        check(o.diverge_after >= 1, "diverge_after", 0.0, ">= 1");
        for (f, v) in [
            ("max_jump_m", o.max_jump_m),
            ("max_jump_rad", o.max_jump_rad),
            ("inlier_distance_m", o.inlier_distance_m),
            ("max_position_variance_m2", o.max_position_variance_m2),
            ("max_yaw_variance_rad2", o.max_yaw_variance_rad2),
            ("search_step_m", o.search_step_m),
            ("search_sigma_m", o.search_sigma_m),
        ] {
            check(v.is_finite() && v > 0.0, f, v, "a finite number > 0");
        }
        for (f, v) in [
            ("init_search_radius_m", o.init_search_radius_m),
            ("init_search_range_rad", o.init_search_range_rad),
        ] {
            check(v.is_finite() && v >= 0.0, f, v, "a finite number >= 0");
        }
        check(
            o.search_step_rad > 0.0 && o.search_step_rad <= PI,
            "search_step_rad",
            o.search_step_rad,
            "in (0, pi]",
        );
        check(
            o.search_max_candidates >= 1,
            "search_max_candidates",
            0.0,
            ">= 1",
        );
        check(
            o.search_points >= 3,
            "search_points",
            o.search_points as f64,
            ">= 3",
        );
        check(o.search_refine >= 1, "search_refine", 0.0, ">= 1");
        for (f, v) in [
            ("min_score", o.min_score),
            ("min_inlier_fraction", o.min_inlier_fraction),
        ] {
            check((0.0..=1.0).contains(&v), f, v, "in [0, 1]");
        }
        check(
            o.full_quality_inlier_fraction > o.min_inlier_fraction
                && o.full_quality_inlier_fraction <= 1.0,
            "full_quality_inlier_fraction",
            o.full_quality_inlier_fraction,
            "in (min_inlier_fraction, 1]",
        );
        out
    }
}

/// Builds the static pyramid: level 0 is the map itself; a coarser cell is occupied if any of
/// its map cells is, else free if any is, else unknown (occupied wins, as in a scan-built
/// coarse level where any endpoint in the cell marks it).
fn build_pyramid(map: &MapImage, opts: &LocalizerOptions) -> Option<MapPyramid<StaticGrid>> {
    let occ = log_odds(opts.occupied_probability);
    let free = log_odds(opts.free_probability);
    let origin = Vector2::new(map.origin[0], map.origin[1]);
    let levels = (0..opts.levels)
        .map(|k| {
            let f = 1u32 << k;
            let (w, h) = (map.width.div_ceil(f), map.height.div_ceil(f));
            let mut best = vec![Cell::Unknown; w as usize * h as usize];
            for iy in 0..map.height {
                for ix in 0..map.width {
                    let i = (iy / f * w + ix / f) as usize;
                    // Invariant: MapImage checked to hold width * height cells.
                    let c = map.cells[(iy * map.width + ix) as usize];
                    best[i] = match (best[i], c) {
                        (Cell::Occupied, _) | (_, Cell::Occupied) => Cell::Occupied,
                        (Cell::Free, _) | (_, Cell::Free) => Cell::Free,
                        _ => Cell::Unknown,
                    };
                }
            }
            StaticGrid::new(w, h, map.resolution * f as f64, origin, best, free, occ)
        })
        .collect::<Option<Vec<_>>>()?;
    MapPyramid::from_levels(levels)
}

impl Localizer {
    /// Builds a localizer over a saved map (copied; never updated).
    pub fn from_map(map: &MapImage, opts: LocalizerOptions) -> Result<Localizer, LocalizerError> {
        check_options(&opts)?;
        if !(map.resolution.is_finite() && map.resolution > 0.0) {
            return Err(LocalizerError::BadMap(format!(
                "resolution {} must be finite and > 0",
                map.resolution
            )));
        }
        if map.origin.iter().any(|v| !v.is_finite()) {
            return Err(LocalizerError::BadMap(format!(
                "origin {:?} must be finite",
                map.origin
            )));
        }
        if map.width == 0
            || map.height == 0
            || map.cells.len() != map.width as usize * map.height as usize
        {
            return Err(LocalizerError::BadMap(format!(
                "{} cells for a {} x {} map",
                map.cells.len(),
                map.width,
                map.height
            )));
        }
        if map.origin[2] != 0.0 {
            return Err(LocalizerError::RotatedMap(map.origin[2]));
        }
        if !map.cells.contains(&Cell::Occupied) {
            return Err(LocalizerError::NoWalls);
        }
        let pyramid = build_pyramid(map, &opts)
            .ok_or_else(|| LocalizerError::BadMap("no pyramid levels".into()))?;
        Ok(Localizer {
            // The inlier test reads distances up to inlier_distance_m; the search's score is
            // zero from search_sigma_m on.
            field: DistanceField::new(map, opts.inlier_distance_m.max(opts.search_sigma_m)),
            opts,
            pyramid,
            pose: None,
            covariance: Matrix3::zeros(),
            bad_in_row: 0,
            diverged: true,
            converging: false,
            reset_counter: 0,
        })
    }

    /// The options in use.
    pub fn options(&self) -> &LocalizerOptions {
        &self.opts
    }

    /// The static pyramid built from the map.
    pub fn pyramid(&self) -> &MapPyramid<StaticGrid> {
        &self.pyramid
    }

    /// The current pose estimate, `None` before the first initialisation.
    pub fn pose(&self) -> Option<Pose2> {
        self.pose
    }

    /// The current reset counter.
    pub fn reset_counter(&self) -> u8 {
        self.reset_counter
    }

    /// Re-initialises at a known pose (e.g. the takeoff point): clears divergence and
    /// increments the reset counter.
    pub fn set_pose(&mut self, pose: Pose2) {
        self.pose = Some(Pose2 {
            yaw: wrap(pose.yaw),
            ..pose
        });
        self.covariance = Matrix3::zeros();
        self.bad_in_row = 0;
        self.diverged = false;
        self.converging = true;
        self.reset_counter = self.reset_counter.wrapping_add(1);
    }

    /// Fraction of `points` (robot frame) within `inlier_distance_m` of a wall from `pose`.
    pub fn inlier_fraction(&self, pose: Pose2, points: &[Vector2<f64>]) -> f64 {
        if points.is_empty() {
            return 0.0;
        }
        let (s, c) = pose.yaw.sin_cos();
        let lim = self.opts.inlier_distance_m as f32;
        let n = points
            .iter()
            .filter(|p| {
                let x = pose.x + c * p.x - s * p.y;
                let y = pose.y + s * p.x + c * p.y;
                self.field.at(x, y) <= lim
            })
            .count();
        n as f64 / points.len() as f64
    }

    /// Searches the whole map for the pose that explains `points` (robot frame, metres) best.
    /// On success (fit and score above the thresholds) the pose is re-initialised as by
    /// [`Localizer::set_pose`] and `(pose, fit)` returned, fit being the inlier fraction 0..1.
    /// On failure the localizer is left unchanged.
    pub fn global_search(&mut self, points_robot: &[Vector2<f64>]) -> Option<(Pose2, f64)> {
        let (pose, fit, r) = self.search(points_robot, None)?;
        self.set_pose(pose);
        self.converging = false;
        self.covariance = r.covariance;
        Some((pose, fit))
    }

    /// Exhaustive search, over the whole map or within `(centre, radius m, heading range rad)`.
    fn search(
        &self,
        points: &[Vector2<f64>],
        region: Option<(Pose2, f64, f64)>,
    ) -> Option<(Pose2, f64, MatchResult)> {
        let o = &self.opts;
        if points.len() < o.min_points {
            return None;
        }
        let stride = points.len().div_ceil(o.search_points).max(1);
        let sub: Vec<Vector2<f64>> = points.iter().step_by(stride).copied().collect();
        let headings: Vec<f64> = match region {
            None => {
                let n = (TAU / o.search_step_rad).ceil().max(1.0) as usize;
                (0..n).map(|h| wrap(h as f64 * TAU / n as f64)).collect()
            }
            Some((c, _, range)) => {
                let n = (range / o.search_step_rad).ceil() as i64;
                let step = if n > 0 { range / n as f64 } else { 0.0 };
                (-n..=n).map(|h| wrap(c.yaw + h as f64 * step)).collect()
            }
        };
        let mut step = o.search_step_m;
        if let Some((_, radius, _)) = region {
            // A search near a known pose needs no coarser grid than its radius.
            step = step.min(radius.max(o.search_step_m / 4.0));
        }
        let positions = loop {
            let mut pos = self.free_positions(step, region.map(|(c, r, _)| (c, r)));
            if let Some((c, _, _)) = region {
                pos.push(Vector2::new(c.x, c.y));
            }
            let count = pos.len() * headings.len();
            if count <= o.search_max_candidates || pos.len() <= 1 {
                break pos;
            }
            step *= (count as f64 / o.search_max_candidates as f64).sqrt() * 1.01;
        };
        if positions.is_empty() {
            return None;
        }
        let sigma = o.search_sigma_m as f32;
        let mut scored: Vec<(f32, usize, usize)> =
            Vec::with_capacity(positions.len() * headings.len());
        let mut rot = vec![Vector2::zeros(); sub.len()];
        for (h, yaw) in headings.iter().enumerate() {
            let (s, c) = yaw.sin_cos();
            for (r, p) in rot.iter_mut().zip(&sub) {
                *r = Vector2::new(c * p.x - s * p.y, s * p.x + c * p.y);
            }
            for (pi, t) in positions.iter().enumerate() {
                let sum: f32 = rot
                    .iter()
                    .map(|r| (1.0 - self.field.at(t.x + r.x, t.y + r.y) / sigma).max(0.0))
                    .sum();
                scored.push((sum, pi, h));
            }
        }
        scored.sort_by(|a, b| b.0.total_cmp(&a.0));
        // Keep distinct candidates: a neighbour of a picked one would refine to the same pose.
        let mut picked: Vec<Pose2> = Vec::new();
        for &(_, pi, h) in &scored {
            if picked.len() >= o.search_refine {
                break;
            }
            let cand = Pose2 {
                x: positions[pi].x,
                y: positions[pi].y,
                yaw: headings[h],
            };
            let near = picked.iter().any(|q| {
                (q.x - cand.x).hypot(q.y - cand.y) < 2.0 * step
                    && wrap(q.yaw - cand.yaw).abs() < 2.0 * o.search_step_rad
            });
            if !near {
                picked.push(cand);
            }
        }
        let mut best: Option<(Pose2, f64, MatchResult)> = None;
        for cand in picked {
            // Twice: the matcher's prior pulls toward the guess, which is up to half a step off.
            let r1 = match_scan(&self.pyramid, points, cand, &o.matcher);
            let r = match_scan(&self.pyramid, points, r1.pose, &o.matcher);
            let fit = self.inlier_fraction(r.pose, points);
            if best.as_ref().is_none_or(|b| fit > b.1) {
                best = Some((r.pose, fit, r));
            }
        }
        best.filter(|(_, fit, r)| *fit >= o.min_inlier_fraction && r.score >= o.min_score)
    }

    /// Candidate positions: centres of a `step` grid over the map that fall in free cells, and
    /// with `within = (centre, radius m)` no farther than the radius from the centre. Only the
    /// grid's rows and columns that can reach the disc are walked: a search near the pose
    /// neither walks nor holds the whole map's candidates.
    fn free_positions(&self, step: f64, within: Option<(Pose2, f64)>) -> Vec<Vector2<f64>> {
        let m = self.pyramid.finest();
        let res = m.resolution();
        let w = m.width() as f64 * res;
        let h = m.height() as f64 * res;
        let nx = (w / step).floor() as usize;
        let ny = (h / step).floor() as usize;
        let o = m.origin();
        // The indices whose centres `o + (k + 0.5) step` lie within `lo..=hi`, padded by one.
        let span = |lo: f64, hi: f64, n: usize| {
            let first = ((lo / step - 0.5).floor() - 1.0).max(0.0);
            let last = ((hi / step - 0.5).ceil() + 2.0).max(0.0);
            (first.min(n as f64) as usize, last.min(n as f64) as usize)
        };
        let ((i0, i1), (j0, j1)) = match within {
            None => ((0, nx), (0, ny)),
            Some((c, r)) => (
                span(c.x - r - o.x, c.x + r - o.x, nx),
                span(c.y - r - o.y, c.y + r - o.y, ny),
            ),
        };
        let mut out = Vec::new();
        for j in j0..j1 {
            for i in i0..i1 {
                let x = o.x + (i as f64 + 0.5) * step;
                let y = o.y + (j as f64 + 0.5) * step;
                if within.is_some_and(|(c, r)| (x - c.x).hypot(y - c.y) > r) {
                    continue;
                }
                let (ix, iy) = m.world_to_cell(Vector2::new(x, y));
                if m.cell(ix, iy) == Some(Cell::Free) {
                    out.push(Vector2::new(x, y));
                }
            }
        }
        out
    }

    /// Matches one scan (`points_robot`: beam end points in the robot frame, metres) taken at
    /// `stamp`. `motion_hint` is the predicted map pose at the scan from the autopilot's own
    /// motion since the last scan (see [`propagate`]); without it the last pose is the
    /// prediction. Before any initialisation nothing is matched and the status is `Diverged`.
    pub fn update(
        &mut self,
        stamp: Timestamp,
        points_robot: &[Vector2<f64>],
        motion_hint: Option<Pose2>,
    ) -> Localization {
        let o = self.opts;
        let Some(last) = self.pose else {
            return Localization {
                stamp,
                pose: motion_hint.unwrap_or_default(),
                covariance: [[0.0; 3]; 3],
                quality: 0,
                status: LocStatus::Diverged,
                jump_m: 0.0,
                reset_counter: self.reset_counter,
                score: 0.0,
                inlier_fraction: 0.0,
            };
        };
        let guess = motion_hint.unwrap_or(last);
        let (mut jump_m, mut score, mut fit) = (0.0, 0.0, 0.0);
        let mut good = None;
        if points_robot.len() >= o.min_points {
            let mut r = match_scan(&self.pyramid, points_robot, guess, &o.matcher);
            fit = self.inlier_fraction(r.pose, points_robot);
            let (mut max_jump_m, mut max_jump_rad) = (o.max_jump_m, o.max_jump_rad);
            if self.converging && fit < o.full_quality_inlier_fraction {
                // A start pose given from outside may be off by more than the matcher's basin.
                let region = (guess, o.init_search_radius_m, o.init_search_range_rad);
                if let Some((_, f, rs)) = self.search(points_robot, Some(region))
                    && f > fit
                {
                    (r, fit) = (rs, f);
                }
                max_jump_m = max_jump_m.max(o.init_search_radius_m + o.search_step_m);
                max_jump_rad = max_jump_rad.max(o.init_search_range_rad + o.search_step_rad);
            }
            jump_m = (r.pose.x - guess.x).hypot(r.pose.y - guess.y);
            let jump_rad = wrap(r.pose.yaw - guess.yaw).abs();
            score = r.score;
            let c = r.covariance;
            let pos_var = c[(0, 0)] + c[(1, 1)];
            let ok = score >= o.min_score
                && fit >= o.min_inlier_fraction
                && pos_var.is_finite()
                && pos_var <= o.max_position_variance_m2
                && c[(2, 2)].is_finite()
                && c[(2, 2)] <= o.max_yaw_variance_rad2
                && jump_m <= max_jump_m
                && jump_rad <= max_jump_rad;
            if ok {
                let q_fit = ((fit - o.min_inlier_fraction)
                    / (o.full_quality_inlier_fraction - o.min_inlier_fraction))
                    .clamp(0.0, 1.0);
                let q_cov = (1.0 - pos_var / o.max_position_variance_m2).clamp(0.0, 1.0);
                let q = (100.0 * q_fit * q_cov).round().clamp(1.0, 100.0) as u8;
                good = Some((r, q));
            }
        }
        let (pose, quality) = match good {
            Some((r, q)) => {
                self.bad_in_row = 0;
                self.converging = false;
                self.covariance = r.covariance;
                (r.pose, q)
            }
            None => {
                self.bad_in_row = self.bad_in_row.saturating_add(1);
                if self.bad_in_row >= o.diverge_after {
                    self.diverged = true;
                }
                self.covariance += Matrix3::from_diagonal(&nalgebra::Vector3::new(
                    o.max_jump_m * o.max_jump_m,
                    o.max_jump_m * o.max_jump_m,
                    o.max_jump_rad * o.max_jump_rad,
                ));
                (guess, 0)
            }
        };
        self.pose = Some(pose);
        let status = if self.diverged {
            LocStatus::Diverged
        } else if self.bad_in_row > 0 {
            LocStatus::Degraded
        } else {
            LocStatus::Tracking
        };
        let c = self.covariance;
        Localization {
            stamp,
            pose,
            covariance: [
                [c[(0, 0)], c[(0, 1)], c[(0, 2)]],
                [c[(1, 0)], c[(1, 1)], c[(1, 2)]],
                [c[(2, 0)], c[(2, 1)], c[(2, 2)]],
            ],
            quality: if status == LocStatus::Tracking {
                quality
            } else {
                0
            },
            status,
            jump_m,
            reset_counter: self.reset_counter,
            score,
            inlier_fraction: fit,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn box_map() -> MapImage {
        // 4 m x 3 m room at 0.05 m with walls on the border and one pillar.
        let mut m = MapImage::new(80, 60, 0.05, [-2.0, -1.5, 0.0], Cell::Free);
        for ix in 0..80 {
            m.set(ix, 0, Cell::Occupied);
            m.set(ix, 59, Cell::Occupied);
        }
        for iy in 0..60 {
            m.set(0, iy, Cell::Occupied);
            m.set(79, iy, Cell::Occupied);
        }
        for ix in 50..56 {
            for iy in 35..41 {
                m.set(ix, iy, Cell::Occupied);
            }
        }
        m
    }

    #[test]
    fn propagate_and_relative_are_inverse() {
        let a = Pose2 {
            x: 1.0,
            y: -2.0,
            yaw: 3.0,
        };
        let d = Pose2 {
            x: 0.3,
            y: 0.1,
            yaw: 0.5,
        };
        let b = propagate(a, d);
        // Forward motion at yaw 3 rad goes roughly west.
        assert!(b.x < a.x);
        assert!((wrap(b.yaw - (3.5 - TAU))).abs() < 1e-12);
        let back = relative(a, b);
        assert!((back.x - d.x).abs() < 1e-12 && (back.y - d.y).abs() < 1e-12);
        assert!((back.yaw - d.yaw).abs() < 1e-12);
    }

    #[test]
    fn options_parse_and_reject_unknown() {
        let o: LocalizerOptions =
            toml::from_str("max_jump_m = 0.8\n[matcher]\niterations_fine = 7")
                .expect("valid options");
        assert_eq!(o.max_jump_m, 0.8);
        assert_eq!(o.matcher.iterations_fine, 7);
        assert_eq!(o.levels, LocalizerOptions::default().levels);
        assert!(toml::from_str::<LocalizerOptions>("max_jmp = 1.0").is_err());
    }

    #[test]
    fn from_map_checks() {
        let m = box_map();
        assert!(Localizer::from_map(&m, LocalizerOptions::default()).is_ok());
        let empty = MapImage::new(10, 10, 0.05, [0.0; 3], Cell::Free);
        assert!(matches!(
            Localizer::from_map(&empty, LocalizerOptions::default()),
            Err(LocalizerError::NoWalls)
        ));
        let mut rotated = m.clone();
        rotated.origin[2] = 0.1;
        assert!(matches!(
            Localizer::from_map(&rotated, LocalizerOptions::default()),
            Err(LocalizerError::RotatedMap(_))
        ));
        let mut short = m.clone();
        short.cells.pop();
        assert!(matches!(
            Localizer::from_map(&short, LocalizerOptions::default()),
            Err(LocalizerError::BadMap(_))
        ));
        let bad = LocalizerOptions {
            levels: 0,
            ..Default::default()
        };
        assert!(matches!(
            Localizer::from_map(&m, bad),
            Err(LocalizerError::BadOption {
                field: "levels",
                ..
            })
        ));
    }

    #[test]
    fn pyramid_levels_follow_map() {
        let loc = Localizer::from_map(&box_map(), LocalizerOptions::default()).unwrap();
        let l = loc.pyramid().levels();
        assert_eq!(l.len(), 3);
        assert_eq!((l[2].width(), l[2].height()), (20, 15));
        let occ = log_odds(0.95);
        let free = log_odds(0.05);
        assert_eq!(l[0].log_odds_at(0, 10), Some(occ));
        assert_eq!(l[0].log_odds_at(10, 10), Some(free));
        // Coarse cell (12, 8) at level 2 covers map cells 48..52 x 32..36: holds pillar cells.
        assert_eq!(l[2].log_odds_at(12, 8), Some(occ));
        assert_eq!(l[2].log_odds_at(5, 5), Some(free));
        // Unknown cells map to log-odds 0.
        let mut m = box_map();
        m.set(10, 10, Cell::Unknown);
        let loc = Localizer::from_map(&m, LocalizerOptions::default()).unwrap();
        assert_eq!(loc.pyramid().finest().log_odds_at(10, 10), Some(0.0));
    }

    #[test]
    fn candidates_near_a_pose_are_the_whole_maps_within_the_radius() {
        let loc = Localizer::from_map(&box_map(), LocalizerOptions::default()).unwrap();
        let mut seen = 0;
        for step in [0.05, 0.1, 0.25, 0.7] {
            let all = loc.free_positions(step, None);
            for (x, y, r) in [
                (1.0, 1.0, 0.6),
                (-3.0, 0.5, 2.0),
                (0.3, -0.2, 0.0),
                (9.0, 9.0, 1.0),
            ] {
                let c = Pose2 { x, y, yaw: 0.0 };
                let want: Vec<_> = all
                    .iter()
                    .copied()
                    .filter(|p| (p.x - c.x).hypot(p.y - c.y) <= r)
                    .collect();
                assert_eq!(
                    loc.free_positions(step, Some((c, r))),
                    want,
                    "{step} {c:?} {r}"
                );
                seen += want.len();
            }
        }
        assert!(
            seen > 500,
            "{seen} candidates: the discs should reach the map"
        );
    }

    #[test]
    fn distance_field_measures_to_walls() {
        let map = box_map();
        let field = DistanceField::new(&map, 1.0);
        // Cell (10, 30) centre is 10 cells from the left wall's centre.
        let (x, y) = map.cell_center(10, 30);
        assert!((field.at(x, y) - 0.5).abs() < 1e-5);
        assert_eq!(field.at(-5.0, 0.0), f32::INFINITY);
        assert_eq!(field.at(-1.99, 0.0), 0.0);
        // Beyond the limit, and the same values as plain floats below it.
        let near = DistanceField::new(&map, 0.3);
        assert!(near.dist.is_coded());
        let (x, y) = map.cell_center(5, 30);
        assert!((near.at(x, y) - 0.25).abs() < 1e-5);
        for iy in 0..map.height as i64 {
            for ix in 0..map.width as i64 {
                let (x, y) = map.cell_center(ix, iy);
                let (a, b) = (field.at(x, y), near.at(x, y));
                if a <= 0.3 {
                    assert_eq!(a.to_bits(), b.to_bits(), "cell {ix}, {iy}");
                } else {
                    assert_eq!(b, f32::INFINITY, "cell {ix}, {iy}");
                }
            }
        }
    }

    #[test]
    fn uninitialised_update_is_diverged() {
        let mut loc = Localizer::from_map(&box_map(), LocalizerOptions::default()).unwrap();
        let out = loc.update(Timestamp(5), &[Vector2::new(1.0, 0.0); 30], None);
        assert_eq!(out.status, LocStatus::Diverged);
        assert_eq!((out.quality, out.reset_counter), (0, 0));
        assert!(loc.pose().is_none());
        loc.set_pose(Pose2::default());
        assert_eq!(loc.reset_counter(), 1);
    }

    #[test]
    fn too_few_points_degrade_then_diverge() {
        let opts = LocalizerOptions {
            diverge_after: 2,
            ..Default::default()
        };
        let mut loc = Localizer::from_map(&box_map(), opts).unwrap();
        let start = Pose2 {
            x: 0.1,
            y: 0.2,
            yaw: 0.3,
        };
        loc.set_pose(start);
        let hint = Pose2 { x: 0.2, ..start };
        let a = loc.update(Timestamp(1), &[Vector2::new(1.0, 0.0); 3], Some(hint));
        assert_eq!(a.status, LocStatus::Degraded);
        assert_eq!(a.pose, hint);
        assert_eq!(a.quality, 0);
        assert!(a.covariance[0][0] > 0.2);
        let b = loc.update(Timestamp(2), &[], None);
        assert_eq!(b.status, LocStatus::Diverged);
        assert_eq!(b.pose, hint);
        loc.set_pose(start);
        assert_eq!(loc.reset_counter(), 2);
    }
}
