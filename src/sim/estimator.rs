//! The PX4 stand-in's horizontal position estimate without GPS: inertial dead reckoning with a
//! seeded accelerometer error, corrected by external vision (relax's ODOMETRY) the way EKF2 fuses
//! it with `EKF2_EV_CTRL` bit 0. Pure and deterministic.
//!
//! Per horizontal axis (ENU east, north) a three-state Kalman filter: position, velocity and
//! accelerometer bias. The "measured" acceleration is the true one plus a bias and white noise:
//!
//! - the bias is drawn per axis at boot from N(0, `accel_bias_sigma_m_s2`²) and then walks by
//!   `accel_bias_walk_m_s2_per_sqrt_s`·√dt per step. The default 0.05 m/s² is what a 0.3 degree
//!   tilt error leaves of gravity in the horizontal (a MEMS IMU after calibration, before the
//!   estimator has learnt its bias): dead reckoning alone is then off by ½·b·t², about 0.6 m
//!   after 5 s and 2.5 m after 10 s, which is why PX4 stops trusting it after EKF2_NOAID_TOUT;
//! - the white noise has `accel_noise_m_s2_per_sqrt_hz` spectral density (0.01: a consumer IMU's
//!   noise with vibration).
//!
//! A vision position is fused with its own variance floored at EKF2_EVP_NOISE², after an
//! innovation gate (EKF2_EVP_GATE standard deviations); a changed `reset_counter`, or rejections
//! for longer than [`EV_RESET_TIMEOUT_S`], reset the position to the measurement. The estimate is
//! valid while the last fusion is younger than EKF2_NOAID_TOUT. On the ground the filter fuses a
//! zero velocity (EKF2's stationary constraint), so it does not drift at rest.

use nalgebra::{Matrix3, Vector2, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// The accelerometer error behind the dead reckoning (see the module doc).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeadReckoning {
    /// Standard deviation of the per-axis accelerometer bias at boot, m/s² (>= 0).
    pub accel_bias_sigma_m_s2: f64,
    /// Random walk of that bias, m/s² per √s (>= 0).
    pub accel_bias_walk_m_s2_per_sqrt_s: f64,
    /// White accelerometer noise, m/s² per √Hz (>= 0).
    pub accel_noise_m_s2_per_sqrt_hz: f64,
    /// Seed of the errors' random numbers.
    pub seed: u64,
}

impl Default for DeadReckoning {
    fn default() -> Self {
        DeadReckoning {
            accel_bias_sigma_m_s2: 0.05,
            accel_bias_walk_m_s2_per_sqrt_s: 0.002,
            accel_noise_m_s2_per_sqrt_hz: 0.01,
            seed: 1,
        }
    }
}

/// Rejected vision for this long resets the position to it (EKF2's `reset_timeout_max`), s.
pub const EV_RESET_TIMEOUT_S: f64 = 7.0;
/// Zero-velocity measurement noise on the ground, m/s.
const ZERO_VEL_NOISE_M_S: f64 = 0.05;

/// What became of one vision position.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum EvFusion {
    /// Fused.
    Fused,
    /// Refused by the innovation gate.
    Rejected,
    /// The position was reset to it (new reset counter, or rejected for too long).
    Reset,
}

/// Counters of the vision fusion.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct EvStats {
    /// Positions fused.
    pub fused: u64,
    /// Positions refused by the gate.
    pub rejected: u64,
    /// Position resets.
    pub resets: u64,
}

/// The horizontal estimator. See the module doc.
#[derive(Clone, Debug)]
pub struct HorizontalEstimator {
    cfg: DeadReckoning,
    /// Per axis: position, velocity, accelerometer bias.
    x: [Vector3<f64>; 2],
    cov: [Matrix3<f64>; 2],
    true_bias: Vector2<f64>,
    rng: ChaCha8Rng,
    last_fused_s: Option<f64>,
    rejected_since_s: Option<f64>,
    reset_counter: Option<u8>,
    stats: EvStats,
}

impl HorizontalEstimator {
    /// An estimator aligned at `position` (ENU metres) at rest, with the error drawn from
    /// `cfg.seed`.
    pub fn new(cfg: DeadReckoning, position: Vector2<f64>) -> Self {
        let mut rng: ChaCha8Rng = rand::SeedableRng::seed_from_u64(cfg.seed);
        let sigma = cfg.accel_bias_sigma_m_s2.max(0.0);
        let true_bias = Vector2::new(sigma * normal(&mut rng), sigma * normal(&mut rng));
        let p0 = Matrix3::from_diagonal(&Vector3::new(1e-4, 1e-4, sigma.max(1e-3).powi(2)));
        HorizontalEstimator {
            x: [
                Vector3::new(position.x, 0.0, 0.0),
                Vector3::new(position.y, 0.0, 0.0),
            ],
            cov: [p0, p0],
            true_bias,
            rng,
            cfg,
            last_fused_s: None,
            rejected_since_s: None,
            reset_counter: None,
            stats: EvStats::default(),
        }
    }

    /// The estimated position, ENU metres.
    pub fn position(&self) -> Vector2<f64> {
        Vector2::new(self.x[0][0], self.x[1][0])
    }

    /// The estimated velocity, ENU m/s.
    pub fn velocity(&self) -> Vector2<f64> {
        Vector2::new(self.x[0][1], self.x[1][1])
    }

    /// The estimated position's standard deviation (the larger axis), metres.
    pub fn position_sigma(&self) -> f64 {
        self.cov[0][(0, 0)].max(self.cov[1][(0, 0)]).max(0.0).sqrt()
    }

    /// The vision fusion counters.
    pub fn stats(&self) -> EvStats {
        self.stats
    }

    /// Whether a vision position was fused (or reset to) within `timeout_s` of `now_s`.
    pub fn valid(&self, now_s: f64, timeout_s: f64) -> bool {
        self.last_fused_s.is_some_and(|t| now_s - t < timeout_s)
    }

    /// Dead reckoning over `dt` seconds in which the true horizontal acceleration was
    /// `true_accel` (ENU m/s²): the IMU measures it with the bias and noise.
    pub fn predict(&mut self, dt: f64, true_accel: Vector2<f64>) {
        if dt.is_nan() || dt <= 0.0 || !dt.is_finite() {
            return;
        }
        let walk = self.cfg.accel_bias_walk_m_s2_per_sqrt_s.max(0.0);
        let noise = self.cfg.accel_noise_m_s2_per_sqrt_hz.max(0.0);
        let f = Matrix3::new(1.0, dt, 0.0, 0.0, 1.0, -dt, 0.0, 0.0, 1.0);
        let q = Matrix3::from_diagonal(&Vector3::new(
            0.0,
            noise * noise * dt + 1e-8,
            walk * walk * dt + 1e-10,
        ));
        for i in 0..2 {
            self.true_bias[i] += walk * dt.sqrt() * normal(&mut self.rng);
            let measured =
                true_accel[i] + self.true_bias[i] + noise / dt.sqrt() * normal(&mut self.rng);
            let x = &mut self.x[i];
            x[1] += (measured - x[2]) * dt;
            x[0] += x[1] * dt;
            self.cov[i] = f * self.cov[i] * f.transpose() + q;
        }
    }

    /// The stationary constraint: the vehicle is at rest on the ground.
    pub fn fuse_zero_velocity(&mut self) {
        let r = ZERO_VEL_NOISE_M_S * ZERO_VEL_NOISE_M_S;
        for i in 0..2 {
            let y = -self.x[i][1];
            self.update(i, 1, y, r);
        }
    }

    /// One vision position (ENU metres) with variance `var_m2` (already floored by the caller),
    /// its reset counter, at `now_s`; `gate` in standard deviations.
    pub fn fuse_position(
        &mut self,
        now_s: f64,
        z: Vector2<f64>,
        var_m2: f64,
        gate: f64,
        reset_counter: u8,
    ) -> EvFusion {
        let counter_changed = self.reset_counter.is_some_and(|c| c != reset_counter);
        self.reset_counter = Some(reset_counter);
        let innov = z - self.position();
        let s = Vector2::new(self.cov[0][(0, 0)] + var_m2, self.cov[1][(0, 0)] + var_m2);
        let ratio = (innov.x * innov.x / s.x).max(innov.y * innov.y / s.y) / (gate * gate);
        let stale = self
            .rejected_since_s
            .is_some_and(|t| now_s - t > EV_RESET_TIMEOUT_S);
        let first = self.last_fused_s.is_none();
        if counter_changed || stale || first {
            for i in 0..2 {
                self.x[i][0] = z[i];
                let c = &mut self.cov[i];
                c[(0, 0)] = var_m2;
                c[(0, 1)] = 0.0;
                c[(1, 0)] = 0.0;
                c[(0, 2)] = 0.0;
                c[(2, 0)] = 0.0;
            }
            self.last_fused_s = Some(now_s);
            self.rejected_since_s = None;
            self.stats.resets += 1;
            return EvFusion::Reset;
        }
        if ratio.is_nan() || ratio > 1.0 {
            self.rejected_since_s.get_or_insert(now_s);
            self.stats.rejected += 1;
            return EvFusion::Rejected;
        }
        for i in 0..2 {
            self.update(i, 0, innov[i], var_m2);
        }
        self.last_fused_s = Some(now_s);
        self.rejected_since_s = None;
        self.stats.fused += 1;
        EvFusion::Fused
    }

    /// Scalar Kalman update of axis `i` with state `k` measured directly (innovation `y`).
    fn update(&mut self, i: usize, k: usize, y: f64, r: f64) {
        let p = self.cov[i];
        let s = p[(k, k)] + r;
        if s.is_nan() || s <= 0.0 {
            return;
        }
        let gain = p.column(k) / s;
        self.x[i] += gain * y;
        let kh = Matrix3::from_fn(|a, b| if b == k { gain[a] } else { 0.0 });
        self.cov[i] = (Matrix3::identity() - kh) * p;
        // Keep it symmetric.
        self.cov[i] = 0.5 * (self.cov[i] + self.cov[i].transpose());
    }
}

/// A standard normal sample (Box-Muller from two uniforms in (0, 1]).
fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.004;

    #[test]
    fn dead_reckoning_alone_drifts_quadratically() {
        let mut e = HorizontalEstimator::new(DeadReckoning::default(), Vector2::zeros());
        let b = e.true_bias;
        for _ in 0..(10.0 / DT) as usize {
            e.predict(DT, Vector2::zeros());
        }
        // ½·b·t² at 10 s (the noise adds centimetres).
        let expect = 0.5 * b * 100.0;
        assert!(
            (e.position() - expect).norm() < 0.1 + 0.2 * expect.norm(),
            "{:?} {expect:?}",
            e.position()
        );
        assert!(
            e.position().norm() > 0.5,
            "the default drift is visible: {:?}",
            e.position()
        );
        assert!(!e.valid(10.0, 5.0));
    }

    #[test]
    fn vision_bounds_the_error_gates_outliers_and_resets() {
        let mut e = HorizontalEstimator::new(DeadReckoning::default(), Vector2::zeros());
        let mut worst: f64 = 0.0;
        let mut t = 0.0;
        let truth = |t: f64| Vector2::new(t.sin() * 3.0, t * 0.5);
        let acc = |t: f64| Vector2::new(-3.0 * t.sin(), 0.0);
        e.x[0][1] = 3.0;
        e.x[1][1] = 0.5;
        for k in 0..(60.0 / DT) as usize {
            t += DT;
            e.predict(DT, acc(t));
            if k % 8 == 0 {
                assert_ne!(
                    e.fuse_position(t, truth(t), 0.05 * 0.05, 5.0, 0),
                    EvFusion::Rejected
                );
            }
            if t > 5.0 {
                worst = worst.max((e.position() - truth(t)).norm());
            }
        }
        assert!(worst < 0.1, "{worst}");
        assert!((e.velocity() - Vector2::new(3.0 * t.cos(), 0.5)).norm() < 0.2);
        assert!(e.valid(t, 5.0));
        // A 10 m outlier is refused; a new reset counter is taken as it is.
        let far = truth(t) + Vector2::new(10.0, 0.0);
        assert_eq!(e.fuse_position(t, far, 0.01, 5.0, 0), EvFusion::Rejected);
        assert_eq!(e.fuse_position(t, far, 0.01, 5.0, 1), EvFusion::Reset);
        assert!((e.position() - far).norm() < 1e-9);
        let s = e.stats();
        assert_eq!((s.rejected, s.resets), (1, 2));
    }
}
