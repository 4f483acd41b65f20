//! PX4's parameters as relaxd reads them: the wire encoding, and the rules that decide whether
//! PX4 is set up so that its own failsafes still protect the vehicle when relax is in control.
//!
//! relaxd only reads (PARAM_REQUEST_READ); it never writes a parameter. PX4 encodes an integer
//! parameter byte-wise: PARAM_VALUE.param_value carries the int32's bits in the float's bytes
//! (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE), so `15` reads as a denormal float, and a
//! float `15.0` written to an integer parameter would set it to 1097859072.

use mavlink::dialects::common::MavParamType;
use serde::{Deserialize, Serialize};

/// A parameter value with PX4's two parameter types.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum ParamValue {
    /// `MAV_PARAM_TYPE_INT32`.
    Int(i32),
    /// `MAV_PARAM_TYPE_REAL32`.
    Float(f32),
}

impl ParamValue {
    /// From PARAM_VALUE's `param_value` and `param_type`, decoded byte-wise as PX4 encodes
    /// integers. Integer types other than INT32 are widened (PX4 itself uses INT32 and REAL32).
    pub fn from_wire(value: f32, ty: MavParamType) -> ParamValue {
        let bits = value.to_bits();
        match ty {
            MavParamType::MAV_PARAM_TYPE_REAL32 | MavParamType::MAV_PARAM_TYPE_REAL64 => {
                ParamValue::Float(value)
            }
            MavParamType::MAV_PARAM_TYPE_UINT8 => ParamValue::Int((bits & 0xff) as i32),
            MavParamType::MAV_PARAM_TYPE_INT8 => ParamValue::Int((bits & 0xff) as u8 as i8 as i32),
            MavParamType::MAV_PARAM_TYPE_UINT16 => ParamValue::Int((bits & 0xffff) as i32),
            MavParamType::MAV_PARAM_TYPE_INT16 => {
                ParamValue::Int((bits & 0xffff) as u16 as i16 as i32)
            }
            _ => ParamValue::Int(bits as i32),
        }
    }

    /// For PARAM_VALUE / PARAM_SET: (`param_value`, `param_type`), integers byte-wise.
    pub fn to_wire(self) -> (f32, MavParamType) {
        match self {
            ParamValue::Int(i) => (f32::from_bits(i as u32), MavParamType::MAV_PARAM_TYPE_INT32),
            ParamValue::Float(f) => (f, MavParamType::MAV_PARAM_TYPE_REAL32),
        }
    }

    /// As a number.
    pub fn as_f64(self) -> f64 {
        match self {
            ParamValue::Int(i) => i as f64,
            ParamValue::Float(f) => f as f64,
        }
    }
}

impl std::fmt::Display for ParamValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ParamValue::Int(i) => write!(f, "{i}"),
            ParamValue::Float(x) => write!(f, "{x}"),
        }
    }
}

/// Settings of the parameter check: the `[autopilot.params]` section.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ParamCheckOptions {
    /// Read PX4's parameters at start and refuse to take control when one would defeat a
    /// failsafe. Off only for an autopilot that does not serve parameters.
    pub enabled: bool,
    /// The PX4 MAVLink instance relaxd is connected to (`MAV_<n>_*`; TELEM2 is normally 1).
    pub mavlink_instance: u8,
    /// The longest COM_OF_LOSS_T accepted, seconds (PX4 holds the last setpoint this long
    /// after relaxd goes quiet).
    pub max_offboard_loss_s: f64,
    /// How long to wait for PX4's answers before judging, seconds.
    pub read_timeout_s: f64,
}

impl Default for ParamCheckOptions {
    fn default() -> Self {
        ParamCheckOptions {
            enabled: true,
            mavlink_instance: 1,
            max_offboard_loss_s: 3.0,
            read_timeout_s: 10.0,
        }
    }
}

impl ParamCheckOptions {
    /// Problems with the values, each naming its key.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        if self.mavlink_instance > 9 {
            p.push("autopilot.params.mavlink_instance must be 0..=9".to_string());
        }
        if !(self.max_offboard_loss_s.is_finite() && self.max_offboard_loss_s > 0.0) {
            p.push("autopilot.params.max_offboard_loss_s must be a finite number > 0".into());
        }
        if !(self.read_timeout_s.is_finite() && (1.0..=120.0).contains(&self.read_timeout_s)) {
            p.push("autopilot.params.read_timeout_s must be within 1..=120 s".into());
        }
        p
    }

    /// The parameters to read, and whether an unreadable one blocks taking control.
    pub fn wanted(&self, localization: bool) -> Vec<(String, bool)> {
        let mut v = vec![
            ("COM_OF_LOSS_T".to_string(), true),
            ("COM_OBL_RC_ACT".to_string(), true),
        ];
        if localization {
            v.push(("EKF2_EV_CTRL".to_string(), true));
            v.push(("EKF2_GPS_CTRL".to_string(), true));
            // Not required: PX4 before v1.14 named it EKF2_HGT_MODE.
            v.push(("EKF2_HGT_REF".to_string(), false));
        }
        let n = self.mavlink_instance;
        // A SITL build has no MAV_n_CONFIG (its links are started by script): not required.
        for key in ["CONFIG", "MODE", "FORWARD"] {
            v.push((format!("MAV_{n}_{key}"), false));
        }
        v
    }
}

/// Whether PX4's EKF2 uses external vision (relax's ODOMETRY), from EKF2_EV_CTRL.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum VisionFusion {
    /// A bit of 0-3 is set: horizontal or vertical position, velocity or yaw is fused.
    Fused,
    /// None of bits 0-3: EKF2 ignores ODOMETRY.
    Ignored,
    /// Asked for, not answered yet.
    Pending,
    /// Not read (the parameter check is off), unanswered, or not PX4's integer parameter.
    Unknown,
}

impl VisionFusion {
    /// From EKF2_EV_CTRL's value.
    pub fn from_ev_ctrl(value: ParamValue) -> VisionFusion {
        match value {
            ParamValue::Int(ev) if ev & 0b1111 != 0 => VisionFusion::Fused,
            ParamValue::Int(_) => VisionFusion::Ignored,
            ParamValue::Float(_) => VisionFusion::Unknown,
        }
    }
}

/// What a parameter's value means for taking control.
#[derive(Clone, Debug, PartialEq)]
pub enum Verdict {
    /// Fine.
    Ok,
    /// Worth a warning in the log; relax still takes control.
    Warn(String),
    /// relax does not take control; the text names the parameter and what to set.
    Refuse(String),
}

/// COM_OBL_RC_ACT's values (PX4 v1.16).
fn offboard_loss_action(v: i32) -> &'static str {
    match v {
        0 => "Position mode",
        1 => "Altitude mode",
        2 => "Stabilized",
        3 => "Return mode",
        4 => "Land mode",
        5 => "Hold mode",
        6 => "Terminate",
        7 => "Disarm",
        _ => "an unknown action",
    }
}

/// Judges one parameter. `localization`: relax flies without GPS on its own ODOMETRY;
/// `setpoint_liveness_s`: how long relaxd's stream outlives a stalled decision loop.
pub fn judge(
    opts: &ParamCheckOptions,
    name: &str,
    value: ParamValue,
    localization: bool,
    setpoint_liveness_s: f64,
) -> Verdict {
    let n = opts.mavlink_instance;
    let v = value.as_f64();
    let int = match value {
        ParamValue::Int(i) => Some(i),
        ParamValue::Float(_) => None,
    };
    match name {
        "COM_OF_LOSS_T" => {
            if v > opts.max_offboard_loss_s {
                Verdict::Refuse(format!(
                    "COM_OF_LOSS_T is {v:.1} s: PX4 would fly on relax's last setpoint that long after relaxd stops; set it to at most {:.1} s (autopilot.params.max_offboard_loss_s), 1 s is PX4's default",
                    opts.max_offboard_loss_s
                ))
            } else if v <= setpoint_liveness_s {
                Verdict::Warn(format!(
                    "COM_OF_LOSS_T is {v:.2} s, not above relaxd's setpoint_liveness_s ({setpoint_liveness_s:.2} s): a slow decision can trip PX4's offboard-loss failsafe"
                ))
            } else {
                Verdict::Ok
            }
        }
        "COM_OBL_RC_ACT" => match int {
            Some(a @ (6 | 7)) => Verdict::Refuse(format!(
                "COM_OBL_RC_ACT is {a} ({}): an offboard loss would drop the vehicle; set 4 (Land mode)",
                offboard_loss_action(a)
            )),
            Some(a @ (3 | 5)) if localization => Verdict::Refuse(format!(
                "COM_OBL_RC_ACT is {a} ({}), which needs a global position that a GPS-denied flight does not have; set 4 (Land mode)",
                offboard_loss_action(a)
            )),
            Some(a @ (0..=2)) => Verdict::Warn(format!(
                "COM_OBL_RC_ACT is {a} ({}): on offboard loss PX4 hands the vehicle to the RC pilot, and lands only without RC",
                offboard_loss_action(a)
            )),
            Some(_) => Verdict::Ok,
            None => Verdict::Refuse(format!(
                "COM_OBL_RC_ACT reads as a float ({v}): not PX4's integer parameter"
            )),
        },
        "EKF2_EV_CTRL" | "EKF2_GPS_CTRL" | "EKF2_HGT_REF" => match int {
            Some(_) => Verdict::Ok,
            None => Verdict::Refuse(format!(
                "{name} reads as a float ({v}): written as a float, not byte-wise; set it again as an integer"
            )),
        },
        x if x == format!("MAV_{n}_MODE") => match int {
            Some(2) => Verdict::Ok,
            Some(m) => Verdict::Warn(format!(
                "{x} is {m}, not 2 (Onboard): PX4 streams the ground station's set on relax's link"
            )),
            None => Verdict::Warn(format!("{x} reads as a float ({v})")),
        },
        x if x == format!("MAV_{n}_FORWARD") => match int {
            Some(0) => Verdict::Ok,
            Some(f) => Verdict::Warn(format!(
                "{x} is {f}: PX4 forwards relax's untargeted traffic (STATUSTEXT) to its other links, e.g. the telemetry radio"
            )),
            None => Verdict::Warn(format!("{x} reads as a float ({v})")),
        },
        x if x == format!("MAV_{n}_CONFIG") => match int {
            Some(0) => Verdict::Warn(format!(
                "{x} is 0 (disabled), yet PX4 answers on this link: check autopilot.params.mavlink_instance"
            )),
            _ => Verdict::Ok,
        },
        _ => Verdict::Ok,
    }
}

/// The name [`ParamCheck::results`] gives the verdict on PX4's position source in
/// localization mode (it judges two parameters together).
pub const POSITION_SOURCE: &str = "EKF2 position source";

/// One parameter as [`ParamCheck::results`] reports it.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamResult {
    /// PX4's name (or [`POSITION_SOURCE`]).
    pub name: String,
    /// The value read; `None` when PX4 did not answer (or for [`POSITION_SOURCE`]).
    pub value: Option<ParamValue>,
    /// What it means for taking control.
    pub verdict: Verdict,
}

/// The parameter check before relax takes control: reads [`ParamCheckOptions::wanted`] and
/// judges each answer ([`judge`]). Pure: the reads go out through the [`super::Link`].
#[derive(Clone, Debug)]
pub struct ParamCheck {
    opts: ParamCheckOptions,
    localization: bool,
    setpoint_liveness_s: f64,
    /// (name, required, answer: None while waiting, Some(None) unanswered).
    reads: Vec<(String, bool, Option<Option<ParamValue>>)>,
    started: Option<crate::time::Timestamp>,
}

impl ParamCheck {
    /// A check not started yet.
    pub fn new(opts: ParamCheckOptions, localization: bool, setpoint_liveness_s: f64) -> Self {
        ParamCheck {
            opts,
            localization,
            setpoint_liveness_s,
            reads: Vec::new(),
            started: None,
        }
    }

    /// Sends the reads (none when the check is off).
    pub fn start(&mut self, now: crate::time::Timestamp, link: &mut super::Link) {
        self.started = Some(now);
        if !self.opts.enabled {
            return;
        }
        self.reads = self
            .opts
            .wanted(self.localization)
            .into_iter()
            .map(|(n, req)| (n, req, None))
            .collect();
        for (name, _, _) in &self.reads {
            link.read_param(now, name);
        }
    }

    /// A value came.
    pub fn on_value(&mut self, name: &str, value: ParamValue) {
        if let Some(r) = self.reads.iter_mut().find(|r| r.0 == name) {
            r.2 = Some(Some(value));
        }
    }

    /// PX4 did not answer for `name`.
    pub fn on_unanswered(&mut self, name: &str) {
        if let Some(r) = self.reads.iter_mut().find(|r| r.0 == name && r.2.is_none()) {
            r.2 = Some(None);
        }
    }

    /// Whether every read is answered (or given up), or the check's time is up.
    pub fn done(&self, now: crate::time::Timestamp) -> bool {
        let Some(t0) = self.started else {
            return false;
        };
        self.reads.iter().all(|r| r.2.is_some()) || now.secs_since(t0) > self.opts.read_timeout_s
    }

    fn value(&self, name: &str) -> Option<i32> {
        self.reads.iter().find_map(|(n, _, a)| match a {
            Some(Some(ParamValue::Int(i))) if n == name => Some(*i),
            _ => None,
        })
    }

    /// In localization mode PX4 must fuse relax's ODOMETRY position, unless it flies on GPS.
    fn fusion_verdict(&self) -> Verdict {
        let (Some(ev), Some(gps)) = (self.value("EKF2_EV_CTRL"), self.value("EKF2_GPS_CTRL"))
        else {
            return Verdict::Ok;
        };
        // Without GPS a GPS height reference holds a stale height: in the real PX4 SITL the
        // vehicle sank from 2.1 m to 0.2 m while EKF2 still read 2 m.
        let height = self.value("EKF2_HGT_REF");
        match (ev & 1 != 0, gps & 1 != 0) {
            (true, false) if height == Some(1) => Verdict::Refuse(format!(
                "EKF2_HGT_REF is 1 (GPS) and EKF2_GPS_CTRL is {gps}: without GPS EKF2 has no height reference and holds a stale height; set EKF2_HGT_REF 2 (range finder) or 0 (barometer)"
            )),
            (true, _) => Verdict::Ok,
            (false, true) => Verdict::Warn(format!(
                "EKF2_EV_CTRL is {ev}: PX4 ignores relax's ODOMETRY and flies on GPS (EKF2_GPS_CTRL {gps}); set EKF2_EV_CTRL 1 (9 to fuse relax's yaw as well) to fly without GPS"
            )),
            (false, false) => Verdict::Refuse(format!(
                "EKF2_EV_CTRL is {ev} and EKF2_GPS_CTRL is {gps}: PX4 has no horizontal position source, it does not fuse relax's ODOMETRY (EKF2_EV_CTRL bit 0); set EKF2_EV_CTRL 1 (9 to fuse relax's yaw as well)"
            )),
        }
    }

    /// Counts every read still waiting as unanswered: the caller's time is up.
    pub fn give_up(&mut self) {
        for r in self.reads.iter_mut().filter(|r| r.2.is_none()) {
            r.2 = Some(None);
        }
    }

    /// Whether the check is on (`autopilot.params.enabled`).
    pub fn enabled(&self) -> bool {
        self.opts.enabled
    }

    /// Each parameter read with its value and verdict, in the order read; in localization mode
    /// then the verdict on PX4's position source (EKF2_EV_CTRL with EKF2_GPS_CTRL), named
    /// [`POSITION_SOURCE`]. Empty when the check is off.
    pub fn results(&self) -> Vec<ParamResult> {
        let mut out: Vec<ParamResult> = self
            .reads
            .iter()
            .map(|(name, required, answer)| {
                let value = (*answer).flatten();
                let verdict = match value {
                    Some(v) => judge(
                        &self.opts,
                        name,
                        v,
                        self.localization,
                        self.setpoint_liveness_s,
                    ),
                    None if *required => Verdict::Refuse(format!(
                        "{name} could not be read from PX4: relax does not fly without knowing it"
                    )),
                    None => Verdict::Warn(format!("{name} could not be read from PX4")),
                };
                ParamResult {
                    name: name.clone(),
                    value,
                    verdict,
                }
            })
            .collect();
        if self.localization && self.opts.enabled {
            out.push(ParamResult {
                name: POSITION_SOURCE.to_string(),
                value: None,
                verdict: self.fusion_verdict(),
            });
        }
        out
    }

    fn verdicts(&self) -> impl Iterator<Item = Verdict> {
        self.results().into_iter().map(|r| r.verdict)
    }

    /// What is worth a warning.
    pub fn warnings(&self) -> Vec<String> {
        self.verdicts()
            .filter_map(|v| match v {
                Verdict::Warn(t) => Some(t),
                _ => None,
            })
            .collect()
    }

    /// Why relax must not take control (empty: it may).
    pub fn refusals(&self) -> Vec<String> {
        self.verdicts()
            .filter_map(|v| match v {
                Verdict::Refuse(t) => Some(t),
                _ => None,
            })
            .collect()
    }

    /// The values read, `NAME=value` (for the log), or why none were.
    pub fn summary(&self) -> String {
        if !self.opts.enabled {
            return "not checked (autopilot.params.enabled = false)".into();
        }
        self.reads
            .iter()
            .map(|(n, _, a)| match a {
                Some(Some(v)) => format!("{n}={v}"),
                _ => format!("{n}=?"),
            })
            .collect::<Vec<_>>()
            .join(" ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integers_are_decoded_byte_wise() {
        let (wire, ty) = ParamValue::Int(15).to_wire();
        assert_eq!(ty, MavParamType::MAV_PARAM_TYPE_INT32);
        assert_eq!(wire.to_bits(), 15);
        assert_eq!(ParamValue::from_wire(wire, ty), ParamValue::Int(15));
        // The float 15.0 sent as an INT32 is what PX4 would store.
        assert_eq!(
            ParamValue::from_wire(15.0, MavParamType::MAV_PARAM_TYPE_INT32),
            ParamValue::Int(1_097_859_072)
        );
        assert_eq!(
            ParamValue::from_wire(1.5, MavParamType::MAV_PARAM_TYPE_REAL32),
            ParamValue::Float(1.5)
        );
        let neg = f32::from_bits(0xffff_fffe);
        assert_eq!(
            ParamValue::from_wire(neg, MavParamType::MAV_PARAM_TYPE_INT8),
            ParamValue::Int(-2)
        );
    }

    #[test]
    fn any_of_ekf2_ev_ctrl_bits_0_to_3_means_vision_is_fused() {
        use ParamValue::{Float, Int};
        assert_eq!(VisionFusion::from_ev_ctrl(Int(0)), VisionFusion::Ignored);
        // Bit 4 and up are not fusion (PX4 v1.16 defines 0-3).
        assert_eq!(VisionFusion::from_ev_ctrl(Int(16)), VisionFusion::Ignored);
        for ev in [1, 2, 4, 8, 9, 15] {
            assert_eq!(
                VisionFusion::from_ev_ctrl(Int(ev)),
                VisionFusion::Fused,
                "{ev}"
            );
        }
        assert_eq!(
            VisionFusion::from_ev_ctrl(Float(1.0)),
            VisionFusion::Unknown
        );
    }

    fn verdict(name: &str, v: ParamValue, loc: bool) -> Verdict {
        judge(&ParamCheckOptions::default(), name, v, loc, 0.5)
    }

    #[test]
    fn failsafe_defeating_values_are_refused_by_name() {
        use ParamValue::{Float, Int};
        assert_eq!(verdict("COM_OF_LOSS_T", Float(1.0), false), Verdict::Ok);
        assert!(
            matches!(verdict("COM_OF_LOSS_T", Float(10.0), false), Verdict::Refuse(t) if t.starts_with("COM_OF_LOSS_T"))
        );
        assert!(matches!(
            verdict("COM_OF_LOSS_T", Float(0.3), false),
            Verdict::Warn(_)
        ));
        assert_eq!(verdict("COM_OBL_RC_ACT", Int(4), false), Verdict::Ok);
        for a in [6, 7] {
            assert!(
                matches!(verdict("COM_OBL_RC_ACT", Int(a), false), Verdict::Refuse(t) if t.contains("COM_OBL_RC_ACT"))
            );
        }
        assert!(matches!(
            verdict("COM_OBL_RC_ACT", Int(5), true),
            Verdict::Refuse(_)
        ));
        assert_eq!(verdict("COM_OBL_RC_ACT", Int(5), false), Verdict::Ok);
        assert!(matches!(
            verdict("COM_OBL_RC_ACT", Int(0), false),
            Verdict::Warn(_)
        ));
        assert_eq!(verdict("EKF2_EV_CTRL", Int(15), true), Verdict::Ok);
        assert!(
            matches!(verdict("EKF2_EV_CTRL", Float(15.0), true), Verdict::Refuse(t) if t.contains("byte-wise"))
        );
        assert!(matches!(
            verdict("MAV_1_FORWARD", Int(1), false),
            Verdict::Warn(_)
        ));
        assert_eq!(verdict("MAV_1_MODE", Int(2), false), Verdict::Ok);
        assert!(matches!(
            verdict("MAV_1_MODE", Int(0), false),
            Verdict::Warn(_)
        ));
    }

    #[test]
    fn localization_needs_px4_to_fuse_relax_odometry_without_gps() {
        use ParamValue::Int;
        let check_h = |ev: i32, gps: i32, hgt: i32| {
            let mut c = ParamCheck::new(ParamCheckOptions::default(), true, 0.5);
            c.reads = ParamCheckOptions::default()
                .wanted(true)
                .into_iter()
                .map(|(n, r)| (n, r, None))
                .collect();
            c.on_value("COM_OF_LOSS_T", ParamValue::Float(1.0));
            c.on_value("COM_OBL_RC_ACT", Int(4));
            c.on_value("EKF2_EV_CTRL", Int(ev));
            c.on_value("EKF2_GPS_CTRL", Int(gps));
            c.on_value("EKF2_HGT_REF", Int(hgt));
            for n in ["MAV_1_CONFIG", "MAV_1_MODE", "MAV_1_FORWARD"] {
                c.on_unanswered(n);
            }
            (c.refusals(), c.warnings())
        };
        let check = |ev: i32, gps: i32| check_h(ev, gps, 2);
        let (refused, _) = check(0, 0);
        assert_eq!(refused.len(), 1, "{refused:?}");
        assert!(refused[0].starts_with("EKF2_EV_CTRL is 0"), "{refused:?}");
        let (refused, warned) = check(0, 7);
        assert!(refused.is_empty(), "GPS flies: {refused:?}");
        assert!(
            warned.iter().any(|w| w.starts_with("EKF2_EV_CTRL")),
            "{warned:?}"
        );
        assert!(check(15, 0).0.is_empty());
        // Vision fused without GPS, but the height from GPS: refused, naming the parameter.
        let (refused, _) = check_h(9, 0, 1);
        assert_eq!(refused.len(), 1, "{refused:?}");
        assert!(
            refused[0].starts_with("EKF2_HGT_REF is 1 (GPS)"),
            "{refused:?}"
        );
        assert!(check_h(9, 0, 0).0.is_empty(), "the barometer is a height");
        assert!(check_h(9, 7, 1).0.is_empty(), "with GPS its height is fine");
        // A required parameter that PX4 never answered blocks.
        let mut c = ParamCheck::new(ParamCheckOptions::default(), false, 0.5);
        c.reads = vec![("COM_OBL_RC_ACT".into(), true, Some(None))];
        assert!(c.refusals()[0].contains("COM_OBL_RC_ACT could not be read"));
    }

    #[test]
    fn results_give_each_parameter_its_value_and_verdict() {
        use ParamValue::{Float, Int};
        let mut link = super::super::Link::new(Default::default());
        let mut c = ParamCheck::new(ParamCheckOptions::default(), true, 0.5);
        c.start(crate::time::Timestamp::ZERO, &mut link);
        c.on_value("COM_OF_LOSS_T", Float(10.0));
        c.on_value("COM_OBL_RC_ACT", Int(4));
        c.on_value("EKF2_EV_CTRL", Int(9));
        c.on_value("EKF2_GPS_CTRL", Int(0));
        c.on_value("EKF2_HGT_REF", Int(2));
        c.on_value("MAV_1_MODE", Int(2));
        assert!(!c.done(crate::time::Timestamp::ZERO));
        // WHEN the caller's time is up, THEN the rest count as unanswered
        c.give_up();
        assert!(c.done(crate::time::Timestamp::ZERO));
        let r = c.results();
        let names: Vec<&str> = r.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "COM_OF_LOSS_T",
                "COM_OBL_RC_ACT",
                "EKF2_EV_CTRL",
                "EKF2_GPS_CTRL",
                "EKF2_HGT_REF",
                "MAV_1_CONFIG",
                "MAV_1_MODE",
                "MAV_1_FORWARD",
                POSITION_SOURCE
            ]
        );
        assert!(matches!(r[0].verdict, Verdict::Refuse(_)));
        assert_eq!(r[0].value, Some(Float(10.0)));
        assert_eq!(r[1].verdict, Verdict::Ok);
        assert_eq!(r[5].value, None);
        assert!(matches!(&r[5].verdict, Verdict::Warn(t) if t.contains("could not be read")));
        assert_eq!(
            r[8].verdict,
            Verdict::Ok,
            "EKF2_EV_CTRL 9 fuses the position"
        );
        // The refusals and warnings are the results' own.
        assert_eq!(c.refusals().len(), 1);
        assert_eq!(c.warnings().len(), 2);
        // A check that is off reads nothing and judges nothing.
        let off = ParamCheck::new(
            ParamCheckOptions {
                enabled: false,
                ..Default::default()
            },
            true,
            0.5,
        );
        assert!(off.results().is_empty() && !off.enabled());
    }

    #[test]
    fn the_wanted_list_depends_on_the_mode_and_instance() {
        let opts = ParamCheckOptions {
            mavlink_instance: 2,
            ..ParamCheckOptions::default()
        };
        let names: Vec<String> = opts.wanted(false).into_iter().map(|(n, _)| n).collect();
        assert!(names.contains(&"MAV_2_FORWARD".to_string()));
        assert!(!names.contains(&"EKF2_EV_CTRL".to_string()));
        assert!(
            opts.wanted(true)
                .contains(&("EKF2_EV_CTRL".to_string(), true))
        );
    }
}
