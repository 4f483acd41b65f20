//! `relaxd check`, the preflight check: everything relaxd needs before a flight, each item
//! judged OK, WARN or FAIL from facts gathered beforehand.
//!
//! - this module: the facts ([`Facts`]) and their judging ([`judge`]) into [`Line`]s. Pure.
//! - [`lidar`], [`autopilot`]: sans-IO collectors that turn the lidar driver's output and the
//!   MAVLink session into facts, and say when each has waited long enough.
//! - [`probe`]: the tokio edge: opens the lidar's serial port and the MAVLink transport, drives
//!   both collectors under their deadlines, loads the survey map and the ONNX model.
//!
//! The check only reads. The lidar is started as relaxd starts it (the motor spins for the
//! measurement, and is stopped again); on the MAVLink link it sends its own heartbeat,
//! parameter reads (PARAM_REQUEST_READ), REQUEST_MESSAGE commands and the answers to PX4's
//! TIMESYNC and events protocol: never arming, a mode change, a setpoint, a stream-rate change
//! or any other command.

pub mod autopilot;
pub mod lidar;
pub mod probe;

use crate::autopilot::CommandOutcome;
use crate::autopilot::params::{POSITION_SOURCE, ParamCheck, ParamValue, Verdict};
use crate::frames::LidarMount;
use crate::lidar::{DeviceInfo, Health, HealthStatus};
use crate::mission::StartMode;
use crate::msg::{FlightMode, LandedState, Scan};
use std::f64::consts::PI;
use std::fmt;
use std::path::PathBuf;

/// How an item stands.
#[derive(Copy, Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    /// Ready.
    Ok,
    /// A flight could start, but look at it.
    Warn,
    /// No flight: the detail says what is wrong and what to do.
    Fail,
}

impl Level {
    /// The tag a line starts with, padded to four characters.
    pub fn tag(self) -> &'static str {
        match self {
            Level::Ok => "OK  ",
            Level::Warn => "WARN",
            Level::Fail => "FAIL",
        }
    }
}

/// One judged item: printed as `OK   <item>: <detail>` (or `WARN`, `FAIL`).
#[derive(Clone, Debug, PartialEq)]
pub struct Line {
    /// The verdict.
    pub level: Level,
    /// What was checked, e.g. `lidar health` or `param COM_OF_LOSS_T`.
    pub item: String,
    /// What was found; for WARN and FAIL also what to do.
    pub detail: String,
}

impl Line {
    fn new(level: Level, item: impl Into<String>, detail: impl Into<String>) -> Line {
        Line {
            level,
            item: item.into(),
            detail: detail.into(),
        }
    }

    fn ok(item: impl Into<String>, detail: impl Into<String>) -> Line {
        Line::new(Level::Ok, item, detail)
    }

    fn warn(item: impl Into<String>, detail: impl Into<String>) -> Line {
        Line::new(Level::Warn, item, detail)
    }

    fn fail(item: impl Into<String>, detail: impl Into<String>) -> Line {
        Line::new(Level::Fail, item, detail)
    }
}

impl fmt::Display for Line {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} {}: {}", self.level.tag(), self.item, self.detail)
    }
}

/// The judged check.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Report {
    /// One line per item, in the order checked.
    pub lines: Vec<Line>,
}

impl Report {
    /// Whether a flight could start: no item failed.
    pub fn flight_could_start(&self) -> bool {
        self.count(Level::Fail) == 0
    }

    /// How many lines have `level`.
    pub fn count(&self, level: Level) -> usize {
        self.lines.iter().filter(|l| l.level == level).count()
    }
}

/// Facts of one part of the check, or why that part was not checked.
#[derive(Clone, Debug, PartialEq)]
pub enum Gathered<T> {
    /// What was found.
    Facts(T),
    /// Not checked (e.g. its configuration section is invalid); judged FAIL.
    NotChecked(String),
}

/// Everything the check found.
#[derive(Clone, Debug)]
pub struct Facts {
    /// The configuration.
    pub config: ConfigFacts,
    /// The lidar.
    pub lidar: Gathered<LidarFacts>,
    /// PX4 over MAVLink.
    pub autopilot: Gathered<AutopilotFacts>,
    /// The survey map.
    pub map: Gathered<MapFacts>,
    /// The re-planner's model.
    pub model: Gathered<ModelFacts>,
}

/// The configuration as relaxd would run with it.
#[derive(Clone, Debug, PartialEq)]
pub struct ConfigFacts {
    /// The file read, or `built-in defaults`.
    pub source: String,
    /// Every problem relaxd would refuse to start with ([`crate::config::Config::validate`]
    /// and the start-mode rules), one per line; empty when valid.
    pub problems: Vec<String>,
    /// `mission.start`.
    pub start: StartMode,
    /// `mission.target_m`.
    pub target: Option<[f64; 2]>,
    /// `localization.enabled`.
    pub localization: bool,
}

/// One revolution measured.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Revolution {
    /// Time of its first sample, seconds on the check's clock.
    pub stamp_s: f64,
    /// Samples in it.
    pub samples: usize,
    /// Of those, real returns ([`crate::msg::ScanSample::is_valid`]).
    pub valid: usize,
}

/// What the lidar did.
#[derive(Clone, Debug, PartialEq)]
pub struct LidarFacts {
    /// `lidar.port`.
    pub port: String,
    /// `lidar.baud`.
    pub baud: u32,
    /// Why the port could not be opened (names the port).
    pub open_error: Option<String>,
    /// How long the A1 had to answer and start scanning, seconds.
    pub answer_wait_s: f64,
    /// GET_INFO's answer.
    pub info: Option<DeviceInfo>,
    /// GET_HEALTH's answer (the last one).
    pub health: Option<Health>,
    /// The scan stream's descriptor came.
    pub scan_started: bool,
    /// The revolutions of the measuring window, in order.
    pub revolutions: Vec<Revolution>,
    /// The measuring window, seconds.
    pub window_s: f64,
    /// The first revolution, in the body frame (the configured mount applied).
    pub one_scan: Option<Scan>,
    /// What the session reported going wrong (restart reasons, errors), oldest first.
    pub problems: Vec<String>,
    /// How the driver ended, when it failed (port closed, read error).
    pub driver_error: Option<String>,
    /// `[lidar.mount]`.
    pub mount: LidarMount,
    /// `mission.lidar_timeout_s`: a revolution slower than this counts as a lost lidar.
    pub lidar_timeout_s: f64,
}

/// PX4's AUTOPILOT_VERSION.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Version {
    /// `flight_sw_version`: major << 24 | minor << 16 | patch << 8 | type.
    pub flight_sw: u32,
    /// `flight_custom_version`: PX4 puts the first 8 bytes of its git hash here.
    pub custom: [u8; 8],
}

impl Version {
    /// (major, minor, patch).
    pub fn numbers(&self) -> (u8, u8, u8) {
        let v = self.flight_sw;
        ((v >> 24) as u8, (v >> 16) as u8, (v >> 8) as u8)
    }

    /// `v1.16.0 (release)`, with the custom version as text or hex when it has one.
    pub fn describe(&self) -> String {
        let (major, minor, patch) = self.numbers();
        let kind = match self.flight_sw & 0xff {
            0 => "dev",
            64..=127 => "alpha",
            128..=191 => "beta",
            192..=254 => "release candidate",
            _ => "release",
        };
        let mut s = format!("v{major}.{minor}.{patch} ({kind})");
        if self.custom.iter().any(|&b| b != 0) {
            let text = self.custom.iter().all(|b| b.is_ascii_graphic());
            let custom = if text {
                String::from_utf8_lossy(&self.custom).into_owned()
            } else {
                self.custom.iter().map(|b| format!("{b:02x}")).collect()
            };
            s.push_str(&format!(", custom version {custom}"));
        }
        s
    }
}

/// What PX4 says about its global position.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct GlobalFacts {
    /// GPS_RAW_INT: (fix_type, satellites visible).
    pub gps: Option<(u8, u8)>,
    /// HOME_POSITION came.
    pub home: bool,
    /// GPS_GLOBAL_ORIGIN came (the EKF's origin is set).
    pub origin: bool,
    /// GLOBAL_POSITION_INT came.
    pub global_position: bool,
}

/// What PX4 said once its heartbeat was heard.
#[derive(Clone, Debug)]
pub struct Heard {
    /// PX4's system id.
    pub system_id: u8,
    /// PX4's component id.
    pub component_id: u8,
    /// HEARTBEAT.autopilot is MAV_AUTOPILOT_PX4.
    pub px4: bool,
    /// Seconds from opening the link to the first heartbeat.
    pub after_s: f64,
    /// The flight mode.
    pub mode: Option<FlightMode>,
    /// Armed.
    pub armed: bool,
    /// EXTENDED_SYS_STATE's landed state.
    pub landed: LandedState,
    /// AUTOPILOT_VERSION, when it came.
    pub version: Option<Version>,
    /// How the REQUEST_MESSAGE for it ended (None: still waiting at the end).
    pub version_request: Option<CommandOutcome>,
    /// The parameter reads and their verdicts.
    pub params: ParamCheck,
    /// LOCAL_POSITION_NED came.
    pub local_position: bool,
    /// ATTITUDE came.
    pub attitude: bool,
    /// The global position.
    pub global: GlobalFacts,
    /// PX4's failing checks that block Offboard, the mode relax flies in (its health report,
    /// else unhealthy SYS_STATUS sensors), but for the missing offboard signal that relaxd's
    /// own setpoints provide; empty when it reported none.
    pub health: String,
    /// How long the check listened after the first heartbeat, seconds.
    pub listened_s: f64,
}

/// What the MAVLink link gave.
#[derive(Clone, Debug)]
pub struct AutopilotFacts {
    /// `autopilot.connection`.
    pub connection: String,
    /// Why the transport could not be opened (names the connection, address or device).
    pub open_error: Option<String>,
    /// How long the heartbeat was waited for, seconds.
    pub heartbeat_wait_s: f64,
    /// Why the transport failed while listening.
    pub io_error: Option<String>,
    /// `localization.enabled`: PX4 flies on relax's ODOMETRY, without GPS.
    pub localization: bool,
    /// What PX4 said (None: no heartbeat).
    pub heard: Option<Heard>,
}

/// The survey map.
#[derive(Clone, Debug, PartialEq)]
pub enum MapFacts {
    /// `planning.map` is unset.
    NotConfigured {
        /// `localization.enabled`, which needs a map.
        localization: bool,
    },
    /// Loaded, and the planner built on it.
    Loaded {
        /// The YAML file.
        path: PathBuf,
        /// Cells per row.
        width: u32,
        /// Rows.
        height: u32,
        /// Metres per cell.
        resolution_m: f64,
        /// `planning.planner`.
        planner: String,
        /// With localization on: whether the localizer could be built on it.
        localizer: Option<Result<(), String>>,
    },
    /// Could not be loaded (the error names the file).
    Failed(String),
}

/// The re-planner's model.
#[derive(Clone, Debug, PartialEq)]
pub enum ModelFacts {
    /// `policy.kind = "baseline"`: no model file.
    Baseline,
    /// The ONNX model loaded.
    Loaded {
        /// The file (or `builtin:d3qn`).
        file: String,
        /// The engine that runs it.
        engine: String,
    },
    /// Could not be loaded (the error names the file).
    Failed(String),
}

/// Judges everything found into one line per item.
pub fn judge(facts: &Facts) -> Report {
    let mut lines = judge_config(&facts.config);
    match &facts.lidar {
        Gathered::Facts(l) => lines.extend(judge_lidar(l)),
        Gathered::NotChecked(why) => lines.push(not_checked("lidar", why)),
    }
    match &facts.autopilot {
        Gathered::Facts(a) => lines.extend(judge_autopilot(a)),
        Gathered::NotChecked(why) => lines.push(not_checked("autopilot", why)),
    }
    match &facts.map {
        Gathered::Facts(m) => lines.push(judge_map(m)),
        Gathered::NotChecked(why) => lines.push(not_checked("map", why)),
    }
    match &facts.model {
        Gathered::Facts(m) => lines.push(judge_model(m)),
        Gathered::NotChecked(why) => lines.push(not_checked("model", why)),
    }
    Report { lines }
}

fn not_checked(item: &str, why: &str) -> Line {
    Line::fail(item, format!("not checked: {why}"))
}

/// The configuration: one OK line, or one FAIL line per problem.
pub fn judge_config(c: &ConfigFacts) -> Vec<Line> {
    if !c.problems.is_empty() {
        return c
            .problems
            .iter()
            .map(|p| Line::fail("config", format!("{}: {p}", c.source)))
            .collect();
    }
    let start = match c.start {
        StartMode::Pilot => "pilot",
        StartMode::Command => "command",
        StartMode::Auto => "auto",
    };
    let mission = match c.target {
        Some([x, y]) => format!("target ({x:.1}, {y:.1}), mission.start = {start}"),
        None => "no target: relaxd is a passenger (it never arms, takes Offboard or lands)".into(),
    };
    let mode = if c.localization {
        ", localization mode (no GPS: PX4 on relax's ODOMETRY)"
    } else {
        ""
    };
    vec![Line::ok(
        "config",
        format!("{}: valid; {mission}{mode}", c.source),
    )]
}

/// The lidar: the device, its health, the scan rate, the returns and the mount.
pub fn judge_lidar(l: &LidarFacts) -> Vec<Line> {
    if let Some(e) = &l.open_error {
        return vec![Line::fail(
            "lidar",
            format!(
                "{e}; check the device (ls -l /dev/ttyUSB* /dev/rplidar) and --serial / lidar.port"
            ),
        )];
    }
    let last_problem = || {
        l.driver_error
            .iter()
            .chain(l.problems.last())
            .next()
            .map(|p| format!(" (last: {p})"))
            .unwrap_or_default()
    };
    if l.info.is_none() && l.health.is_none() && !l.scan_started {
        return vec![Line::fail(
            "lidar",
            format!(
                "no answer from {} at {} baud within {:.0} s{}: is the A1 powered and on this port, and lidar.baud right (A1: 115200)?",
                l.port,
                l.baud,
                l.answer_wait_s,
                last_problem()
            ),
        )];
    }
    let mut lines = Vec::new();
    lines.push(match &l.info {
        Some(i) if i.is_a1() => Line::ok(
            "lidar",
            format!(
                "RPLIDAR A1 (model 0x{:02X}) firmware {}.{:02}, hardware {}, serial {} on {}",
                i.model,
                i.firmware.0,
                i.firmware.1,
                i.hardware,
                i.serial_hex(),
                l.port
            ),
        ),
        Some(i) => Line::warn(
            "lidar",
            format!(
                "model 0x{:02X} (firmware {}.{:02}) on {} is not an A1: relax's driver and timings are the A1's",
                i.model, i.firmware.0, i.firmware.1, l.port
            ),
        ),
        None => Line::fail(
            "lidar",
            format!(
                "no GET_INFO answer from {} within {:.0} s{}: power-cycle the A1",
                l.port,
                l.answer_wait_s,
                last_problem()
            ),
        ),
    });
    lines.push(match l.health {
        Some(Health {
            status: HealthStatus::Good,
            ..
        }) => Line::ok("lidar health", "Good"),
        Some(Health {
            status: HealthStatus::Warning,
            error_code,
        }) => Line::warn(
            "lidar health",
            format!(
                "Warning (error code 0x{error_code:04X}): the A1 scans but reports a problem; check its power supply and window"
            ),
        ),
        Some(Health {
            status: HealthStatus::Error,
            error_code,
        }) => Line::fail(
            "lidar health",
            format!(
                "Error (error code 0x{error_code:04X}), still after RESET: power-cycle the A1; replace it if it stays"
            ),
        ),
        None => Line::fail(
            "lidar health",
            format!("no GET_HEALTH answer from {}{}", l.port, last_problem()),
        ),
    });
    lines.push(judge_scan_rate(l, &last_problem()));
    if !l.revolutions.is_empty() {
        lines.push(judge_returns(&l.revolutions));
    }
    lines.push(judge_mount(&l.mount, l.one_scan.as_ref()));
    lines
}

/// Revolutions per second over the measured stamps (None below two revolutions).
fn scan_rate_hz(revs: &[Revolution]) -> Option<f64> {
    let (first, last) = (revs.first()?, revs.last()?);
    let span = last.stamp_s - first.stamp_s;
    (revs.len() >= 2 && span > 0.0).then(|| (revs.len() - 1) as f64 / span)
}

/// The A1's usual rotation rates, Hz (5.5 typical).
const A1_RATE_HZ: (f64, f64) = (4.0, 15.0);

fn judge_scan_rate(l: &LidarFacts, last_problem: &str) -> Line {
    const ITEM: &str = "lidar scan rate";
    if !l.scan_started {
        return Line::fail(
            ITEM,
            format!(
                "the A1 on {} answered but never started scanning within {:.0} s{last_problem}: power-cycle it",
                l.port, l.answer_wait_s
            ),
        );
    }
    let n = l.revolutions.len();
    let Some(hz) = scan_rate_hz(&l.revolutions) else {
        return Line::fail(
            ITEM,
            format!(
                "{n} revolution(s) in {:.1} s after the scan started{last_problem}: the motor does not turn or the data stops (USB power? the adapter's DTR motor line?)",
                if n == 0 { l.answer_wait_s } else { l.window_s }
            ),
        );
    };
    let restarts = if l.problems.is_empty() {
        String::new()
    } else {
        format!(
            "; the session restarted {} time(s), last: {}",
            l.problems.len(),
            l.problems[l.problems.len() - 1]
        )
    };
    let measured = format!("{hz:.1} Hz over {:.1} s ({n} revolutions)", l.window_s);
    if 1.0 / hz > l.lidar_timeout_s {
        Line::fail(
            ITEM,
            format!(
                "{measured}: a revolution takes longer than mission.lidar_timeout_s ({} s), relaxd would count the lidar as lost; check the motor",
                l.lidar_timeout_s
            ),
        )
    } else if !(A1_RATE_HZ.0..=A1_RATE_HZ.1).contains(&hz) || !l.problems.is_empty() {
        Line::warn(
            ITEM,
            format!(
                "{measured}{restarts}{}",
                if (A1_RATE_HZ.0..=A1_RATE_HZ.1).contains(&hz) {
                    ""
                } else {
                    ": outside the A1's usual 5-10 Hz; check the motor and its supply"
                }
            ),
        )
    } else {
        Line::ok(ITEM, measured)
    }
}

fn judge_returns(revs: &[Revolution]) -> Line {
    const ITEM: &str = "lidar returns";
    let mut valid: Vec<usize> = revs.iter().map(|r| r.valid).collect();
    valid.sort_unstable();
    let mut samples: Vec<usize> = revs.iter().map(|r| r.samples).collect();
    samples.sort_unstable();
    let median = |v: &[usize]| v[v.len() / 2];
    let (lo, hi) = (valid[0], valid[valid.len() - 1]);
    if hi == 0 {
        Line::warn(
            ITEM,
            format!(
                "no valid return in {} revolutions of about {} samples: nothing within the A1's 12 m, or its window is covered",
                revs.len(),
                median(&samples)
            ),
        )
    } else {
        Line::ok(
            ITEM,
            format!(
                "{} valid of {} samples per revolution (min {lo}, max {hi}, {} revolutions)",
                median(&valid),
                median(&samples),
                revs.len()
            ),
        )
    }
}

/// The mount in words.
pub fn describe_mount(m: &LidarMount) -> String {
    let zero = if m.yaw_deg == 0.0 {
        "the A1's 0° on the nose".to_string()
    } else {
        format!(
            "the A1's 0° at {:.1}° counter-clockwise of the nose",
            m.yaw_deg
        )
    };
    let side = if m.upside_down {
        "upside down"
    } else {
        "upright"
    };
    let identity = if m.is_identity() {
        " (the default)"
    } else {
        ""
    };
    format!(
        "{side}, {zero}, centre {:.2} m forward and {:.2} m left of the reference point{identity}",
        m.x_m, m.y_m
    )
}

/// Returns a quarter needs before [`nearest_by_quarter`] names its nearest range: the
/// [`NEAREST_OF`]-th closest, so that a lone speckle (the A1's spurious short readings) does
/// not count, while a hand held in front of the lidar does.
pub const NEAREST_OF: usize = 3;

/// The nearest range in each quarter around the vehicle (body frame): ahead, left, behind,
/// right, each 90° wide centred on its direction; the [`NEAREST_OF`]-th closest valid return,
/// None when the quarter has fewer.
pub fn nearest_by_quarter(scan: &Scan) -> [Option<f32>; 4] {
    let mut ranges: [Vec<f32>; 4] = Default::default();
    for s in scan.samples.iter().filter(|s| s.is_valid()) {
        let a = (s.angle_rad as f64).rem_euclid(2.0 * PI);
        let q = (((a + PI / 4.0) / (PI / 2.0)).floor() as usize) % 4;
        ranges[q].push(s.range_m);
    }
    ranges.map(|mut r| {
        r.sort_by(f32::total_cmp);
        r.get(NEAREST_OF - 1).copied()
    })
}

fn judge_mount(m: &LidarMount, scan: Option<&Scan>) -> Line {
    let mount = describe_mount(m);
    let Some(scan) = scan else {
        return Line::ok("lidar mount", format!("{mount}; no scan to apply it to"));
    };
    let q = nearest_by_quarter(scan);
    let r = |v: Option<f32>| v.map_or("-".to_string(), |r| format!("{r:.2} m"));
    Line::ok(
        "lidar mount",
        format!(
            "{mount}; one scan in the body frame, nearest ahead {}, left {}, behind {}, right {} (hold a hand in front of the nose to see the mount is right)",
            r(q[0]),
            r(q[1]),
            r(q[2]),
            r(q[3])
        ),
    )
}

/// PX4: the heartbeat, its version, the parameters, its position, armed, its health.
pub fn judge_autopilot(a: &AutopilotFacts) -> Vec<Line> {
    if let Some(e) = &a.open_error {
        return vec![Line::fail(
            "autopilot",
            format!("{e}; check --mavlink / autopilot.connection"),
        )];
    }
    let Some(h) = &a.heard else {
        let io = a
            .io_error
            .as_ref()
            .map(|e| format!(" ({e})"))
            .unwrap_or_default();
        return vec![Line::fail(
            "autopilot",
            format!(
                "no heartbeat on {} within {:.0} s{io}: is PX4 running and sending to this port? (serial: TX to RX, SER_TEL2_BAUD, MAV_1_CONFIG; SITL: udpin:0.0.0.0:14540)",
                a.connection, a.heartbeat_wait_s
            ),
        )];
    };
    let mut lines = Vec::new();
    let mode = h.mode.map_or("unknown".to_string(), |m| format!("{m:?}"));
    let who = format!(
        "system {} component {} on {}, heard after {:.1} s, mode {mode}",
        h.system_id, h.component_id, a.connection, h.after_s
    );
    lines.push(if h.px4 {
        Line::ok("autopilot", format!("PX4, {who}"))
    } else {
        Line::warn(
            "autopilot",
            format!("not PX4 ({who}): relax follows PX4's rules and parameters"),
        )
    });
    if let Some(e) = &a.io_error {
        lines.push(Line::fail(
            "autopilot",
            format!("the link {} failed while listening: {e}", a.connection),
        ));
    }
    lines.push(match (&h.version, h.version_request) {
        (Some(v), _) if v.numbers() < (1, 16, 0) => Line::warn(
            "autopilot version",
            format!(
                "PX4 {}: relax follows PX4 v1.16's rules (offboard, events); older firmware is untested",
                v.describe()
            ),
        ),
        (Some(v), _) => Line::ok("autopilot version", format!("PX4 {}", v.describe())),
        (None, r) => Line::warn(
            "autopilot version",
            format!(
                "no AUTOPILOT_VERSION within {:.0} s (REQUEST_MESSAGE {}): the firmware version is unknown",
                h.listened_s,
                r.map_or("unanswered".to_string(), |r| format!("{r:?}"))
            ),
        ),
    });
    lines.extend(judge_params(&h.params));
    lines.push(if h.local_position {
        Line::ok("local position", "PX4 streams LOCAL_POSITION_NED")
    } else if a.localization {
        Line::ok(
            "local position",
            "none yet: in localization mode PX4 gets it from relaxd's ODOMETRY once relaxd runs",
        )
    } else {
        Line::fail(
            "local position",
            format!(
                "no LOCAL_POSITION_NED within {:.0} s: PX4 has no local position (no GPS fix yet? EKF2 not aligned?); relaxd waits for one before it flies",
                h.listened_s
            ),
        )
    });
    lines.push(if h.attitude {
        Line::ok("attitude", "PX4 streams ATTITUDE")
    } else {
        Line::fail(
            "attitude",
            format!(
                "no ATTITUDE within {:.0} s: relaxd waits for it; set MAV_1_MODE 2 (Onboard) on the companion's link",
                h.listened_s
            ),
        )
    });
    lines.push(judge_global(&h.global, a.localization, h.listened_s));
    let landed = match h.landed {
        LandedState::Undefined => "landed state unknown",
        LandedState::OnGround => "on the ground",
        LandedState::InAir => "in the air",
        LandedState::Takeoff => "taking off",
        LandedState::Landing => "landing",
    };
    lines.push(if h.armed {
        Line::warn(
            "armed",
            format!(
                "ARMED ({landed}, mode {mode}): the check commanded nothing; relaxd started now commands nothing either until the pilot switches to Offboard"
            ),
        )
    } else {
        Line::ok("armed", format!("disarmed, {landed}"))
    });
    lines.push(if h.health.is_empty() {
        Line::ok("px4 health", "no failing check reported")
    } else {
        Line::warn(
            "px4 health",
            format!(
                "PX4 reports: {}; it may refuse to arm until these clear",
                h.health
            ),
        )
    });
    lines
}

/// One line per parameter read, with the parameter check's own verdicts.
pub fn judge_params(p: &ParamCheck) -> Vec<Line> {
    if !p.enabled() {
        return vec![Line::warn(
            "params",
            "not checked (autopilot.params.enabled = false): PX4's failsafe parameters are not read",
        )];
    }
    p.results()
        .into_iter()
        .map(|r| {
            let item = if r.name == POSITION_SOURCE {
                r.name.clone()
            } else {
                format!("param {}", r.name)
            };
            match r.verdict {
                Verdict::Ok => Line::ok(item, ok_param_detail(&r.name, r.value)),
                Verdict::Warn(t) => Line::warn(item, t),
                Verdict::Refuse(t) => {
                    Line::fail(item, format!("{t} (relaxd would not take control)"))
                }
            }
        })
        .collect()
}

fn ok_param_detail(name: &str, value: Option<ParamValue>) -> String {
    match (name, value) {
        (POSITION_SOURCE, _) => "PX4 has a horizontal position source for the flight".into(),
        ("COM_OF_LOSS_T", Some(v)) => format!("{v} s"),
        ("COM_OBL_RC_ACT", Some(ParamValue::Int(4))) => "4 (Land mode on offboard loss)".into(),
        (_, Some(v)) => v.to_string(),
        (_, None) => "not read".into(),
    }
}

fn judge_global(g: &GlobalFacts, localization: bool, listened_s: f64) -> Line {
    const ITEM: &str = "global position";
    let mut have = Vec::new();
    if let Some((fix, sats)) = g.gps {
        let kind = match fix {
            0 => "no GPS",
            1 => "no fix",
            2 => "2D fix",
            3 => "3D fix",
            4 => "DGPS fix",
            5 => "RTK float",
            6 => "RTK fixed",
            7 => "static fix",
            8 => "PPP fix",
            _ => "unknown fix type",
        };
        have.push(format!("GPS {kind} ({sats} satellites)"));
    }
    if g.home {
        have.push("home set".into());
    }
    if g.origin {
        have.push("EKF origin set".into());
    }
    if g.global_position {
        have.push("GLOBAL_POSITION_INT".into());
    }
    let fix3d = g.gps.is_some_and(|(fix, _)| fix >= 3);
    let global = fix3d || g.home || g.origin || g.global_position;
    let detail = have.join(", ");
    if global {
        Line::ok(ITEM, detail)
    } else if localization {
        Line::ok(
            ITEM,
            format!(
                "none{}: not needed, localization mode flies on relax's ODOMETRY",
                if detail.is_empty() {
                    String::new()
                } else {
                    format!(" ({detail})")
                }
            ),
        )
    } else {
        Line::warn(
            ITEM,
            format!(
                "no GPS fix, home or EKF origin within {listened_s:.0} s{}: PX4's Hold and Return need a global position; outdoors, wait for the GPS fix",
                if detail.is_empty() {
                    String::new()
                } else {
                    format!(" ({detail})")
                }
            ),
        )
    }
}

/// The survey map.
pub fn judge_map(m: &MapFacts) -> Line {
    const ITEM: &str = "map";
    match m {
        MapFacts::NotConfigured { localization: true } => Line::fail(
            ITEM,
            "localization.enabled needs planning.map (or --map): the survey map to localize in",
        ),
        MapFacts::NotConfigured {
            localization: false,
        } => Line::ok(
            ITEM,
            "none configured (planning.map): the navigator steers straight for the target",
        ),
        MapFacts::Loaded {
            localizer: Some(Err(e)),
            path,
            ..
        } => Line::fail(
            ITEM,
            format!(
                "{}: localization map: {e}; survey again or use a map relaxd made",
                path.display()
            ),
        ),
        MapFacts::Loaded {
            path,
            width,
            height,
            resolution_m,
            planner,
            localizer,
        } => Line::ok(
            ITEM,
            format!(
                "{}: {width} x {height} cells of {resolution_m} m ({:.1} x {:.1} m), planner {planner}{}",
                path.display(),
                *width as f64 * resolution_m,
                *height as f64 * resolution_m,
                if localizer.is_some() {
                    ", localizer ready"
                } else {
                    ""
                }
            ),
        ),
        MapFacts::Failed(e) => Line::fail(
            ITEM,
            format!(
                "{e}; check both files of the map (YAML and PGM) are there and readable, or fix --map / planning.map"
            ),
        ),
    }
}

/// The re-planner's model.
pub fn judge_model(m: &ModelFacts) -> Line {
    const ITEM: &str = "model";
    match m {
        ModelFacts::Baseline => Line::ok(
            ITEM,
            "none needed (policy.kind = \"baseline\": the reactive rule)",
        ),
        ModelFacts::Loaded { file, engine } => Line::ok(ITEM, format!("{file}, engine {engine}")),
        ModelFacts::Failed(e) => Line::fail(
            ITEM,
            format!("{e}; use model = \"builtin:d3qn\" or a model made by `relax train`"),
        ),
    }
}

#[cfg(test)]
mod tests;
