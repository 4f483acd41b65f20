//! PX4's events (the MAVLink events protocol), decoded with the firmware's own definitions
//! ([`super::px4_events`]), and the latest health and arming-check report built from them.
//!
//! PX4 sends STATUSTEXT only on links that heard a ground station's heartbeat, so the companion's
//! link never sees "Arming denied: ...". It does get EVENT messages: every time the result of
//! PX4's health and arming checks changes, PX4 sends a report, framed by two summary events
//! (`commander_arming_check_summary` first, `commander_health_summary` last), with one
//! `check_*` event per failing check in between. Each check carries the navigation-mode groups
//! it blocks as its first argument. [`Px4Events`] keeps the latest complete report, so that a
//! refused arm or mode change can be explained with PX4's words.

use mavlink::dialects::common::EVENT_DATA;

use super::px4_events::{ENUMS, EVENTS, MODE_GROUPS};
use crate::msg::Severity;

/// The type of one event argument, as PX4's metadata declares it.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum ArgType {
    /// uint8_t.
    U8,
    /// int8_t.
    I8,
    /// uint16_t.
    U16,
    /// int16_t.
    I16,
    /// uint32_t.
    U32,
    /// int32_t.
    I32,
    /// uint64_t.
    U64,
    /// int64_t.
    I64,
    /// float.
    F32,
    /// One of [`super::px4_events::ENUMS`], by index.
    Enum(usize),
}

impl ArgType {
    fn size(self) -> usize {
        match self {
            ArgType::U8 | ArgType::I8 => 1,
            ArgType::U16 | ArgType::I16 => 2,
            ArgType::U32 | ArgType::I32 | ArgType::F32 => 4,
            ArgType::U64 | ArgType::I64 => 8,
            ArgType::Enum(i) => ENUMS.get(i).map_or(1, |e| e.ty.size()),
        }
    }
}

/// One event definition.
#[derive(Debug)]
pub struct EventDef {
    /// Full id: component << 24 | sub-id.
    pub id: u32,
    /// PX4's name of it (`check_modes_offboard_signal`).
    pub name: &'static str,
    /// The message template; `{N}` is argument N (from 1), `{N:.Pu}` with P decimals and unit u.
    pub message: &'static str,
    /// The arguments, in order (packed little-endian into EVENT.arguments).
    pub args: &'static [ArgType],
}

/// One of PX4's enums.
#[derive(Debug)]
pub struct EnumDef {
    /// Its name.
    pub name: &'static str,
    /// Its integer type.
    pub ty: ArgType,
    /// A bitfield (the value is a set of entries) rather than one entry.
    pub bitfield: bool,
    /// (value, description), sorted by value.
    pub entries: &'static [(u64, &'static str)],
}

/// An event as relaxd logs it.
#[derive(Clone, Debug, PartialEq)]
pub struct Px4Event {
    /// Full id.
    pub id: u32,
    /// PX4's name (`"unknown"` for an id the table lacks).
    pub name: &'static str,
    /// The message with its arguments filled in.
    pub text: String,
    /// The external log level as a severity (None: protocol or disabled).
    pub severity: Option<Severity>,
    /// For checks: the navigation-mode groups the failure blocks (a bitfield).
    pub modes: Option<u32>,
}

fn definition(id: u32) -> Option<&'static EventDef> {
    EVENTS
        .binary_search_by_key(&id, |e| e.id)
        .ok()
        .map(|i| &EVENTS[i])
}

fn severity_of(level: u8) -> Option<Severity> {
    Some(match level & 0x0f {
        0 => Severity::Emergency,
        1 => Severity::Alert,
        2 => Severity::Critical,
        3 => Severity::Error,
        4 => Severity::Warning,
        5 => Severity::Notice,
        6 => Severity::Info,
        7 => Severity::Debug,
        _ => return None,
    })
}

/// An argument's raw value from the packed bytes (zeros past the end: MAVLink 2 trims them).
#[derive(Copy, Clone, Debug)]
enum Value {
    Int(i128),
    Float(f32),
}

fn read_args(types: &[ArgType], bytes: &[u8]) -> Vec<Value> {
    let mut at = 0;
    let mut get = |n: usize| {
        let mut b = [0u8; 8];
        for (k, v) in b.iter_mut().enumerate().take(n) {
            *v = bytes.get(at + k).copied().unwrap_or(0);
        }
        at += n;
        b
    };
    types
        .iter()
        .map(|&t| {
            let b = get(t.size());
            let t = match t {
                ArgType::Enum(i) => ENUMS.get(i).map_or(ArgType::U8, |e| e.ty),
                t => t,
            };
            match t {
                ArgType::U8 => Value::Int(b[0] as i128),
                ArgType::I8 => Value::Int(b[0] as i8 as i128),
                ArgType::U16 => Value::Int(u16::from_le_bytes([b[0], b[1]]) as i128),
                ArgType::I16 => Value::Int(i16::from_le_bytes([b[0], b[1]]) as i128),
                ArgType::U32 => Value::Int(u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as i128),
                ArgType::I32 => Value::Int(i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as i128),
                ArgType::F32 => Value::Float(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                ArgType::U64 => Value::Int(u64::from_le_bytes(b) as i128),
                ArgType::I64 | ArgType::Enum(_) => Value::Int(i64::from_le_bytes(b) as i128),
            }
        })
        .collect()
}

fn enum_text(e: &EnumDef, v: i128) -> String {
    if e.bitfield {
        let set: Vec<&str> = e
            .entries
            .iter()
            .filter(|(bit, _)| *bit != 0 && (v as u64) & bit == *bit)
            .map(|(_, d)| *d)
            .collect();
        if set.is_empty() {
            "none".into()
        } else {
            set.join(", ")
        }
    } else {
        e.entries
            .iter()
            .find(|(k, _)| *k as i128 == v)
            .map_or_else(|| v.to_string(), |(_, d)| (*d).to_string())
    }
}

/// Fills `{N}` and `{N:.Pu}` placeholders (N from 1) with the arguments.
fn render(def: &EventDef, values: &[Value]) -> String {
    let mut out = String::with_capacity(def.message.len() + 16);
    let mut rest = def.message;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let Some(close) = rest[open..].find('}') else {
            out.push_str(&rest[open..]);
            return out;
        };
        let spec = &rest[open + 1..open + close];
        rest = &rest[open + close + 1..];
        let digits = spec.chars().take_while(|c| c.is_ascii_digit()).count();
        let Some(n) = spec[..digits].parse::<usize>().ok().filter(|&n| n >= 1) else {
            out.push('{');
            out.push_str(spec);
            out.push('}');
            continue;
        };
        let tail = &spec[digits..];
        let (precision, unit) = match tail.strip_prefix(":.") {
            Some(t) => {
                let d = t.chars().take_while(|c| c.is_ascii_digit()).count();
                (t[..d].parse::<usize>().ok(), &t[d..])
            }
            None => (None, tail),
        };
        let unit = unit.trim_end_matches("_v");
        let text = match (values.get(n - 1), def.args.get(n - 1)) {
            (Some(Value::Int(v)), Some(ArgType::Enum(i))) => ENUMS
                .get(*i)
                .map_or_else(|| v.to_string(), |e| enum_text(e, *v)),
            (Some(Value::Int(v)), _) => v.to_string(),
            (Some(Value::Float(f)), _) => match precision {
                Some(p) => format!("{f:.p$}"),
                None => f.to_string(),
            },
            (None, _) => "?".into(),
        };
        out.push_str(&text);
        if !unit.is_empty() {
            out.push_str(if unit == "m/s" { " m/s" } else { unit });
        }
    }
    out.push_str(rest);
    out
}

/// Decodes one EVENT message.
pub fn decode(ev: &EVENT_DATA) -> Px4Event {
    let severity = severity_of(ev.log_levels);
    let Some(def) = definition(ev.id) else {
        return Px4Event {
            id: ev.id,
            name: "unknown",
            text: format!("PX4 event {:#010x} (not in relax's PX4 v1.16 table)", ev.id),
            severity,
            modes: None,
        };
    };
    let values = read_args(def.args, &ev.arguments);
    let modes = match (def.args.first(), values.first()) {
        (Some(ArgType::Enum(i)), Some(Value::Int(v)))
            if ENUMS
                .get(*i)
                .is_some_and(|e| e.name == "navigation_mode_group_t") =>
        {
            Some(*v as u32)
        }
        _ => None,
    };
    Px4Event {
        id: ev.id,
        name: def.name,
        text: render(def, &values),
        severity,
        modes,
    }
}

/// The navigation-mode group bit of a HEARTBEAT custom_mode, if PX4 has one for it.
pub fn mode_group_bit(custom_mode: u32) -> Option<u8> {
    MODE_GROUPS
        .iter()
        .find(|(_, m)| *m == custom_mode)
        .map(|(bit, _)| *bit)
}

/// Name of the summary event that opens a health and arming-check report.
const REPORT_START: &str = "commander_arming_check_summary";
/// Name of the summary event that closes it.
const REPORT_END: &str = "commander_health_summary";

/// The events seen so far: the latest health and arming-check report and the event sequence.
#[derive(Clone, Debug, Default)]
pub struct Px4Events {
    building: Option<Vec<Px4Event>>,
    report: Option<Vec<Px4Event>>,
    last_sequence: Option<u16>,
}

impl Px4Events {
    /// A new EVENT. Returns the event when it is one to log (not a check inside a report and
    /// not a summary: those are kept as the report).
    pub fn on_event(&mut self, ev: &EVENT_DATA) -> Option<Px4Event> {
        // The same event again (a re-sent one we asked for, or a duplicate on a second link).
        if self.last_sequence == Some(ev.sequence) {
            return None;
        }
        self.last_sequence = Some(ev.sequence);
        let e = decode(ev);
        match e.name {
            REPORT_START => {
                self.building = Some(Vec::new());
                None
            }
            REPORT_END => {
                if let Some(checks) = self.building.take() {
                    self.report = Some(checks);
                }
                None
            }
            name if name.starts_with("check_") => {
                if let Some(b) = &mut self.building {
                    b.push(e);
                    None
                } else {
                    Some(e)
                }
            }
            _ => Some(e),
        }
    }

    /// The newest event sequence number seen.
    pub fn last_sequence(&self) -> Option<u16> {
        self.last_sequence
    }

    /// Whether a whole report has been received.
    pub fn have_report(&self) -> bool {
        self.report.is_some()
    }

    /// The failing checks of the latest report, as PX4 words them: those that block
    /// `custom_mode` (a HEARTBEAT custom_mode) when it is given. Errors (what blocks arming or
    /// the mode) when there are any, else warnings; informational ones never.
    pub fn failing_checks(&self, custom_mode: Option<u32>) -> Vec<String> {
        self.failing_checks_except(custom_mode, &[])
    }

    /// [`Px4Events::failing_checks`] without the checks named in `except` (PX4's event
    /// names, e.g. `check_modes_offboard_signal`).
    pub fn failing_checks_except(&self, custom_mode: Option<u32>, except: &[&str]) -> Vec<String> {
        let Some(report) = &self.report else {
            return Vec::new();
        };
        let bit = custom_mode.and_then(mode_group_bit);
        let affects = |e: &&Px4Event| {
            !except.contains(&e.name)
                && match (bit, e.modes) {
                    (Some(b), Some(m)) => m & (1u32 << b) != 0,
                    _ => true,
                }
        };
        let pick = |worst: Severity| -> Vec<String> {
            let mut texts: Vec<String> = Vec::new();
            for e in report
                .iter()
                .filter(affects)
                .filter(|e| e.severity.is_some_and(|s| s <= worst))
            {
                if !texts.contains(&e.text) {
                    texts.push(e.text.clone());
                }
            }
            texts
        };
        let errors = pick(Severity::Error);
        if errors.is_empty() {
            pick(Severity::Warning)
        } else {
            errors
        }
    }
}

/// The names of SYS_STATUS sensor bits that are present and enabled but not healthy.
pub fn unhealthy_sensors(present: u32, enabled: u32, health: u32) -> Vec<&'static str> {
    const BITS: &[(u32, &str)] = &[
        (0x1, "gyro"),
        (0x2, "accelerometer"),
        (0x4, "magnetometer"),
        (0x8, "barometer"),
        (0x20, "GPS"),
        (0x40, "optical flow"),
        (0x80, "vision position"),
        (0x100, "laser position"),
        (0x800, "attitude stabilization"),
        (0x1000, "yaw position"),
        (0x2000, "altitude control"),
        (0x4000, "position control"),
        (0x8000, "motor outputs"),
        (0x10000, "RC receiver"),
        (0x200000, "AHRS"),
        (0x400000, "terrain"),
        (0x1000000, "logging"),
        (0x2000000, "battery"),
        (0x10000000, "pre-arm checks"),
        (0x40000000, "propulsion"),
    ];
    BITS.iter()
        .filter(|(b, _)| present & b != 0 && enabled & b != 0 && health & b == 0)
        .map(|(_, n)| *n)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn event(id: u32, seq: u16, level: u8, args: &[u8]) -> EVENT_DATA {
        let mut arguments = [0u8; 40];
        arguments[..args.len()].copy_from_slice(args);
        EVENT_DATA {
            id,
            event_time_boot_ms: 0,
            sequence: seq,
            destination_component: 0,
            destination_system: 0,
            log_levels: level,
            arguments,
        }
    }

    fn id_of(name: &str) -> u32 {
        EVENTS.iter().find(|e| e.name == name).expect(name).id
    }

    #[test]
    fn the_table_is_sorted_and_has_the_checks_px4_sent() {
        assert!(EVENTS.windows(2).all(|w| w[0].id < w[1].id));
        // Ids seen on the wire from the v1.16 SITL (arming in Offboard without setpoints).
        assert_eq!(id_of("check_modes_offboard_signal"), 0x012f_1dc7);
        assert_eq!(id_of("commander_arm_denied_resolve_failures"), 0x0102_089d);
        assert_eq!(mode_group_bit(6 << 16), Some(14), "Offboard");
        assert_eq!(mode_group_bit((4 << 16) | (3 << 24)), Some(4), "Hold");
    }

    #[test]
    fn a_report_keeps_its_checks_and_filters_them_by_mode() {
        let mut ev = Px4Events::default();
        let start = id_of(REPORT_START);
        let end = id_of(REPORT_END);
        // Arguments as PX4 sent them: modes (u32 bitfield), health component index (u8).
        let offboard = event(
            id_of("check_modes_offboard_signal"),
            2,
            0x33,
            &[0x00, 0x40, 0, 0, 0x14],
        );
        let global = event(
            id_of("check_modes_global_pos"),
            3,
            0x33,
            &[0x38, 0, 0, 0, 0x18],
        );
        assert_eq!(ev.on_event(&event(start, 1, 0x88, &[])), None);
        assert_eq!(ev.on_event(&offboard), None);
        assert_eq!(ev.on_event(&global), None);
        assert!(!ev.have_report(), "not complete before its summary");
        assert_eq!(ev.on_event(&event(end, 4, 0x88, &[])), None);
        assert_eq!(ev.failing_checks(Some(6 << 16)), vec!["No offboard signal"]);
        assert_eq!(
            ev.failing_checks(Some((4 << 16) | (3 << 24))),
            vec!["Navigation error: No valid global position estimate"]
        );
        assert_eq!(ev.failing_checks(None).len(), 2);
        assert!(
            ev.failing_checks_except(Some(6 << 16), &["check_modes_offboard_signal"])
                .is_empty()
        );
        // A new report replaces the old one: everything passes now.
        ev.on_event(&event(start, 5, 0x88, &[]));
        ev.on_event(&event(end, 6, 0x88, &[]));
        assert!(ev.failing_checks(None).is_empty());
    }

    #[test]
    fn other_events_are_logged_with_their_arguments() {
        let mut ev = Px4Events::default();
        let denied = ev
            .on_event(&event(
                id_of("commander_arm_denied_resolve_failures"),
                7,
                0x62,
                &[],
            ))
            .expect("logged");
        assert_eq!(
            denied.text,
            "Arming denied: Resolve system health failures first"
        );
        assert_eq!(denied.severity, Some(Severity::Critical));
        // A float argument with its precision and unit ("CPU load too high: {3:.1}%").
        let cpu = decode(&event(
            id_of("check_cpuload_too_high"),
            8,
            0x44,
            &[0, 0, 0, 0, 0, 0x00, 0x00, 0xb4, 0x42],
        ));
        assert_eq!(cpu.text, "CPU load too high: 90.0%");
        // The same sequence number twice is one event.
        assert_eq!(
            ev.on_event(&event(
                id_of("commander_arm_denied_resolve_failures"),
                7,
                0x62,
                &[]
            )),
            None
        );
        let unknown = decode(&event(0x7f00_0001, 9, 0x44, &[]));
        assert!(unknown.text.contains("0x7f000001"), "{}", unknown.text);
    }

    #[test]
    fn unhealthy_sensor_bits_are_named() {
        // SYS_STATUS from the v1.16 SITL before the EKF aligned: pre-arm checks failing.
        let names = unhealthy_sensors(0x1300_402f, 0x1301_402f, 0x0320_883f);
        assert!(names.contains(&"pre-arm checks"), "{names:?}");
        assert!(unhealthy_sensors(0x2f, 0x2f, 0x2f).is_empty());
    }
}
