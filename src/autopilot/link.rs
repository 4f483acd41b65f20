//! The MAVLink session with PX4, sans-IO (quinn style): feed it received messages with
//! [`Link::handle_message`] and the passage of time with [`Link::handle_timeout`]; take what it
//! wants to send with [`Link::poll_transmit`] / [`Link::poll_transmit_frame`], what happened with
//! [`Link::poll_event`], and when to wake it next with [`Link::poll_timeout`].
//!
//! What it does (PX4 behaviour per `docs/px4-behaviour.md`):
//! - sends our HEARTBEAT at 1 Hz (ONBOARD_CONTROLLER, autopilot INVALID, our system id = the
//!   autopilot's, component 191) so PX4 sees an onboard controller;
//! - learns the autopilot's system/component id from its first HEARTBEAT, reports
//!   [`LinkEvent::Connected`], [`LinkEvent::HeartbeatLost`] and [`LinkEvent::Regained`];
//! - turns telemetry into a [`VehicleState`] in our ENU/FLU frames (conversions from
//!   [`crate::frames`]);
//! - asks PX4 for the streams we need with SET_MESSAGE_INTERVAL, each retried until ACKed;
//! - sends commands as COMMAND_LONG with retries, one outstanding per MAV_CMD, and reports each
//!   outcome as [`LinkEvent::CommandResult`];
//! - streams the latest offboard setpoint at `setpoint_hz` while the caller keeps refreshing it,
//!   and stops (so PX4's own offboard-loss failsafe takes over) when the caller goes quiet;
//! - answers PX4's TIMESYNC requests; sends STATUSTEXT, OBSTACLE_DISTANCE and ODOMETRY on demand;
//! - with MAVLink 2 signing on ([`Link::enable_signing`]): signs every frame, sends PX4 the key
//!   with SETUP_SIGNING once connected, obeys only correctly signed commands to its own
//!   component (frames fed with [`Link::handle_frame`]), and reports what it refused.

use std::collections::{BTreeSet, VecDeque};
use std::time::Duration;

use mavlink::MavHeader;
use mavlink::dialects::common::*;
use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::frames;
use crate::msg::{FlightMode, LandedState, Setpoint, Severity, VehicleState};
use crate::time::{Timestamp, earliest};

use super::events::{Px4Events, unhealthy_sensors};
use super::params::ParamValue;
use super::signing::{SignatureCheck, Signer, SigningEpoch, SigningKey, SigningOptions, Verifier};
use super::wire;

/// MAV_COMP_ID_ONBOARD_COMPUTER.
pub const COMP_ID_ONBOARD_COMPUTER: u8 = 191;
/// MAVLink message ids we ask PX4 to stream.
pub mod msg_id {
    /// SYS_STATUS.
    pub const SYS_STATUS: u32 = 1;
    /// ATTITUDE.
    pub const ATTITUDE: u32 = 30;
    /// LOCAL_POSITION_NED.
    pub const LOCAL_POSITION_NED: u32 = 32;
    /// GPS_GLOBAL_ORIGIN (asked for with REQUEST_MESSAGE: PX4 sends it when it changes).
    pub const GPS_GLOBAL_ORIGIN: u32 = 49;
    /// BATTERY_STATUS.
    pub const BATTERY_STATUS: u32 = 147;
    /// HOME_POSITION.
    pub const HOME_POSITION: u32 = 242;
    /// EXTENDED_SYS_STATE.
    pub const EXTENDED_SYS_STATE: u32 = 245;
}
/// PX4's magic param2 of COMPONENT_ARM_DISARM that forces the action.
const FORCE_MAGIC: f32 = 21196.0;
/// How long an IN_PROGRESS command may stay open before it is reported as timed out.
const IN_PROGRESS_TIMEOUT: Duration = Duration::from_secs(10);
/// How long after its ACK a command's result may still be contradicted by a second ACK: some
/// PX4 v1.16 builds ACK DO_SET_MODE twice, ACCEPTED at once and Commander's result after it
/// (PX4 pull requests 24704 and 27343).
const SECOND_ACK_WINDOW: Duration = Duration::from_secs(1);
/// How many of PX4's recent events to ask for again at connection (its last health report).
const EVENT_REPLAY: u16 = 24;
/// Position + yaw (ignore velocity, acceleration, yaw rate): MAVSDK's and PX4's 0x09F8.
pub const TYPE_MASK_POSITION: u16 = 2552;
/// Velocity + yaw (ignore position, acceleration, yaw rate).
pub const TYPE_MASK_VELOCITY: u16 = 1 | 2 | 4 | 64 | 128 | 256 | 2048;
/// OBSTACLE_DISTANCE: bins, bin width, and the "unknown" value.
pub const OBSTACLE_BINS: usize = 72;
/// Width of one OBSTACLE_DISTANCE bin, degrees.
pub const OBSTACLE_BIN_DEG: f64 = 5.0;
/// OBSTACLE_DISTANCE value for "no information about this direction".
pub const OBSTACLE_UNKNOWN: u16 = u16::MAX;
/// Longest STATUSTEXT we split into chunks (more is cut).
pub const STATUSTEXT_MAX_CHUNKS: usize = 8;

/// One stream we ask the autopilot for.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MessageInterval {
    /// MAVLink message id (e.g. 245 EXTENDED_SYS_STATE).
    pub msg_id: u32,
    /// Rate, Hz (> 0; 0 or less asks PX4 to stop the stream).
    pub hz: f32,
}

/// Settings of the MAVLink session: the `[autopilot]` section of the daemon configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LinkOptions {
    /// Our system id (1-255). Unset: use the autopilot's, learned from its heartbeat (MAVLink's
    /// rule for a companion of that vehicle); 1 until then.
    pub system_id: Option<u8>,
    /// Our component id (1-255); 191 = MAV_COMP_ID_ONBOARD_COMPUTER.
    pub component_id: u8,
    /// Rate of our own HEARTBEAT, Hz (0.2-10).
    pub heartbeat_hz: f64,
    /// The autopilot counts as lost after this long without its HEARTBEAT, seconds (1-30).
    pub heartbeat_timeout_s: f64,
    /// A command is resent when no COMMAND_ACK came within this, seconds (0.05-5).
    pub command_timeout_s: f64,
    /// Resends of a command before it is reported as timed out (0-10).
    pub command_retries: u32,
    /// Rate of the offboard setpoint stream, Hz (PX4 needs > 2; 10-50 is usual).
    pub setpoint_hz: f64,
    /// The stream stops when the caller has not refreshed the setpoint for this long, seconds
    /// (0.1-0.9: below PX4's COM_OF_LOSS_T of 1 s, so PX4 sees the loss promptly).
    pub setpoint_liveness_s: f64,
    /// Streams requested with SET_MESSAGE_INTERVAL on every (re)connection.
    pub message_intervals: Vec<MessageInterval>,
    /// Answer the autopilot's TIMESYNC requests.
    pub answer_timesync: bool,
}

impl Default for LinkOptions {
    fn default() -> Self {
        Self {
            system_id: None,
            component_id: COMP_ID_ONBOARD_COMPUTER,
            heartbeat_hz: 1.0,
            heartbeat_timeout_s: 3.0,
            command_timeout_s: 0.5,
            command_retries: 3,
            setpoint_hz: 20.0,
            setpoint_liveness_s: 0.5,
            message_intervals: vec![
                MessageInterval {
                    msg_id: msg_id::EXTENDED_SYS_STATE,
                    hz: 5.0,
                },
                MessageInterval {
                    msg_id: msg_id::HOME_POSITION,
                    hz: 1.0,
                },
                MessageInterval {
                    msg_id: msg_id::SYS_STATUS,
                    hz: 2.0,
                },
                MessageInterval {
                    msg_id: msg_id::LOCAL_POSITION_NED,
                    hz: 30.0,
                },
                MessageInterval {
                    msg_id: msg_id::ATTITUDE,
                    hz: 50.0,
                },
            ],
            answer_timesync: true,
        }
    }
}

impl LinkOptions {
    /// Problems with the values, each naming its key under `autopilot.link`. Every period and
    /// timeout here becomes a `Duration`, so each must be a finite number in its range.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        if self.system_id == Some(0) {
            p.push("autopilot.link.system_id must be within 1..=255 (or unset)".into());
        }
        if self.component_id == 0 {
            p.push("autopilot.link.component_id must be within 1..=255".into());
        }
        // (key, value, low, high, unit); `contains` is false for NaN and infinities here.
        for (key, v, lo, hi, unit) in [
            ("heartbeat_hz", self.heartbeat_hz, 0.2, 10.0, "Hz"),
            (
                "heartbeat_timeout_s",
                self.heartbeat_timeout_s,
                1.0,
                30.0,
                "s",
            ),
            ("command_timeout_s", self.command_timeout_s, 0.05, 5.0, "s"),
            (
                "setpoint_liveness_s",
                self.setpoint_liveness_s,
                0.1,
                0.9,
                "s",
            ),
        ] {
            if !(lo..=hi).contains(&v) {
                p.push(format!(
                    "autopilot.link.{key} must be within {lo}..={hi} {unit}, got {v}"
                ));
            }
        }
        // PX4 leaves Offboard below 2 Hz of setpoints.
        if !(self.setpoint_hz > 2.0 && self.setpoint_hz <= 100.0) {
            p.push(format!(
                "autopilot.link.setpoint_hz must be > 2 and <= 100 Hz (PX4 needs more than 2), got {}",
                self.setpoint_hz
            ));
        }
        if self.command_retries > 10 {
            p.push(format!(
                "autopilot.link.command_retries must be within 0..=10, got {}",
                self.command_retries
            ));
        }
        for (i, m) in self.message_intervals.iter().enumerate() {
            // 0 or less stops the stream; above that the interval is 1e6 / hz microseconds.
            if !(m.hz.is_finite() && m.hz <= 1000.0) {
                p.push(format!(
                    "autopilot.link.message_intervals[{i}].hz must be a number <= 1000 Hz (<= 0 stops the stream), got {}",
                    m.hz
                ));
            }
        }
        p
    }
}

/// Something we ask the autopilot to do.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Command {
    /// COMPONENT_ARM_DISARM(1).
    Arm,
    /// COMPONENT_ARM_DISARM(0); PX4 refuses it unless landed.
    Disarm,
    /// COMPONENT_ARM_DISARM(0, 21196): disarm even in the air (the motors stop).
    ForceDisarm,
    /// DO_SET_MODE(1 = custom, main mode, sub mode).
    SetMode(FlightMode),
    /// NAV_TAKEOFF. `altitude_m` is metres above home (needs HOME_POSITION; without it PX4's
    /// default MIS_TAKEOFF_ALT is used); `None` uses PX4's default.
    Takeoff {
        /// Metres above home.
        altitude_m: Option<f32>,
    },
    /// NAV_LAND at the current position.
    Land,
    /// NAV_RETURN_TO_LAUNCH.
    ReturnToLaunch,
    /// SET_MESSAGE_INTERVAL(msg_id, 1e6 / hz µs; hz <= 0 stops the stream).
    SetMessageInterval {
        /// MAVLink message id.
        msg_id: u32,
        /// Rate, Hz.
        hz: f32,
    },
    /// REQUEST_MESSAGE(msg_id): PX4 sends it once, before the ACK.
    RequestMessage(u32),
}

impl Command {
    fn mav_cmd(&self) -> MavCmd {
        match self {
            Command::Arm | Command::Disarm | Command::ForceDisarm => {
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM
            }
            Command::SetMode(_) => MavCmd::MAV_CMD_DO_SET_MODE,
            Command::Takeoff { .. } => MavCmd::MAV_CMD_NAV_TAKEOFF,
            Command::Land => MavCmd::MAV_CMD_NAV_LAND,
            Command::ReturnToLaunch => MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH,
            Command::SetMessageInterval { .. } => MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            Command::RequestMessage(_) => MavCmd::MAV_CMD_REQUEST_MESSAGE,
        }
    }

    /// param1..param7.
    fn params(&self, home_amsl_m: Option<f64>) -> [f32; 7] {
        let nan = f32::NAN;
        match *self {
            Command::Arm => [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            Command::Disarm => [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            Command::ForceDisarm => [0.0, FORCE_MAGIC, 0.0, 0.0, 0.0, 0.0, 0.0],
            Command::SetMode(mode) => {
                let (main, sub) = px4_main_sub(mode);
                [1.0, main as f32, sub as f32, 0.0, 0.0, 0.0, 0.0]
            }
            Command::Takeoff { altitude_m } => {
                // PX4 reads param7 as AMSL; NaN means "default takeoff altitude".
                let alt = match (altitude_m, home_amsl_m) {
                    (Some(rel), Some(home)) => (home + rel as f64) as f32,
                    _ => nan,
                };
                [0.0, 0.0, 0.0, nan, nan, nan, alt]
            }
            Command::Land => [0.0, 0.0, 0.0, nan, nan, nan, nan],
            Command::ReturnToLaunch => [0.0; 7],
            Command::SetMessageInterval { msg_id, hz } => {
                let interval_us = if hz > 0.0 { 1e6 / hz } else { -1.0 };
                [msg_id as f32, interval_us, nan, nan, nan, nan, nan]
            }
            Command::RequestMessage(id) => [id as f32, nan, nan, nan, nan, nan, nan],
        }
    }
}

/// PX4 custom mode numbers of a [`FlightMode`]: (main mode, sub mode).
pub fn px4_main_sub(mode: FlightMode) -> (u8, u8) {
    match mode {
        FlightMode::Manual => (1, 0),
        FlightMode::Altitude => (2, 0),
        FlightMode::Position => (3, 0),
        FlightMode::Hold => (4, 3),
        FlightMode::Takeoff => (4, 2),
        FlightMode::Mission => (4, 4),
        FlightMode::Return => (4, 5),
        FlightMode::Land => (4, 6),
        FlightMode::Acro => (5, 0),
        FlightMode::Offboard => (6, 0),
        FlightMode::Stabilized => (7, 0),
        FlightMode::Other(custom) => (((custom >> 16) & 0xFF) as u8, (custom >> 24) as u8),
    }
}

/// HEARTBEAT.custom_mode (PX4: `main << 16 | sub << 24`) into a [`FlightMode`].
pub fn flight_mode_from_custom(custom_mode: u32) -> FlightMode {
    let main = (custom_mode >> 16) & 0xFF;
    let sub = custom_mode >> 24;
    match (main, sub) {
        (1, _) => FlightMode::Manual,
        (2, _) => FlightMode::Altitude,
        (3, 0) => FlightMode::Position,
        (4, 2) => FlightMode::Takeoff,
        (4, 3) => FlightMode::Hold,
        (4, 4) => FlightMode::Mission,
        (4, 5) => FlightMode::Return,
        (4, 6) => FlightMode::Land,
        (5, _) => FlightMode::Acro,
        (6, _) => FlightMode::Offboard,
        (7, _) => FlightMode::Stabilized,
        _ => FlightMode::Other(custom_mode),
    }
}

/// Handle of one issued command, echoed in its [`LinkEvent::CommandResult`].
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct CommandId(pub u64);

/// How a command ended (MAV_RESULT, plus our own timeout).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum CommandOutcome {
    /// MAV_RESULT_ACCEPTED.
    Accepted,
    /// MAV_RESULT_TEMPORARILY_REJECTED (e.g. a mode switch PX4 denied right now).
    TemporarilyRejected,
    /// MAV_RESULT_DENIED.
    Denied,
    /// MAV_RESULT_UNSUPPORTED (or any other result code we do not expect from PX4).
    Unsupported,
    /// MAV_RESULT_FAILED.
    Failed,
    /// MAV_RESULT_IN_PROGRESS: a final result follows.
    InProgress,
    /// No ACK after all retries.
    Timeout,
}

impl CommandOutcome {
    fn from_result(r: MavResult) -> Self {
        match r {
            MavResult::MAV_RESULT_ACCEPTED => Self::Accepted,
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED => Self::TemporarilyRejected,
            MavResult::MAV_RESULT_DENIED => Self::Denied,
            MavResult::MAV_RESULT_FAILED => Self::Failed,
            MavResult::MAV_RESULT_IN_PROGRESS => Self::InProgress,
            _ => Self::Unsupported,
        }
    }
}

/// Something the session wants the caller to know.
#[derive(Clone, Debug, PartialEq)]
pub enum LinkEvent {
    /// First HEARTBEAT from an autopilot: these are its ids.
    Connected {
        /// Autopilot system id.
        system_id: u8,
        /// Autopilot component id.
        component_id: u8,
    },
    /// No HEARTBEAT for `heartbeat_timeout_s`.
    HeartbeatLost,
    /// HEARTBEATs again after [`LinkEvent::HeartbeatLost`].
    Regained,
    /// A command issued with [`Link::command`] ended (or reported progress).
    CommandResult {
        /// The handle [`Link::command`] returned.
        id: CommandId,
        /// The command.
        command: Command,
        /// What happened.
        result: CommandOutcome,
    },
    /// A stream request from [`LinkOptions::message_intervals`] was refused or never ACKed.
    MessageIntervalFailed {
        /// Message id.
        msg_id: u32,
        /// PX4's answer (or Timeout).
        result: CommandOutcome,
    },
    /// The setpoint stream stopped because the caller did not refresh it in time.
    SetpointStreamStopped,
    /// HEARTBEAT.base_mode armed flag changed.
    ArmedChanged(bool),
    /// HEARTBEAT.custom_mode changed (also reported for the first heartbeat).
    ModeChanged(FlightMode),
    /// EXTENDED_SYS_STATE.landed_state changed.
    LandedChanged(LandedState),
    /// PX4's global origin (GPS_GLOBAL_ORIGIN) was heard for the first time, or moved.
    GlobalOrigin(crate::frames::Geodetic),
    /// An event from PX4 (the MAVLink events protocol), decoded with PX4's own definitions:
    /// what a ground station would show. Checks of PX4's health report are not reported one by
    /// one; [`Link::refusal_reason`] gives them when PX4 refuses something.
    Px4Event {
        /// Severity (the event's external log level).
        severity: Severity,
        /// PX4's text with its arguments.
        text: String,
    },
    /// A parameter read with [`Link::read_param`] came back.
    Param {
        /// PX4's name.
        name: String,
        /// The value, integers decoded byte-wise.
        value: ParamValue,
    },
    /// A parameter read got no answer after all retries (PX4 does not have it).
    ParamUnanswered {
        /// PX4's name.
        name: String,
    },
    /// A COMMAND_LONG addressed to relaxd's own component (e.g. MAV_CMD_MISSION_START from a
    /// ground station, forwarded by PX4); answer it with [`Link::answer_command`].
    CommandReceived {
        /// Sender's system id.
        from_system: u8,
        /// Sender's component id.
        from_component: u8,
        /// The command.
        command: MavCmd,
        /// param1..param7.
        params: [f32; 7],
        /// The `confirmation` field (0 on the first send, more on resends).
        confirmation: u8,
    },
    /// Signing is on and a frame was refused (a command to relaxd not correctly signed, or
    /// telemetry that must be signed and was not). Reported once per source, reason, and
    /// whether it was a command to relaxd; every refusal is counted in [`Link::signing_stats`].
    FrameRefused {
        /// Sender's system id.
        from_system: u8,
        /// Sender's component id.
        from_component: u8,
        /// The message's MAVLink name.
        message: &'static str,
        /// Why.
        why: SignatureCheck,
    },
    /// A STATUSTEXT from the autopilot (chunks are not reassembled; NULs removed).
    StatusText {
        /// Severity.
        severity: Severity,
        /// Text, verbatim (PX4's trailing tab kept).
        text: String,
    },
}

/// Input for an ODOMETRY message (external position for PX4's EKF2), in our frames.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct OdometryInput {
    /// When the pose was, on relaxd's clock; sent on PX4's clock ([`Link::px4_time_us`]).
    pub stamp: Timestamp,
    /// Position in the map frame, ENU metres.
    pub position: Vector3<f64>,
    /// Roll (FLU), radians.
    pub roll: f64,
    /// Pitch (FLU), radians.
    pub pitch: f64,
    /// Heading, radians counter-clockwise from east.
    pub yaw: f64,
    /// Position variance, m² (x and y; NaN = unknown).
    pub var_xy_m2: f32,
    /// Height variance, m² (NaN = unknown).
    pub var_z_m2: f32,
    /// Heading variance, rad² (NaN = unknown).
    pub var_yaw_rad2: f32,
    /// Incremented whenever the localizer jumps (relocalization): PX4 resets its fusion then.
    pub reset_counter: u8,
    /// Quality 0-100 (%), -1 = failed, 0 = unknown.
    pub quality: i8,
    /// Send the pose in MAV_FRAME_LOCAL_FRD (true, a world frame not aligned with north, what a
    /// map without compass gives) or MAV_FRAME_LOCAL_NED (false).
    pub local_frd: bool,
}

#[derive(Clone, Debug)]
struct Pending {
    id: CommandId,
    command: Command,
    mav_cmd: MavCmd,
    /// Internal SET_MESSAGE_INTERVAL from the options (reported as MessageIntervalFailed).
    interval_of: Option<u32>,
    /// Times sent so far.
    sends: u32,
    /// When the next resend (or the timeout) is due; None: not sent yet.
    deadline: Option<Timestamp>,
    in_progress: bool,
}

/// A command whose ACK came: kept for [`SECOND_ACK_WINDOW`].
#[derive(Clone, Debug)]
struct Acked {
    id: CommandId,
    command: Command,
    mav_cmd: MavCmd,
    result: CommandOutcome,
    at: Timestamp,
}

/// PX4's clock as relaxd sees it, from relaxd's own TIMESYNC requests: what relaxd stamps
/// ODOMETRY with, and what it answers PX4's TIMESYNC requests with, so that PX4's own offset
/// estimate comes out near zero and its `sync_stamp` leaves the stamp as it is.
#[derive(Clone, Debug, Default)]
struct ClockSync {
    /// PX4's clock minus ours, nanoseconds.
    offset_ns: Option<f64>,
    /// Samples in a row far from the estimate (PX4 rebooted: its clock jumped).
    far: u32,
    next_request: Option<Timestamp>,
}

/// STATUSTEXT chunks sent at once before pacing starts.
const TEXT_BURST: f64 = 4.0;
/// STATUSTEXT chunks per second after a burst (PX4 itself sends at most a few per second).
const TEXT_RATE_HZ: f64 = 10.0;

/// A TIMESYNC reply slower than this is not a sample.
const CLOCK_MAX_RTT_NS: i64 = 50_000_000;
/// A sample this far from the estimate counts as far.
const CLOCK_JUMP_NS: f64 = 50_000_000.0;

impl ClockSync {
    fn on_reply(&mut self, now_ns: i64, tc1: i64, ts1: i64) {
        let rtt = now_ns - ts1;
        if !(0..CLOCK_MAX_RTT_NS).contains(&rtt) {
            return;
        }
        let sample = (tc1 - (ts1 + now_ns) / 2) as f64;
        match self.offset_ns {
            Some(o) if (sample - o).abs() > CLOCK_JUMP_NS => {
                self.far += 1;
                if self.far > 5 {
                    self.offset_ns = Some(sample);
                    self.far = 0;
                }
            }
            Some(o) => {
                self.offset_ns = Some(o + 0.1 * (sample - o));
                self.far = 0;
            }
            None => self.offset_ns = Some(sample),
        }
    }
}

#[derive(Clone, Debug)]
struct ParamRead {
    name: String,
    sends: u32,
    deadline: Option<Timestamp>,
}

#[derive(Clone, Debug)]
struct Stream {
    setpoint: Setpoint,
    refreshed_at: Timestamp,
    next_send: Timestamp,
}

/// The MAVLink session with the autopilot. See the module docs.
#[derive(Debug)]
pub struct Link {
    opts: LinkOptions,
    /// Autopilot ids, once seen.
    autopilot: Option<(u8, u8)>,
    last_heartbeat: Option<Timestamp>,
    lost: bool,
    /// None: send our heartbeat at the next chance.
    next_heartbeat: Option<Timestamp>,
    vehicle: VehicleState,
    /// Home, ENU metres, and its altitude AMSL in metres.
    home: Option<(Vector3<f64>, f64)>,
    /// The EKF's origin on Earth (GPS_GLOBAL_ORIGIN), once PX4 has sent it.
    global_origin: Option<crate::frames::Geodetic>,
    sequence: u8,
    next_command_id: u64,
    pending: Vec<Pending>,
    stream: Option<Stream>,
    statustext_id: u16,
    tx: VecDeque<MavMessage>,
    /// STATUSTEXT chunks not yet sent: paced by a token bucket ([`TEXT_BURST`] at once, then
    /// [`TEXT_RATE_HZ`]), as PX4 forwards them on a link whose buffer a burst overflows.
    texts: VecDeque<MavMessage>,
    text_tokens: f64,
    /// When the bucket was last refilled (the last `handle_timeout`).
    text_clock: Option<Timestamp>,
    events: VecDeque<LinkEvent>,
    px4_events: Px4Events,
    events_requested: bool,
    /// SYS_STATUS sensors: present, enabled, healthy.
    sys_status: Option<[u32; 3]>,
    acked: VecDeque<Acked>,
    param_reads: Vec<ParamRead>,
    clock: ClockSync,
    /// MAVLink 2 signing, when on.
    signing: Option<LinkSigning>,
    /// The latest `now` handed in: the time outgoing frames are signed at.
    now: Timestamp,
}

/// What signing refused and sent so far.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct SigningStats {
    /// Frames accepted with a valid signature.
    pub valid: u64,
    /// Commands to relaxd's own component refused (unsigned, badly signed, replayed).
    pub refused_commands: u64,
    /// Other frames refused (telemetry unsigned without `allow_unsigned_from_autopilot`, or
    /// badly signed, or replayed).
    pub refused_other: u64,
    /// Unsigned frames accepted from the autopilot (`allow_unsigned_from_autopilot`).
    pub unsigned_accepted: u64,
    /// SETUP_SIGNING messages sent to the autopilot.
    pub setup_sent: u64,
}

#[derive(Debug)]
struct LinkSigning {
    signer: Signer,
    verifier: Verifier,
    epoch: SigningEpoch,
    allow_unsigned_from_autopilot: bool,
    stats: SigningStats,
    /// (source, a command to relaxd or not, reason) already reported with
    /// [`LinkEvent::FrameRefused`]: a refused command is reported even after the same sender's
    /// refused heartbeats.
    reported: BTreeSet<((u8, u8), bool, SignatureCheck)>,
}

impl Link {
    /// A session that has not heard the autopilot yet.
    pub fn new(opts: LinkOptions) -> Self {
        Self {
            opts,
            autopilot: None,
            last_heartbeat: None,
            lost: false,
            next_heartbeat: None,
            vehicle: VehicleState::default(),
            home: None,
            global_origin: None,
            sequence: 0,
            next_command_id: 1,
            pending: Vec::new(),
            stream: None,
            statustext_id: 0,
            tx: VecDeque::new(),
            texts: VecDeque::new(),
            text_tokens: TEXT_BURST,
            text_clock: None,
            events: VecDeque::new(),
            px4_events: Px4Events::default(),
            events_requested: false,
            sys_status: None,
            acked: VecDeque::new(),
            param_reads: Vec::new(),
            clock: ClockSync::default(),
            signing: None,
            now: Timestamp::ZERO,
        }
    }

    /// Turns MAVLink 2 signing on (`[autopilot.signing]`): frames are signed with `key` and
    /// `opts.link_id`, their timestamps `epoch` + `now`.
    pub fn enable_signing(&mut self, key: SigningKey, epoch: SigningEpoch, opts: &SigningOptions) {
        self.signing = Some(LinkSigning {
            signer: Signer::new(key.clone(), opts.link_id, epoch),
            verifier: Verifier::new(key),
            epoch,
            allow_unsigned_from_autopilot: opts.allow_unsigned_from_autopilot,
            stats: SigningStats::default(),
            reported: BTreeSet::new(),
        });
    }

    /// Signing's counters, when signing is on.
    pub fn signing_stats(&self) -> Option<SigningStats> {
        self.signing.as_ref().map(|s| s.stats)
    }

    /// Feeds one received frame, with its bytes for the signature check. Without signing it is
    /// [`handle_message`](Self::handle_message).
    pub fn handle_frame(&mut self, now: Timestamp, frame: &wire::Frame<'_>) {
        let check = match &mut self.signing {
            Some(s) => s.verifier.check(frame.raw),
            None => SignatureCheck::Unverified,
        };
        self.handle_checked(now, frame.header, &frame.message, check);
    }

    /// Whether signing lets this frame through; counts and reports a refusal.
    fn signing_admits(
        &mut self,
        header: MavHeader,
        msg: &MavMessage,
        check: SignatureCheck,
    ) -> bool {
        let own = (self.system_id(), self.opts.component_id);
        let Some(s) = &mut self.signing else {
            return true;
        };
        if check.valid() {
            s.stats.valid += 1;
            return true;
        }
        let to_us = match msg {
            MavMessage::COMMAND_LONG(c) => (c.target_system, c.target_component) == own,
            MavMessage::COMMAND_INT(c) => (c.target_system, c.target_component) == own,
            _ => false,
        };
        let unsigned = matches!(check, SignatureCheck::Unsigned | SignatureCheck::Unverified);
        if !to_us && unsigned && s.allow_unsigned_from_autopilot {
            s.stats.unsigned_accepted += 1;
            return true;
        }
        if to_us {
            s.stats.refused_commands += 1;
        } else {
            s.stats.refused_other += 1;
        }
        let from = (header.system_id.min(255) as u8, header.component_id);
        let why = if unsigned {
            SignatureCheck::Unsigned
        } else {
            check
        };
        if s.reported.insert((from, to_us, why)) {
            use mavlink::Message;
            self.events.push_back(LinkEvent::FrameRefused {
                from_system: from.0,
                from_component: from.1,
                message: msg.message_name(),
                why,
            });
        }
        // An autopilot that does not sign yet cannot be heard until it has the key: hand it
        // over at each of its unsigned heartbeats until it signs.
        if unsigned
            && self.autopilot.is_none()
            && let MavMessage::HEARTBEAT(hb) = msg
            && is_autopilot(hb)
        {
            self.setup_signing(self.now, from.0, from.1);
        }
        false
    }

    /// Installs relaxd's key on the autopilot (SETUP_SIGNING), when signing is on.
    fn setup_signing(&mut self, now: Timestamp, sys: u8, comp: u8) {
        let Some(s) = &mut self.signing else {
            return;
        };
        s.stats.setup_sent += 1;
        self.tx
            .push_back(MavMessage::SETUP_SIGNING(SETUP_SIGNING_DATA {
                initial_timestamp: s.epoch.ticks(now),
                target_system: sys,
                target_component: comp,
                secret_key: *s.signer.key().bytes(),
            }));
    }

    /// The options it runs with.
    pub fn options(&self) -> &LinkOptions {
        &self.opts
    }

    /// The vehicle as telemetry describes it, in our frames.
    pub fn vehicle(&self) -> &VehicleState {
        &self.vehicle
    }

    /// Home position (ENU metres from the EKF origin) once PX4 has sent HOME_POSITION.
    pub fn home(&self) -> Option<Vector3<f64>> {
        self.home.map(|(p, _)| p)
    }

    /// Where PX4's local frame has its origin on Earth, once PX4 has sent GPS_GLOBAL_ORIGIN
    /// (PX4 has one after a GPS fix, or after SET_GPS_GLOBAL_ORIGIN).
    pub fn global_origin(&self) -> Option<crate::frames::Geodetic> {
        self.global_origin
    }

    /// Tells PX4 where its local frame's origin is on Earth (SET_GPS_GLOBAL_ORIGIN), for a
    /// vehicle without GPS: PX4's Hold and Return need a global position. Nothing is sent
    /// before the autopilot was heard.
    // The message, not its successor MAV_CMD_DO_SET_GLOBAL_ORIGIN: PX4 v1.16 handles only the
    // message.
    #[allow(deprecated)]
    pub fn set_global_origin(&mut self, now: Timestamp, origin: &crate::frames::Geodetic) {
        let Some((sys, _)) = self.autopilot else {
            return;
        };
        self.tx.push_back(MavMessage::SET_GPS_GLOBAL_ORIGIN(
            mavlink::dialects::common::SET_GPS_GLOBAL_ORIGIN_DATA {
                latitude: (origin.lat_deg * 1e7).round() as i32,
                longitude: (origin.lon_deg * 1e7).round() as i32,
                altitude: (origin.alt_m * 1e3).round() as i32,
                target_system: sys,
                time_usec: self.px4_time_us(now).unwrap_or(0),
            },
        ));
    }

    /// The autopilot's (system id, component id), once its heartbeat was heard.
    pub fn autopilot_ids(&self) -> Option<(u8, u8)> {
        self.autopilot
    }

    /// Whether the autopilot's heartbeat is fresh at `now`.
    pub fn connected(&self, now: Timestamp) -> bool {
        match (self.autopilot, self.last_heartbeat) {
            (Some(_), Some(t)) => now.secs_since(t) < self.opts.heartbeat_timeout_s,
            _ => false,
        }
    }

    /// Whether the setpoint stream is running.
    pub fn streaming(&self) -> bool {
        self.stream.is_some()
    }

    /// Our system id: the configured one, else the autopilot's, else 1.
    pub fn system_id(&self) -> u8 {
        self.opts
            .system_id
            .or(self.autopilot.map(|(s, _)| s))
            .unwrap_or(1)
    }

    /// The header for our next frame (the sequence is advanced by
    /// [`poll_transmit_frame`](Self::poll_transmit_frame); callers framing
    /// [`poll_transmit`](Self::poll_transmit) output themselves should call
    /// [`next_header`](Self::next_header) instead).
    pub fn header(&self) -> MavHeader {
        MavHeader {
            system_id: self.system_id() as u32,
            component_id: self.opts.component_id,
            sequence: self.sequence,
        }
    }

    /// The header for the next frame, advancing the sequence number.
    pub fn next_header(&mut self) -> MavHeader {
        let h = self.header();
        self.sequence = self.sequence.wrapping_add(1);
        h
    }

    /// Whether [`Link::handle_message`] reads messages with this id; it ignores every other, so
    /// the flight recorder may leave those out. A message `handle_message` learns to read
    /// belongs here too (the recorder's replay test fails otherwise).
    pub fn reads_message(id: u32) -> bool {
        use mavlink::MessageData;
        use mavlink::dialects::common::*;
        [
            HEARTBEAT_DATA::ID,
            COMMAND_LONG_DATA::ID,
            LOCAL_POSITION_NED_DATA::ID,
            ATTITUDE_DATA::ID,
            EXTENDED_SYS_STATE_DATA::ID,
            SYS_STATUS_DATA::ID,
            EVENT_DATA::ID,
            CURRENT_EVENT_SEQUENCE_DATA::ID,
            PARAM_VALUE_DATA::ID,
            BATTERY_STATUS_DATA::ID,
            HOME_POSITION_DATA::ID,
            COMMAND_ACK_DATA::ID,
            TIMESYNC_DATA::ID,
            STATUSTEXT_DATA::ID,
            GPS_GLOBAL_ORIGIN_DATA::ID,
        ]
        .contains(&id)
    }

    /// Feeds one received message. With signing on, a message without its bytes counts as
    /// unsigned: use [`handle_frame`](Self::handle_frame).
    pub fn handle_message(&mut self, now: Timestamp, header: MavHeader, msg: &MavMessage) {
        self.handle_checked(now, header, msg, SignatureCheck::Unverified);
    }

    fn handle_checked(
        &mut self,
        now: Timestamp,
        header: MavHeader,
        msg: &MavMessage,
        check: SignatureCheck,
    ) {
        self.now = self.now.max(now);
        if !self.signing_admits(header, msg, check) {
            return;
        }
        if let MavMessage::HEARTBEAT(hb) = msg {
            self.on_heartbeat(now, header, hb);
            return;
        }
        if let MavMessage::COMMAND_LONG(c) = msg
            && c.target_system == self.system_id()
            && c.target_component == self.opts.component_id
        {
            self.events.push_back(LinkEvent::CommandReceived {
                from_system: header.system_id.min(255) as u8,
                from_component: header.component_id,
                command: c.command,
                params: [
                    c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
                ],
                confirmation: c.confirmation,
            });
            return;
        }
        let Some((sys, comp)) = self.autopilot else {
            return;
        };
        if header.system_id != sys as u32 || header.component_id != comp {
            return;
        }
        match msg {
            MavMessage::LOCAL_POSITION_NED(p) => {
                let pos = Vector3::new(p.x as f64, p.y as f64, p.z as f64);
                let vel = Vector3::new(p.vx as f64, p.vy as f64, p.vz as f64);
                self.vehicle.position = frames::ned_to_enu(pos);
                self.vehicle.velocity = frames::ned_to_enu(vel);
                self.vehicle.position_at = Some(now);
                self.vehicle.stamp = now;
            }
            MavMessage::ATTITUDE(a) => {
                let (roll, pitch) = frames::attitude_frd_to_flu(a.roll as f64, a.pitch as f64);
                self.vehicle.roll = roll;
                self.vehicle.pitch = pitch;
                self.vehicle.yaw = frames::yaw_ned_to_enu(a.yaw as f64);
                self.vehicle.yaw_rate = yaw_rate_frd_to_flu(a.yawspeed as f64);
                self.vehicle.attitude_at = Some(now);
                self.vehicle.stamp = now;
            }
            MavMessage::EXTENDED_SYS_STATE(s) => {
                let landed = match s.landed_state {
                    MavLandedState::MAV_LANDED_STATE_ON_GROUND => LandedState::OnGround,
                    MavLandedState::MAV_LANDED_STATE_IN_AIR => LandedState::InAir,
                    MavLandedState::MAV_LANDED_STATE_TAKEOFF => LandedState::Takeoff,
                    MavLandedState::MAV_LANDED_STATE_LANDING => LandedState::Landing,
                    _ => LandedState::Undefined,
                };
                if landed != self.vehicle.landed {
                    self.vehicle.landed = landed;
                    self.events.push_back(LinkEvent::LandedChanged(landed));
                }
                self.vehicle.stamp = now;
            }
            MavMessage::SYS_STATUS(s) => {
                self.vehicle.battery_pct = battery_pct(s.battery_remaining);
                self.sys_status = Some([
                    s.onboard_control_sensors_present.bits(),
                    s.onboard_control_sensors_enabled.bits(),
                    s.onboard_control_sensors_health.bits(),
                ]);
                self.vehicle.stamp = now;
            }
            MavMessage::EVENT(e) => {
                if let Some(ev) = self.px4_events.on_event(e)
                    && let Some(severity) = ev.severity
                {
                    self.events.push_back(LinkEvent::Px4Event {
                        severity,
                        text: ev.text,
                    });
                }
            }
            MavMessage::CURRENT_EVENT_SEQUENCE(c) if !self.events_requested => {
                // PX4 sends its health report only when it changes; ask for the recent events
                // again so that a relaxd started after PX4 knows the report in force.
                self.events_requested = true;
                self.tx
                    .push_back(MavMessage::REQUEST_EVENT(REQUEST_EVENT_DATA {
                        first_sequence: c.sequence.wrapping_sub(EVENT_REPLAY - 1),
                        last_sequence: c.sequence,
                        target_system: sys,
                        target_component: comp,
                    }));
            }
            MavMessage::PARAM_VALUE(v) => {
                let name = v.param_id.to_str().unwrap_or_default().to_string();
                if let Some(i) = self.param_reads.iter().position(|r| r.name == name) {
                    self.param_reads.remove(i);
                    self.events.push_back(LinkEvent::Param {
                        name,
                        value: ParamValue::from_wire(v.param_value, v.param_type),
                    });
                }
            }
            MavMessage::BATTERY_STATUS(b) => {
                self.vehicle.battery_pct = battery_pct(b.battery_remaining);
                self.vehicle.stamp = now;
            }
            MavMessage::HOME_POSITION(h) => {
                let p = Vector3::new(h.x as f64, h.y as f64, h.z as f64);
                self.home = Some((frames::ned_to_enu(p), h.altitude as f64 / 1000.0));
            }
            MavMessage::GPS_GLOBAL_ORIGIN(g) => {
                let origin = crate::frames::Geodetic {
                    lat_deg: g.latitude as f64 * 1e-7,
                    lon_deg: g.longitude as f64 * 1e-7,
                    alt_m: g.altitude as f64 * 1e-3,
                };
                if self.global_origin != Some(origin) {
                    self.events.push_back(LinkEvent::GlobalOrigin(origin));
                }
                self.global_origin = Some(origin);
            }
            MavMessage::COMMAND_ACK(ack) => self.on_ack(now, ack),
            MavMessage::TIMESYNC(ts) if self.opts.answer_timesync => {
                let now_ns = now.as_micros() as i64 * 1000;
                if ts.tc1 != 0 {
                    self.clock.on_reply(now_ns, ts.tc1, ts.ts1);
                } else if let Some(offset) = self.clock.offset_ns {
                    // Answered on PX4's own clock (see ClockSync); not before it is known, so
                    // that PX4's filter never starts from relaxd's clock.
                    self.tx.push_back(MavMessage::TIMESYNC(TIMESYNC_DATA {
                        tc1: now_ns + offset as i64,
                        ts1: ts.ts1,
                        target_system: sys,
                        target_component: comp,
                    }));
                }
            }
            MavMessage::STATUSTEXT(st) => {
                let bytes: Vec<u8> = st.text.iter().copied().take_while(|&b| b != 0).collect();
                self.events.push_back(LinkEvent::StatusText {
                    severity: severity_from_mav(st.severity),
                    text: String::from_utf8_lossy(&bytes).into_owned(),
                });
            }
            _ => {}
        }
    }

    fn on_heartbeat(&mut self, now: Timestamp, header: MavHeader, hb: &HEARTBEAT_DATA) {
        let Ok(sys) = u8::try_from(header.system_id) else {
            return;
        };
        match self.autopilot {
            None => {
                if !is_autopilot(hb) {
                    return;
                }
                self.autopilot = Some((sys, header.component_id));
                self.events.push_back(LinkEvent::Connected {
                    system_id: sys,
                    component_id: header.component_id,
                });
                // Our heartbeat goes out with the learned id at once.
                self.next_heartbeat = None;
                self.setup_signing(now, sys, header.component_id);
                self.request_intervals();
            }
            Some((s, c)) if s == sys && c == header.component_id => {
                if self.lost {
                    self.lost = false;
                    self.events.push_back(LinkEvent::Regained);
                    // PX4 may have rebooted and forgotten our stream requests.
                    self.setup_signing(now, sys, header.component_id);
                    self.request_intervals();
                }
            }
            Some(_) => return,
        }
        self.last_heartbeat = Some(now);
        self.vehicle.heartbeat_at = Some(now);
        self.vehicle.stamp = now;
        let armed = hb
            .base_mode
            .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
        if armed != self.vehicle.armed {
            self.vehicle.armed = armed;
            self.events.push_back(LinkEvent::ArmedChanged(armed));
        }
        let mode = flight_mode_from_custom(hb.custom_mode);
        if self.vehicle.mode != Some(mode) {
            self.vehicle.mode = Some(mode);
            self.events.push_back(LinkEvent::ModeChanged(mode));
        }
    }

    fn request_intervals(&mut self) {
        // Drop stale internal requests before queueing a fresh round.
        self.pending.retain(|p| p.interval_of.is_none());
        for mi in self.opts.message_intervals.clone() {
            let id = self.alloc_id();
            self.pending.push(Pending {
                id,
                command: Command::SetMessageInterval {
                    msg_id: mi.msg_id,
                    hz: mi.hz,
                },
                mav_cmd: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                interval_of: Some(mi.msg_id),
                sends: 0,
                deadline: None,
                in_progress: false,
            });
        }
    }

    fn alloc_id(&mut self) -> CommandId {
        let id = CommandId(self.next_command_id);
        self.next_command_id += 1;
        id
    }

    fn on_ack(&mut self, now: Timestamp, ack: &COMMAND_ACK_DATA) {
        let ours = (ack.target_system == 0 || ack.target_system == self.system_id())
            && (ack.target_component == 0 || ack.target_component == self.opts.component_id);
        if !ours {
            return;
        }
        let result = CommandOutcome::from_result(ack.result);
        // The ACK answers the oldest sent command with that MAV_CMD (only one is ever in flight).
        let Some(i) = self
            .pending
            .iter()
            .position(|p| p.mav_cmd == ack.command && p.deadline.is_some())
        else {
            self.second_ack(now, ack.command, result);
            return;
        };
        if result == CommandOutcome::InProgress {
            let p = &mut self.pending[i];
            if !p.in_progress {
                p.in_progress = true;
                p.deadline = Some(now + IN_PROGRESS_TIMEOUT);
                let ev = self.result_event(i, result);
                self.events.extend(ev);
            }
            return;
        }
        let ev = self.result_event(i, result);
        self.events.extend(ev);
        let p = self.pending.remove(i);
        if p.interval_of.is_none() {
            self.acked.push_back(Acked {
                id: p.id,
                command: p.command,
                mav_cmd: p.mav_cmd,
                result,
                at: now,
            });
        }
        self.send_ready_commands(now);
    }

    /// An ACK for no command in flight: a second ACK of one just answered. When it says
    /// otherwise than the first, the command's result is reported again with it.
    fn second_ack(&mut self, now: Timestamp, mav_cmd: MavCmd, result: CommandOutcome) {
        self.acked
            .retain(|a| now.secs_since(a.at) <= SECOND_ACK_WINDOW.as_secs_f64());
        if let Some(a) = self.acked.iter_mut().rev().find(|a| a.mav_cmd == mav_cmd)
            && a.result != result
        {
            a.result = result;
            self.events.push_back(LinkEvent::CommandResult {
                id: a.id,
                command: a.command,
                result,
            });
        }
    }

    /// Why PX4 refuses to arm or to enter a mode, in PX4's words, as far as it has told:
    /// the failing checks of its latest health report that block `mode` (all of them when
    /// `None`), else the unhealthy SYS_STATUS sensors. Empty when PX4 said nothing.
    pub fn refusal_reason(&self, mode: Option<FlightMode>) -> String {
        self.refusal_reason_except(mode, &[])
    }

    /// [`Link::refusal_reason`] without PX4's checks named in `except` (its event names, e.g.
    /// `check_modes_offboard_signal`, which relaxd's own setpoint stream clears).
    pub fn refusal_reason_except(&self, mode: Option<FlightMode>, except: &[&str]) -> String {
        let custom = mode.map(|m| {
            let (main, sub) = px4_main_sub(m);
            ((main as u32) << 16) | ((sub as u32) << 24)
        });
        let checks = self.px4_events.failing_checks_except(custom, except);
        if !checks.is_empty() {
            return checks.join("; ");
        }
        match self.sys_status {
            Some([present, enabled, health]) => {
                let bad = unhealthy_sensors(present, enabled, health);
                if bad.is_empty() {
                    String::new()
                } else {
                    format!("unhealthy: {}", bad.join(", "))
                }
            }
            None => String::new(),
        }
    }

    /// Answers a [`LinkEvent::CommandReceived`] with a COMMAND_ACK to its sender.
    pub fn answer_command(&mut self, to: (u8, u8), command: MavCmd, result: MavResult) {
        self.tx.push_back(MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command,
            result,
            progress: 0,
            result_param2: 0,
            target_system: to.0,
            target_component: to.1,
        }));
    }

    /// Reads one of PX4's parameters (PARAM_REQUEST_READ by name, resent as commands are);
    /// the answer comes as [`LinkEvent::Param`] or [`LinkEvent::ParamUnanswered`].
    pub fn read_param(&mut self, now: Timestamp, name: &str) {
        if self.param_reads.iter().any(|r| r.name == name) {
            return;
        }
        self.param_reads.push(ParamRead {
            name: name.to_string(),
            sends: 0,
            deadline: None,
        });
        self.param_timers(now);
    }

    fn param_timers(&mut self, now: Timestamp) {
        let Some((sys, comp)) = self.autopilot else {
            return;
        };
        // Parameters answer slower than commands (PX4 serves them from a queue): twice the wait.
        let wait = Duration::from_secs_f64(2.0 * self.opts.command_timeout_s.max(0.0));
        let retries = self.opts.command_retries;
        let mut i = 0;
        while i < self.param_reads.len() {
            let r = &mut self.param_reads[i];
            if r.deadline.is_some_and(|d| now < d) {
                i += 1;
                continue;
            }
            if r.sends > retries {
                let name = self.param_reads.remove(i).name;
                self.events.push_back(LinkEvent::ParamUnanswered { name });
                continue;
            }
            self.tx
                .push_back(MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
                    param_index: -1,
                    target_system: sys,
                    target_component: comp,
                    param_id: r.name.as_str().into(),
                }));
            r.sends += 1;
            r.deadline = Some(now + wait);
            i += 1;
        }
    }

    fn result_event(&self, i: usize, result: CommandOutcome) -> Option<LinkEvent> {
        let p = &self.pending[i];
        match p.interval_of {
            Some(msg_id) if result != CommandOutcome::Accepted => {
                Some(LinkEvent::MessageIntervalFailed { msg_id, result })
            }
            Some(_) => None,
            None => Some(LinkEvent::CommandResult {
                id: p.id,
                command: p.command,
                result,
            }),
        }
    }

    /// Issues a command; its outcome arrives as [`LinkEvent::CommandResult`] with the returned id.
    /// Commands wait until the autopilot is known, and a command waits while another with the same
    /// MAV_CMD is in flight (their ACKs could not be told apart).
    pub fn command(&mut self, now: Timestamp, command: Command) -> CommandId {
        let id = self.alloc_id();
        self.pending.push(Pending {
            id,
            command,
            mav_cmd: command.mav_cmd(),
            interval_of: None,
            sends: 0,
            deadline: None,
            in_progress: false,
        });
        if matches!(
            command,
            Command::Takeoff {
                altitude_m: Some(_)
            }
        ) && self.home.is_none()
        {
            tracing::warn!("takeoff altitude given but no HOME_POSITION yet: PX4 uses its default");
        }
        self.send_ready_commands(now);
        id
    }

    /// Sends every pending command that is not blocked by an in-flight one with the same MAV_CMD.
    fn send_ready_commands(&mut self, now: Timestamp) {
        let Some((sys, comp)) = self.autopilot else {
            return;
        };
        let home_alt = self.home.map(|(_, a)| a);
        let timeout = Duration::from_secs_f64(self.opts.command_timeout_s.max(0.0));
        let mut busy: Vec<MavCmd> = self
            .pending
            .iter()
            .filter(|p| p.deadline.is_some())
            .map(|p| p.mav_cmd)
            .collect();
        for p in self.pending.iter_mut() {
            if p.deadline.is_some() || busy.contains(&p.mav_cmd) {
                continue;
            }
            busy.push(p.mav_cmd);
            self.tx
                .push_back(command_long(sys, comp, &p.command, 0, home_alt));
            p.sends = 1;
            p.deadline = Some(now + timeout);
        }
    }

    /// Advances timers: heartbeat, heartbeat loss, command retries, setpoint stream.
    pub fn handle_timeout(&mut self, now: Timestamp) {
        self.now = self.now.max(now);
        // Our heartbeat.
        if self.next_heartbeat.is_none_or(|t| now >= t) {
            self.tx.push_back(self.own_heartbeat());
            let period = Duration::from_secs_f64(1.0 / self.opts.heartbeat_hz.max(0.01));
            self.next_heartbeat = Some(match self.next_heartbeat {
                Some(t) if now < t + period => t + period,
                _ => now + period,
            });
        }
        // Autopilot heartbeat loss.
        if let (Some(_), Some(t)) = (self.autopilot, self.last_heartbeat)
            && !self.lost
            && now.secs_since(t) >= self.opts.heartbeat_timeout_s
        {
            self.lost = true;
            self.events.push_back(LinkEvent::HeartbeatLost);
        }
        self.command_timers(now);
        self.param_timers(now);
        self.clock_timer(now);
        self.stream_timer(now);
        self.text_timer(now);
    }

    /// relaxd's own TIMESYNC requests: 10 Hz until PX4's clock is known, then 1 Hz.
    fn clock_timer(&mut self, now: Timestamp) {
        let Some((sys, comp)) = self.autopilot else {
            return;
        };
        if !self.opts.answer_timesync || self.clock.next_request.is_some_and(|t| now < t) {
            return;
        }
        let period_ms = if self.clock.offset_ns.is_some() {
            1000
        } else {
            100
        };
        self.clock.next_request = Some(now + Duration::from_millis(period_ms));
        self.tx.push_back(MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1: now.as_micros() as i64 * 1000,
            target_system: sys,
            target_component: comp,
        }));
    }

    /// A time on relaxd's clock as a time on PX4's (microseconds since PX4's boot), once
    /// TIMESYNC has told the offset.
    pub fn px4_time_us(&self, t: Timestamp) -> Option<u64> {
        let offset = self.clock.offset_ns?;
        let ns = t.as_micros() as f64 * 1000.0 + offset;
        (ns >= 0.0).then(|| (ns / 1000.0) as u64)
    }

    fn command_timers(&mut self, now: Timestamp) {
        let Some((sys, comp)) = self.autopilot else {
            return;
        };
        let home_alt = self.home.map(|(_, a)| a);
        let timeout = Duration::from_secs_f64(self.opts.command_timeout_s.max(0.0));
        let mut i = 0;
        while i < self.pending.len() {
            let p = &mut self.pending[i];
            match p.deadline {
                Some(d) if now >= d => {
                    if !p.in_progress && p.sends <= self.opts.command_retries {
                        // MAVLink's rule: a resend carries confirmation + 1.
                        let confirmation = p.sends.min(255) as u8;
                        self.tx.push_back(command_long(
                            sys,
                            comp,
                            &p.command,
                            confirmation,
                            home_alt,
                        ));
                        p.sends += 1;
                        p.deadline = Some(now + timeout);
                        i += 1;
                    } else {
                        let ev = self.result_event(i, CommandOutcome::Timeout);
                        self.events.extend(ev);
                        self.pending.remove(i);
                    }
                }
                _ => i += 1,
            }
        }
        // Queued commands may be waiting for one that just finished; and commands issued before
        // the autopilot was known go out now.
        self.send_ready_commands(now);
    }

    fn stream_timer(&mut self, now: Timestamp) {
        let Some(stream) = &mut self.stream else {
            return;
        };
        if now < stream.next_send {
            return;
        }
        if now.secs_since(stream.refreshed_at) > self.opts.setpoint_liveness_s {
            self.stream = None;
            self.events.push_back(LinkEvent::SetpointStreamStopped);
            return;
        }
        let period = Duration::from_secs_f64(1.0 / self.opts.setpoint_hz.max(0.1));
        stream.next_send = if now < stream.next_send + period {
            stream.next_send + period
        } else {
            now + period
        };
        let setpoint = stream.setpoint;
        if let Some((sys, comp)) = self.autopilot {
            self.tx
                .push_back(position_target(now, sys, comp, &setpoint));
        }
    }

    /// Sets (or refreshes) the offboard setpoint. The stream starts at once and keeps sending the
    /// latest setpoint at `setpoint_hz` for as long as this is called again within
    /// `setpoint_liveness_s`; call it every decision cycle, even with an unchanged setpoint.
    pub fn set_setpoint(&mut self, now: Timestamp, setpoint: Setpoint) {
        match &mut self.stream {
            Some(s) => {
                s.setpoint = setpoint;
                s.refreshed_at = now;
            }
            None => {
                self.stream = Some(Stream {
                    setpoint,
                    refreshed_at: now,
                    next_send: now,
                });
                // The first setpoint goes out without waiting for the caller's next timeout.
                self.stream_timer(now);
            }
        }
    }

    /// The setpoint being streamed, if the stream runs.
    pub fn setpoint(&self) -> Option<&Setpoint> {
        self.stream.as_ref().map(|s| &s.setpoint)
    }

    /// Stops the setpoint stream (no [`LinkEvent::SetpointStreamStopped`] for a deliberate stop).
    pub fn clear_setpoint(&mut self) {
        self.stream = None;
    }

    /// Queues a STATUSTEXT, split into 50-byte chunks (at most [`STATUSTEXT_MAX_CHUNKS`]) that
    /// share an `id` (0 for a single chunk, MAVLink's convention).
    pub fn status_text(&mut self, severity: Severity, text: &str) {
        let chunks = split_chunks(text, 50, STATUSTEXT_MAX_CHUNKS);
        let id = if chunks.len() > 1 {
            self.statustext_id = self.statustext_id.wrapping_add(1).max(1);
            self.statustext_id
        } else {
            0
        };
        for (seq, chunk) in chunks.iter().enumerate() {
            self.texts
                .push_back(MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                    severity: severity_to_mav(severity),
                    text: chunk.as_str().into(),
                    id,
                    chunk_seq: seq as u8,
                }));
        }
        self.release_texts();
    }

    /// Moves queued STATUSTEXT chunks to the transmit queue while the bucket allows.
    fn release_texts(&mut self) {
        while self.text_tokens >= 1.0 {
            let Some(m) = self.texts.pop_front() else {
                break;
            };
            self.text_tokens -= 1.0;
            self.tx.push_back(m);
        }
    }

    /// Refills the STATUSTEXT bucket for the time since the last call, then releases.
    fn text_timer(&mut self, now: Timestamp) {
        if let Some(t) = self.text_clock {
            let gained = now.secs_since(t).max(0.0) * TEXT_RATE_HZ;
            self.text_tokens = (self.text_tokens + gained).min(TEXT_BURST);
        }
        self.text_clock = Some(now);
        self.release_texts();
    }

    /// Queues an OBSTACLE_DISTANCE: 72 bins of 5°, clockwise from forward in MAV_FRAME_BODY_FRD,
    /// centimetres (0 touching, `max_cm + 1` clear, 65535 unknown). Build `ranges_cm` with
    /// [`ObstacleBins`] or [`obstacle_bins_from_sectors`].
    pub fn obstacle_distance(
        &mut self,
        now: Timestamp,
        ranges_cm: &[u16; OBSTACLE_BINS],
        min_cm: u16,
        max_cm: u16,
    ) {
        self.tx
            .push_back(MavMessage::OBSTACLE_DISTANCE(OBSTACLE_DISTANCE_DATA {
                time_usec: now.as_micros(),
                distances: *ranges_cm,
                min_distance: min_cm,
                max_distance: max_cm,
                sensor_type: MavDistanceSensor::MAV_DISTANCE_SENSOR_LASER,
                increment: OBSTACLE_BIN_DEG as u8,
                increment_f: OBSTACLE_BIN_DEG as f32,
                angle_offset: 0.0,
                frame: MavFrame::MAV_FRAME_BODY_FRD,
            }));
    }

    /// Queues an ODOMETRY with the localizer's pose (external vision input for EKF2), stamped
    /// with the pose's time on PX4's clock (relaxd's own until TIMESYNC told the offset; PX4
    /// uses the arrival time then anyway).
    pub fn odometry(&mut self, odo: &OdometryInput) {
        let time_usec = self
            .px4_time_us(odo.stamp)
            .unwrap_or_else(|| odo.stamp.as_micros());
        self.tx.push_back(odometry_message(time_usec, odo));
    }

    /// The next message to send, if any.
    pub fn poll_transmit(&mut self) -> Option<MavMessage> {
        self.tx.pop_front()
    }

    /// Frames the next message to send (MAVLink 2, our header, next sequence number) onto `out`,
    /// signed when signing is on (at the latest `now` handed in). Returns false when there was
    /// nothing to send.
    pub fn poll_transmit_frame(&mut self, out: &mut Vec<u8>) -> bool {
        let Some(msg) = self.tx.pop_front() else {
            return false;
        };
        let header = self.next_header();
        match &mut self.signing {
            Some(s) => wire::encode_signed(header, &msg, &mut s.signer, self.now, out),
            None => wire::encode(header, &msg, out),
        }
        true
    }

    /// The next event, if any.
    pub fn poll_event(&mut self) -> Option<LinkEvent> {
        self.events.pop_front()
    }

    /// When [`handle_timeout`](Self::handle_timeout) should be called next. A deadline in the
    /// past (or [`Timestamp::ZERO`] before the first call) means "now".
    pub fn poll_timeout(&self) -> Option<Timestamp> {
        let mut t = Some(self.next_heartbeat.unwrap_or(Timestamp::ZERO));
        if let Some(c) = self.clock.next_request.filter(|_| self.autopilot.is_some()) {
            t = earliest(t, Some(c));
        }
        if let (Some(_), Some(hb), false) = (self.autopilot, self.last_heartbeat, self.lost) {
            t = earliest(
                t,
                Some(hb + Duration::from_secs_f64(self.opts.heartbeat_timeout_s.max(0.0))),
            );
        }
        for p in &self.pending {
            t = earliest(t, p.deadline);
        }
        if self.autopilot.is_some() {
            for r in &self.param_reads {
                t = earliest(t, Some(r.deadline.unwrap_or(Timestamp::ZERO)));
            }
        }
        if let Some(s) = &self.stream {
            t = earliest(t, Some(s.next_send));
        }
        if !self.texts.is_empty() {
            let wait = ((1.0 - self.text_tokens).max(0.0) / TEXT_RATE_HZ).max(0.001);
            let at = self
                .text_clock
                .map_or(Timestamp::ZERO, |c| c + Duration::from_secs_f64(wait));
            t = earliest(t, Some(at));
        }
        t
    }

    fn own_heartbeat(&self) -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }
}

/// Whether a HEARTBEAT is an autopilot's (not a ground station's or a companion's).
fn is_autopilot(hb: &HEARTBEAT_DATA) -> bool {
    hb.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID
        && !matches!(
            hb.mavtype,
            MavType::MAV_TYPE_GCS | MavType::MAV_TYPE_ONBOARD_CONTROLLER
        )
}

/// Body yaw rate, FRD (clockwise seen from above) into FLU (counter-clockwise).
// Not in crate::frames yet (it has no body-rate conversion); the lead is asked to move it there.
fn yaw_rate_frd_to_flu(r_frd: f64) -> f64 {
    -r_frd
}

fn battery_pct(remaining: i8) -> Option<f32> {
    (remaining >= 0).then_some(remaining as f32)
}

fn command_long(
    sys: u8,
    comp: u8,
    command: &Command,
    confirmation: u8,
    home_amsl_m: Option<f64>,
) -> MavMessage {
    let p = command.params(home_amsl_m);
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: p[0],
        param2: p[1],
        param3: p[2],
        param4: p[3],
        param5: p[4],
        param6: p[5],
        param7: p[6],
        command: command.mav_cmd(),
        target_system: sys,
        target_component: comp,
        confirmation,
    })
}

/// SET_POSITION_TARGET_LOCAL_NED for a setpoint (frame LOCAL_NED).
pub fn position_target(now: Timestamp, sys: u8, comp: u8, setpoint: &Setpoint) -> MavMessage {
    let zero = Vector3::zeros();
    let (pos, vel, yaw, mask) = match *setpoint {
        Setpoint::Position { position, yaw } => {
            (frames::enu_to_ned(position), zero, yaw, TYPE_MASK_POSITION)
        }
        Setpoint::Velocity { velocity, yaw } => {
            (zero, frames::enu_to_ned(velocity), yaw, TYPE_MASK_VELOCITY)
        }
    };
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms: (now.as_micros() / 1000) as u32,
        x: pos.x as f32,
        y: pos.y as f32,
        z: pos.z as f32,
        vx: vel.x as f32,
        vy: vel.y as f32,
        vz: vel.z as f32,
        afx: 0.0,
        afy: 0.0,
        afz: 0.0,
        yaw: frames::yaw_enu_to_ned(yaw) as f32,
        yaw_rate: 0.0,
        type_mask: PositionTargetTypemask::from_bits_retain(mask),
        target_system: sys,
        target_component: comp,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
    })
}

/// ODOMETRY for a localizer pose: position NED (or world-FRD), attitude quaternion FRD, velocity
/// unknown (NaN), pose covariance diagonal from the variances, estimator type VISION (the type
/// PX4 routes to its external-vision input).
pub fn odometry_message(time_usec: u64, odo: &OdometryInput) -> MavMessage {
    let p = frames::enu_to_ned(odo.position);
    let (roll, pitch) = frames::attitude_flu_to_frd(odo.roll, odo.pitch);
    let yaw = frames::yaw_enu_to_ned(odo.yaw);
    let q = UnitQuaternion::from_euler_angles(roll, pitch, yaw);
    let mut pose_cov = [f32::NAN; 21];
    if !odo.var_xy_m2.is_nan() {
        pose_cov = [0.0; 21];
        // Diagonal of the upper-triangular 6x6 (x, y, z, roll, pitch, yaw), row-major.
        pose_cov[0] = odo.var_xy_m2;
        pose_cov[6] = odo.var_xy_m2;
        pose_cov[11] = odo.var_z_m2;
        pose_cov[15] = f32::NAN;
        pose_cov[18] = f32::NAN;
        pose_cov[20] = odo.var_yaw_rad2;
    }
    let mut vel_cov = [0.0f32; 21];
    vel_cov[0] = f32::NAN;
    MavMessage::ODOMETRY(ODOMETRY_DATA {
        time_usec,
        x: p.x as f32,
        y: p.y as f32,
        z: p.z as f32,
        q: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
        vx: f32::NAN,
        vy: f32::NAN,
        vz: f32::NAN,
        rollspeed: f32::NAN,
        pitchspeed: f32::NAN,
        yawspeed: f32::NAN,
        pose_covariance: pose_cov,
        velocity_covariance: vel_cov,
        frame_id: if odo.local_frd {
            MavFrame::MAV_FRAME_LOCAL_FRD
        } else {
            MavFrame::MAV_FRAME_LOCAL_NED
        },
        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
        reset_counter: odo.reset_counter,
        estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_VISION,
        quality: odo.quality,
    })
}

/// Splits `text` into chunks of at most `max_bytes` bytes on character boundaries. A text whose
/// last chunk is exactly full gets an empty closing chunk (MAVLink: a chunk shorter than 50 bytes
/// ends the message). At most `max_chunks` chunks; the rest is dropped.
fn split_chunks(text: &str, max_bytes: usize, max_chunks: usize) -> Vec<String> {
    let mut chunks = Vec::new();
    let mut cur = String::new();
    for ch in text.chars() {
        if cur.len() + ch.len_utf8() > max_bytes {
            chunks.push(std::mem::take(&mut cur));
        }
        cur.push(ch);
    }
    let last_full = cur.len() == max_bytes;
    chunks.push(cur);
    if last_full && chunks.len() > 1 {
        chunks.push(String::new());
    }
    chunks.truncate(max_chunks);
    chunks
}

fn severity_to_mav(s: Severity) -> MavSeverity {
    match s {
        Severity::Emergency => MavSeverity::MAV_SEVERITY_EMERGENCY,
        Severity::Alert => MavSeverity::MAV_SEVERITY_ALERT,
        Severity::Critical => MavSeverity::MAV_SEVERITY_CRITICAL,
        Severity::Error => MavSeverity::MAV_SEVERITY_ERROR,
        Severity::Warning => MavSeverity::MAV_SEVERITY_WARNING,
        Severity::Notice => MavSeverity::MAV_SEVERITY_NOTICE,
        Severity::Info => MavSeverity::MAV_SEVERITY_INFO,
        Severity::Debug => MavSeverity::MAV_SEVERITY_DEBUG,
    }
}

fn severity_from_mav(s: MavSeverity) -> Severity {
    match s {
        MavSeverity::MAV_SEVERITY_EMERGENCY => Severity::Emergency,
        MavSeverity::MAV_SEVERITY_ALERT => Severity::Alert,
        MavSeverity::MAV_SEVERITY_CRITICAL => Severity::Critical,
        MavSeverity::MAV_SEVERITY_ERROR => Severity::Error,
        MavSeverity::MAV_SEVERITY_WARNING => Severity::Warning,
        MavSeverity::MAV_SEVERITY_NOTICE => Severity::Notice,
        MavSeverity::MAV_SEVERITY_INFO => Severity::Info,
        MavSeverity::MAV_SEVERITY_DEBUG => Severity::Debug,
    }
}

/// Index of the OBSTACLE_DISTANCE bin (clockwise from forward, 5° each, bin `i` centred on
/// `i·5°`) that holds a body-frame direction given counter-clockwise in radians (FLU).
pub fn obstacle_bin_of(angle_ccw_rad: f64) -> usize {
    // Counter-clockwise-from-forward into clockwise-from-forward degrees: the same mirror as the
    // lidar's, so the frames function serves.
    let cw_deg = frames::ccw_rad_to_lidar_cw_deg(angle_ccw_rad);
    ((cw_deg / OBSTACLE_BIN_DEG).round() as usize) % OBSTACLE_BINS
}

/// Min-pools returns into the 72 OBSTACLE_DISTANCE bins.
#[derive(Clone, Debug)]
pub struct ObstacleBins {
    min_cm: u16,
    max_cm: u16,
    bins: [u16; OBSTACLE_BINS],
}

impl ObstacleBins {
    /// All bins unknown; ranges are clamped to `[min_cm, max_cm]` (below min: 0, touching).
    pub fn new(min_cm: u16, max_cm: u16) -> Self {
        Self {
            min_cm,
            max_cm,
            bins: [OBSTACLE_UNKNOWN; OBSTACLE_BINS],
        }
    }

    /// A return at a body-frame bearing (counter-clockwise radians from forward) and range (m).
    /// A range beyond `max_cm` (or infinite) marks the bin clear; NaN or <= 0 is ignored.
    pub fn add(&mut self, angle_ccw_rad: f64, range_m: f64) {
        if range_m.is_nan() || range_m <= 0.0 {
            return;
        }
        let v = self.encode(range_m);
        let b = &mut self.bins[obstacle_bin_of(angle_ccw_rad)];
        if *b == OBSTACLE_UNKNOWN || v < *b {
            *b = v;
        }
    }

    fn encode(&self, range_m: f64) -> u16 {
        let cm = range_m * 100.0;
        if cm < self.min_cm as f64 {
            0
        } else if cm > self.max_cm as f64 {
            self.max_cm.saturating_add(1)
        } else {
            cm.round() as u16
        }
    }

    /// The bins.
    pub fn finish(&self) -> [u16; OBSTACLE_BINS] {
        self.bins
    }
}

/// Our counter-clockwise body-frame sectors into the 72 clockwise FRD bins. Sector `k` of `n` is
/// centred on `k·2π/n` counter-clockwise from forward and holds the minimum range there in metres
/// (`INFINITY` = nothing seen within range, NaN = unknown). Every bin takes the sector its centre
/// falls in.
pub fn obstacle_bins_from_sectors(
    ranges_m: &[f32],
    min_cm: u16,
    max_cm: u16,
) -> [u16; OBSTACLE_BINS] {
    let enc = ObstacleBins::new(min_cm, max_cm);
    let mut out = [OBSTACLE_UNKNOWN; OBSTACLE_BINS];
    let n = ranges_m.len();
    if n == 0 {
        return out;
    }
    for (i, o) in out.iter_mut().enumerate() {
        // Bin i points i·5° clockwise, i.e. -i·5° counter-clockwise.
        let ccw = frames::lidar_cw_deg_to_ccw_rad(i as f64 * OBSTACLE_BIN_DEG);
        let k = ((ccw / std::f64::consts::TAU * n as f64).round() as usize) % n;
        let r = ranges_m[k] as f64;
        *o = if r.is_nan() {
            OBSTACLE_UNKNOWN
        } else if r <= 0.0 {
            0
        } else {
            enc.encode(r)
        };
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    const PX4: MavHeader = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };

    fn t(s: f64) -> Timestamp {
        Timestamp::from_secs_f64(s)
    }

    fn px4_heartbeat(custom_mode: u32, base_mode: u8) -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::from_bits_retain(base_mode),
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    fn ack(command: MavCmd, result: MavResult) -> MavMessage {
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command,
            result,
            progress: 0,
            result_param2: 0,
            target_system: 1,
            target_component: 191,
        })
    }

    fn drain_tx(link: &mut Link) -> Vec<MavMessage> {
        std::iter::from_fn(|| link.poll_transmit()).collect()
    }

    fn drain_events(link: &mut Link) -> Vec<LinkEvent> {
        std::iter::from_fn(|| link.poll_event()).collect()
    }

    /// A link connected to a PX4 in Hold, with all stream requests ACKed.
    fn connected_link(opts: LinkOptions) -> Link {
        let mut link = Link::new(opts);
        link.handle_timeout(t(0.0));
        link.handle_message(t(0.1), PX4, &px4_heartbeat(0x0304_0000, 29));
        for _ in 0..link.opts.message_intervals.len() {
            link.handle_timeout(t(0.1));
            link.handle_message(
                t(0.1),
                PX4,
                &ack(
                    MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                    MavResult::MAV_RESULT_ACCEPTED,
                ),
            );
        }
        drain_tx(&mut link);
        drain_events(&mut link);
        link
    }

    #[test]
    fn connects_learns_ids_and_heartbeats() {
        let mut link = Link::new(LinkOptions::default());
        assert_eq!(link.poll_timeout(), Some(Timestamp::ZERO));
        link.handle_timeout(t(0.0));
        let tx = drain_tx(&mut link);
        assert!(matches!(&tx[..], [MavMessage::HEARTBEAT(h)]
            if h.mavtype == MavType::MAV_TYPE_ONBOARD_CONTROLLER
            && h.autopilot == MavAutopilot::MAV_AUTOPILOT_INVALID));
        // A GCS heartbeat is not the autopilot.
        let gcs = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            ..HEARTBEAT_DATA::default()
        });
        let gcs_h = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        };
        link.handle_message(t(0.2), gcs_h, &gcs);
        assert!(!link.connected(t(0.2)));
        let px4 = MavHeader {
            system_id: 7,
            component_id: 1,
            sequence: 0,
        };
        link.handle_message(t(0.3), px4, &px4_heartbeat(0x0304_0000, 157));
        assert!(link.connected(t(0.3)));
        let ev = drain_events(&mut link);
        assert_eq!(
            ev[..3],
            [
                LinkEvent::Connected {
                    system_id: 7,
                    component_id: 1
                },
                LinkEvent::ArmedChanged(true),
                LinkEvent::ModeChanged(FlightMode::Hold)
            ]
        );
        assert_eq!(link.header().system_id, 7);
        assert_eq!(link.header().component_id, 191);
        link.handle_timeout(t(0.3));
        let tx = drain_tx(&mut link);
        // Heartbeat with the new id at once, then the first stream request.
        assert!(matches!(tx[0], MavMessage::HEARTBEAT(_)));
        assert!(matches!(&tx[1], MavMessage::COMMAND_LONG(c)
            if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL && c.param1 == 245.0
            && c.param2 == 200_000.0 && c.target_system == 7));
        // 1 Hz heartbeat.
        let mut n = 0;
        let mut now = t(0.3);
        while now < t(10.3) {
            now = link.poll_timeout().expect("timers").max(now);
            link.handle_timeout(now);
            for m in drain_tx(&mut link) {
                if matches!(m, MavMessage::HEARTBEAT(_)) {
                    n += 1;
                }
            }
            link.handle_message(now, px4, &px4_heartbeat(0x0304_0000, 157));
            now += Duration::from_millis(1);
        }
        assert!((9..=11).contains(&n), "{n} heartbeats in 10 s");
    }

    #[test]
    fn heartbeat_lost_and_regained() {
        let mut link = connected_link(LinkOptions::default());
        link.handle_timeout(t(2.0));
        assert!(drain_events(&mut link).is_empty());
        assert_eq!(link.poll_timeout().map(|d| d <= t(3.1)), Some(true));
        link.handle_timeout(t(3.2));
        assert_eq!(drain_events(&mut link), vec![LinkEvent::HeartbeatLost]);
        assert!(!link.connected(t(3.2)));
        link.handle_timeout(t(4.0));
        assert!(drain_events(&mut link).is_empty(), "lost is reported once");
        link.handle_message(t(5.0), PX4, &px4_heartbeat(0x0304_0000, 29));
        assert_eq!(drain_events(&mut link), vec![LinkEvent::Regained]);
        assert!(link.connected(t(5.0)));
    }

    #[test]
    fn telemetry_is_converted_to_enu() {
        let mut link = connected_link(LinkOptions::default());
        link.handle_message(
            t(1.0),
            PX4,
            &MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms: 0,
                x: 1.0,
                y: 2.0,
                z: -3.0,
                vx: 0.5,
                vy: -0.25,
                vz: 0.1,
            }),
        );
        link.handle_message(
            t(1.0),
            PX4,
            &MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: 0,
                roll: 0.1,
                pitch: 0.2,
                yaw: FRAC_PI_2 as f32, // facing east
                rollspeed: 0.0,
                pitchspeed: 0.0,
                yawspeed: 0.3, // turning clockwise
            }),
        );
        link.handle_message(
            t(1.0),
            PX4,
            &MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
                landed_state: MavLandedState::MAV_LANDED_STATE_IN_AIR,
            }),
        );
        link.handle_message(
            t(1.0),
            PX4,
            &MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                battery_remaining: 76,
                ..Default::default()
            }),
        );
        let v = link.vehicle();
        assert_eq!(v.position, Vector3::new(2.0, 1.0, 3.0));
        assert_eq!(v.velocity, Vector3::new(-0.25, 0.5, -0.1f32 as f64));
        assert!((v.roll - 0.1f32 as f64).abs() < 1e-9);
        assert!((v.pitch + 0.2f32 as f64).abs() < 1e-9);
        assert!(v.yaw.abs() < 1e-6, "east is 0 in ENU, got {}", v.yaw);
        assert!((v.yaw_rate + 0.3f32 as f64).abs() < 1e-9);
        assert_eq!(v.landed, LandedState::InAir);
        assert_eq!(v.battery_pct, Some(76.0));
        assert_eq!(v.position_at, Some(t(1.0)));
        assert_eq!(
            drain_events(&mut link),
            vec![LinkEvent::LandedChanged(LandedState::InAir)]
        );
        // Telemetry from another system is ignored.
        let other = MavHeader {
            system_id: 9,
            component_id: 1,
            sequence: 0,
        };
        link.handle_message(
            t(2.0),
            other,
            &MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA::default()),
        );
        assert_eq!(link.vehicle().position, Vector3::new(2.0, 1.0, 3.0));
    }

    #[test]
    fn modes_decode_from_custom_mode() {
        for mode in [
            FlightMode::Manual,
            FlightMode::Altitude,
            FlightMode::Position,
            FlightMode::Hold,
            FlightMode::Takeoff,
            FlightMode::Mission,
            FlightMode::Return,
            FlightMode::Land,
            FlightMode::Acro,
            FlightMode::Offboard,
            FlightMode::Stabilized,
        ] {
            let (main, sub) = px4_main_sub(mode);
            let custom = (main as u32) << 16 | (sub as u32) << 24;
            assert_eq!(flight_mode_from_custom(custom), mode);
        }
        assert_eq!(flight_mode_from_custom(0x0006_0000), FlightMode::Offboard);
        assert_eq!(flight_mode_from_custom(100_925_440), FlightMode::Land);
        assert_eq!(
            flight_mode_from_custom(0x000A_0000),
            FlightMode::Other(0x000A_0000)
        );
    }

    #[test]
    fn command_is_retried_then_acked() {
        let mut link = connected_link(LinkOptions::default());
        let id = link.command(t(1.0), Command::SetMode(FlightMode::Offboard));
        let first = drain_tx(&mut link);
        assert!(matches!(&first[..], [MavMessage::COMMAND_LONG(c)]
            if c.command == MavCmd::MAV_CMD_DO_SET_MODE && c.param1 == 1.0 && c.param2 == 6.0
            && c.param3 == 0.0 && c.confirmation == 0 && c.target_system == 1
            && c.target_component == 1));
        assert!(link.poll_timeout().is_some_and(|d| d <= t(1.5)));
        link.handle_timeout(t(1.2));
        assert!(
            drain_tx(&mut link)
                .iter()
                .all(|m| !matches!(m, MavMessage::COMMAND_LONG(_)))
        );
        link.handle_timeout(t(1.5));
        let resend = drain_tx(&mut link);
        assert!(
            resend
                .iter()
                .any(|m| matches!(m, MavMessage::COMMAND_LONG(c) if c.confirmation == 1))
        );
        link.handle_message(
            t(1.6),
            PX4,
            &ack(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED),
        );
        assert_eq!(
            drain_events(&mut link),
            vec![LinkEvent::CommandResult {
                id,
                command: Command::SetMode(FlightMode::Offboard),
                result: CommandOutcome::Accepted
            }]
        );
        // No more resends.
        link.handle_timeout(t(3.0));
        assert!(
            drain_tx(&mut link)
                .iter()
                .all(|m| !matches!(m, MavMessage::COMMAND_LONG(_)))
        );
    }

    #[test]
    fn command_times_out_after_retries() {
        let mut link = connected_link(LinkOptions::default());
        let id = link.command(t(1.0), Command::Arm);
        let mut sends = Vec::new();
        let mut now = t(1.0);
        let mut events = Vec::new();
        for m in drain_tx(&mut link) {
            if let MavMessage::COMMAND_LONG(c) = m {
                sends.push(c.confirmation);
            }
        }
        while now < t(5.0) {
            now = link.poll_timeout().expect("timer").max(now);
            link.handle_timeout(now);
            link.handle_message(now, PX4, &px4_heartbeat(0x0304_0000, 29));
            for m in drain_tx(&mut link) {
                if let MavMessage::COMMAND_LONG(c) = m {
                    assert_eq!(c.param1, 1.0);
                    sends.push(c.confirmation);
                }
            }
            events.extend(drain_events(&mut link));
            now += Duration::from_millis(1);
        }
        assert_eq!(sends, vec![0, 1, 2, 3], "first send plus 3 retries");
        assert_eq!(
            events,
            vec![LinkEvent::CommandResult {
                id,
                command: Command::Arm,
                result: CommandOutcome::Timeout
            }]
        );
    }

    #[test]
    fn same_mav_cmd_waits_for_the_first() {
        let mut link = connected_link(LinkOptions::default());
        let a = link.command(t(1.0), Command::Arm);
        let b = link.command(t(1.0), Command::ForceDisarm);
        let land = link.command(t(1.0), Command::Land);
        let tx = drain_tx(&mut link);
        assert_eq!(tx.len(), 2, "arm and land go, force-disarm waits");
        link.handle_message(
            t(1.1),
            PX4,
            &ack(
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
            ),
        );
        let tx = drain_tx(&mut link);
        assert!(matches!(&tx[..], [MavMessage::COMMAND_LONG(c)] if c.param2 == 21196.0));
        let ev = drain_events(&mut link);
        assert_eq!(
            ev,
            vec![LinkEvent::CommandResult {
                id: a,
                command: Command::Arm,
                result: CommandOutcome::TemporarilyRejected
            }]
        );
        assert_ne!(b, land);
    }

    #[test]
    fn interval_request_refused_is_reported() {
        let opts = LinkOptions {
            message_intervals: vec![MessageInterval { msg_id: 0, hz: 2.0 }],
            ..LinkOptions::default()
        };
        let mut link = Link::new(opts);
        link.handle_message(t(0.0), PX4, &px4_heartbeat(0x0304_0000, 29));
        link.handle_timeout(t(0.0));
        link.handle_message(
            t(0.1),
            PX4,
            &ack(
                MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                MavResult::MAV_RESULT_FAILED,
            ),
        );
        let ev = drain_events(&mut link);
        assert!(ev.contains(&LinkEvent::MessageIntervalFailed {
            msg_id: 0,
            result: CommandOutcome::Failed
        }));
    }

    #[test]
    fn setpoint_stream_rate_and_liveness() {
        let mut link = connected_link(LinkOptions::default());
        let sp = Setpoint::Position {
            position: Vector3::new(1.0, 2.0, 1.5),
            yaw: 0.0,
        };
        let mut stamps = Vec::new();
        let mut events = Vec::new();
        let mut now = t(1.0);
        // The caller refreshes at 10 Hz for 3 s, then stops.
        let mut next_refresh = now;
        while now < t(6.0) {
            if now >= next_refresh && now < t(4.0) {
                link.set_setpoint(now, sp);
                next_refresh += Duration::from_millis(100);
            }
            link.handle_timeout(now);
            link.handle_message(now, PX4, &px4_heartbeat(0x0006_0000, 29));
            for m in drain_tx(&mut link) {
                if let MavMessage::SET_POSITION_TARGET_LOCAL_NED(p) = m {
                    assert_eq!(p.type_mask.bits(), 2552);
                    assert_eq!(p.coordinate_frame, MavFrame::MAV_FRAME_LOCAL_NED);
                    assert_eq!((p.x, p.y, p.z), (2.0, 1.0, -1.5));
                    assert!((p.yaw - FRAC_PI_2 as f32).abs() < 1e-6);
                    stamps.push(now);
                }
            }
            events.extend(drain_events(&mut link));
            now += Duration::from_millis(1);
        }
        let in_window = stamps
            .iter()
            .filter(|s| **s >= t(1.0) && **s < t(4.0))
            .count();
        assert!(
            (58..=62).contains(&in_window),
            "{in_window} setpoints in 3 s"
        );
        let last = *stamps.last().expect("some setpoints");
        // Last refresh at 3.9 s; liveness 0.5 s: nothing after 4.4 s.
        assert!(last <= t(4.45) && last >= t(4.3), "last setpoint at {last}");
        assert_eq!(
            events
                .iter()
                .filter(|e| **e == LinkEvent::SetpointStreamStopped)
                .count(),
            1
        );
        assert!(!link.streaming());
    }

    #[test]
    fn velocity_setpoint_mask() {
        let m = position_target(
            t(1.0),
            1,
            1,
            &Setpoint::Velocity {
                velocity: Vector3::new(0.0, 0.0, -0.5),
                yaw: 0.0,
            },
        );
        let MavMessage::SET_POSITION_TARGET_LOCAL_NED(p) = m else {
            panic!("wrong message")
        };
        assert_eq!(p.type_mask.bits(), TYPE_MASK_VELOCITY);
        assert_eq!(p.vz, 0.5, "down is +z in NED");
    }

    #[test]
    fn statustext_chunks() {
        let mut link = Link::new(LinkOptions::default());
        link.status_text(Severity::Warning, "short");
        let text: String = (0..120)
            .map(|i| char::from(b'a' + (i % 26) as u8))
            .collect();
        link.status_text(Severity::Info, &text);
        let msgs: Vec<_> = drain_tx(&mut link)
            .into_iter()
            .filter_map(|m| match m {
                MavMessage::STATUSTEXT(s) => Some(s),
                _ => None,
            })
            .collect();
        assert_eq!(msgs.len(), 4);
        assert_eq!(msgs[0].id, 0);
        assert_eq!(msgs[0].severity, MavSeverity::MAV_SEVERITY_WARNING);
        assert_eq!(msgs[0].text.to_str().expect("utf8"), "short");
        let id = msgs[1].id;
        assert_ne!(id, 0);
        let mut joined = String::new();
        for (k, m) in msgs[1..].iter().enumerate() {
            assert_eq!(m.id, id);
            assert_eq!(m.chunk_seq as usize, k);
            joined.push_str(m.text.to_str().expect("utf8").trim_end_matches('\0'));
        }
        assert_eq!(joined, text);
        assert_eq!(
            split_chunks(&"x".repeat(100), 50, 8).len(),
            3,
            "closing empty chunk"
        );
        assert_eq!(split_chunks("é".repeat(30).as_str(), 50, 8)[0].len(), 50);
    }

    #[test]
    fn obstacle_bins_left_obstacle() {
        // An obstacle 90° to the left is 270° clockwise from forward: bin 54.
        let mut bins = ObstacleBins::new(20, 1200);
        bins.add(FRAC_PI_2, 2.0);
        bins.add(FRAC_PI_2 + 0.01, 2.5); // the min wins
        bins.add(0.0, 50.0); // ahead: clear
        bins.add(-FRAC_PI_2, 0.1); // right, closer than min: touching
        let b = bins.finish();
        assert_eq!(b[54], 200);
        assert_eq!(b[0], 1201);
        assert_eq!(b[18], 0);
        assert_eq!(b[36], OBSTACLE_UNKNOWN);
        // The same from 8 CCW sectors (45° each; sector 2 is left).
        let mut sectors = [f32::INFINITY; 8];
        sectors[2] = 2.0;
        sectors[6] = f32::NAN;
        let b = obstacle_bins_from_sectors(&sectors, 20, 1200);
        assert_eq!(b[54], 200);
        assert_eq!(b[0], 1201);
        assert_eq!(b[18], OBSTACLE_UNKNOWN, "right sector unknown");
        let mut link = Link::new(LinkOptions::default());
        link.obstacle_distance(t(2.0), &b, 20, 1200);
        let MavMessage::OBSTACLE_DISTANCE(o) = link.poll_transmit().expect("queued") else {
            panic!("wrong message")
        };
        assert_eq!(o.frame, MavFrame::MAV_FRAME_BODY_FRD);
        assert_eq!(o.increment_f, 5.0);
        assert_eq!(o.time_usec, 2_000_000);
        assert_eq!(o.distances[54], 200);
    }

    #[test]
    fn odometry_encoding() {
        let odo = OdometryInput {
            stamp: t(1.5),
            position: Vector3::new(3.0, 4.0, 1.0),
            roll: 0.0,
            pitch: 0.0,
            yaw: 0.0, // facing east = 90° in NED
            var_xy_m2: 0.01,
            var_z_m2: 0.04,
            var_yaw_rad2: 0.001,
            reset_counter: 2,
            quality: 80,
            local_frd: false,
        };
        let MavMessage::ODOMETRY(o) = odometry_message(1_500_000, &odo) else {
            panic!("wrong message")
        };
        assert_eq!((o.x, o.y, o.z), (4.0, 3.0, -1.0));
        let s = std::f32::consts::FRAC_1_SQRT_2;
        assert!(
            (o.q[0] - s).abs() < 1e-6 && (o.q[3] - s).abs() < 1e-6,
            "{:?}",
            o.q
        );
        assert_eq!(o.frame_id, MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!(o.child_frame_id, MavFrame::MAV_FRAME_BODY_FRD);
        assert_eq!(
            o.estimator_type,
            MavEstimatorType::MAV_ESTIMATOR_TYPE_VISION
        );
        assert_eq!((o.reset_counter, o.quality), (2, 80));
        assert_eq!((o.pose_covariance[0], o.pose_covariance[6]), (0.01, 0.01));
        assert_eq!(o.pose_covariance[20], 0.001);
        assert!(o.vx.is_nan() && o.velocity_covariance[0].is_nan());
        assert_eq!(o.time_usec, 1_500_000);
        // It survives the wire.
        let mut buf = Vec::new();
        wire::encode(PX4, &MavMessage::ODOMETRY(o.clone()), &mut buf);
        let mut d = wire::Deframer::new();
        d.push(&buf);
        let (_, back) = d.next().expect("frame").expect("valid");
        let MavMessage::ODOMETRY(b) = back else {
            panic!("wrong message")
        };
        assert_eq!((b.x, b.reset_counter, b.quality), (o.x, 2, 80));
    }

    #[test]
    fn px4_clock_from_timesync_stamps_odometry_and_answers_on_px4_time() {
        let mut link = connected_link(LinkOptions::default());
        let timesync = |tc1: i64, ts1: i64| {
            MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1,
                ts1,
                target_system: 0,
                target_component: 0,
            })
        };
        // Before PX4's clock is known, PX4's requests go unanswered (its filter must not start
        // from relaxd's clock).
        link.handle_message(t(2.0), PX4, &timesync(0, 12345));
        let tx = drain_tx(&mut link);
        assert!(
            !tx.iter()
                .any(|m| matches!(m, MavMessage::TIMESYNC(ts) if ts.tc1 != 0))
        );
        // relaxd's own request goes out with its clock in ts1.
        link.handle_timeout(t(2.1));
        let ts1 = drain_tx(&mut link)
            .into_iter()
            .find_map(|m| match m {
                MavMessage::TIMESYNC(ts) if ts.tc1 == 0 => Some(ts.ts1),
                _ => None,
            })
            .expect("a TIMESYNC request");
        assert_eq!(ts1, 2_100_000_000);
        // PX4, booted 40 s before relaxd's clock started, answers 4 ms later.
        let px4_ahead_ns: i64 = 40_000_000_000;
        link.handle_message(
            t(2.104),
            PX4,
            &timesync(ts1 + 2_000_000 + px4_ahead_ns, ts1),
        );
        let px4_now = link.px4_time_us(t(3.0)).expect("known");
        assert!((px4_now as i64 - 43_000_000).abs() < 10, "{px4_now}");
        // PX4's requests are answered on PX4's clock now.
        link.handle_message(t(3.0), PX4, &timesync(0, 777));
        let tx = drain_tx(&mut link);
        assert!(
            tx.iter().any(|m| matches!(m, MavMessage::TIMESYNC(ts)
                if ts.ts1 == 777 && (ts.tc1 - 43_000_000_000).abs() < 10_000)),
            "{tx:?}"
        );
        // ODOMETRY carries the pose's time on PX4's clock.
        let odo = OdometryInput {
            stamp: t(2.95),
            position: Vector3::zeros(),
            roll: 0.0,
            pitch: 0.0,
            yaw: 0.0,
            var_xy_m2: f32::NAN,
            var_z_m2: f32::NAN,
            var_yaw_rad2: f32::NAN,
            reset_counter: 0,
            quality: 50,
            local_frd: false,
        };
        link.odometry(&odo);
        let stamp = drain_tx(&mut link)
            .into_iter()
            .find_map(|m| match m {
                MavMessage::ODOMETRY(o) => Some(o.time_usec),
                _ => None,
            })
            .expect("odometry");
        assert!((stamp as i64 - 42_950_000).abs() < 10, "{stamp}");
        // A reply that took 100 ms is not a sample.
        link.handle_message(t(4.0), PX4, &timesync(1, 3_900_000_000));
        assert_eq!(link.px4_time_us(t(3.0)), Some(px4_now));
    }

    #[test]
    fn poll_transmit_frame_sequences() {
        let mut link = Link::new(LinkOptions::default());
        link.status_text(Severity::Info, "a");
        link.status_text(Severity::Info, "b");
        let mut buf = Vec::new();
        assert!(link.poll_transmit_frame(&mut buf));
        assert!(link.poll_transmit_frame(&mut buf));
        assert!(!link.poll_transmit_frame(&mut buf));
        let mut d = wire::Deframer::new();
        d.push(&buf);
        let seqs: Vec<u8> = std::iter::from_fn(|| d.next())
            .map(|r| r.expect("valid").0.sequence)
            .collect();
        assert_eq!(seqs, vec![0, 1]);
    }

    /// Frames `msg` from `h` as bytes and feeds it through a deframer, as the daemon does.
    fn feed(link: &mut Link, now: Timestamp, bytes: &[u8]) {
        let mut d = wire::Deframer::new();
        d.push(bytes);
        while let Some(f) = d.next_frame() {
            link.handle_frame(now, &f.expect("valid frame"));
        }
    }

    #[test]
    fn signing_obeys_only_signed_commands_and_sets_up_the_autopilot() {
        use super::super::signing::{SigningKey, SigningOptions, Verifier};
        let key = SigningKey::from_bytes([9; 32]);
        let opts = SigningOptions {
            enabled: true,
            link_id: 3,
            ..SigningOptions::default()
        };
        let mut link = Link::new(LinkOptions::default());
        link.enable_signing(key.clone(), SigningEpoch::LOCKSTEP, &opts);
        link.handle_timeout(t(0.0));
        // PX4 without signing: its unsigned heartbeat is taken (allow_unsigned_from_autopilot)
        // and answered with SETUP_SIGNING to its ids.
        let mut hb = Vec::new();
        wire::encode(PX4, &px4_heartbeat(0x0304_0000, 29), &mut hb);
        feed(&mut link, t(0.1), &hb);
        assert_eq!(link.autopilot_ids(), Some((1, 1)));
        let setup: Vec<_> = drain_tx(&mut link)
            .into_iter()
            .filter_map(|m| match m {
                MavMessage::SETUP_SIGNING(s) => Some(s),
                _ => None,
            })
            .collect();
        assert_eq!(setup.len(), 1);
        assert_eq!((setup[0].target_system, setup[0].target_component), (1, 1));
        assert_eq!(&setup[0].secret_key, key.bytes());
        assert_eq!(
            setup[0].initial_timestamp,
            SigningEpoch::LOCKSTEP.ticks(t(0.1))
        );
        drain_events(&mut link);

        // Every frame relaxd sends is signed with the key and link id 3.
        link.status_text(Severity::Info, "hello");
        link.handle_timeout(t(1.5));
        let mut out = Vec::new();
        let mut sent = 0;
        let mut v = Verifier::new(key.clone());
        while link.poll_transmit_frame(&mut out) {
            let mut d = wire::Deframer::new();
            d.push(&out);
            let f = d.next_frame().unwrap().unwrap();
            assert!(f.signed());
            assert_eq!(f.raw[f.raw.len() - 13], 3);
            assert!(v.check(f.raw).valid());
            out.clear();
            sent += 1;
        }
        assert!(sent >= 2, "{sent}");

        // A ground station's MISSION_START to component 191: unsigned, ignored and reported
        // once; signed, obeyed; the same signed bytes again, a replay, ignored.
        let gcs = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        };
        let start = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_MISSION_START,
            target_system: 1,
            target_component: 191,
            ..COMMAND_LONG_DATA::default()
        });
        let mut unsigned = Vec::new();
        wire::encode(gcs, &start, &mut unsigned);
        feed(&mut link, t(2.0), &unsigned);
        feed(&mut link, t(2.1), &unsigned);
        let ev = drain_events(&mut link);
        assert_eq!(
            ev,
            vec![LinkEvent::FrameRefused {
                from_system: 255,
                from_component: 190,
                message: "COMMAND_LONG",
                why: SignatureCheck::Unsigned,
            }]
        );
        let mut gcs_signer = Signer::new(key.clone(), 1, SigningEpoch::LOCKSTEP);
        let mut signed = Vec::new();
        wire::encode_signed(gcs, &start, &mut gcs_signer, t(2.2), &mut signed);
        feed(&mut link, t(2.2), &signed);
        let ev = drain_events(&mut link);
        assert!(
            matches!(
                ev.as_slice(),
                [LinkEvent::CommandReceived {
                    from_system: 255,
                    from_component: 190,
                    command: MavCmd::MAV_CMD_MISSION_START,
                    ..
                }]
            ),
            "{ev:?}"
        );
        feed(&mut link, t(2.3), &signed);
        let ev = drain_events(&mut link);
        assert!(
            matches!(
                ev.as_slice(),
                [LinkEvent::FrameRefused {
                    why: SignatureCheck::Replayed,
                    ..
                }]
            ),
            "{ev:?}"
        );
        // Signed with another key: refused.
        let mut wrong = Signer::new(SigningKey::from_bytes([1; 32]), 1, SigningEpoch::LOCKSTEP);
        let mut bad = Vec::new();
        wire::encode_signed(gcs, &start, &mut wrong, t(2.4), &mut bad);
        feed(&mut link, t(2.4), &bad);
        assert!(matches!(
            drain_events(&mut link).as_slice(),
            [LinkEvent::FrameRefused {
                why: SignatureCheck::BadSignature,
                ..
            }]
        ));
        let s = link.signing_stats().unwrap();
        assert_eq!(s.refused_commands, 4, "{s:?}");
        assert_eq!(s.setup_sent, 1);
    }

    #[test]
    fn signing_without_unsigned_telemetry_hands_the_key_over_first() {
        use super::super::signing::{SigningKey, SigningOptions};
        let key = SigningKey::from_bytes([9; 32]);
        let opts = SigningOptions {
            enabled: true,
            allow_unsigned_from_autopilot: false,
            ..SigningOptions::default()
        };
        let mut link = Link::new(LinkOptions::default());
        link.enable_signing(key.clone(), SigningEpoch::LOCKSTEP, &opts);
        let mut hb = Vec::new();
        wire::encode(PX4, &px4_heartbeat(0x0304_0000, 29), &mut hb);
        feed(&mut link, t(0.1), &hb);
        // Not heard (its heartbeat is unsigned), but given the key.
        assert_eq!(link.autopilot_ids(), None);
        assert!(
            drain_tx(&mut link)
                .iter()
                .any(|m| matches!(m, MavMessage::SETUP_SIGNING(_)))
        );
        // Once it signs, it is heard.
        let mut px4 = Signer::new(key, 0, SigningEpoch::LOCKSTEP);
        let mut shb = Vec::new();
        wire::encode_signed(
            PX4,
            &px4_heartbeat(0x0304_0000, 29),
            &mut px4,
            t(1.1),
            &mut shb,
        );
        feed(&mut link, t(1.1), &shb);
        assert_eq!(link.autopilot_ids(), Some((1, 1)));
    }

    #[test]
    fn options_deserialize_with_defaults() {
        let o: LinkOptions = toml::from_str("setpoint_hz = 30.0\n").expect("valid toml");
        assert_eq!(o.setpoint_hz, 30.0);
        assert_eq!(o.component_id, 191);
        assert!(toml::from_str::<LinkOptions>("bogus = 1\n").is_err());
    }
}
