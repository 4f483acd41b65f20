//! Commander: the navigation states, what each needs to run and to arm, arming and disarming,
//! COMMAND_LONG/COMMAND_INT and their COMMAND_ACKs, and the health and arming-check report.

use super::Px4;
use super::failsafe::LandDetector;
use super::link::LinkId;
use super::manual::ManualCtl;
use crate::msg::FlightMode;
use crate::time::Timestamp;
use mavlink::MessageData;
use mavlink::dialects::common::*;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// PX4 navigation states the stand-in models (`vehicle_status.nav_state`).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum NavMode {
    /// MANUAL (needs manual control; flown as Altitude, see [`Px4`]).
    Manual,
    /// ALTCTL (needs manual control): throttle is a climb rate, sticks a horizontal velocity
    /// without position lock.
    Altitude,
    /// POSCTL (needs manual control and a local position): sticks are horizontal velocity,
    /// throttle a climb rate, centred sticks hold the position.
    Position,
    /// STABILIZED (needs manual control; flown as Altitude).
    Stabilized,
    /// ACRO (needs manual control; flown as Altitude).
    Acro,
    /// AUTO.LOITER, the boot mode.
    Hold,
    /// AUTO.TAKEOFF.
    Takeoff,
    /// AUTO.MISSION (never armable: the stand-in holds no mission).
    Mission,
    /// AUTO.RTL.
    Return,
    /// AUTO.LAND.
    Land,
    /// OFFBOARD.
    Offboard,
    /// TERMINATION (motors off).
    Termination,
}

impl NavMode {
    /// HEARTBEAT.custom_mode: main_mode << 16 | sub_mode << 24.
    pub fn custom_mode(self) -> u32 {
        let (main, sub) = match self {
            NavMode::Manual => (1, 0),
            NavMode::Altitude => (2, 0),
            NavMode::Position => (3, 0),
            NavMode::Stabilized => (7, 0),
            NavMode::Acro => (5, 0),
            NavMode::Hold => (4, 3),
            NavMode::Takeoff => (4, 2),
            NavMode::Mission => (4, 4),
            NavMode::Return => (4, 5),
            NavMode::Land => (4, 6),
            NavMode::Offboard => (6, 0),
            NavMode::Termination => (10, 0),
        };
        (main << 16) | (sub << 24)
    }

    /// The mode for DO_SET_MODE's custom main/sub mode, or PX4's complaint.
    fn from_custom(main: u32, sub: u32) -> Result<NavMode, &'static str> {
        Ok(match main {
            1 => NavMode::Manual,
            2 => NavMode::Altitude,
            3 => NavMode::Position,
            5 => NavMode::Acro,
            6 => NavMode::Offboard,
            7 => NavMode::Stabilized,
            4 => match sub {
                0 | 4 => NavMode::Mission,
                2 => NavMode::Takeoff,
                3 => NavMode::Hold,
                5 => NavMode::Return,
                6 => NavMode::Land,
                _ => return Err("Unsupported auto mode"),
            },
            _ => return Err("Unsupported main mode"),
        })
    }

    /// The name PX4 uses in "Switching to %s is currently not available".
    pub fn name(self) -> &'static str {
        match self {
            NavMode::Manual => "Manual",
            NavMode::Altitude => "Altitude",
            NavMode::Position => "Position",
            NavMode::Stabilized => "Stabilized",
            NavMode::Acro => "Acro",
            NavMode::Hold => "Hold",
            NavMode::Takeoff => "Takeoff",
            NavMode::Mission => "Mission",
            NavMode::Return => "Return",
            NavMode::Land => "Land",
            NavMode::Offboard => "Offboard",
            NavMode::Termination => "Termination",
        }
    }

    /// The shared [`FlightMode`] for this state.
    pub fn flight_mode(self) -> FlightMode {
        match self {
            NavMode::Manual => FlightMode::Manual,
            NavMode::Altitude => FlightMode::Altitude,
            NavMode::Position => FlightMode::Position,
            NavMode::Stabilized => FlightMode::Stabilized,
            NavMode::Acro => FlightMode::Acro,
            NavMode::Hold => FlightMode::Hold,
            NavMode::Takeoff => FlightMode::Takeoff,
            NavMode::Mission => FlightMode::Mission,
            NavMode::Return => FlightMode::Return,
            NavMode::Land => FlightMode::Land,
            NavMode::Offboard => FlightMode::Offboard,
            NavMode::Termination => FlightMode::Other(self.custom_mode()),
        }
    }

    pub(super) fn needs_manual_control(self) -> bool {
        matches!(
            self,
            NavMode::Manual
                | NavMode::Altitude
                | NavMode::Position
                | NavMode::Stabilized
                | NavMode::Acro
        )
    }

    fn prevents_arming(self) -> bool {
        matches!(self, NavMode::Return | NavMode::Land | NavMode::Termination)
    }

    pub(super) fn is_auto(self) -> bool {
        matches!(
            self,
            NavMode::Hold | NavMode::Takeoff | NavMode::Mission | NavMode::Return | NavMode::Land
        )
    }
}

impl Px4 {
    pub(super) fn target_ok(&self, sys: u8, comp: u8, cmd: MavCmd) -> bool {
        let comp_free = matches!(
            cmd,
            MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
                | MavCmd::MAV_CMD_REQUEST_PROTOCOL_VERSION
        );
        (sys == 0 || sys == self.sysid) && (comp_free || comp == 0 || comp == self.compid)
    }

    /// Queues a COMMAND_ACK: on the receiving link only (`local`, the mavlink module's own
    /// commands) or on every link where the sender was seen (Commander's answers).
    pub(super) fn ack(
        &mut self,
        link: LinkId,
        src: (u32, u8),
        cmd: MavCmd,
        result: MavResult,
        local: bool,
    ) {
        // PX4 addresses the ACK to the command's sender (mavlink_main.cpp).
        let m = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: cmd,
            result,
            target_system: src.0.min(255) as u8,
            target_component: src.1,
            ..Default::default()
        });
        for l in &mut self.links {
            if l.id == link || (!local && l.seen.contains(&src)) {
                l.out.push_back(m.clone());
            }
        }
    }

    pub(super) fn handle_command(
        &mut self,
        now: Timestamp,
        link: LinkId,
        src: (u32, u8),
        cmd: MavCmd,
        p: [f32; 7],
    ) {
        use MavResult::*;
        match cmd {
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                let r = self.set_message_interval(now, link, p);
                self.ack(link, src, cmd, r, true);
            }
            MavCmd::MAV_CMD_GET_MESSAGE_INTERVAL => {
                let m = self.message_interval(link, p[0]);
                self.links[link.index()].out.push_back(m);
                self.ack(link, src, cmd, MAV_RESULT_ACCEPTED, true);
            }
            MavCmd::MAV_CMD_REQUEST_MESSAGE => {
                let r = self.request_message(now, link, p[0], p[1]);
                self.ack(link, src, cmd, r, true);
            }
            MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => {
                let r = self.request_message(now, link, AUTOPILOT_VERSION_DATA::ID as f32, 0.0);
                self.ack(link, src, cmd, r, true);
            }
            MavCmd::MAV_CMD_REQUEST_PROTOCOL_VERSION => {
                let r = self.request_message(now, link, PROTOCOL_VERSION_DATA::ID as f32, 0.0);
                self.ack(link, src, cmd, r, true);
            }
            MavCmd::MAV_CMD_GET_HOME_POSITION => {
                let r = self.request_message(now, link, HOME_POSITION_DATA::ID as f32, 0.0);
                self.ack(link, src, cmd, r, true);
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if let Some(r) = self.cmd_arm_disarm(now, p[0], p[1]) {
                    self.ack(link, src, cmd, r, false);
                }
            }
            MavCmd::MAV_CMD_DO_SET_MODE => {
                if self.sim.double_ack_set_mode {
                    // The MAVLink module's own ACK, before Commander has judged the command.
                    self.ack(link, src, cmd, MAV_RESULT_ACCEPTED, false);
                }
                if let Some(r) = self.cmd_set_mode(now, src, [p[0], p[1], p[2]]) {
                    self.ack(link, src, cmd, r, false);
                }
            }
            MavCmd::MAV_CMD_NAV_TAKEOFF => {
                let r = self.cmd_takeoff(now, src, p[6]);
                self.ack(link, src, cmd, r, false);
            }
            MavCmd::MAV_CMD_NAV_LAND => {
                self.user_mode_change(now, NavMode::Land);
                self.statustext(
                    now,
                    MavSeverity::MAV_SEVERITY_INFO,
                    "Landing at current position\t",
                );
                self.ack(link, src, cmd, MAV_RESULT_ACCEPTED, false);
            }
            MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH => {
                let r = if self.can_run(NavMode::Return) || !self.armed {
                    // Commander's text comes before the navigator's "RTL: start return ...".
                    self.statustext(now, MavSeverity::MAV_SEVERITY_INFO, "Returning to launch\t");
                    self.user_mode_change(now, NavMode::Return);
                    MAV_RESULT_ACCEPTED
                } else {
                    self.mode_not_available(now, src, NavMode::Return);
                    MAV_RESULT_TEMPORARILY_REJECTED
                };
                self.ack(link, src, cmd, r, false);
            }
            _ => self.ack(link, src, cmd, MAV_RESULT_UNSUPPORTED, false),
        }
    }

    fn cmd_arm_disarm(&mut self, now: Timestamp, p1: f32, p2: f32) -> Option<MavResult> {
        let action = p1.round();
        if action != 0.0 && action != 1.0 {
            let text = format!("Unsupported ARM_DISARM param: {p1:.3}\t");
            self.statustext(now, MavSeverity::MAV_SEVERITY_CRITICAL, &text);
            return None;
        }
        let forced = (p2 - 21196.0).abs() < 0.5;
        if action == 1.0 {
            if self.armed {
                return Some(MavResult::MAV_RESULT_ACCEPTED);
            }
            if !self.can_arm(now) {
                self.statustext(
                    now,
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    "Arming denied: Resolve system health failures first\t",
                );
                let denied = self.health.arm_denied((now.as_micros() / 1000) as u32);
                for l in &mut self.links {
                    l.out.push_back(denied.clone());
                }
                return Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
            }
            if let Some(text) = self.throttle_arming_check(now) {
                self.statustext(now, MavSeverity::MAV_SEVERITY_CRITICAL, text);
                return Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
            }
            self.arm(now);
            self.statustext(
                now,
                MavSeverity::MAV_SEVERITY_INFO,
                "Armed by external command\t",
            );
        } else {
            if !self.armed {
                return Some(MavResult::MAV_RESULT_ACCEPTED);
            }
            if !(forced || self.ld.landed || self.ld.maybe_landed) {
                self.statustext(
                    now,
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    "Disarming denied: not landed\t",
                );
                return Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
            }
            self.disarm(now, "Disarmed by external command\t");
        }
        Some(MavResult::MAV_RESULT_ACCEPTED)
    }

    pub(super) fn cmd_set_mode(
        &mut self,
        now: Timestamp,
        src: (u32, u8),
        p: [f32; 3],
    ) -> Option<MavResult> {
        let base = p[0].round() as u32;
        let mode = if base & 1 != 0 {
            NavMode::from_custom(p[1].round() as u32, p[2].round() as u32)
        } else if base & 4 != 0 {
            Ok(NavMode::Mission)
        } else if base & 64 != 0 && base & 8 != 0 {
            Ok(NavMode::Position)
        } else if base & 64 != 0 && base & 16 != 0 {
            Ok(NavMode::Stabilized)
        } else if base & 64 != 0 {
            Ok(NavMode::Manual)
        } else {
            Err("Unsupported base mode")
        };
        let mode = match mode {
            Ok(m) => m,
            Err(text) => {
                self.statustext(
                    now,
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    &format!("{text}\t"),
                );
                return Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
            }
        };
        if !self.armed || mode == NavMode::Land || self.can_run(mode) {
            self.user_mode_change(now, mode);
            Some(MavResult::MAV_RESULT_ACCEPTED)
        } else {
            self.mode_not_available(now, src, mode);
            Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED)
        }
    }

    fn cmd_takeoff(&mut self, now: Timestamp, src: (u32, u8), alt_amsl: f32) -> MavResult {
        if self.armed && !self.can_run(NavMode::Takeoff) {
            self.mode_not_available(now, src, NavMode::Takeoff);
            return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
        }
        self.pending_takeoff_amsl = alt_amsl as f64;
        self.user_mode_change(now, NavMode::Takeoff);
        MavResult::MAV_RESULT_ACCEPTED
    }

    /// "Switching to %s is currently not available", only for compid 190 senders, 1/s at most.
    fn mode_not_available(&mut self, now: Timestamp, src: (u32, u8), mode: NavMode) {
        if src.1 != 190 {
            return;
        }
        if self.mode_text_at.is_some_and(|t| now.secs_since(t) < 1.0) {
            return;
        }
        self.mode_text_at = Some(now);
        let text = format!("Switching to {} is currently not available\t", mode.name());
        self.statustext(now, MavSeverity::MAV_SEVERITY_CRITICAL, &text);
    }

    pub(super) fn can_run(&self, mode: NavMode) -> bool {
        if self.crashed {
            return false;
        }
        match mode {
            // Multicopter Hold and Return need a global position (commander's
            // ModeUtil/mode_requirements.cpp): without GPS there is none.
            NavMode::Hold => self.local_position_valid() && self.global_position_valid(),
            NavMode::Takeoff => self.local_position_valid(),
            NavMode::Return => {
                self.local_position_valid() && self.global_position_valid() && self.home.is_some()
            }
            NavMode::Land | NavMode::Termination => true,
            NavMode::Offboard => self.offboard_signal(self.now),
            NavMode::Mission => false,
            NavMode::Position => {
                self.manual_control_present(self.now) && self.local_position_valid()
            }
            m if m.needs_manual_control() => self.manual_control_present(self.now),
            _ => false,
        }
    }

    pub(super) fn can_arm(&self, now: Timestamp) -> bool {
        let mode_ok = match self.nav {
            NavMode::Offboard => self.offboard_signal(now),
            m if m.prevents_arming() => false,
            m => self.can_run(m),
        };
        self.aligned && !self.crashed && mode_ok
    }

    /// The manual-control arming check: the throttle must be low (a climb-rate mode: at most a
    /// little above centre) when manual control is present in a manual mode.
    fn throttle_arming_check(&self, now: Timestamp) -> Option<&'static str> {
        let m = self.manual.filter(|_| self.manual_control_present(now))?;
        match self.nav {
            NavMode::Position | NavMode::Altitude if m.throttle > 0.2 => {
                Some("Arming denied: throttle above center\t")
            }
            NavMode::Manual | NavMode::Stabilized | NavMode::Acro if m.throttle > -0.6 => {
                Some("Arming denied: high throttle\t")
            }
            _ => None,
        }
    }

    fn arm(&mut self, now: Timestamp) {
        self.man_ctl = ManualCtl::default();
        self.armed = true;
        self.armed_at = now;
        self.takeoff_since_arming = false;
        self.landed_since = now;
        self.tko_ramp_start = None;
        if self.p.COM_HOME_EN != 0 {
            self.home = Some((self.est.pos, self.est.yaw));
        }
    }

    pub(super) fn disarm(&mut self, now: Timestamp, text: &str) {
        self.armed = false;
        self.failsafe = false;
        self.tko_ramp_start = None;
        self.ld = LandDetector::landed_now();
        if !text.is_empty() {
            self.statustext(now, MavSeverity::MAV_SEVERITY_INFO, text);
        }
        // The mode reverts to the last user intention that neither prevents arming nor is Takeoff.
        self.set_nav(now, self.intent);
    }

    /// A user-requested mode change (already judged allowed).
    fn user_mode_change(&mut self, now: Timestamp, mode: NavMode) {
        self.failsafe = false;
        self.intent_changed = true;
        if !mode.prevents_arming() && mode != NavMode::Takeoff {
            self.intent = mode;
        }
        self.set_nav(now, mode);
    }

    pub(super) fn set_nav(&mut self, now: Timestamp, mode: NavMode) {
        let prev = self.nav;
        self.nav = mode;
        match mode {
            NavMode::Hold if prev != NavMode::Takeoff => {
                self.hold_target = (self.est.pos, self.est.yaw);
            }
            NavMode::Takeoff => self.enter_takeoff(now),
            NavMode::Land => {
                // PX4 does not stop first: it lands at a point ahead, as far as it brakes.
                let v = self.est.vel.xy();
                let speed = v.norm();
                let ahead = if speed > 1e-6 {
                    v / speed
                        * (self.sim.land_brake_lag_s * speed
                            + speed * speed / (2.0 * self.sim.land_brake_decel_m_s2))
                } else {
                    v
                };
                self.land_xy = (
                    self.est.pos.x + ahead.x,
                    self.est.pos.y + ahead.y,
                    self.est.yaw,
                );
            }
            NavMode::Return => self.enter_rtl(now),
            NavMode::Offboard => self.tko_ramp_start = None,
            m if m.needs_manual_control() && m != prev => self.man_ctl = ManualCtl::default(),
            _ => {}
        }
    }

    fn enter_takeoff(&mut self, now: Timestamp) {
        let home_z = self.home.map_or(0.0, |h| h.0.z);
        let amsl = self.pending_takeoff_amsl;
        let target = if amsl.is_finite() {
            amsl - self.sim.origin_alt_m
        } else {
            let text = format!(
                "Using default takeoff altitude: {:.1} m\t",
                self.p.MIS_TAKEOFF_ALT
            );
            self.statustext(now, MavSeverity::MAV_SEVERITY_INFO, &text);
            home_z + self.p.MIS_TAKEOFF_ALT as f64
        };
        if target < self.est.pos.z {
            self.statustext(
                now,
                MavSeverity::MAV_SEVERITY_INFO,
                "Already higher than takeoff altitude\t",
            );
        }
        self.takeoff_alt = target.max(self.est.pos.z);
        self.hold_target = (
            Vector3::new(self.est.pos.x, self.est.pos.y, self.takeoff_alt),
            self.est.yaw,
        );
        self.tko_ramp_start = None;
    }

    /// PX4's health and arming-check report: sent on every link when the failing checks change
    /// (see [`crate::sim::health`]), and the event sequence at 0.2 Hz.
    pub(super) fn report_health(&mut self, now: Timestamp) {
        use crate::sim::health::{Check, LEVEL_ERROR, LEVEL_INFO, LEVEL_WARNING, groups};
        let mut checks = Vec::new();
        let mut fail = |name, modes, component, level| {
            checks.push(Check {
                name,
                modes,
                component,
                level,
            })
        };
        if !self.local_position_valid() {
            fail(
                "check_modes_local_pos",
                groups::LOCAL_POSITION,
                0x11,
                LEVEL_ERROR,
            );
        }
        if !self.global_position_valid() {
            fail(
                "check_modes_global_pos",
                groups::GLOBAL_POSITION,
                0x18,
                LEVEL_ERROR,
            );
        }
        fail("check_modes_mission", groups::MISSION, 0x14, LEVEL_INFO);
        if !self.offboard_signal(now) {
            fail(
                "check_modes_offboard_signal",
                groups::OFFBOARD,
                0x14,
                LEVEL_ERROR,
            );
        }
        if !self.manual_control_present(now) {
            fail(
                "check_modes_manual_control",
                groups::ALL,
                0x07,
                LEVEL_WARNING,
            );
        }
        if self.gcs_lost || self.gcs_hb_at.is_none() {
            fail("check_rc_dl_no_dllink", groups::ALL, 0x0c, LEVEL_INFO);
        }
        let boot_ms = (now.as_micros() / 1000) as u32;
        let events = self.health.update(boot_ms, checks);
        if now >= self.next_event_sequence_at {
            self.next_event_sequence_at = now + std::time::Duration::from_secs(5);
            let seq = MavMessage::CURRENT_EVENT_SEQUENCE(CURRENT_EVENT_SEQUENCE_DATA {
                sequence: self.health.last_sequence(),
                flags: MavEventCurrentSequenceFlags::empty(),
            });
            for l in &mut self.links {
                l.out.push_back(seq.clone());
            }
        }
        for l in &mut self.links {
            l.out.extend(events.iter().cloned());
        }
    }
}
