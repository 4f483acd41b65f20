//! Failsafes and landing: the data-link, offboard and manual-control losses and their actions,
//! Return (RTL) and its phases, the land detector and auto-disarm.

use super::{NavMode, Px4};
use crate::sim::vehicle::ControlTarget;
use crate::time::Timestamp;
use mavlink::dialects::common::*;
use nalgebra::Vector3;

#[derive(Copy, Clone, Debug, PartialEq)]
pub(super) enum RtlPhase {
    Climb,
    Return,
    Descend,
    Land,
}

/// Land detector stages (MulticopterLandDetector, simplified).
#[derive(Copy, Clone, Debug)]
pub(super) struct LandDetector {
    ground_contact: bool,
    pub(super) maybe_landed: bool,
    pub(super) landed: bool,
    gc_cond_since: Option<Timestamp>,
    ml_cond_since: Option<Timestamp>,
    l_cond_since: Option<Timestamp>,
}

impl LandDetector {
    pub(super) fn landed_now() -> Self {
        LandDetector {
            ground_contact: true,
            maybe_landed: true,
            landed: true,
            gc_cond_since: None,
            ml_cond_since: None,
            l_cond_since: None,
        }
    }
}

fn hysteresis(cond: bool, since: &mut Option<Timestamp>, now: Timestamp, hold_s: f64) -> bool {
    if !cond {
        *since = None;
        return false;
    }
    let t0 = *since.get_or_insert(now);
    now.secs_since(t0) >= hold_s
}

const RTL_ALT_ACCEPT_M: f64 = 0.3;
const RTL_XY_ACCEPT_M: f64 = 0.5;

impl Px4 {
    pub(super) fn links_health(&mut self, now: Timestamp) {
        if let Some(t) = self.onboard_hb_at
            && !self.onboard_lost
            && now.secs_since(t) > self.p.COM_OBC_LOSS_T as f64
        {
            self.onboard_lost = true;
            self.statustext(
                now,
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "Connection to mission computer lost\t",
            );
        }
        if let Some(t) = self.gcs_hb_at
            && !self.gcs_lost
            && now.secs_since(t) > self.p.COM_DL_LOSS_T as f64
        {
            self.gcs_lost = true;
            self.statustext(
                now,
                MavSeverity::MAV_SEVERITY_INFO,
                "Connection to ground station lost\t",
            );
        }
    }

    pub(super) fn land_detector(&mut self, now: Timestamp) {
        let was_landed = self.ld.landed;
        if !self.armed {
            self.ld = LandDetector::landed_now();
        } else {
            let stage = self.p.LNDMC_TRIG_TIME as f64 / 3.0;
            let v = self.est.vel;
            // Without a valid horizontal velocity PX4 counts horizontal movement as "not
            // known", not as moving (MulticopterLandDetector::_get_ground_contact_state): a
            // vehicle that lost its position source still lands and disarms.
            let horizontal_movement =
                self.local_position_valid() && v.xy().norm() >= self.p.LNDMC_XY_VEL_MAX as f64;
            let low_thrust_contact = self.est.on_ground
                && v.z.abs() < self.p.LNDMC_Z_VEL_MAX as f64
                && !horizontal_movement;
            let descend_cmd = self
                .target
                .commanded_vz()
                .is_some_and(|vz| -vz >= 1.1 * self.p.LNDMC_Z_VEL_MAX as f64);
            // Not flying a setpoint (idle on the ground) counts as low thrust, too.
            let idle = matches!(self.target, ControlTarget::Idle) && self.est.on_ground;
            let gc_cond = idle
                || (low_thrust_contact && (descend_cmd || self.ld.maybe_landed || self.ld.landed));
            self.ld.ground_contact = hysteresis(gc_cond, &mut self.ld.gc_cond_since, now, stage);
            let ml_cond = self.ld.ground_contact && low_thrust_contact;
            self.ld.maybe_landed =
                idle || hysteresis(ml_cond, &mut self.ld.ml_cond_since, now, stage);
            let l_cond = self.ld.maybe_landed;
            self.ld.landed = idle || hysteresis(l_cond, &mut self.ld.l_cond_since, now, stage);
            if !gc_cond {
                self.ld.maybe_landed = false;
                self.ld.landed = false;
            }
        }
        if self.armed && was_landed && !self.ld.landed {
            self.takeoff_since_arming = true;
            self.statustext(now, MavSeverity::MAV_SEVERITY_INFO, "Takeoff detected\t");
            if self.p.COM_HOME_EN != 0 {
                self.home = Some((self.est.pos, self.est.yaw));
            }
        } else if self.armed && !was_landed && self.ld.landed {
            self.statustext(now, MavSeverity::MAV_SEVERITY_INFO, "Landing detected\t");
        }
        if self.ld.landed != was_landed {
            self.landed_since = now;
        }
    }

    /// NAV_RCL_ACT as a mode (`None`: disarm).
    fn rc_loss_action(&self) -> Option<NavMode> {
        match self.p.NAV_RCL_ACT {
            1 => Some(NavMode::Hold),
            2 => Some(NavMode::Return),
            3 => Some(NavMode::Land),
            5 => Some(NavMode::Termination),
            6 => None, // disarm
            _ => Some(NavMode::Hold),
        }
    }

    pub(super) fn offboard_failsafe(&mut self, now: Timestamp) {
        let manual = self.manual_control_present(now);
        let action = match self.p.COM_OBL_RC_ACT {
            0 if manual => Some(NavMode::Position),
            1 if manual => Some(NavMode::Altitude),
            2 if manual => Some(NavMode::Stabilized),
            0..=2 => self.rc_loss_action(),
            3 => Some(NavMode::Return),
            4 => Some(NavMode::Land),
            5 => Some(NavMode::Hold),
            6 => Some(NavMode::Termination),
            7 => None,
            _ => Some(NavMode::Land),
        };
        self.apply_failsafe(now, action);
    }

    /// Manual control lost in a mode that needs it: NAV_RCL_ACT (0 = no action).
    pub(super) fn manual_loss_failsafe(&mut self, now: Timestamp) {
        if self.p.NAV_RCL_ACT == 0 {
            return;
        }
        let action = self.rc_loss_action();
        self.apply_failsafe(now, action);
    }

    /// Enters a failsafe action: a mode, or `None` to disarm.
    pub(super) fn apply_failsafe(&mut self, now: Timestamp, action: Option<NavMode>) {
        self.failsafe = true;
        self.statustext(
            now,
            MavSeverity::MAV_SEVERITY_CRITICAL,
            "Failsafe activated\t",
        );
        match action {
            // Return needs home; Hold needs a position: fall back to Land as PX4 does.
            Some(m) if self.can_run(m) => self.set_nav(now, m),
            Some(_) => self.set_nav(now, NavMode::Land),
            None => self.disarm(now, ""),
        }
        if self.nav == NavMode::Termination && self.armed {
            self.armed = false;
        }
    }

    pub(super) fn enter_rtl(&mut self, now: Timestamp) {
        let (home, _) = self.home.unwrap_or((self.est.pos, self.est.yaw));
        let dist = (self.est.pos.xy() - home.xy()).norm();
        let ret = self.p.RTL_RETURN_ALT as f64;
        let desc = self.p.RTL_DESCEND_ALT as f64;
        let cone = self.p.RTL_CONE_ANG as f64;
        let needed = if cone > 0.0 {
            (dist / cone.to_radians().tan()).clamp(desc.min(ret), ret)
        } else {
            ret
        };
        let rel = (self.est.pos.z - home.z).max(needed);
        self.rtl_alt = home.z + rel;
        self.rtl_phase = RtlPhase::Climb;
        let text = format!(
            "RTL: start return at {} m ({} m above destination)\t",
            (self.sim.origin_alt_m + self.rtl_alt).ceil() as i64,
            rel.ceil() as i64
        );
        self.statustext(now, MavSeverity::MAV_SEVERITY_INFO, &text);
    }

    pub(super) fn rtl_target(&mut self, now: Timestamp) -> ControlTarget {
        let (home, home_yaw) = self.home.unwrap_or((self.est.pos, self.est.yaw));
        let pos = self.est.pos;
        if self.rtl_phase == RtlPhase::Climb && pos.z >= self.rtl_alt - RTL_ALT_ACCEPT_M {
            self.rtl_phase = RtlPhase::Return;
        }
        if self.rtl_phase == RtlPhase::Return && (pos.xy() - home.xy()).norm() < RTL_XY_ACCEPT_M {
            self.rtl_phase = RtlPhase::Descend;
        }
        let descend_z = home.z + self.p.RTL_DESCEND_ALT as f64;
        if self.rtl_phase == RtlPhase::Descend
            && (self.rtl_alt <= descend_z || pos.z <= descend_z + RTL_ALT_ACCEPT_M)
        {
            self.rtl_phase = RtlPhase::Land;
            self.statustext(
                now,
                MavSeverity::MAV_SEVERITY_INFO,
                "RTL: land at destination\t",
            );
        }
        match self.rtl_phase {
            RtlPhase::Climb => ControlTarget::Position {
                position: Vector3::new(self.land_xy.0, self.land_xy.1, self.rtl_alt),
                yaw: Some(self.land_xy.2),
            },
            RtlPhase::Return => ControlTarget::Position {
                position: Vector3::new(home.x, home.y, self.rtl_alt),
                yaw: None,
            },
            RtlPhase::Descend => ControlTarget::Position {
                position: Vector3::new(home.x, home.y, descend_z.min(self.rtl_alt)),
                yaw: Some(home_yaw),
            },
            RtlPhase::Land => self.land_target(home.x, home.y, home_yaw),
        }
    }

    pub(super) fn auto_disarm(&mut self, now: Timestamp) {
        if !self.armed || !self.ld.landed {
            return;
        }
        let landed_for = now.secs_since(self.landed_since.max(self.armed_at));
        if self.takeoff_since_arming {
            let t = self.p.COM_DISARM_LAND as f64;
            if t > 0.0 && landed_for >= t {
                self.disarm(now, "Disarmed by landing\t");
            }
        } else {
            let t = self.p.COM_DISARM_PRFLT as f64;
            if t >= 0.0 && landed_for >= t + self.p.COM_SPOOLUP_TIME as f64 {
                self.disarm(now, "Disarmed by auto preflight disarming\t");
            }
        }
    }
}
