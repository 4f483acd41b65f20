//! The navigator's targets for the auto modes: takeoff and its climb ramp, Hold, Land.

use super::{NavMode, Px4};
use crate::sim::vehicle::ControlTarget;
use crate::time::Timestamp;
use nalgebra::Vector3;

pub(super) const TAKEOFF_Z_GAIN: f64 = 1.0;

impl Px4 {
    fn land_speed(&self, height: f64) -> f64 {
        let slow = self.p.MPC_LAND_SPEED as f64;
        let fast = (self.p.MPC_Z_V_AUTO_DN as f64).max(slow);
        let (a1, a2) = (self.p.MPC_LAND_ALT1 as f64, self.p.MPC_LAND_ALT2 as f64);
        if height <= a2 || a1 <= a2 {
            slow
        } else if height >= a1 {
            fast
        } else {
            slow + (fast - slow) * (height - a2) / (a1 - a2)
        }
    }

    pub(super) fn land_target(&self, x: f64, y: f64, yaw: f64) -> ControlTarget {
        if self.ld.landed {
            return ControlTarget::Idle;
        }
        let home_z = self.home.map_or(0.0, |h| h.0.z);
        let vz = -self.land_speed(self.est.pos.z - home_z);
        if !self.local_position_valid() {
            // Descend: no horizontal position, only the (dead-reckoned) velocity held at zero.
            return ControlTarget::PositionVelocity {
                position: Vector3::repeat(f64::NAN),
                velocity: Vector3::new(0.0, 0.0, vz),
                yaw: Some(yaw),
            };
        }
        ControlTarget::PositionVelocity {
            position: Vector3::new(x, y, f64::NAN),
            velocity: Vector3::new(f64::NAN, f64::NAN, vz),
            yaw: Some(yaw),
        }
    }

    /// The takeoff ramp: None while spooling up, else the climb-rate cap (m/s).
    pub(super) fn takeoff_ramp(&mut self, now: Timestamp, climb_speed: f64) -> Option<f64> {
        if now.secs_since(self.armed_at) < self.p.COM_SPOOLUP_TIME as f64 {
            return None;
        }
        let start = *self.tko_ramp_start.get_or_insert(now);
        let t = self.p.MPC_TKO_RAMP_T as f64;
        let frac = if t > 0.0 {
            (now.secs_since(start) / t).clamp(0.0, 1.0)
        } else {
            1.0
        };
        Some(climb_speed * frac.max(0.02))
    }

    pub(super) fn navigate(&mut self, now: Timestamp) -> ControlTarget {
        if !self.armed {
            return ControlTarget::Idle;
        }
        match self.nav {
            NavMode::Takeoff => {
                if self.est.pos.z >= self.takeoff_alt - self.p.NAV_MC_ALT_RAD as f64 {
                    // Commander forces Hold on completion, at the takeoff setpoint.
                    self.intent = NavMode::Hold;
                    self.set_nav(now, NavMode::Hold);
                    return ControlTarget::Position {
                        position: self.hold_target.0,
                        yaw: Some(self.hold_target.1),
                    };
                }
                let Some(cap) = self.takeoff_ramp(now, self.p.MPC_TKO_SPEED as f64) else {
                    return ControlTarget::Idle;
                };
                let vz = (TAKEOFF_Z_GAIN * (self.takeoff_alt - self.est.pos.z)).min(cap);
                let (p, yaw) = self.hold_target;
                ControlTarget::PositionVelocity {
                    position: Vector3::new(p.x, p.y, f64::NAN),
                    velocity: Vector3::new(f64::NAN, f64::NAN, vz),
                    yaw: Some(yaw),
                }
            }
            NavMode::Hold => {
                if self.ld.landed {
                    ControlTarget::Idle
                } else {
                    ControlTarget::Position {
                        position: self.hold_target.0,
                        yaw: Some(self.hold_target.1),
                    }
                }
            }
            NavMode::Land => {
                let (x, y, yaw) = self.land_xy;
                self.land_target(x, y, yaw)
            }
            NavMode::Return => self.rtl_target(now),
            NavMode::Offboard => self.offboard_target(now),
            NavMode::Termination => ControlTarget::Idle,
            NavMode::Position => self.manual_target(now, true),
            NavMode::Altitude | NavMode::Manual | NavMode::Stabilized | NavMode::Acro => {
                self.manual_target(now, false)
            }
            NavMode::Mission => ControlTarget::Position {
                position: self.est.pos,
                yaw: Some(self.est.yaw),
            },
        }
    }
}
