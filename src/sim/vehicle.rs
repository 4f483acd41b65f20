//! Multicopter dynamics behind a PX4-like position controller.
//!
//! The model is a point mass with a first-order thrust lag and linear drag, driven by a cascade
//! shaped like PX4's `mc_pos_control`: P on position gives a velocity setpoint (clamped to
//! `MPC_XY_VEL_MAX`-like limits), P on velocity gives an acceleration setpoint (clamped to the
//! acceleration and tilt limits). Roll and pitch follow the achieved horizontal acceleration
//! (tilt = atan(a/g)), so tilt shows up in the attitude the PX4 stand-in reports. Everything is
//! in the internal ENU map frame and FLU body frame of [`crate::frames`]. Deterministic: the same
//! inputs give the same trajectory; step sizes of 1-10 ms are intended.

use crate::frames::wrap_pi;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Standard gravity, m/s².
pub const GRAVITY: f64 = 9.80665;

/// Vehicle and controller parameters. PX4 names in brackets are the parameters they stand for.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VehicleParams {
    /// Collision radius of the airframe, metres (0.05-2).
    pub radius_m: f64,
    /// Horizontal speed limit, m/s (0.1-20) [`MPC_XY_VEL_MAX`, PX4 default 12; 5 here as for a
    /// small indoor quad, equal to PX4's `MPC_XY_CRUISE` default].
    pub max_speed_xy: f64,
    /// Climb speed limit, m/s (0.1-10) (PX4 `MPC_Z_VEL_MAX_UP`).
    pub max_speed_up: f64,
    /// Descent speed limit, m/s (0.1-10) (PX4 `MPC_Z_VEL_MAX_DN`).
    pub max_speed_down: f64,
    /// Horizontal acceleration limit, m/s² (0.5-15) (PX4 `MPC_ACC_HOR_MAX`).
    pub max_accel_xy: f64,
    /// Vertical acceleration limit, m/s² (0.5-15) (PX4 `MPC_ACC_UP_MAX`/`MPC_ACC_DOWN_MAX`).
    pub max_accel_z: f64,
    /// Tilt limit, degrees (5-60) (PX4 `MPC_TILTMAX_AIR`).
    pub max_tilt_deg: f64,
    /// Horizontal position gain, 1/s (0-5) (PX4 `MPC_XY_P`).
    pub pos_gain_xy: f64,
    /// Vertical position gain, 1/s (0-5) (PX4 `MPC_Z_P`).
    pub pos_gain_z: f64,
    /// Horizontal velocity gain, 1/s (0-10) (PX4 `MPC_XY_VEL_P_ACC`).
    pub vel_gain_xy: f64,
    /// Vertical velocity gain, 1/s (0-20) (PX4 `MPC_Z_VEL_P_ACC`).
    pub vel_gain_z: f64,
    /// Heading gain, 1/s (0-10) (PX4 `MC_YAW_P`).
    pub yaw_gain: f64,
    /// Yaw rate limit, degrees/s (1-360) (PX4 `MPC_YAWRAUTO_MAX`).
    pub max_yaw_rate_deg: f64,
    /// Linear drag coefficient, 1/s (0-2): drag acceleration = -drag · velocity. The controller
    /// feeds it forward, as PX4's velocity integrator would learn it.
    pub drag: f64,
    /// Time constant of the thrust/attitude response, seconds (0.001-1).
    pub thrust_tau_s: f64,
    /// Touchdown speed above which the airframe counts as crashed, m/s (0.5-20).
    pub crash_speed: f64,
}

impl Default for VehicleParams {
    fn default() -> Self {
        VehicleParams {
            radius_m: 0.25,
            max_speed_xy: 5.0,
            max_speed_up: 3.0,
            max_speed_down: 1.5,
            max_accel_xy: 3.0,
            max_accel_z: 4.0,
            max_tilt_deg: 35.0,
            pos_gain_xy: 0.95,
            pos_gain_z: 1.0,
            vel_gain_xy: 1.8,
            vel_gain_z: 4.0,
            yaw_gain: 2.8,
            max_yaw_rate_deg: 60.0,
            drag: 0.15,
            thrust_tau_s: 0.08,
            crash_speed: 3.0,
        }
    }
}

/// What the position controller is asked to do, in the ENU map frame.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum ControlTarget {
    /// No setpoint: motors off when disarmed, spinning at idle when armed (stays on the ground; in
    /// the air it means no thrust control and the vehicle falls).
    Idle,
    /// Hold a position.
    Position {
        /// ENU metres.
        position: Vector3<f64>,
        /// Heading, radians CCW from east; `None` keeps the current heading.
        yaw: Option<f64>,
    },
    /// Fly a velocity.
    Velocity {
        /// ENU m/s.
        velocity: Vector3<f64>,
        /// Heading, radians CCW from east; `None` keeps the current heading.
        yaw: Option<f64>,
    },
    /// Position with velocity feed-forward, per axis: a NaN position component leaves that axis
    /// to the velocity alone, a NaN velocity component means no feed-forward on it (both NaN:
    /// hold the axis where it is). This is how PX4's trajectory setpoint mixes axes.
    PositionVelocity {
        /// ENU metres, NaN components ignored.
        position: Vector3<f64>,
        /// ENU m/s, NaN components ignored.
        velocity: Vector3<f64>,
        /// Heading, radians CCW from east; `None` keeps the current heading.
        yaw: Option<f64>,
    },
}

impl ControlTarget {
    /// The commanded vertical velocity (ENU, m/s) if the target is an explicit velocity on z.
    pub fn commanded_vz(&self) -> Option<f64> {
        match self {
            ControlTarget::Velocity { velocity, .. } => Some(velocity.z),
            ControlTarget::PositionVelocity { velocity, .. } if velocity.z.is_finite() => {
                Some(velocity.z)
            }
            _ => None,
        }
    }
}

/// The simulated multicopter, in the ENU map frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Vehicle {
    /// Parameters.
    pub params: VehicleParams,
    /// ENU metres; z = 0 is the ground.
    pub position: Vector3<f64>,
    /// ENU m/s.
    pub velocity: Vector3<f64>,
    /// ENU m/s² (achieved, without gravity).
    pub acceleration: Vector3<f64>,
    /// Roll about body x (FLU), radians; negative when accelerating to the left.
    pub roll: f64,
    /// Pitch about body y (FLU: positive = nose down), radians; positive when accelerating
    /// forward.
    pub pitch: f64,
    /// Heading, radians CCW from east, in `(-π, π]`.
    pub yaw: f64,
    /// Yaw rate, rad/s CCW.
    pub yaw_rate: f64,
    /// Resting on the ground (z ≈ 0 and not climbing).
    pub on_ground: bool,
    /// Wrecked: no thrust any more (set by a hard touchdown or by the world on a collision).
    pub crashed: bool,
}

impl Vehicle {
    /// A vehicle standing on the ground at `position` (z is forced to 0 if below) facing `yaw`.
    pub fn new(params: VehicleParams, position: Vector3<f64>, yaw: f64) -> Self {
        let mut position = position;
        position.z = position.z.max(0.0);
        Vehicle {
            params,
            position,
            velocity: Vector3::zeros(),
            acceleration: Vector3::zeros(),
            roll: 0.0,
            pitch: 0.0,
            yaw: wrap_pi(yaw),
            yaw_rate: 0.0,
            on_ground: position.z <= GROUND_EPS,
            crashed: false,
        }
    }

    /// Advances the vehicle by `dt` seconds under `target`. Disarmed or crashed vehicles get no
    /// thrust (they fall and rest on the ground).
    pub fn step(&mut self, dt: f64, target: &ControlTarget, armed: bool) {
        if dt.is_nan() || dt <= 0.0 || !dt.is_finite() {
            return;
        }
        let p = &self.params;
        let powered = armed && !self.crashed && !matches!(target, ControlTarget::Idle);
        // Commanded acceleration (ENU, gravity compensated) and yaw setpoint.
        let (a_cmd, yaw_sp) = if powered {
            let (v_sp, yaw_sp) = self.velocity_setpoint(target);
            (self.acceleration_setpoint(v_sp), yaw_sp)
        } else {
            // Motors off or idling: thrust below weight (it rests on the ground or falls).
            (Vector3::new(0.0, 0.0, -GRAVITY), None)
        };
        // Thrust lag: the achieved control acceleration follows the command.
        let alpha = (dt / p.thrust_tau_s.max(1e-3)).min(1.0);
        let a_ctrl_prev = self.acceleration + p.drag * self.velocity;
        let a_ctrl = if powered {
            a_ctrl_prev + (a_cmd - a_ctrl_prev) * alpha
        } else {
            a_cmd
        };
        let mut accel = a_ctrl - p.drag * self.velocity;
        // Ground: the ground pushes back; no sliding while resting on it.
        let resting = self.position.z <= GROUND_EPS && accel.z <= 0.0;
        if resting {
            accel = Vector3::zeros();
            self.velocity = Vector3::zeros();
        }
        self.velocity += accel * dt;
        self.position += self.velocity * dt;
        if self.position.z < 0.0 {
            if -self.velocity.z > p.crash_speed {
                self.crashed = true;
            }
            self.position.z = 0.0;
            self.velocity = Vector3::zeros();
            accel = Vector3::zeros();
        }
        self.acceleration = accel;
        self.on_ground = self.position.z <= GROUND_EPS && self.velocity.z <= 1e-3;

        // Yaw: P on heading, rate limited.
        let max_rate = p.max_yaw_rate_deg.to_radians();
        self.yaw_rate = match yaw_sp {
            Some(y) if powered && y.is_finite() => {
                (p.yaw_gain * wrap_pi(y - self.yaw)).clamp(-max_rate, max_rate)
            }
            _ => 0.0,
        };
        self.yaw = wrap_pi(self.yaw + self.yaw_rate * dt);

        // Tilt follows the horizontal control acceleration, in the body frame.
        if powered && !self.on_ground {
            let (s, c) = self.yaw.sin_cos();
            let fwd = c * a_ctrl.x + s * a_ctrl.y;
            let left = -s * a_ctrl.x + c * a_ctrl.y;
            let lift = (a_ctrl.z + GRAVITY).max(0.1);
            self.pitch = (fwd / lift).atan();
            self.roll = (-left * self.pitch.cos() / lift).atan();
        } else {
            self.pitch = 0.0;
            self.roll = 0.0;
        }
    }

    /// Outer loop: the velocity setpoint (ENU, limited) and the heading setpoint.
    fn velocity_setpoint(&self, target: &ControlTarget) -> (Vector3<f64>, Option<f64>) {
        let p = &self.params;
        let (pos, ff, yaw) = match *target {
            ControlTarget::Idle => (Vector3::repeat(f64::NAN), Vector3::zeros(), None),
            ControlTarget::Position { position, yaw } => (position, Vector3::repeat(f64::NAN), yaw),
            ControlTarget::Velocity { velocity, yaw } => (Vector3::repeat(f64::NAN), velocity, yaw),
            ControlTarget::PositionVelocity {
                position,
                velocity,
                yaw,
            } => (position, velocity, yaw),
        };
        let gains = [p.pos_gain_xy, p.pos_gain_xy, p.pos_gain_z];
        let mut v = Vector3::zeros();
        for i in 0..3 {
            let ffi = if ff[i].is_finite() { ff[i] } else { 0.0 };
            v[i] = if pos[i].is_finite() {
                gains[i] * (pos[i] - self.position[i]) + ffi
            } else if ff[i].is_finite() {
                ff[i]
            } else {
                0.0
            };
        }
        let h = (v.x * v.x + v.y * v.y).sqrt();
        if h > p.max_speed_xy {
            let k = p.max_speed_xy / h;
            v.x *= k;
            v.y *= k;
        }
        v.z = v.z.clamp(-p.max_speed_down, p.max_speed_up);
        (v, yaw)
    }

    /// Inner loop: the control acceleration (ENU, gravity compensated) for a velocity setpoint.
    fn acceleration_setpoint(&self, v_sp: Vector3<f64>) -> Vector3<f64> {
        let p = &self.params;
        let mut a = Vector3::new(
            p.vel_gain_xy * (v_sp.x - self.velocity.x) + p.drag * v_sp.x,
            p.vel_gain_xy * (v_sp.y - self.velocity.y) + p.drag * v_sp.y,
            p.vel_gain_z * (v_sp.z - self.velocity.z) + p.drag * v_sp.z,
        );
        a.z = a.z.clamp(-p.max_accel_z, p.max_accel_z);
        let tilt_limit = GRAVITY * p.max_tilt_deg.to_radians().tan();
        let a_max = p.max_accel_xy.min(tilt_limit);
        let h = (a.x * a.x + a.y * a.y).sqrt();
        if h > a_max {
            let k = a_max / h;
            a.x *= k;
            a.y *= k;
        }
        a
    }
}

/// Height below which the vehicle counts as touching the ground, metres.
const GROUND_EPS: f64 = 0.01;

#[cfg(test)]
mod tests {
    use super::*;

    fn run(v: &mut Vehicle, t: &ControlTarget, secs: f64, dt: f64) {
        let n = (secs / dt).round() as usize;
        for _ in 0..n {
            v.step(dt, t, true);
        }
    }

    #[test]
    fn climbs_and_holds_position() {
        let mut v = Vehicle::new(VehicleParams::default(), Vector3::zeros(), 0.0);
        let target = ControlTarget::Position {
            position: Vector3::new(3.0, -2.0, 2.5),
            yaw: Some(1.0),
        };
        run(&mut v, &target, 15.0, 0.004);
        assert!(
            (v.position - Vector3::new(3.0, -2.0, 2.5)).norm() < 0.05,
            "{v:?}"
        );
        assert!(v.velocity.norm() < 0.05);
        assert!((v.yaw - 1.0).abs() < 0.01);
        assert!(!v.on_ground && !v.crashed);
    }

    #[test]
    fn respects_speed_limits_and_tilts_forward() {
        let mut v = Vehicle::new(VehicleParams::default(), Vector3::new(0.0, 0.0, 2.0), 0.0);
        v.on_ground = false;
        let target = ControlTarget::Position {
            position: Vector3::new(50.0, 0.0, 2.0),
            yaw: None,
        };
        let mut max_speed: f64 = 0.0;
        let mut max_pitch: f64 = 0.0;
        for _ in 0..2500 {
            v.step(0.004, &target, true);
            max_speed = max_speed.max(v.velocity.xy().norm());
            max_pitch = max_pitch.max(v.pitch);
        }
        assert!(max_speed <= 5.0 + 1e-6 && max_speed > 4.8, "{max_speed}");
        // Accelerating east while facing east: nose down, positive pitch in FLU.
        assert!(
            max_pitch > 0.2 && max_pitch < 35f64.to_radians() + 1e-6,
            "{max_pitch}"
        );
        assert!(v.roll.abs() < 1e-6);
    }

    #[test]
    fn ground_contact_and_velocity_descent() {
        let mut v = Vehicle::new(VehicleParams::default(), Vector3::new(0.0, 0.0, 1.0), 0.0);
        let target = ControlTarget::Velocity {
            velocity: Vector3::new(0.0, 0.0, -0.7),
            yaw: None,
        };
        run(&mut v, &target, 4.0, 0.002);
        assert_eq!(v.position.z, 0.0);
        assert!(v.on_ground && !v.crashed);
        // Disarmed in the air: falls and crashes.
        let mut v = Vehicle::new(VehicleParams::default(), Vector3::new(0.0, 0.0, 5.0), 0.0);
        for _ in 0..2000 {
            v.step(0.005, &ControlTarget::Idle, false);
        }
        assert!(v.crashed && v.on_ground);
    }

    #[test]
    fn deterministic_with_step_size_independence() {
        let target = ControlTarget::Position {
            position: Vector3::new(1.0, 1.0, 1.5),
            yaw: None,
        };
        let mut a = Vehicle::new(VehicleParams::default(), Vector3::zeros(), 0.3);
        let mut b = a.clone();
        run(&mut a, &target, 10.0, 0.001);
        run(&mut b, &target, 10.0, 0.01);
        assert!((a.position - b.position).norm() < 0.05);
    }
}
