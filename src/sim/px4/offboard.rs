//! Offboard control: SET_POSITION_TARGET_LOCAL_NED, the offboard signal, and the target an
//! offboard setpoint gives.

use super::Px4;
use super::navigator::TAKEOFF_Z_GAIN;
use crate::frames::{
    attitude_flu_to_frd, body_to_map_2d, ned_to_enu, wrap_pi, yaw_enu_to_ned, yaw_ned_to_enu,
};
use crate::sim::vehicle::ControlTarget;
use crate::time::Timestamp;
use mavlink::dialects::common::*;
use nalgebra::{Rotation3, Vector3};

/// The last offboard setpoint, in PX4's NED with NaN for ignored fields.
#[derive(Copy, Clone, Debug)]
pub(super) struct OffboardSetpoint {
    at: Timestamp,
    pub(super) pos: Vector3<f64>,
    pub(super) vel: Vector3<f64>,
    acc: Vector3<f64>,
    yaw: f64,
    /// NED yaw rate (clockwise), rad/s; used when yaw is ignored.
    yaw_rate: f64,
}

impl OffboardSetpoint {
    fn any_pos(&self) -> bool {
        self.pos.iter().any(|v| v.is_finite())
    }
    fn any_vel(&self) -> bool {
        self.vel.iter().any(|v| v.is_finite())
    }
    fn any_acc(&self) -> bool {
        self.acc.iter().any(|v| v.is_finite())
    }
}

impl Px4 {
    /// Whether the offboard signal is present (a setpoint younger than COM_OF_LOSS_T).
    pub fn offboard_signal(&self, now: Timestamp) -> bool {
        self.offboard.is_some_and(|sp| {
            now.secs_since(sp.at) < self.p.COM_OF_LOSS_T as f64
                && (sp.any_pos() || sp.any_vel() || sp.any_acc())
                && (self.local_position_valid() || !(sp.any_pos() || sp.any_vel()))
        })
    }

    pub(super) fn handle_setpoint(
        &mut self,
        now: Timestamp,
        sp: &SET_POSITION_TARGET_LOCAL_NED_DATA,
    ) {
        if !((sp.target_system == 0 || sp.target_system == self.sysid)
            && (sp.target_component == 0 || sp.target_component == self.compid))
        {
            return;
        }
        let m = sp.type_mask.bits();
        let pick = |bit: u16, v: f32| {
            if m & bit != 0 { f64::NAN } else { v as f64 }
        };
        let (pos, vel, acc) = match sp.coordinate_frame {
            MavFrame::MAV_FRAME_LOCAL_NED => (
                Vector3::new(pick(1, sp.x), pick(2, sp.y), pick(4, sp.z)),
                Vector3::new(pick(8, sp.vx), pick(16, sp.vy), pick(32, sp.vz)),
                Vector3::new(pick(64, sp.afx), pick(128, sp.afy), pick(256, sp.afz)),
            ),
            MavFrame::MAV_FRAME_BODY_NED => {
                let yaw_ned = yaw_enu_to_ned(self.est.yaw);
                let vel = if m & (8 | 16 | 32) != 0 {
                    Vector3::repeat(f64::NAN)
                } else {
                    let (n, e) = body_to_map_2d(yaw_ned, sp.vx as f64, sp.vy as f64);
                    Vector3::new(n, e, sp.vz as f64)
                };
                let acc_b = Vector3::new(pick(64, sp.afx), pick(128, sp.afy), pick(256, sp.afz));
                let acc = if acc_b.iter().all(|v| v.is_finite()) {
                    self.body_to_ned_rotation() * acc_b
                } else {
                    Vector3::repeat(f64::NAN)
                };
                (Vector3::repeat(f64::NAN), vel, acc)
            }
            other => {
                let text = format!(
                    "SET_POSITION_TARGET_LOCAL_NED coordinate frame {} unsupported",
                    other as u32
                );
                self.statustext(now, MavSeverity::MAV_SEVERITY_CRITICAL, &text);
                return;
            }
        };
        let set = OffboardSetpoint {
            at: now,
            pos,
            vel,
            acc,
            yaw: pick(1024, sp.yaw),
            yaw_rate: pick(2048, sp.yaw_rate),
        };
        if m & 512 != 0 && set.any_acc() {
            self.statustext(
                now,
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "SET_POSITION_TARGET_LOCAL_NED force not supported",
            );
            return;
        }
        if !(set.any_pos() || set.any_vel() || set.any_acc()) {
            self.statustext(
                now,
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "SET_POSITION_TARGET_LOCAL_NED invalid",
            );
            return;
        }
        self.offboard = Some(set);
    }

    fn body_to_ned_rotation(&self) -> Rotation3<f64> {
        let (r, p) = attitude_flu_to_frd(self.est.roll, self.est.pitch);
        Rotation3::from_euler_angles(r, p, yaw_enu_to_ned(self.est.yaw))
    }

    pub(super) fn offboard_target(&mut self, now: Timestamp) -> ControlTarget {
        let Some(sp) = self.offboard else {
            return ControlTarget::Position {
                position: self.est.pos,
                yaw: Some(self.est.yaw),
            };
        };
        let pos = ned_to_enu(sp.pos);
        let vel = ned_to_enu(sp.vel);
        let acc = ned_to_enu(sp.acc);
        let yaw = if sp.yaw.is_finite() {
            self.yaw_rate_sp = None;
            Some(yaw_ned_to_enu(sp.yaw))
        } else if sp.yaw_rate.is_finite() {
            // A yaw-rate setpoint is flown as a heading that moves at that rate.
            let current = yaw_enu_to_ned(self.est.yaw);
            let (y0, t0) = self.yaw_rate_sp.unwrap_or((current, now));
            let y = wrap_pi(y0 + sp.yaw_rate * now.secs_since(t0).max(0.0));
            self.yaw_rate_sp = Some((y, now));
            Some(yaw_ned_to_enu(y))
        } else {
            self.yaw_rate_sp = None;
            None
        };
        if self.ld.landed {
            let want_takeoff = self.offboard_signal(now)
                && ((pos.z.is_finite() && pos.z > self.est.pos.z)
                    || (vel.z.is_finite() && vel.z > 0.0)
                    || (acc.z.is_finite() && acc.z > 0.0));
            if !want_takeoff && self.tko_ramp_start.is_none() {
                return ControlTarget::Idle;
            }
        }
        let ramping = self
            .tko_ramp_start
            .is_none_or(|t| now.secs_since(t) < self.p.MPC_TKO_RAMP_T as f64);
        if self.ld.landed || (ramping && self.tko_ramp_start.is_some()) {
            let Some(cap) = self.takeoff_ramp(now, self.p.MPC_Z_VEL_MAX_UP as f64) else {
                return ControlTarget::Idle;
            };
            let vz = if pos.z.is_finite() {
                TAKEOFF_Z_GAIN * (pos.z - self.est.pos.z)
            } else if vel.z.is_finite() {
                vel.z
            } else {
                cap
            };
            return ControlTarget::PositionVelocity {
                position: Vector3::new(pos.x, pos.y, f64::NAN),
                velocity: Vector3::new(vel.x, vel.y, vz.min(cap)),
                yaw,
            };
        }
        let all = |v: &Vector3<f64>| v.iter().all(|c| c.is_finite());
        let none = |v: &Vector3<f64>| v.iter().all(|c| !c.is_finite());
        if all(&pos) && none(&vel) {
            ControlTarget::Position { position: pos, yaw }
        } else if none(&pos) && all(&vel) {
            ControlTarget::Velocity { velocity: vel, yaw }
        } else {
            ControlTarget::PositionVelocity {
                position: pos,
                velocity: vel,
                yaw,
            }
        }
    }
}
