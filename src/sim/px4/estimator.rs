//! EKF2's stand-in: the estimate PX4 reports and flies on (the truth with a heading and GPS
//! error, or without GPS dead reckoning corrected by ODOMETRY), its validity and its origin.

use super::Px4;
use crate::frames::{Geodetic, attitude_flu_to_frd, ned_to_enu, wrap_pi, yaw_enu_to_ned};
use crate::sim::estimator::{EvFusion, EvStats, HorizontalEstimator};
use crate::sim::vehicle::{ControlTarget, Vehicle};
use crate::time::Timestamp;
use mavlink::dialects::common::*;
use nalgebra::{Vector2, Vector3};

/// Snapshot of the vehicle as the estimator would see it.
#[derive(Copy, Clone, Debug, Default)]
pub(super) struct Estimate {
    pub(super) pos: Vector3<f64>,
    pub(super) vel: Vector3<f64>,
    pub(super) roll: f64,
    pub(super) pitch: f64,
    pub(super) yaw: f64,
    /// Body rates FRD, rad/s.
    pub(super) rates: Vector3<f64>,
    pub(super) on_ground: bool,
}

impl Px4 {
    /// Whether the local position estimate is valid: with GPS, once aligned; without, while
    /// external vision was fused within EKF2_NOAID_TOUT.
    pub fn local_position_valid(&self) -> bool {
        match &self.hekf {
            None => self.aligned,
            Some(e) => {
                self.aligned
                    && e.valid(self.now.as_secs_f64(), self.p.EKF2_NOAID_TOUT as f64 * 1e-6)
            }
        }
    }

    /// GPS off: the vision fusion counters.
    pub fn vision_stats(&self) -> Option<EvStats> {
        self.hekf.as_ref().map(|e| e.stats())
    }

    pub(super) fn gps(&self) -> bool {
        self.p.EKF2_GPS_CTRL & 1 != 0
    }

    /// Whether EKF2 has a global position: with GPS fused, or without GPS once a companion
    /// set the origin (vision alone gives a local position only).
    pub fn global_position_valid(&self) -> bool {
        self.aligned
            && (self.gps() || (self.external_origin.is_some() && self.local_position_valid()))
    }

    /// Where the local frame's origin is on Earth: the configured one, or the one a companion
    /// set without GPS.
    pub(super) fn origin(&self) -> Geodetic {
        self.external_origin.unwrap_or(Geodetic {
            lat_deg: self.sim.origin_lat_deg,
            lon_deg: self.sim.origin_lon_deg,
            alt_m: self.sim.origin_alt_m,
        })
    }

    /// SET_GPS_GLOBAL_ORIGIN: the origin a companion gives EKF2 without GPS.
    pub(super) fn set_gps_global_origin(&mut self, g: &SET_GPS_GLOBAL_ORIGIN_DATA) {
        // EKF2 takes a companion's origin only while no GNSS sets its own.
        if (g.target_system == 0 || g.target_system == self.sysid) && !self.gps() {
            self.external_origin = Some(Geodetic {
                lat_deg: g.latitude as f64 * 1e-7,
                lon_deg: g.longitude as f64 * 1e-7,
                alt_m: g.altitude as f64 * 1e-3,
            });
        }
    }

    /// External vision (EKF2 with EKF2_EV_CTRL bit 0): ODOMETRY's horizontal position, in
    /// MAV_FRAME_LOCAL_NED, fused when GPS is off. Position variance from the message
    /// (EKF2_EV_NOISE_MD 0) floored by EKF2_EVP_NOISE², or the parameter alone.
    pub(super) fn handle_odometry(&mut self, now: Timestamp, o: &ODOMETRY_DATA) {
        if self.p.EKF2_EV_CTRL & 1 == 0
            || o.frame_id != MavFrame::MAV_FRAME_LOCAL_NED
            || (o.quality as i32) < self.p.EKF2_EV_QMIN
            || !(o.x.is_finite() && o.y.is_finite())
        {
            return;
        }
        let floor = (self.p.EKF2_EVP_NOISE as f64).powi(2);
        let msg_var = (o.pose_covariance[0] as f64).max(o.pose_covariance[6] as f64);
        let var = if self.p.EKF2_EV_NOISE_MD == 0 && msg_var.is_finite() {
            msg_var.max(floor)
        } else {
            floor
        };
        // When the pose was: the companion's stamp on PX4's clock once TIMESYNC converged,
        // the arrival time before, less EKF2_EV_DELAY. EKF2 fuses it at that time on its
        // delayed horizon; the stand-in's estimate is at `now`, so the pose is moved on by the
        // estimated velocity. A pose from outside EKF2's buffer (half a second) is dropped.
        let now_us = now.as_micros();
        let at_us = self.timesync.sync_stamp(o.time_usec, now_us) as f64
            - self.p.EKF2_EV_DELAY as f64 * 1000.0;
        let age_s = (now_us as f64 - at_us) * 1e-6;
        if !(-0.05..=0.5).contains(&age_s) {
            return;
        }
        let z =
            ned_to_enu(Vector3::new(o.x as f64, o.y as f64, 0.0)).xy() + self.est.vel.xy() * age_s;
        let gate = self.p.EKF2_EVP_GATE as f64;
        let Some(e) = &mut self.hekf else {
            return;
        };
        let r = e.fuse_position(now.as_secs_f64(), z, var, gate, o.reset_counter);
        if r != EvFusion::Rejected {
            self.est.pos.x = e.position().x;
            self.est.pos.y = e.position().y;
        }
    }

    /// Moves a target from the estimate's frame to the truth's: positions by the position
    /// error, velocities by the velocity error (horizontal only; the altitude is the truth),
    /// the heading by the heading error. PX4's controllers fly on the estimate: a yaw setpoint
    /// equal to the estimated heading holds the vehicle's heading, whatever the truth.
    pub(super) fn to_truth(&self, t: ControlTarget) -> ControlTarget {
        let gps_error = self.gps_err.is_some();
        if self.hekf.is_none() && !gps_error && self.heading_offset == 0.0 {
            return t;
        }
        let dp = self.est.pos.xy() - self.truth_xy.0;
        let dv = self.est.vel.xy() - self.truth_xy.1;
        let shift = |v: Vector3<f64>, d: Vector2<f64>| Vector3::new(v.x - d.x, v.y - d.y, v.z);
        let offset = self.heading_offset;
        let turn = |yaw: Option<f64>| {
            if offset == 0.0 {
                yaw
            } else {
                yaw.map(|y| wrap_pi(y - offset))
            }
        };
        match t {
            ControlTarget::Idle => t,
            ControlTarget::Position { position, yaw } => ControlTarget::Position {
                position: shift(position, dp),
                yaw: turn(yaw),
            },
            ControlTarget::Velocity { velocity, yaw } => ControlTarget::Velocity {
                velocity: shift(velocity, dv),
                yaw: turn(yaw),
            },
            ControlTarget::PositionVelocity {
                position,
                velocity,
                yaw,
            } => ControlTarget::PositionVelocity {
                position: shift(position, dp),
                velocity: shift(velocity, dv),
                yaw: turn(yaw),
            },
        }
    }

    pub(super) fn observe(&mut self, now: Timestamp, v: &Vehicle) {
        let (r, p) = attitude_flu_to_frd(v.roll, v.pitch);
        let y = yaw_enu_to_ned(v.yaw);
        if let Some((t, r0, p0, y0)) = self.prev_att {
            let dt = now.secs_since(t);
            if dt > 1e-6 {
                self.est.rates = Vector3::new(
                    wrap_pi(r - r0) / dt,
                    wrap_pi(p - p0) / dt,
                    wrap_pi(y - y0) / dt,
                );
                self.prev_att = Some((now, r, p, y));
            }
        } else {
            self.prev_att = Some((now, r, p, y));
        }
        self.est.pos = v.position;
        self.est.vel = v.velocity;
        self.truth_xy = (v.position.xy(), v.velocity.xy());
        if !self.gps() {
            let true_accel = match self.prev_vel {
                Some((t, v0)) if now > t => (v.velocity.xy() - v0) / now.secs_since(t),
                _ => Vector2::zeros(),
            };
            let dt = self
                .prev_vel
                .map_or(0.0, |(t, _)| now.secs_since(t).max(0.0));
            self.prev_vel = Some((now, v.velocity.xy()));
            let cfg = self.sim.dead_reckoning.clone();
            let e = self
                .hekf
                .get_or_insert_with(|| HorizontalEstimator::new(cfg, v.position.xy()));
            e.predict(dt, true_accel);
            if v.on_ground && self.ld.landed {
                e.fuse_zero_velocity();
            }
            self.est.pos.x = e.position().x;
            self.est.pos.y = e.position().y;
            self.est.vel.x = e.velocity().x;
            self.est.vel.y = e.velocity().y;
        } else if let Some((dp, dv)) = self.gps_error(now) {
            self.est.pos.x += dp.x;
            self.est.pos.y += dp.y;
            self.est.vel.x += dv.x;
            self.est.vel.y += dv.y;
        }
        self.est.roll = v.roll;
        self.est.pitch = v.pitch;
        self.heading_offset = self.yaw_error(now, v.on_ground);
        self.est.yaw = wrap_pi(v.yaw + self.heading_offset);
        self.est.on_ground = v.on_ground;
        self.have_vehicle = true;
        if v.crashed && !self.crashed {
            self.crash(now, "hard touchdown");
        }
    }

    /// The estimator's GPS position and velocity error now, None when it is off (see
    /// [`Px4Sim::gps_velocity_error_mps`](super::Px4Sim::gps_velocity_error_mps)).
    fn gps_error(&mut self, now: Timestamp) -> Option<(Vector2<f64>, Vector2<f64>)> {
        let sigma = self.sim.gps_velocity_error_mps;
        if sigma.is_nan() || sigma <= 0.0 {
            return None;
        }
        let mut normal = || standard_normal(&mut self.gps_rng);
        let (p, u) = match self.gps_err {
            // Start in the stationary state of the velocity error, with no position error yet
            // (the EKF has just aligned on the ground).
            None => (
                Vector2::zeros(),
                Vector2::new(sigma * normal(), sigma * normal()),
            ),
            Some((p, u, t)) => {
                let dt = now.secs_since(t).max(0.0);
                let a = (-dt / self.sim.gps_velocity_error_tau_s.max(1e-3)).exp();
                let k = sigma * (1.0 - a * a).sqrt();
                let u2 = Vector2::new(a * u.x + k * normal(), a * u.y + k * normal());
                let b = (-dt / self.sim.gps_position_error_tau_s.max(1e-3)).exp();
                (b * p + u2 * dt, u2)
            }
        };
        self.gps_err = Some((p, u, now));
        Some((p, u))
    }

    /// The estimator's heading error now (see
    /// [`Px4Sim::yaw_error_sigma_rad`](super::Px4Sim::yaw_error_sigma_rad)).
    fn yaw_error(&mut self, now: Timestamp, on_ground: bool) -> f64 {
        let sigma = self.sim.yaw_error_sigma_rad;
        if sigma.is_nan() || sigma <= 0.0 {
            return self.sim.yaw_error_bias_rad;
        }
        if self.sim.yaw_error_in_flight_only && on_ground {
            self.yaw_err = Some((0.0, now));
            self.yaw_err_smooth = 0.0;
            return self.sim.yaw_error_bias_rad;
        }
        let dt = self
            .yaw_err
            .map_or(0.0, |(_, t)| now.secs_since(t).max(0.0));
        let mut normal = || standard_normal(&mut self.yaw_rng);
        let e = match self.yaw_err {
            None => sigma * normal(),
            Some((e, t)) => {
                let a = (-now.secs_since(t).max(0.0) / self.sim.yaw_error_tau_s.max(1e-3)).exp();
                a * e + sigma * (1.0 - a * a).sqrt() * normal()
            }
        };
        self.yaw_err = Some((e, now));
        let tau = self.sim.yaw_error_smooth_s;
        if tau > 0.0 {
            self.yaw_err_smooth += (1.0 - (-dt / tau).exp()) * (e - self.yaw_err_smooth);
            return self.yaw_err_smooth + self.sim.yaw_error_bias_rad;
        }
        e + self.sim.yaw_error_bias_rad
    }
}

/// One standard normal draw (Box-Muller from two uniforms in (0, 1]) for the estimator errors.
fn standard_normal(rng: &mut rand_chacha::ChaCha8Rng) -> f64 {
    use rand::Rng;
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use crate::sim::px4::{Px4, Px4Params, Px4Sim};
    use crate::time::Timestamp;
    use nalgebra::Vector2;

    #[test]
    fn gps_error_is_off_by_default_and_wanders_as_documented() {
        let mut px4 = Px4::new(Px4Params::default());
        assert!(px4.gps_error(Timestamp::ZERO).is_none());
        let mut px4 = Px4::with_sim(
            Px4Params::default(),
            Px4Sim {
                gps_velocity_error_mps: 0.05,
                ..Px4Sim::default()
            },
        );
        // 20 000 simulated seconds at 20 Hz: the position's spread and a 0.18 s step's.
        let dt = 0.05;
        let (mut sum2, mut step2, mut n, mut steps) = (0.0, 0.0, 0usize, 0usize);
        let mut prev: Option<Vector2<f64>> = None;
        for k in 0..400_000u64 {
            let now = Timestamp::from_secs_f64(k as f64 * dt);
            let (p, u) = px4.gps_error(now).unwrap();
            assert!(p.iter().chain(u.iter()).all(|x| x.is_finite()));
            if k > 2_000 {
                sum2 += p.x * p.x + p.y * p.y;
                n += 2;
                if k % 4 == 0 {
                    // Every 0.2 s (the nearest to a revolution on this grid).
                    if let Some(q) = prev {
                        step2 += (p - q).norm_squared();
                        steps += 2;
                    }
                    prev = Some(p);
                }
            }
        }
        let sigma = (sum2 / n as f64).sqrt();
        let step = (step2 / steps as f64).sqrt();
        // sigma_u * sqrt(tau_u * tau_p^2 / (tau_u + tau_p)) = 0.54 m; a step ~ 0.05 * 0.2 m.
        assert!((0.35..0.75).contains(&sigma), "position sigma {sigma}");
        assert!((0.005..0.015).contains(&step), "0.2 s step sigma {step}");
    }
}
