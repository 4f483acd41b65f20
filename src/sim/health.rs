//! The PX4 stand-in's health and arming-check report, sent as PX4 v1.16 sends it: EVENT
//! messages of the events protocol on every link, whenever the set of failing checks changes,
//! framed by PX4's two summary events, plus the events of a refused arm. Event ids come from
//! the firmware's own definitions ([`crate::autopilot::px4_events`]), so relaxd decodes the
//! stand-in's events with the same table as the real firmware's.
//!
//! What the real firmware sent, seen on the v1.16 SITL's companion link (sequence of one report,
//! arguments = the navigation-mode groups blocked, then the health component index):
//! `commander_arming_check_summary`, `check_modes_local_pos` (Error), `check_modes_global_pos`
//! (Error), `check_modes_mission` (Info), `check_modes_offboard_signal` (Error),
//! `check_modes_manual_control` (Warning), `check_rc_dl_no_dllink` (Info),
//! `commander_health_summary`.

use crate::autopilot::px4_events::EVENTS;
use mavlink::dialects::common::{EVENT_DATA, MavMessage};

/// One failing check: PX4's event name, the mode groups it blocks, the health component index
/// and the log level byte (internal << 4 | external).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Check {
    /// PX4's event name (`check_modes_offboard_signal`).
    pub name: &'static str,
    /// Navigation-mode groups blocked (bits of `navigation_mode_group_t`).
    pub modes: u32,
    /// Health component index (`health_component_t` bit number).
    pub component: u8,
    /// Log levels byte.
    pub level: u8,
}

/// Error level (internal and external), as PX4 sends a blocking check.
pub const LEVEL_ERROR: u8 = 0x33;
/// Warning level.
pub const LEVEL_WARNING: u8 = 0x44;
/// Informational level.
pub const LEVEL_INFO: u8 = 0x66;
/// Protocol level (the summaries).
const LEVEL_PROTOCOL: u8 = 0x88;
/// "Arming denied: Resolve system health failures first": critical for the user.
const LEVEL_ARM_DENIED: u8 = 0x62;

/// The groups PX4 reported for each check (from the v1.16 SITL).
pub mod groups {
    /// Every mode that needs a local position (`check_modes_local_pos`).
    pub const LOCAL_POSITION: u32 = 0x007e_007c;
    /// Mission, Hold and Return (`check_modes_global_pos`).
    pub const GLOBAL_POSITION: u32 = 0x38;
    /// Mission (`check_modes_mission`).
    pub const MISSION: u32 = 0x08;
    /// Offboard (`check_modes_offboard_signal`).
    pub const OFFBOARD: u32 = 0x4000;
    /// All (`check_modes_manual_control`, `check_rc_dl_no_dllink`).
    pub const ALL: u32 = 0xffff_ffff;
}

fn id_of(name: &str) -> u32 {
    EVENTS.iter().find(|e| e.name == name).map_or(0, |e| e.id)
}

/// How many sent events are kept for REQUEST_EVENT.
const KEPT: usize = 64;

/// The report state and the event sequence.
#[derive(Clone, Debug, Default)]
pub struct HealthReport {
    last: Option<Vec<Check>>,
    sequence: u16,
    sent: std::collections::VecDeque<EVENT_DATA>,
}

impl HealthReport {
    fn event(&mut self, boot_ms: u32, name: &str, level: u8, args: &[u8]) -> MavMessage {
        let mut arguments = [0u8; 40];
        arguments[..args.len()].copy_from_slice(args);
        let e = EVENT_DATA {
            id: id_of(name),
            event_time_boot_ms: boot_ms,
            sequence: self.sequence,
            destination_component: 0,
            destination_system: 0,
            log_levels: level,
            arguments,
        };
        self.sequence = self.sequence.wrapping_add(1);
        if self.sent.len() >= KEPT {
            self.sent.pop_front();
        }
        self.sent.push_back(e.clone());
        MavMessage::EVENT(e)
    }

    /// The failing checks now; returns the report's events when they differ from the last.
    pub fn update(&mut self, boot_ms: u32, mut checks: Vec<Check>) -> Vec<MavMessage> {
        checks.sort_by_key(|c| c.name);
        if self.last.as_ref() == Some(&checks) {
            return Vec::new();
        }
        let mut out = vec![self.event(
            boot_ms,
            "commander_arming_check_summary",
            LEVEL_PROTOCOL,
            &[],
        )];
        for c in &checks {
            let m = c.modes.to_le_bytes();
            out.push(self.event(
                boot_ms,
                c.name,
                c.level,
                &[m[0], m[1], m[2], m[3], c.component],
            ));
        }
        out.push(self.event(boot_ms, "commander_health_summary", LEVEL_PROTOCOL, &[]));
        self.last = Some(checks);
        out
    }

    /// The event of a refused arm.
    pub fn arm_denied(&mut self, boot_ms: u32) -> MavMessage {
        self.event(
            boot_ms,
            "commander_arm_denied_resolve_failures",
            LEVEL_ARM_DENIED,
            &[],
        )
    }

    /// The next sequence number (CURRENT_EVENT_SEQUENCE.sequence is the last one sent).
    pub fn last_sequence(&self) -> u16 {
        self.sequence.wrapping_sub(1)
    }

    /// The kept events with sequence numbers in `first..=last` (REQUEST_EVENT).
    pub fn replay(&self, first: u16, last: u16) -> Vec<MavMessage> {
        let span = last.wrapping_sub(first);
        self.sent
            .iter()
            .filter(|e| e.sequence.wrapping_sub(first) <= span)
            .map(|e| MavMessage::EVENT(e.clone()))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autopilot::events::Px4Events;

    fn offboard_check() -> Check {
        Check {
            name: "check_modes_offboard_signal",
            modes: groups::OFFBOARD,
            component: 0x14,
            level: LEVEL_ERROR,
        }
    }

    #[test]
    fn a_report_is_sent_on_change_and_relax_reads_it() {
        let mut r = HealthReport::default();
        let out = r.update(10, vec![offboard_check()]);
        assert_eq!(out.len(), 3, "summary, one check, summary");
        assert!(
            r.update(20, vec![offboard_check()]).is_empty(),
            "unchanged: nothing"
        );
        let mut seen = Px4Events::default();
        for m in &out {
            if let MavMessage::EVENT(e) = m {
                assert_eq!(seen.on_event(e), None);
            }
        }
        assert_eq!(
            seen.failing_checks(Some(6 << 16)),
            vec!["No offboard signal"]
        );
        assert!(
            seen.failing_checks(Some(3 << 16)).is_empty(),
            "not Position's"
        );
        let replay = r.replay(r.last_sequence().wrapping_sub(1), r.last_sequence());
        assert_eq!(replay.len(), 2);
    }
}
