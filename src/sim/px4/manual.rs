//! Manual control: MANUAL_CONTROL, PX4's stick shaping, and the manual modes' controller
//! (Position, Altitude and the modes flown as Altitude).

use super::{NavMode, Px4};
use crate::frames::wrap_pi;
use crate::sim::vehicle::ControlTarget;
use crate::time::Timestamp;
use mavlink::dialects::common::*;
use nalgebra::Vector3;

/// The last MANUAL_CONTROL, as PX4's `manual_control_setpoint` (each axis in -1..1).
#[derive(Copy, Clone, Debug, Default)]
pub(super) struct ManualInput {
    at: Timestamp,
    /// x / 1000: forward (positive) and back.
    pitch: f64,
    /// y / 1000: right (positive) and left.
    roll: f64,
    /// z / 1000 * 2 - 1: PX4 reads MANUAL_CONTROL.z as 0..1000 with 500 at the centre.
    pub(super) throttle: f64,
    /// r / 1000: yaw right (clockwise, positive) and left.
    yaw: f64,
}

impl ManualInput {
    fn from_message(now: Timestamp, m: &MANUAL_CONTROL_DATA) -> Self {
        // INT16_MAX marks an axis invalid: it reads as centred.
        let axis = |v: i16, centre: f64| {
            if v == i16::MAX {
                centre
            } else {
                (v as f64 / 1000.0).clamp(-1.0, 1.0)
            }
        };
        ManualInput {
            at: now,
            pitch: axis(m.x, 0.0),
            roll: axis(m.y, 0.0),
            throttle: (axis(m.z, 0.5).clamp(0.0, 1.0)) * 2.0 - 1.0,
            yaw: axis(m.r, 0.0),
        }
    }
}

/// PX4's stick shaping (`math::expo_deadzone`): a deadzone, rescaled to full range, then expo
/// (`(1 - e)·v + e·v³`). `v` in -1..1, `expo` in 0..1, `deadzone` in 0..1.
pub fn stick_expo_deadzone(v: f64, expo: f64, deadzone: f64) -> f64 {
    let v = v.clamp(-1.0, 1.0);
    let dz = deadzone.clamp(0.0, 0.99);
    let d = if v.abs() <= dz {
        0.0
    } else {
        (v - dz * v.signum()) / (1.0 - dz)
    };
    let e = expo.clamp(0.0, 1.0);
    (1.0 - e) * d + e * d * d * d
}

/// State of the manual position/altitude controller (FlightTaskManualPosition, simplified).
#[derive(Copy, Clone, Debug, Default)]
pub(super) struct ManualCtl {
    /// Locked horizontal position (estimate frame), once sticks are centred and slow.
    hold_xy: Option<(f64, f64)>,
    /// Locked altitude, once the throttle is centred and the climb rate small.
    hold_z: Option<f64>,
    /// Heading setpoint (ENU), moved by the yaw stick.
    yaw_sp: Option<f64>,
    last: Option<Timestamp>,
}

/// How far the manual modes' heading setpoint may run ahead of the heading, radians.
const MANUAL_YAW_LEAD_RAD: f64 = 0.5;

impl Px4 {
    /// Whether manual control is present: a MANUAL_CONTROL younger than COM_RC_LOSS_T.
    pub fn manual_control_present(&self, now: Timestamp) -> bool {
        self.manual
            .is_some_and(|m| now.secs_since(m.at) < self.p.COM_RC_LOSS_T as f64)
    }

    /// MANUAL_CONTROL for us, taken while COM_RC_IN_MODE allows MAVLink manual control.
    pub(super) fn manual_control(&mut self, now: Timestamp, m: &MANUAL_CONTROL_DATA) {
        if (m.target != 0 && m.target != self.sysid) || !(1..=3).contains(&self.p.COM_RC_IN_MODE) {
            return;
        }
        let first = self.manual.is_none();
        self.manual = Some(ManualInput::from_message(now, m));
        // Commander: manual control before any mode change turns the boot Hold into
        // Position.
        if first && !self.armed && !self.intent_changed && self.nav == NavMode::Hold {
            self.intent = NavMode::Position;
            self.set_nav(now, NavMode::Position);
        }
    }

    /// The manual modes (FlightTaskManualPosition / ManualAltitude, simplified): sticks in the
    /// body frame give a horizontal velocity (up to min(MPC_VEL_MANUAL, MPC_XY_VEL_MAX)), the
    /// throttle a climb rate (MPC_Z_VEL_MAX_UP/DN), the yaw stick a yaw rate (MPC_MAN_Y_MAX),
    /// each shaped by the deadzone and expo. Centred sticks lock the altitude and, with
    /// `position_lock` (Position mode), the position once slower than MPC_HOLD_MAX_XY/Z.
    /// On the ground a throttle above centre takes off through the spool-up and the ramp.
    pub(super) fn manual_target(&mut self, now: Timestamp, position_lock: bool) -> ControlTarget {
        let p = &self.p;
        let dt = self
            .man_ctl
            .last
            .map_or(0.0, |t| now.secs_since(t).clamp(0.0, 0.1));
        self.man_ctl.last = Some(now);
        // Lost sticks read as centred (the loss failsafe takes over).
        let m = self
            .manual
            .filter(|_| self.manual_control_present(now))
            .unwrap_or(ManualInput {
                throttle: 0.0,
                ..ManualInput::default()
            });
        let dz = p.MAN_DEADZONE as f64;
        let fwd = stick_expo_deadzone(m.pitch, p.MPC_XY_MAN_EXPO as f64, dz);
        let right = stick_expo_deadzone(m.roll, p.MPC_XY_MAN_EXPO as f64, dz);
        let climb = stick_expo_deadzone(m.throttle, p.MPC_Z_MAN_EXPO as f64, dz);
        let yaw_stick = stick_expo_deadzone(m.yaw, p.MPC_YAW_EXPO as f64, dz);
        let (up, down) = (p.MPC_Z_VEL_MAX_UP as f64, p.MPC_Z_VEL_MAX_DN as f64);
        let vz_sp = if climb >= 0.0 {
            climb * up
        } else {
            climb * down
        };
        let vmax = (p.MPC_VEL_MANUAL as f64).min(p.MPC_XY_VEL_MAX as f64);
        let (hold_xy_max, hold_z_max) = (p.MPC_HOLD_MAX_XY as f64, p.MPC_HOLD_MAX_Z as f64);
        let ramp_t = p.MPC_TKO_RAMP_T as f64;
        // Yaw stick right = clockwise = ENU heading decreasing; the setpoint stays within
        // MANUAL_YAW_LEAD_RAD of the heading.
        let max_rate = (p.MPC_MAN_Y_MAX as f64).to_radians();
        let ysp = self.man_ctl.yaw_sp.unwrap_or(self.est.yaw) - yaw_stick * max_rate * dt;
        let lead = wrap_pi(ysp - self.est.yaw).clamp(-MANUAL_YAW_LEAD_RAD, MANUAL_YAW_LEAD_RAD);
        let ysp = wrap_pi(self.est.yaw + lead);
        self.man_ctl.yaw_sp = Some(ysp);

        if self.ld.landed && vz_sp <= 0.0 {
            // On the ground with the throttle low: idle, and the next takeoff ramps again.
            self.tko_ramp_start = None;
            self.man_ctl = ManualCtl {
                last: Some(now),
                ..ManualCtl::default()
            };
            return ControlTarget::Idle;
        }
        if self.ld.landed
            || self
                .tko_ramp_start
                .is_some_and(|t| now.secs_since(t) < ramp_t)
        {
            let Some(cap) = self.takeoff_ramp(now, up) else {
                return ControlTarget::Idle;
            };
            let (hx, hy) = *self
                .man_ctl
                .hold_xy
                .get_or_insert((self.est.pos.x, self.est.pos.y));
            self.man_ctl.hold_z = None;
            return ControlTarget::PositionVelocity {
                position: Vector3::new(hx, hy, f64::NAN),
                velocity: Vector3::new(f64::NAN, f64::NAN, vz_sp.min(cap)),
                yaw: Some(ysp),
            };
        }

        let nan = f64::NAN;
        let (s, c) = self.est.yaw.sin_cos();
        let (mut pos, mut vel) = (Vector3::repeat(nan), Vector3::repeat(nan));
        if fwd != 0.0 || right != 0.0 || !position_lock {
            // Body FLU: forward (cos, sin), right (sin, -cos).
            self.man_ctl.hold_xy = None;
            vel.x = vmax * (fwd * c + right * s);
            vel.y = vmax * (fwd * s - right * c);
        } else {
            if self.man_ctl.hold_xy.is_none() && self.est.vel.xy().norm() < hold_xy_max {
                self.man_ctl.hold_xy = Some((self.est.pos.x, self.est.pos.y));
            }
            match self.man_ctl.hold_xy {
                Some((hx, hy)) => (pos.x, pos.y) = (hx, hy),
                None => (vel.x, vel.y) = (0.0, 0.0),
            }
        }
        if climb != 0.0 {
            self.man_ctl.hold_z = None;
            vel.z = vz_sp;
        } else {
            if self.man_ctl.hold_z.is_none() && self.est.vel.z.abs() < hold_z_max {
                self.man_ctl.hold_z = Some(self.est.pos.z);
            }
            match self.man_ctl.hold_z {
                Some(hz) => pos.z = hz,
                None => vel.z = 0.0,
            }
        }
        ControlTarget::PositionVelocity {
            position: pos,
            velocity: vel,
            yaw: Some(ysp),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::stick_expo_deadzone;

    #[test]
    fn stick_shaping_is_px4s_deadzone_then_expo() {
        assert_eq!(stick_expo_deadzone(0.05, 0.6, 0.1), 0.0);
        assert_eq!(stick_expo_deadzone(1.0, 0.6, 0.1), 1.0);
        assert_eq!(stick_expo_deadzone(-1.0, 0.6, 0.1), -1.0);
        // 0.5: (0.5 - 0.1) / 0.9 = 0.444, then 0.4 * 0.444 + 0.6 * 0.444^3 = 0.2305.
        assert!((stick_expo_deadzone(0.5, 0.6, 0.1) - 0.2305).abs() < 1e-3);
        assert!((stick_expo_deadzone(0.5, 0.0, 0.0) - 0.5).abs() < 1e-12);
    }
}
