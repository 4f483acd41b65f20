//! Gauss-Newton scan matching on the bilinearly interpolated map (Kohlbrecher et al. 2011,
//! "A flexible and scalable SLAM system with full 3D motion estimation", Sec. IV-B).
//!
//! Minimises `sum_i (1 - M(S_i(xi)))^2` over the pose `xi = (x, y, yaw)`, where `S_i` is scan
//! point `i` moved into the world by `xi` and `M` the interpolated occupancy probability. Each
//! iteration solves `(H + W) dxi = b + W (xi0 - xi)`, where `H = sum J^T J`, `b = sum J^T r`; the
//! small prior `W` toward the initial guess is our addition: it keeps the solution where it was
//! along directions the scan cannot see (a featureless corridor), where plain Gauss-Newton would
//! invert a singular Hessian. A step is kept only if it lowers the cost (else it is halved, up
//! to four times), also our addition. Levels are matched coarse to fine.

use super::grid::LogOddsGrid;
use super::pyramid::MapPyramid;
use crate::msg::Pose2;
use nalgebra::{Matrix3, Vector2, Vector3};

/// Scan matcher settings.
#[derive(Copy, Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct MatcherOptions {
    /// Gauss-Newton iterations on every level but the finest (Hector: 3), 1-50.
    pub iterations_coarse: u32,
    /// Gauss-Newton iterations on the finest level (Hector: 5), 1-50.
    pub iterations_fine: u32,
    /// Largest yaw change per iteration, radians (Hector: 0.2), > 0.
    pub max_angle_step_rad: f64,
    /// Largest translation change per iteration, metres, > 0.
    pub max_translation_step_m: f64,
    /// Prior weight toward the initial guess on x and y, per scan point, 1/m^2, >= 0.
    pub prior_weight_translation: f64,
    /// Prior weight toward the initial guess on yaw, per scan point, 1/rad^2, >= 0.
    pub prior_weight_rotation: f64,
    /// The cost reads each cell as the probability of its log-odds divided by this, > 0
    /// (1: Hector). The probability saturates after two or three hits, so a wall seen through
    /// range noise is a band of cells all near 1, and a scan can settle anywhere in it;
    /// above 1 the band keeps its hit counts and peaks where most returns fell.
    pub log_odds_temperature: f64,
}

impl Default for MatcherOptions {
    fn default() -> Self {
        MatcherOptions {
            iterations_coarse: 3,
            iterations_fine: 5,
            max_angle_step_rad: 0.2,
            max_translation_step_m: 0.5,
            prior_weight_translation: 1.0,
            prior_weight_rotation: 1.0,
            log_odds_temperature: 1.0,
        }
    }
}

impl MatcherOptions {
    /// Problems with the values, each naming its key under `key` (e.g. `mapping.slam.matcher`).
    pub fn problems(&self, key: &str) -> Vec<String> {
        let mut p = Vec::new();
        for (name, v) in [
            ("iterations_coarse", self.iterations_coarse),
            ("iterations_fine", self.iterations_fine),
        ] {
            if !(1..=50).contains(&v) {
                p.push(format!("{key}.{name} must be within 1..=50, got {v}"));
            }
        }
        let (nn, pos) = (super::non_negative, super::positive);
        let steps = [
            ("max_angle_step_rad", self.max_angle_step_rad),
            ("max_translation_step_m", self.max_translation_step_m),
        ];
        super::check_each(&mut p, key, &steps, pos, "a finite number > 0");
        let priors = [
            ("prior_weight_translation", self.prior_weight_translation),
            ("prior_weight_rotation", self.prior_weight_rotation),
        ];
        super::check_each(&mut p, key, &priors, nn, "a finite number >= 0");
        let temperature = [("log_odds_temperature", self.log_odds_temperature)];
        super::check_each(&mut p, key, &temperature, pos, "a finite number > 0");
        p
    }

    /// The factor on each cell's log-odds the cost reads.
    fn gain(&self) -> f32 {
        (1.0 / self.log_odds_temperature) as f32
    }
}

/// The outcome of matching one scan.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct MatchResult {
    /// The matched pose.
    pub pose: Pose2,
    /// `sum J^T J` of the data term at the final pose on the finest level (world units: m, rad).
    /// Small eigenvalues flag directions the scan does not constrain.
    pub hessian: Matrix3<f64>,
    /// Pose covariance estimate: the inverse of the (prior-regularised) Hessian scaled by the
    /// mean squared residual.
    pub covariance: Matrix3<f64>,
    /// Mean interpolated occupancy probability at the matched scan points, 0..1 (1: every point
    /// on a certain wall), of the map itself whatever `log_odds_temperature` is.
    pub score: f64,
}

fn to_vec(p: Pose2) -> Vector3<f64> {
    Vector3::new(p.x, p.y, p.yaw)
}

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = a.rem_euclid(t);
    if r > std::f64::consts::PI { r - t } else { r }
}

/// Data-term Hessian, gradient and residual statistics at `xi`.
fn linearise<G: LogOddsGrid>(
    grid: &G,
    points: &[Vector2<f64>],
    xi: Vector3<f64>,
    gain: f32,
) -> (Matrix3<f64>, Vector3<f64>, f64, f64) {
    let (s, c) = xi.z.sin_cos();
    let t = Vector2::new(xi.x, xi.y);
    let mut h = Matrix3::zeros();
    let mut b = Vector3::zeros();
    let mut sum_r2 = 0.0;
    let mut sum_m = 0.0;
    for p in points {
        let w = Vector2::new(c * p.x - s * p.y, s * p.x + c * p.y) + t;
        let m = grid.sample_scaled(w, gain);
        let r = 1.0 - m.value;
        let g = m.gradient;
        let dyaw = g.x * (-s * p.x - c * p.y) + g.y * (c * p.x - s * p.y);
        let j = Vector3::new(g.x, g.y, dyaw);
        h += j * j.transpose();
        b += j * r;
        sum_r2 += r * r;
        sum_m += m.value;
    }
    (h, b, sum_r2, sum_m)
}

/// Runs `iterations` Gauss-Newton steps on one grid from `guess`, pulled toward `prior`.
pub fn match_level<G: LogOddsGrid>(
    grid: &G,
    points: &[Vector2<f64>],
    guess: Pose2,
    prior: Pose2,
    iterations: u32,
    opts: &MatcherOptions,
) -> Pose2 {
    let n = points.len().max(1) as f64;
    let w = Matrix3::from_diagonal(&Vector3::new(
        opts.prior_weight_translation * n,
        opts.prior_weight_translation * n,
        opts.prior_weight_rotation * n,
    ));
    let gain = opts.gain();
    let xi0 = to_vec(prior);
    let mut xi = to_vec(guess);
    let prior_cost = |x: &Vector3<f64>| {
        let mut d = x - xi0;
        d.z = wrap(d.z);
        (d.transpose() * w * d)[(0, 0)]
    };
    let (mut h, mut b, r2, _) = linearise(grid, points, xi, gain);
    let mut cost = r2 + prior_cost(&xi);
    for _ in 0..iterations {
        let mut diff = xi0 - xi;
        diff.z = wrap(diff.z);
        let Some(mut d) = (h + w).try_inverse().map(|inv| inv * (b + w * diff)) else {
            break;
        };
        if !d.iter().all(|v| v.is_finite()) {
            break;
        }
        d.z = d.z.clamp(-opts.max_angle_step_rad, opts.max_angle_step_rad);
        let dt = (d.x * d.x + d.y * d.y).sqrt();
        if dt > opts.max_translation_step_m {
            let k = opts.max_translation_step_m / dt;
            d.x *= k;
            d.y *= k;
        }
        // Accept the step only if it lowers the cost, else halve it: the interpolated map is
        // piecewise linear with its ridge below 1, where a full Gauss-Newton step overshoots.
        let mut accepted = false;
        for _ in 0..4 {
            let cand = xi + d;
            let (h2, b2, r2, _) = linearise(grid, points, cand, gain);
            let c2 = r2 + prior_cost(&cand);
            if c2 < cost {
                (xi, h, b, cost) = (cand, h2, b2, c2);
                accepted = true;
                break;
            }
            d *= 0.5;
        }
        if !accepted {
            break;
        }
    }
    Pose2 {
        x: xi.x,
        y: xi.y,
        yaw: wrap(xi.z),
    }
}

/// Matches `points` (robot frame, metres) against the pyramid, coarse to fine, from `guess`.
pub fn match_scan<G: LogOddsGrid>(
    pyramid: &MapPyramid<G>,
    points: &[Vector2<f64>],
    guess: Pose2,
    opts: &MatcherOptions,
) -> MatchResult {
    let mut pose = guess;
    for (i, grid) in pyramid.levels().iter().enumerate().rev() {
        let it = if i == 0 {
            opts.iterations_fine
        } else {
            opts.iterations_coarse
        };
        pose = match_level(grid, points, pose, guess, it, opts);
    }
    let n = points.len().max(1) as f64;
    let gain = opts.gain();
    let (h, _, sum_r2, mut sum_m) = linearise(pyramid.finest(), points, to_vec(pose), gain);
    if gain != 1.0 {
        sum_m = linearise(pyramid.finest(), points, to_vec(pose), 1.0).3;
    }
    let w = Matrix3::from_diagonal(&Vector3::new(
        opts.prior_weight_translation * n,
        opts.prior_weight_translation * n,
        opts.prior_weight_rotation * n,
    ));
    let covariance = (h + w)
        .try_inverse()
        .map_or(Matrix3::from_diagonal_element(f64::INFINITY), |inv| {
            inv * (sum_r2 / n)
        });
    MatchResult {
        pose,
        hessian: h,
        covariance,
        score: sum_m / n,
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::mapping::grid::{OccupancyGrid, UpdateOptions, log_odds};

    /// Wall segments of a synthetic world.
    pub(crate) type Segments = Vec<(Vector2<f64>, Vector2<f64>)>;

    /// An 8 m x 6 m room with an off-centre pillar and a wall stub (no symmetry).
    pub(crate) fn room() -> Segments {
        let v = Vector2::new;
        let mut s = vec![
            (v(-4.0, -3.0), v(4.0, -3.0)),
            (v(4.0, -3.0), v(4.0, 3.0)),
            (v(4.0, 3.0), v(-4.0, 3.0)),
            (v(-4.0, 3.0), v(-4.0, -3.0)),
            (v(-4.0, 1.0), v(-2.5, 1.0)),
        ];
        let (a, b, c, d) = (v(1.5, 0.8), v(2.1, 0.8), v(2.1, 1.6), v(1.5, 1.6));
        s.extend([(a, b), (b, c), (c, d), (d, a)]);
        // Walls through cell centres of a 0.05 m grid centred on 0: a wall on a cell border
        // would be drawn half a cell to one side or the other depending on rounding.
        let shift = v(0.025, 0.025);
        s.into_iter().map(|(p, q)| (p + shift, q + shift)).collect()
    }

    /// Ray-casts `beams` beams over 360 degrees from `pose`; returns robot-frame end points.
    pub(crate) fn cast(world: &Segments, pose: Pose2, beams: usize, max: f64) -> Vec<Vector2<f64>> {
        let o = Vector2::new(pose.x, pose.y);
        let mut out = Vec::new();
        for k in 0..beams {
            let a = k as f64 / beams as f64 * std::f64::consts::TAU;
            let d = Vector2::new((pose.yaw + a).cos(), (pose.yaw + a).sin());
            let mut best = f64::INFINITY;
            for (p, q) in world {
                let e = q - p;
                let den = d.x * (-e.y) - d.y * (-e.x);
                if den.abs() < 1e-12 {
                    continue;
                }
                let w = p - o;
                let t = (w.x * (-e.y) - w.y * (-e.x)) / den;
                let u = (d.x * w.y - d.y * w.x) / den;
                if t > 0.0 && (0.0..=1.0).contains(&u) && t < best {
                    best = t;
                }
            }
            if best < max {
                out.push(Vector2::new(a.cos() * best, a.sin() * best));
            }
        }
        out
    }

    pub(crate) fn to_world(pose: Pose2, pts: &[Vector2<f64>]) -> Vec<Vector2<f64>> {
        let (s, c) = pose.yaw.sin_cos();
        pts.iter()
            .map(|p| Vector2::new(pose.x + c * p.x - s * p.y, pose.y + s * p.x + c * p.y))
            .collect()
    }

    /// Where the test maps of [`room`] are surveyed from.
    pub(crate) const ROOM_POSES: [Pose2; 4] = [
        Pose2 {
            x: 0.0,
            y: 0.0,
            yaw: 0.0,
        },
        Pose2 {
            x: -2.0,
            y: -1.5,
            yaw: 0.5,
        },
        Pose2 {
            x: 2.5,
            y: -1.0,
            yaw: -0.3,
        },
        Pose2 {
            x: 0.5,
            y: 2.0,
            yaw: 1.0,
        },
    ];

    /// A 3-level map of [`room`] at 0.05 m: 360-beam scans from `poses`, each inserted
    /// `repeats` times.
    pub(crate) fn room_map_from(poses: &[Pose2], repeats: usize) -> MapPyramid {
        let world = room();
        let mut pyr = MapPyramid::new(256, 0.05, Vector2::zeros(), 3, UpdateOptions::default());
        for &pose in poses {
            let pts = cast(&world, pose, 360, 20.0);
            for _ in 0..repeats {
                pyr.insert_scan(Vector2::new(pose.x, pose.y), &to_world(pose, &pts));
            }
        }
        pyr
    }

    fn room_map() -> MapPyramid {
        room_map_from(&ROOM_POSES, 3)
    }

    #[test]
    fn converges_from_known_offsets() {
        let pyr = room_map();
        let world = room();
        let truth = Pose2 {
            x: 0.7,
            y: -0.4,
            yaw: 0.25,
        };
        let scan = cast(&world, truth, 360, 20.0);
        for (dx, dy, dyaw) in [
            (0.15, -0.1, 0.08),
            (-0.25, 0.2, -0.1),
            (0.3, 0.0, 0.0),
            (0.0, 0.0, 0.15),
        ] {
            let guess = Pose2 {
                x: truth.x + dx,
                y: truth.y + dy,
                yaw: truth.yaw + dyaw,
            };
            let r = match_scan(&pyr, &scan, guess, &MatcherOptions::default());
            let et = ((r.pose.x - truth.x).powi(2) + (r.pose.y - truth.y).powi(2)).sqrt();
            let er = wrap(r.pose.yaw - truth.yaw).abs();
            assert!(et < 0.02 && er < 0.01, "offset ({dx}, {dy}, {dyaw}): {r:?}");
            assert!(r.score > 0.8, "{r:?}");
            assert!(r.covariance[(0, 0)] < 1e-3, "{r:?}");
        }
        // Zero iterations leave the guess alone.
        let same = match_level(
            pyr.finest(),
            &scan,
            truth,
            truth,
            0,
            &MatcherOptions::default(),
        );
        assert_eq!(same, truth);
    }

    #[test]
    fn angle_step_is_capped() {
        let pyr = room_map();
        let truth = Pose2 {
            x: 0.0,
            y: 0.0,
            yaw: 0.0,
        };
        let scan = cast(&room(), truth, 360, 20.0);
        let guess = Pose2 { yaw: 0.6, ..truth };
        let opts = MatcherOptions {
            prior_weight_rotation: 0.0,
            prior_weight_translation: 0.0,
            ..Default::default()
        };
        for grid in pyr.levels() {
            let one = match_level(grid, &scan, guess, guess, 1, &opts);
            assert!((one.yaw - guess.yaw).abs() <= 0.2 + 1e-12, "{one:?}");
        }
        let capped = MatcherOptions {
            max_angle_step_rad: 0.05,
            ..opts
        };
        let r = match_level(&pyr.levels()[2], &scan, guess, guess, 3, &capped);
        assert!((r.yaw - guess.yaw).abs() <= 0.15 + 1e-12, "{r:?}");
    }

    #[test]
    fn a_temperature_lets_the_scan_find_the_peak_of_a_saturated_band() {
        // A wall seen through range noise: five columns hit 1, 3, 10, 3 and 1 times (Hector's
        // 0.9 per hit), free in front, unknown behind. The scan's wall lands on the 3-hit
        // column; the true wall is the 10-hit column, 0.05 m further.
        let opts = UpdateOptions::default();
        let mut grid = OccupancyGrid::new(80, 80, 0.05, Vector2::zeros(), opts);
        let hit = log_odds(opts.update_factor_occupied);
        for iy in 0..80 {
            for ix in 0..38 {
                grid.set_log_odds(ix, iy, 10.0 * log_odds(opts.update_factor_free));
            }
            for (ix, hits) in (38..).zip([1.0, 3.0, 10.0, 3.0, 1.0]) {
                grid.set_log_odds(ix, iy, hits * hit);
            }
        }
        let points: Vec<_> = (-30..=30)
            .map(|k| Vector2::new(1.0, k as f64 * 0.05))
            .collect();
        let guess = Pose2 {
            x: 39.5 * 0.05 - 1.0,
            y: 2.0,
            yaw: 0.0,
        };
        let peak = 40.5 * 0.05 - 1.0;
        let matched = |t: f64| {
            let o = MatcherOptions {
                log_odds_temperature: t,
                ..MatcherOptions::default()
            };
            match_level(&grid, &points, guess, guess, 5, &o)
        };
        // Hector's reading: the band is all but 1, its gradient vanishes under the prior.
        let hector = matched(1.0);
        assert!((hector.x - guess.x).abs() < 0.005, "{hector:?}");
        let tempered = matched(3.0);
        assert!(
            (tempered.x - peak).abs() < 0.015,
            "{tempered:?}, peak at x {peak}"
        );
        assert!(tempered.yaw.abs() < 1e-3 && (tempered.y - 2.0).abs() < 1e-3);
    }

    #[test]
    fn featureless_corridor_does_not_run_away() {
        let v = Vector2::new;
        let corridor: Segments = vec![
            (v(-40.0, -1.0), v(40.0, -1.0)),
            (v(-40.0, 1.0), v(40.0, 1.0)),
        ];
        let mut pyr = MapPyramid::new(512, 0.05, Vector2::zeros(), 3, UpdateOptions::default());
        for x in [-3.0, 0.0, 3.0] {
            let pose = Pose2 {
                x,
                y: 0.0,
                yaw: 0.0,
            };
            let pts = cast(&corridor, pose, 360, 8.0);
            for _ in 0..3 {
                pyr.insert_scan(v(pose.x, pose.y), &to_world(pose, &pts));
            }
        }
        let truth = Pose2 {
            x: 0.4,
            y: 0.1,
            yaw: 0.02,
        };
        let scan = cast(&corridor, truth, 360, 8.0);
        let guess = Pose2 {
            x: 0.0,
            y: 0.25,
            yaw: -0.03,
        };
        let r = match_scan(&pyr, &scan, guess, &MatcherOptions::default());
        // Across the corridor and in yaw the scan is informative; along it, stay near the guess.
        assert!((r.pose.y - truth.y).abs() < 0.03, "{r:?}");
        assert!(wrap(r.pose.yaw - truth.yaw).abs() < 0.01, "{r:?}");
        assert!((r.pose.x - guess.x).abs() < 0.2, "{r:?}");
        // The Hessian says so: x is (nearly) unconstrained compared with y.
        assert!(r.hessian[(0, 0)] < 0.05 * r.hessian[(1, 1)], "{r:?}");
    }
}
