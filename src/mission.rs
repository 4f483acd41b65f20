//! The mission executive: a pure state machine that takes the vehicle from the ground to the
//! target and back onto the ground, and decides what to do when something goes wrong.
//!
//! Nothing arms, takes off or takes control without an explicit go ([`StartMode`]). Sequence:
//! wait for the autopilot and the lidar, read PX4's failsafe parameters, stream a hold setpoint
//! and wait for the go. The pilot's go is arming and switching to Offboard (PX4's own companion
//! pattern); the ground station's is MAV_CMD_MISSION_START to relaxd's component, after which
//! relax switches to Offboard while disarmed and then arms (as PX4 requires: Hold needs a global
//! position that a GPS-denied vehicle lacks). Then climb, cruise with the navigator (one
//! decision per scan), stop and hold over the target until slow, land with PX4's Land mode and
//! judge the mission by where the vehicle touched down. Every phase change goes to the ground
//! station as a STATUSTEXT. A mode change or arming is judged by PX4's HEARTBEAT, not by its
//! COMMAND_ACK (some PX4 v1.16 builds ACK DO_SET_MODE twice), and a refusal is logged with
//! PX4's reason.
//!
//! Failsafes: a stale lidar holds position, then lands; a lost heartbeat stops the setpoint stream
//! at once, so PX4 runs its own offboard-loss failsafe (Land, per `firmware-config/`); a mode change
//! by the pilot or PX4 hands control back for good (relax never re-engages in that flight); the
//! time limit lands.

use crate::autopilot::params::{ParamCheck, ParamCheckOptions};
use crate::autopilot::{Command, CommandId, CommandOutcome, Link, LinkEvent};
use crate::msg::{FlightMode, LandedState, Scan, Setpoint, Severity, VehicleState};
use crate::navigator::{NavDecision, Navigator};
use crate::planning::CostGrid;
use crate::replan::{
    FlightGrids, NewRoute, ReplanDone, ReplanJob, ReplanOptions, ReplanReason, ReplanRequest,
    Replanner,
};
use crate::route::RoutePlanner;
use crate::time::Timestamp;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Duration;

/// Who says go.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StartMode {
    /// The pilot arms and switches to Offboard (RC or ground station) while relaxd streams
    /// its setpoints; relaxd never arms.
    #[default]
    Pilot,
    /// A ground station sends MAV_CMD_MISSION_START to relaxd's component; relaxd answers with
    /// COMMAND_ACK, switches to Offboard and arms.
    Command,
    /// relaxd starts by itself as soon as it is ready: the simulator's mode, given only on the
    /// command line (`relaxd --start auto`) and refused on a serial autopilot link.
    Auto,
}

impl StartMode {
    /// What the operator has to do, for the log.
    fn waiting_for(self) -> &'static str {
        match self {
            StartMode::Pilot => "waiting for the pilot to arm and switch to Offboard",
            StartMode::Command => "waiting for MISSION_START from the ground station",
            StartMode::Auto => "starting by itself (SITL)",
        }
    }
}

/// The frame a mission's target and waypoints are given in (`[mission] target_frame`).
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TargetFrame {
    /// PX4's local frame of this boot (ENU metres from the EKF origin).
    #[default]
    Local,
    /// The survey map's frame: what `relax plan` and the map image show.
    Map,
}

/// Mission settings: the `[mission]` section of the daemon's config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MissionOptions {
    /// Target, metres east and north of the autopilot's local origin (the EKF origin, normally
    /// the takeoff point), or of the survey map's origin with `target_frame = "map"`. `None`
    /// means no mission: the daemon flies nothing and waits.
    pub target_m: Option<[f64; 2]>,
    /// Waypoints to pass on the way to the target, in the same frame as the target (usually
    /// the mission planner's path; empty: straight for the target).
    pub waypoints_m: Vec<[f64; 2]>,
    /// The frame of `target_m` and `waypoints_m`: `"local"` (PX4's local frame of this boot,
    /// the default) or `"map"` (the survey map's frame, placed as `[planning] placement`
    /// says before the route is planned; needs `planning.map`).
    pub target_frame: TargetFrame,
    /// Who starts the mission: `"pilot"` (default) or `"command"` ([`StartMode`]).
    pub start: StartMode,
    /// The navigator steers for the first waypoint at least this far ahead, metres (> 0): a
    /// look-ahead along the path, so the drone does not stop at every metre-spaced waypoint.
    pub lookahead_m: f64,
    /// Cruise altitude above the local origin, metres (0.5-50). The paper flies at 4.4 m.
    pub altitude_m: f64,
    /// Altitude error at which the climb counts as done, metres (> 0).
    pub altitude_tolerance_m: f64,
    /// How long the hold setpoint must have streamed before relax switches to Offboard,
    /// seconds (PX4 needs > 0.5 s of setpoints at > 2 Hz before Offboard is allowed).
    pub setpoint_warmup_s: f64,
    /// The whole mission from arming must end within this, seconds; then it lands where it is.
    pub time_limit_s: f64,
    /// No scan for this long in flight: hold position, seconds.
    pub lidar_timeout_s: f64,
    /// No scan for this long in flight: land, seconds (> `lidar_timeout_s`).
    pub lidar_land_after_s: f64,
    /// Position or attitude older than this counts as stale telemetry, seconds.
    pub telemetry_timeout_s: f64,
    /// How often a refused arm or mode command is tried before the mission is aborted.
    pub command_attempts: u32,
    /// How long PX4's HEARTBEAT may take to show a requested mode or arming before the command
    /// is sent again, seconds (PX4's heartbeat comes at 1 Hz).
    pub mode_confirm_s: f64,
    /// How long the vehicle may report a mode other than Offboard before relax accepts that the
    /// pilot or PX4 took over, seconds (covers the heartbeat's 1 Hz lag).
    pub mode_change_grace_s: f64,
    /// Over the target the vehicle holds until its horizontal speed is below this, m/s, before
    /// Land (PX4's Land does not stop first: it brakes while it descends).
    pub settle_speed_m_s: f64,
    /// ... and it is within this of the target, metres (inside the reach radius, so that the
    /// estimate's error and the descent's drift still leave the touchdown inside it).
    pub settle_radius_m: f64,
    /// ... for this long, seconds.
    pub settle_hold_s: f64,
    /// Land anyway after holding over the target this long, seconds.
    pub settle_timeout_s: f64,
    /// Once still over the target, relax itself descends to this height above the takeoff
    /// point (to within `HANDOVER_ABOVE_M`) before PX4's Land takes over, metres (0: Land from
    /// where the vehicle stopped). PX4's Land drifts while it descends (the SITL touched down
    /// 0.4-1.5 m from where Land was asked, hovering; real PX4 about 1 m per metre of descent
    /// in SIH); held in Offboard the descent stays over the target.
    pub descend_to_m: f64,
    /// Descent rate of that descent, m/s.
    pub descend_speed_m_s: f64,
    /// In-flight re-planning around obstacles the survey map lacks (`[mission.replan]`).
    pub replan: ReplanOptions,
}

/// How far above `descend_to_m` the descent may end, metres: PX4's Land starts there. Small,
/// since every metre of PX4's Land descent drifts the touchdown (the real firmware in SIH:
/// about 1 m per metre, a farm touchdown 1.02 m off after Land from 1.2 m).
pub const HANDOVER_ABOVE_M: f64 = 0.15;

impl Default for MissionOptions {
    fn default() -> Self {
        MissionOptions {
            target_m: None,
            waypoints_m: Vec::new(),
            target_frame: TargetFrame::Local,
            start: StartMode::Pilot,
            lookahead_m: 3.0,
            altitude_m: 2.5,
            altitude_tolerance_m: 0.3,
            setpoint_warmup_s: 1.0,
            time_limit_s: 300.0,
            lidar_timeout_s: 0.6,
            lidar_land_after_s: 5.0,
            telemetry_timeout_s: 1.0,
            command_attempts: 3,
            mode_confirm_s: 2.5,
            mode_change_grace_s: 1.5,
            settle_speed_m_s: 0.3,
            settle_radius_m: 0.3,
            settle_hold_s: 1.0,
            settle_timeout_s: 15.0,
            descend_to_m: 0.4,
            descend_speed_m_s: 0.5,
            replan: ReplanOptions::default(),
        }
    }
}

impl MissionOptions {
    /// Problems with the values, each naming its key.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        let mut check = |ok: bool, msg: &str| {
            if !ok {
                p.push(format!("mission.{msg}"));
            }
        };
        // Each time is compared with elapsed time: an infinite or NaN one would never expire.
        let secs = |v: f64, lo: f64, hi: f64| v.is_finite() && v >= lo && v <= hi;
        check(
            (0.5..=50.0).contains(&self.altitude_m),
            "altitude_m must be within 0.5..=50 m",
        );
        check(
            self.altitude_tolerance_m > 0.0 && self.altitude_tolerance_m.is_finite(),
            "altitude_tolerance_m must be > 0",
        );
        check(
            secs(self.setpoint_warmup_s, 0.5, 60.0),
            "setpoint_warmup_s must be within 0.5..=60 s",
        );
        check(
            secs(self.time_limit_s, 1.0, 86_400.0),
            "time_limit_s must be within 1..=86400 s",
        );
        check(
            secs(self.lidar_timeout_s, 0.05, 60.0),
            "lidar_timeout_s must be within 0.05..=60 s",
        );
        check(
            self.lidar_land_after_s > self.lidar_timeout_s && self.lidar_land_after_s <= 600.0,
            "lidar_land_after_s must be greater than lidar_timeout_s and at most 600 s",
        );
        check(
            secs(self.telemetry_timeout_s, 0.05, 60.0),
            "telemetry_timeout_s must be within 0.05..=60 s",
        );
        check(
            (1..=20).contains(&self.command_attempts),
            "command_attempts must be within 1..=20",
        );
        check(
            secs(self.mode_confirm_s, 0.5, 30.0),
            "mode_confirm_s must be within 0.5..=30 s",
        );
        check(
            secs(self.mode_change_grace_s, 0.0, 10.0),
            "mode_change_grace_s must be within 0..=10 s",
        );
        check(
            secs(self.settle_speed_m_s, 0.05, 5.0),
            "settle_speed_m_s must be within 0.05..=5 m/s",
        );
        check(
            secs(self.settle_radius_m, 0.05, 10.0),
            "settle_radius_m must be within 0.05..=10 m",
        );
        check(
            secs(self.settle_hold_s, 0.0, 30.0),
            "settle_hold_s must be within 0..=30 s",
        );
        check(
            secs(self.settle_timeout_s, 1.0, 300.0) && self.settle_timeout_s > self.settle_hold_s,
            "settle_timeout_s must be within 1..=300 s and above settle_hold_s",
        );
        check(
            secs(self.descend_to_m, 0.0, 10.0),
            "descend_to_m must be within 0..=10 m",
        );
        check(
            secs(self.descend_speed_m_s, 0.1, 3.0),
            "descend_speed_m_s must be within 0.1..=3 m/s",
        );
        check(
            self.lookahead_m > 0.0 && self.lookahead_m.is_finite(),
            "lookahead_m must be > 0",
        );
        check(
            self.waypoints_m.iter().flatten().all(|v| v.is_finite()),
            "waypoints_m must hold finite numbers",
        );
        if let Some(t) = self.target_m {
            check(
                t.iter().all(|v| v.is_finite()),
                "target_m must be two finite numbers",
            );
        }
        p.extend(self.replan.problems());
        p
    }
}

/// Where the mission is.
#[derive(Clone, Debug, PartialEq)]
pub enum Phase {
    /// Waiting for the autopilot's heartbeat and fresh position and attitude.
    WaitAutopilot,
    /// Waiting for the lidar's first scans.
    WaitLidar,
    /// No target configured: connected, idle.
    Idle,
    /// Reading PX4's failsafe parameters before anything else.
    CheckParams,
    /// Streaming a hold setpoint and waiting for the go ([`StartMode`]).
    Ready {
        /// When the stream started.
        since: Timestamp,
    },
    /// Offboard mode requested (disarmed: PX4 accepts any mode then).
    EnterOffboard,
    /// Arm command sent, in Offboard.
    Arming,
    /// Climbing to the mission altitude over the takeoff point.
    Climb,
    /// Flying toward the target, one navigator decision per scan.
    Cruise,
    /// Holding position because the lidar went quiet.
    Hold {
        /// Since when.
        since: Timestamp,
    },
    /// Holding over the target until the vehicle is slow enough to land there.
    Settle {
        /// Since when.
        since: Timestamp,
    },
    /// Descending over the target in Offboard, to `mission.descend_to_m`.
    Descend {
        /// Since when.
        since: Timestamp,
        /// The height setpoint, metres (lowered at `descend_speed_m_s`).
        z: f64,
        /// When it was last lowered.
        at: Timestamp,
    },
    /// Land mode requested or active.
    Landing,
    /// The mission is over (see [`Mission::outcome`]).
    Done,
    /// The autopilot's heartbeat was lost in flight; PX4 runs its own failsafe.
    LinkLost,
}

impl Phase {
    /// The phase's name, as the status lines give it.
    pub fn name(&self) -> &'static str {
        match self {
            Phase::WaitAutopilot => "waiting for autopilot",
            Phase::WaitLidar => "waiting for lidar",
            Phase::Idle => "idle (no target)",
            Phase::CheckParams => "reading PX4 parameters",
            Phase::Ready { .. } => "ready",
            Phase::EnterOffboard => "entering offboard",
            Phase::Arming => "arming",
            Phase::Climb => "climbing",
            Phase::Cruise => "cruising",
            Phase::Hold { .. } => "holding (lidar stale)",
            Phase::Settle { .. } => "stopping over the target",
            Phase::Descend { .. } => "descending over the target",
            Phase::Landing => "landing",
            Phase::Done => "done",
            Phase::LinkLost => "autopilot link lost",
        }
    }
}

/// How a mission ended.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub enum Outcome {
    /// The vehicle touched down within the reach radius of the target and disarmed.
    Reached,
    /// The mission was given up; the text says why (the vehicle was landed, or never flew).
    Aborted(String),
    /// The pilot or PX4 took the vehicle out of Offboard: relax handed it back for good.
    HandedBack(String),
    /// The time limit ran out; the vehicle landed where it was.
    TimedOut,
}

impl Outcome {
    /// relaxd's exit status for this outcome ([`crate::daemon::exit_status`]).
    pub fn exit_status(&self) -> u8 {
        use crate::daemon::exit_status::{ABORTED, HANDED_BACK, REACHED, TIMED_OUT};
        match self {
            Outcome::Reached => REACHED,
            Outcome::Aborted(_) => ABORTED,
            Outcome::HandedBack(_) => HANDED_BACK,
            Outcome::TimedOut => TIMED_OUT,
        }
    }
}

/// The answer to a start command (MAV_CMD_MISSION_START).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum StartReply {
    /// Started (MAV_RESULT_ACCEPTED).
    Accepted,
    /// Not yet: try again later (MAV_RESULT_TEMPORARILY_REJECTED); the text says why.
    NotReady(String),
    /// Never in this run (MAV_RESULT_DENIED); the text says why.
    Denied(String),
}

/// An arm or mode command in flight, judged by the HEARTBEAT.
#[derive(Clone, Debug)]
struct Request {
    command: Command,
    id: CommandId,
    sent: Timestamp,
    attempts: u32,
    retry_at: Option<Timestamp>,
}

/// The mission executive.
#[derive(Debug)]
pub struct Mission {
    opts: MissionOptions,
    phase: Phase,
    outcome: Option<Outcome>,
    /// Why the landing was started, kept for the outcome.
    land_reason: Option<Outcome>,
    /// Arrival time of the newest scan.
    last_scan_at: Option<Timestamp>,
    /// When relax took control (the mission clock starts here).
    armed_at: Option<Timestamp>,
    /// Position over which the climb happens.
    takeoff_xy: Option<[f64; 2]>,
    /// The setpoint to keep streaming between decisions.
    setpoint: Option<Setpoint>,
    /// The arm, mode or land command relax waits to see in the heartbeat.
    request: Option<Request>,
    /// When a mode other than Offboard was first seen in an Offboard phase.
    off_mode_since: Option<Timestamp>,
    /// PX4 has shown Land in this landing.
    land_seen: bool,
    /// A go was given (start command accepted, or auto start).
    go: bool,
    /// The vehicle was armed or in the air when relaxd became ready: it commands nothing
    /// unless the pilot hands the vehicle over by switching to Offboard.
    flying_at_start: bool,
    /// PX4's parameters, read before relax may take control.
    params: ParamCheck,
    /// The navigator's reach radius, for judging the touchdown.
    reach_m: f64,
    /// Since when the vehicle has been slow over the target.
    still_since: Option<Timestamp>,
    /// The survey map and planner, when the mission is planned before takeoff (shared with
    /// the re-plans running off the decision loop).
    planner: Option<Arc<RoutePlanner>>,
    /// The re-plans run on another thread: the route's plan frees this thread's search state.
    replans_elsewhere: bool,
    /// The map is placed in the local frame and the target is in the local frame.
    placed: bool,
    /// Added to PX4's heading for the navigator and the obstacle memory, radians
    /// ([`crate::heading`]); the setpoints keep PX4's heading.
    heading_correction: f64,
    /// Since when relax has waited for PX4's global origin to place the map.
    origin_wait_since: Option<Timestamp>,
    /// Index of the route point the navigator steers for (the route is the waypoints, then the
    /// target).
    route_index: usize,
    /// Status lines for the ground station and the log (drained by the caller).
    notes: Vec<(Severity, String)>,
    /// In-flight re-planning state (obstacle memory, progress).
    replanner: Replanner,
    /// The survey map plus the remembered obstacles, for the re-plans (out with a running
    /// re-plan: then empty).
    flight_grids: FlightGrids,
    /// A re-plan asked for and not yet taken by the caller ([`Mission::take_replan_job`]).
    replan_job: Option<ReplanJob>,
    /// Which flight grid the current route was re-planned on (`Some(true)`: the tight one);
    /// `None` while it is the survey map's route.
    replanned_tight: Option<bool>,
    /// Where PX4's position was last trusted, once a position source said it was not (in
    /// localization mode, the localizer lost its match): `None` while it is trusted.
    untrusted_since_xy: Option<[f64; 2]>,
}

/// Period of the executive's own tick (setpoint refresh, staleness checks).
const TICK: Duration = Duration::from_millis(50);
/// How long relax waits for PX4's global origin to place a geo-referenced map, seconds (PX4
/// sets its origin at the first GPS fix).
const ORIGIN_WAIT_S: f64 = 10.0;
/// How long after PX4 refused a command relax tries again.
const RETRY_AFTER: Duration = Duration::from_secs(1);

impl Mission {
    /// A mission in its first phase; with a `planner`, the route is planned on the survey map
    /// before takeoff and the vehicle does not take off when there is no path. PX4's
    /// parameters are checked with the defaults of [`ParamCheckOptions`] unless
    /// [`Mission::with_param_check`] says otherwise.
    pub fn new(opts: MissionOptions, planner: Option<RoutePlanner>) -> Self {
        Mission {
            replanner: Replanner::new(opts.replan.clone()),
            flight_grids: [None, None],
            replan_job: None,
            replanned_tight: None,
            untrusted_since_xy: None,
            planner: planner.map(Arc::new),
            replans_elsewhere: false,
            placed: false,
            heading_correction: 0.0,
            origin_wait_since: None,
            opts,
            phase: Phase::WaitAutopilot,
            outcome: None,
            land_reason: None,
            last_scan_at: None,
            armed_at: None,
            takeoff_xy: None,
            setpoint: None,
            request: None,
            off_mode_since: None,
            land_seen: false,
            go: false,
            flying_at_start: false,
            params: ParamCheck::new(ParamCheckOptions::default(), false, 0.5),
            reach_m: 1.0,
            still_since: None,
            route_index: 0,
            notes: Vec::new(),
        }
    }

    /// The in-flight re-plans run on another thread (relaxd's): the route planned before
    /// takeoff then frees the search state this thread keeps between plans (up to 10 MB on a
    /// farm), which no later plan here would reuse.
    pub fn set_replans_elsewhere(&mut self, elsewhere: bool) {
        self.replans_elsewhere = elsewhere;
    }

    /// The vehicle is in a mode relax did not ask for (`what` says which): once that has lasted
    /// `mode_change_grace_s`, hands it back for good. Returns whether it did.
    fn hand_back_after_grace(
        &mut self,
        now: Timestamp,
        link: &mut Link,
        what: &str,
        mode: Option<FlightMode>,
    ) -> bool {
        let since = *self.off_mode_since.get_or_insert(now);
        if now.secs_since(since) <= self.opts.mode_change_grace_s {
            return false;
        }
        let why =
            format!("{what} (now {mode:?}); relax will not take control again in this flight");
        self.finish(link, Outcome::HandedBack(why));
        true
    }

    /// The parameter check to run before relax takes control: its options, whether relax
    /// flies on its own ODOMETRY (GPS-denied), and the link's setpoint liveness.
    pub fn with_param_check(
        mut self,
        opts: ParamCheckOptions,
        localization: bool,
        setpoint_liveness_s: f64,
    ) -> Self {
        self.params = ParamCheck::new(opts, localization, setpoint_liveness_s);
        self
    }

    /// The current phase.
    pub fn phase(&self) -> &Phase {
        &self.phase
    }

    /// The outcome, once the mission is over.
    pub fn outcome(&self) -> Option<&Outcome> {
        self.outcome.as_ref()
    }

    /// The options in force.
    pub fn options(&self) -> &MissionOptions {
        &self.opts
    }

    /// The target in the local frame at cruise altitude, if any.
    pub fn target(&self) -> Option<Vector3<f64>> {
        self.opts
            .target_m
            .map(|t| Vector3::new(t[0], t[1], self.opts.altitude_m))
    }

    /// The route in the local frame at cruise altitude: the waypoints, then the target.
    pub fn route(&self) -> Vec<Vector3<f64>> {
        let z = self.opts.altitude_m;
        let mut r: Vec<Vector3<f64>> = self
            .opts
            .waypoints_m
            .iter()
            .map(|w| Vector3::new(w[0], w[1], z))
            .collect();
        r.extend(self.target());
        r
    }

    /// Replaces the waypoints (the mission planner's path), before the flight starts.
    pub fn set_waypoints(&mut self, waypoints_m: Vec<[f64; 2]>) {
        self.opts.waypoints_m = waypoints_m;
        self.route_index = 0;
        self.replanned_tight = None;
    }

    /// The status lines [`Mission::drain_notes`] would hand out now, left in place.
    pub fn notes(&self) -> &[(Severity, String)] {
        &self.notes
    }

    /// Status lines produced since the last call (phase changes, failsafes), for the log.
    pub fn drain_notes(&mut self) -> Vec<(Severity, String)> {
        std::mem::take(&mut self.notes)
    }

    /// When the executive wants its next [`Mission::tick`].
    pub fn poll_timeout(&self, now: Timestamp) -> Option<Timestamp> {
        match self.phase {
            Phase::Done => None,
            _ => Some(now + TICK),
        }
    }

    fn set_phase(&mut self, link: &mut Link, phase: Phase, detail: &str, severity: Severity) {
        let text = if detail.is_empty() {
            format!("relax: {}", phase.name())
        } else {
            format!("relax: {}: {}", phase.name(), detail)
        };
        link.status_text(severity, &text);
        self.notes.push((severity, text));
        self.phase = phase;
    }

    fn finish(&mut self, link: &mut Link, outcome: Outcome) {
        let (detail, sev) = match &outcome {
            Outcome::Reached => ("target reached".to_string(), Severity::Info),
            Outcome::Aborted(why) => (format!("aborted: {why}"), Severity::Warning),
            Outcome::HandedBack(why) => (format!("handed back: {why}"), Severity::Warning),
            Outcome::TimedOut => ("time limit reached".to_string(), Severity::Warning),
        };
        link.clear_setpoint();
        self.setpoint = None;
        self.request = None;
        self.outcome = Some(outcome);
        self.set_phase(link, Phase::Done, &detail, sev);
    }

    /// Sends `command` and waits to see it in the heartbeat ([`Mission::drive_request`]).
    fn request(&mut self, now: Timestamp, link: &mut Link, command: Command) {
        let id = link.command(now, command);
        self.request = Some(Request {
            command,
            id,
            sent: now,
            attempts: 1,
            retry_at: None,
        });
    }

    /// Resends the outstanding request when PX4 refused it a second ago or the heartbeat has
    /// not shown it within `mode_confirm_s`. Returns the reason once every attempt is spent.
    fn drive_request(
        &mut self,
        now: Timestamp,
        link: &mut Link,
        unlimited: bool,
    ) -> Option<String> {
        let r = self.request.as_ref()?;
        let due = match r.retry_at {
            Some(at) => now >= at,
            None => now.secs_since(r.sent) > self.opts.mode_confirm_s,
        };
        if !due {
            return None;
        }
        if r.attempts >= self.opts.command_attempts && !unlimited {
            let what = describe(r.command);
            let reason = self.refusal_text(link, r.command, None);
            self.request = None;
            return Some(format!("{what} refused: {reason}"));
        }
        let (command, attempts) = (r.command, r.attempts);
        let id = link.command(now, command);
        self.request = Some(Request {
            command,
            id,
            sent: now,
            attempts: attempts + 1,
            retry_at: None,
        });
        None
    }

    /// PX4's reason for refusing `command`, as far as it has told.
    fn refusal_text(
        &self,
        link: &Link,
        command: Command,
        result: Option<CommandOutcome>,
    ) -> String {
        let mode = match command {
            Command::SetMode(m) => Some(m),
            Command::Arm => link.vehicle().mode,
            _ => None,
        };
        let reason = link.refusal_reason(mode);
        let ack = match result {
            Some(CommandOutcome::Timeout) => "no answer from PX4".to_string(),
            Some(r) => format!("PX4 answered {r:?}"),
            None => "PX4's heartbeat never showed it".to_string(),
        };
        if reason.is_empty() {
            ack
        } else {
            format!("{reason} ({ack})")
        }
    }

    fn hold_here(&mut self, now: Timestamp, link: &mut Link, v: &VehicleState, z: f64) {
        let sp = Setpoint::Position {
            position: Vector3::new(v.position.x, v.position.y, z),
            yaw: v.yaw,
        };
        self.setpoint = Some(sp);
        link.set_setpoint(now, sp);
    }

    /// Starts a landing with PX4's Land mode (always allowed by PX4), remembering why.
    pub fn land(&mut self, now: Timestamp, link: &mut Link, reason: Outcome, detail: &str) {
        if matches!(self.phase, Phase::Landing | Phase::Done) {
            return;
        }
        self.land_reason = Some(reason);
        self.land_seen = false;
        self.off_mode_since = None;
        self.request(now, link, Command::Land);
        let sev = if detail.is_empty() {
            Severity::Info
        } else {
            Severity::Warning
        };
        self.set_phase(link, Phase::Landing, detail, sev);
    }

    /// A request from outside (SIGTERM, operator) to end the mission safely: land if relax
    /// is flying, otherwise stop without touching the vehicle. A passenger
    /// ([`Mission::passenger`]) and a vehicle the pilot flies are left alone.
    pub fn abort(&mut self, now: Timestamp, link: &mut Link, why: &str) {
        if self.passenger() {
            let text = format!("relax: stopping ({why}); the pilot keeps the vehicle");
            link.status_text(Severity::Info, &text);
            self.notes.push((Severity::Info, text));
            return;
        }
        if (self.flying() || matches!(self.phase, Phase::Arming | Phase::EnterOffboard))
            && link.vehicle().armed
        {
            self.land(now, link, Outcome::Aborted(why.to_string()), why);
            return;
        }
        if self.outcome.is_none() && !matches!(self.phase, Phase::Landing) {
            self.finish(link, Outcome::Aborted(why.to_string()));
        }
    }

    /// A start command (MAV_CMD_MISSION_START) from a ground station, in `[mission] start =
    /// "command"`: accepted when relax is ready and the vehicle is on the ground, disarmed.
    pub fn start_command(&mut self, now: Timestamp, link: &mut Link) -> StartReply {
        let reply = if self.opts.start != StartMode::Command {
            StartReply::Denied(format!(
                "mission.start is \"{}\", not \"command\"",
                match self.opts.start {
                    StartMode::Pilot => "pilot",
                    StartMode::Command => "command",
                    StartMode::Auto => "auto",
                }
            ))
        } else if self.passenger() {
            StartReply::Denied("no mission target".into())
        } else if self.go || self.armed_at.is_some() || self.outcome.is_some() {
            StartReply::Denied("the mission has already started".into())
        } else if self.flying_at_start {
            StartReply::Denied(
                "the vehicle was already armed or flying: switch to Offboard to hand it to relax"
                    .into(),
            )
        } else if let Phase::Ready { .. } = self.phase {
            if link.vehicle().armed {
                StartReply::Denied("the vehicle is armed: relax arms it itself".into())
            } else {
                StartReply::Accepted
            }
        } else {
            StartReply::NotReady(format!("relax is {}", self.phase.name()))
        };
        let text = match &reply {
            StartReply::Accepted => "relax: start command accepted".to_string(),
            StartReply::NotReady(why) => format!("relax: start refused for now: {why}"),
            StartReply::Denied(why) => format!("relax: start refused: {why}"),
        };
        let sev = if reply == StartReply::Accepted {
            Severity::Info
        } else {
            Severity::Warning
        };
        self.note(link, sev, text);
        if reply == StartReply::Accepted {
            self.go = true;
            self.tick(now, link);
        }
        reply
    }

    fn fresh(&self, now: Timestamp, at: Option<Timestamp>, limit_s: f64) -> bool {
        at.is_some_and(|t| now.secs_since(t) <= limit_s)
    }

    /// Whether relax has no mission target: it never arms, takes control or lands the vehicle
    /// (a pilot flies; relax maps or localizes).
    pub fn passenger(&self) -> bool {
        self.opts.target_m.is_none()
    }

    /// Whether relax is flying the vehicle (climb, cruise, hold or stopping over the target).
    pub fn flying(&self) -> bool {
        self.in_offboard_phase()
    }

    /// Whether the mission is still on its way to a takeoff: waiting for the autopilot or the
    /// lidar, checking parameters, ready for the go, entering Offboard or arming.
    pub fn before_takeoff(&self) -> bool {
        matches!(
            self.phase,
            Phase::WaitAutopilot
                | Phase::WaitLidar
                | Phase::CheckParams
                | Phase::Ready { .. }
                | Phase::Arming
                | Phase::EnterOffboard
        )
    }

    fn in_offboard_phase(&self) -> bool {
        matches!(
            self.phase,
            Phase::Climb
                | Phase::Cruise
                | Phase::Hold { .. }
                | Phase::Settle { .. }
                | Phase::Descend { .. }
        )
    }

    /// A link event (command results, heartbeat loss, parameters) from [`Link::poll_event`].
    pub fn on_link_event(&mut self, now: Timestamp, ev: &LinkEvent, link: &mut Link) {
        match ev {
            LinkEvent::HeartbeatLost => {
                if link.vehicle().armed && !matches!(self.phase, Phase::Done) {
                    // We cannot command a vehicle we do not hear; stopping the stream makes PX4's
                    // offboard-loss failsafe (Land) take over at once instead of after a stale hold.
                    link.clear_setpoint();
                    self.setpoint = None;
                    self.request = None;
                    self.set_phase(
                        link,
                        Phase::LinkLost,
                        "no heartbeat; PX4 failsafe expected",
                        Severity::Critical,
                    );
                } else if !matches!(self.phase, Phase::Done) {
                    link.clear_setpoint();
                    self.setpoint = None;
                    self.request = None;
                    self.set_phase(
                        link,
                        Phase::WaitAutopilot,
                        "heartbeat lost",
                        Severity::Warning,
                    );
                }
            }
            LinkEvent::CommandResult { id, result, .. } => {
                let Some(r) = &self.request else {
                    return;
                };
                if r.id != *id {
                    return;
                }
                if matches!(
                    result,
                    CommandOutcome::Accepted | CommandOutcome::InProgress
                ) {
                    // The heartbeat decides; a second ACK may still say otherwise.
                    return;
                }
                let what = describe(r.command);
                let reason = self.refusal_text(link, r.command, Some(*result));
                let text = format!(
                    "relax: {what} refused: {reason} (attempt {} of {})",
                    r.attempts, self.opts.command_attempts
                );
                if let Some(r) = &mut self.request {
                    r.retry_at = Some(now + RETRY_AFTER);
                }
                self.note(link, Severity::Warning, text);
            }
            LinkEvent::Param { name, value } => self.params.on_value(name, *value),
            LinkEvent::ParamUnanswered { name } => self.params.on_unanswered(name),
            _ => {}
        }
    }

    /// The periodic step: phase transitions that depend on telemetry and time, setpoint refresh.
    pub fn tick(&mut self, now: Timestamp, link: &mut Link) {
        let v = link.vehicle().clone();
        let telemetry_ok = link.connected(now)
            && self.fresh(now, v.position_at, self.opts.telemetry_timeout_s)
            && self.fresh(now, v.attitude_at, self.opts.telemetry_timeout_s);
        let lidar_ok = self.fresh(now, self.last_scan_at, self.opts.lidar_timeout_s);

        // The pilot or PX4 (failsafe) took the vehicle out of Offboard: hand it back for good.
        if self.in_offboard_phase() {
            if v.mode != Some(FlightMode::Offboard) {
                if self.hand_back_after_grace(now, link, "vehicle left Offboard", v.mode) {
                    return;
                }
            } else {
                self.off_mode_since = None;
            }
            if !v.armed {
                self.finish(link, Outcome::Aborted("disarmed in flight".into()));
                return;
            }
            if let Some(armed_at) = self.armed_at
                && now.secs_since(armed_at) > self.opts.time_limit_s
            {
                self.land(now, link, Outcome::TimedOut, "time limit reached");
                return;
            }
        }

        self.check_replan_deadline(now, link);
        match self.phase.clone() {
            Phase::WaitAutopilot => {
                if telemetry_ok {
                    self.set_phase(link, Phase::WaitLidar, "", Severity::Info);
                }
            }
            Phase::WaitLidar => {
                if !lidar_ok {
                    return;
                }
                if self.opts.target_m.is_none() {
                    self.set_phase(link, Phase::Idle, "no mission target", Severity::Info);
                } else {
                    self.params.start(now, link);
                    self.set_phase(link, Phase::CheckParams, "", Severity::Info);
                }
            }
            Phase::Idle => {}
            Phase::CheckParams => {
                if !self.params.done(now) {
                    return;
                }
                for text in self.params.warnings() {
                    self.note(link, Severity::Warning, format!("relax: PX4 {text}"));
                }
                let refusals = self.params.refusals();
                if !refusals.is_empty() {
                    let why = format!("not taking control: {}", refusals.join("; "));
                    self.finish(link, Outcome::Aborted(why));
                    return;
                }
                self.note(
                    link,
                    Severity::Info,
                    format!("relax: PX4 parameters: {}", self.params.summary()),
                );
                if self.place_map(now, link) != Some(true) {
                    return;
                }
                if !self.plan_route(link, &v) {
                    return;
                }
                self.flying_at_start = v.armed || !matches!(v.landed, LandedState::OnGround);
                self.go = self.opts.start == StartMode::Auto && !self.flying_at_start;
                self.hold_here(now, link, &v, v.position.z);
                let detail = if self.flying_at_start {
                    "the vehicle is already armed or flying: relax commands nothing; switch to Offboard to hand it over"
                } else {
                    self.opts.start.waiting_for()
                };
                self.set_phase(link, Phase::Ready { since: now }, detail, Severity::Info);
            }
            Phase::Ready { since } => {
                // The hold setpoint follows the vehicle, so that a pilot who flew it somewhere
                // and then switches to Offboard has it hold there.
                self.hold_here(now, link, &v, v.position.z);
                if v.armed && v.mode == Some(FlightMode::Offboard) {
                    // The pilot handed the vehicle over (relax's stream is what PX4 flies now).
                    self.engage(now, link, &v, "the pilot switched to Offboard");
                    return;
                }
                if !self.go || !telemetry_ok || now.secs_since(since) < self.opts.setpoint_warmup_s
                {
                    return;
                }
                self.request(now, link, Command::SetMode(FlightMode::Offboard));
                self.set_phase(link, Phase::EnterOffboard, "", Severity::Info);
            }
            Phase::EnterOffboard => {
                self.hold_here(now, link, &v, v.position.z);
                if v.armed {
                    // Armed by someone else meanwhile: relax does not fly what it did not arm.
                    self.finish(
                        link,
                        Outcome::Aborted(
                            "armed by someone else while relax entered Offboard".into(),
                        ),
                    );
                } else if v.mode == Some(FlightMode::Offboard) {
                    self.request(now, link, Command::Arm);
                    self.set_phase(link, Phase::Arming, "", Severity::Info);
                } else if let Some(why) = self.drive_request(now, link, false) {
                    self.finish(link, Outcome::Aborted(why));
                }
            }
            Phase::Arming => {
                self.hold_here(now, link, &v, v.position.z);
                if v.armed && v.mode == Some(FlightMode::Offboard) {
                    self.engage(now, link, &v, "armed in Offboard");
                } else if v.mode.is_some_and(|m| m != FlightMode::Offboard) {
                    let why = format!("PX4 left Offboard before arming (now {:?})", v.mode);
                    self.finish(link, Outcome::Aborted(why));
                } else if let Some(why) = self.drive_request(now, link, false) {
                    self.finish(link, Outcome::Aborted(why));
                }
            }
            Phase::Climb => {
                if let Some(sp) = self.setpoint {
                    link.set_setpoint(now, sp);
                }
                if (v.position.z - self.opts.altitude_m).abs() <= self.opts.altitude_tolerance_m {
                    let detail = match self.opts.target_m {
                        Some(t) => format!("target ({:.1}, {:.1})", t[0], t[1]),
                        None => String::new(),
                    };
                    self.set_phase(link, Phase::Cruise, &detail, Severity::Info);
                }
            }
            Phase::Cruise => {
                let stale_for = self
                    .last_scan_at
                    .map_or(f64::INFINITY, |t| now.secs_since(t));
                if stale_for > self.opts.lidar_timeout_s {
                    self.hold_here(now, link, &v, self.opts.altitude_m);
                    let detail = format!("no scan for {stale_for:.1} s");
                    self.set_phase(link, Phase::Hold { since: now }, &detail, Severity::Warning);
                } else if let Some(sp) = self.setpoint {
                    link.set_setpoint(now, sp);
                }
            }
            Phase::Hold { since } => {
                if lidar_ok {
                    self.set_phase(link, Phase::Cruise, "lidar back", Severity::Info);
                } else if now.secs_since(since) + self.opts.lidar_timeout_s
                    > self.opts.lidar_land_after_s
                {
                    self.land(
                        now,
                        link,
                        Outcome::Aborted("lidar lost".into()),
                        "lidar lost: landing",
                    );
                } else if let Some(sp) = self.setpoint {
                    link.set_setpoint(now, sp);
                }
            }
            Phase::Settle { since } => self.settle(now, link, &v, since),
            Phase::Descend { since, z, at } => self.descend(now, link, &v, since, z, at),
            Phase::Landing => {
                if v.mode == Some(FlightMode::Land) {
                    // PX4 flies the descent itself now; our stream only keeps Offboard alive.
                    link.clear_setpoint();
                    self.setpoint = None;
                    self.request = None;
                    self.land_seen = true;
                    self.off_mode_since = None;
                }
                // A mode relax did not ask for, armed: a pilot's switch or PX4's own failsafe.
                // Asking for Land again would take the vehicle back from them.
                let taken = v.armed
                    && match v.mode {
                        Some(FlightMode::Land) | None => false,
                        Some(FlightMode::Offboard) => self.land_seen,
                        Some(_) => true,
                    };
                if taken {
                    self.hand_back_after_grace(
                        now,
                        link,
                        "vehicle taken out of the landing",
                        v.mode,
                    );
                    return;
                }
                if !v.armed {
                    if let Some([x, y]) = self.untrusted_since_xy {
                        let drift = (v.position.x - x).hypot(v.position.y - y);
                        self.note(
                            link,
                            Severity::Info,
                            format!(
                                "relax: touchdown judged at ({x:.2}, {y:.2}), where PX4's position was last trusted (localization): it moved {drift:.1} m from there after"
                            ),
                        );
                    }
                    let outcome = match self.land_reason.clone() {
                        Some(Outcome::Reached) | None => self.judge_touchdown(&v),
                        Some(other) => other,
                    };
                    self.finish(link, outcome);
                } else if v.mode != Some(FlightMode::Land) {
                    // Land is always allowed: keep asking while the vehicle is up.
                    let _ = self.drive_request(now, link, true);
                    if self.request.is_none() {
                        self.request(now, link, Command::Land);
                    }
                }
            }
            Phase::LinkLost => {
                if telemetry_ok {
                    if v.armed {
                        self.land(
                            now,
                            link,
                            Outcome::Aborted("autopilot link lost in flight".into()),
                            "link regained: landing",
                        );
                    } else {
                        self.finish(
                            link,
                            Outcome::Aborted("autopilot link lost in flight".into()),
                        );
                    }
                }
            }
            Phase::Done => {}
        }
    }

    /// relax takes control: the climb over where the vehicle is.
    fn engage(&mut self, now: Timestamp, link: &mut Link, v: &VehicleState, how: &str) {
        self.request = None;
        self.armed_at = Some(now);
        let xy = [v.position.x, v.position.y];
        self.takeoff_xy = Some(xy);
        let sp = Setpoint::Position {
            position: Vector3::new(xy[0], xy[1], self.opts.altitude_m),
            yaw: v.yaw,
        };
        self.setpoint = Some(sp);
        link.set_setpoint(now, sp);
        let detail = format!("{how}; to {:.1} m", self.opts.altitude_m);
        self.set_phase(link, Phase::Climb, &detail, Severity::Info);
    }

    /// Places the survey map in this boot's local frame (by its geodetic origin when it has
    /// one, see [`crate::route::MapPlacement`]) and brings a map-frame target into the local
    /// frame. `None` while it waits for PX4's global origin; `Some(false)` when the mission
    /// was aborted.
    fn place_map(&mut self, now: Timestamp, link: &mut Link) -> Option<bool> {
        if self.placed {
            return Some(true);
        }
        let mut origin_in_local = None;
        let mut placed_text = None;
        if let Some(planner) = &mut self.planner {
            if planner.wants_global_origin() {
                let Some(px4_origin) = link.global_origin() else {
                    let since = *self.origin_wait_since.get_or_insert(now);
                    if now.secs_since(since) < ORIGIN_WAIT_S {
                        return None;
                    }
                    let why = format!(
                        "not taking control: the survey map is geo-referenced but PX4 reported no global origin in {ORIGIN_WAIT_S:.0} s (no GPS fix yet?); wait for the fix, or fly on an offset with [planning] placement = \"offset\""
                    );
                    self.finish(link, Outcome::Aborted(why));
                    return Some(false);
                };
                let o = Arc::make_mut(planner).place(&px4_origin);
                placed_text = Some(format!(
                    "relax: map placed by its geodetic origin: the map's (0, 0) is {:.2} m east, {:.2} m north of PX4's origin",
                    o[0], o[1]
                ));
            }
            origin_in_local = Some(planner.map_origin_in_local());
        }
        if let Some(text) = placed_text {
            self.note(link, Severity::Info, text);
        }
        if self.opts.target_frame == TargetFrame::Map {
            // Validated with the config: a map-frame target comes with a map.
            let o = origin_in_local.unwrap_or([0.0, 0.0]);
            let to_local = |p: [f64; 2]| [p[0] + o[0], p[1] + o[1]];
            self.opts.waypoints_m = self.opts.waypoints_m.iter().map(|&p| to_local(p)).collect();
            if let Some(t) = self.opts.target_m {
                let l = to_local(t);
                self.opts.target_m = Some(l);
                let text = format!(
                    "relax: target ({:.2}, {:.2}) on the map is ({:.2}, {:.2}) in the local frame",
                    t[0], t[1], l[0], l[1]
                );
                self.note(link, Severity::Info, text);
            }
            self.opts.target_frame = TargetFrame::Local;
        }
        self.placed = true;
        Some(true)
    }

    /// Plans the route on the survey map from where the vehicle is; false (and the mission
    /// aborted) when there is no path.
    fn plan_route(&mut self, link: &mut Link, v: &VehicleState) -> bool {
        let (Some(planner), Some(target)) = (&self.planner, self.opts.target_m) else {
            return true;
        };
        if !self.opts.waypoints_m.is_empty() {
            // The operator's own route: flown as given (the map still serves the re-plans).
            let text = format!(
                "relax: flying the {} configured waypoints",
                self.opts.waypoints_m.len()
            );
            self.note(link, Severity::Info, text);
            return true;
        }
        let planned = planner.plan([v.position.x, v.position.y], target);
        if self.replans_elsewhere {
            crate::planning::release_thread_state();
        }
        match planned {
            Ok(path) => {
                let detail = format!(
                    "{} path, {:.1} m, {} waypoints",
                    path.planner,
                    path.length_m,
                    path.waypoints.len()
                );
                let mut wps = path.waypoints;
                wps.pop(); // the target itself is the route's last point
                self.set_waypoints(wps);
                self.note(link, Severity::Info, format!("relax: planned: {detail}"));
                true
            }
            Err(e) => {
                let why = format!("no mission: {e}");
                link.status_text(Severity::Critical, &format!("relax: {why}"));
                self.finish(link, Outcome::Aborted(why));
                false
            }
        }
    }

    /// Over the target: hold there until the vehicle is slow, then land.
    fn settle(&mut self, now: Timestamp, link: &mut Link, v: &VehicleState, since: Timestamp) {
        if let Some(sp) = self.setpoint {
            link.set_setpoint(now, sp);
        }
        let speed = v.velocity.xy().norm();
        let off = self
            .opts
            .target_m
            .map_or(0.0, |t| (v.position.x - t[0]).hypot(v.position.y - t[1]));
        let radius = self.opts.settle_radius_m.min(self.reach_m);
        let held = if speed < self.opts.settle_speed_m_s && off <= radius {
            now.secs_since(*self.still_since.get_or_insert(now))
        } else {
            self.still_since = None;
            0.0
        };
        let detail = if held >= self.opts.settle_hold_s {
            format!("{speed:.2} m/s, {off:.2} m from the target")
        } else if now.secs_since(since) > self.opts.settle_timeout_s {
            format!(
                "still {speed:.2} m/s and {off:.2} m from the target after {:.0} s",
                self.opts.settle_timeout_s
            )
        } else {
            return;
        };
        if self.opts.descend_to_m > 0.0 && v.position.z > self.opts.descend_to_m + HANDOVER_ABOVE_M
        {
            let phase = Phase::Descend {
                since: now,
                z: v.position.z,
                at: now,
            };
            self.set_phase(link, phase, &detail, Severity::Info);
        } else {
            self.land(now, link, Outcome::Reached, &detail);
        }
    }

    /// Down over the target in Offboard, then PX4's Land for the touchdown.
    fn descend(
        &mut self,
        now: Timestamp,
        link: &mut Link,
        v: &VehicleState,
        since: Timestamp,
        z: f64,
        at: Timestamp,
    ) {
        let floor = self.opts.descend_to_m;
        let Some(t) = self.opts.target_m else {
            return;
        };
        // PX4's position controller lets the vehicle wander off the point while it descends
        // (half a metre in SIH); the descent pauses until it is back over the target.
        let off = (v.position.x - t[0]).hypot(v.position.y - t[1]);
        let over = off <= self.opts.settle_radius_m.min(self.reach_m);
        let z = if over {
            (z - self.opts.descend_speed_m_s * now.secs_since(at)).max(floor)
        } else {
            z
        };
        let yaw = match self.setpoint {
            Some(Setpoint::Position { yaw, .. } | Setpoint::Velocity { yaw, .. }) => yaw,
            None => v.yaw,
        };
        let sp = Setpoint::Position {
            position: Vector3::new(t[0], t[1], z),
            yaw,
        };
        self.setpoint = Some(sp);
        link.set_setpoint(now, sp);
        self.phase = Phase::Descend { since, z, at: now };
        let low = v.position.z <= floor + HANDOVER_ABOVE_M;
        // Long enough for the whole descent and as long again to settle on the floor.
        let budget =
            2.0 * (self.opts.altitude_m / self.opts.descend_speed_m_s) + self.opts.settle_timeout_s;
        if (low && over) || now.secs_since(since) > budget {
            let detail = format!(
                "{:.2} m above the takeoff point, {off:.2} m from the target",
                v.position.z
            );
            self.land(now, link, Outcome::Reached, &detail);
        }
    }

    /// Where the vehicle touched down decides the mission.
    fn judge_touchdown(&self, v: &VehicleState) -> Outcome {
        let Some(t) = self.opts.target_m else {
            return Outcome::Reached;
        };
        let [x, y] = self
            .untrusted_since_xy
            .unwrap_or([v.position.x, v.position.y]);
        let d = (x - t[0]).hypot(y - t[1]);
        if d <= self.reach_m {
            Outcome::Reached
        } else {
            Outcome::Aborted(format!(
                "touched down {d:.1} m from the target, outside the reach radius of {:.1} m",
                self.reach_m
            ))
        }
    }

    /// The survey map and where its (0, 0) lies in PX4's local frame, once it is placed for
    /// this flight; None without a map or before.
    pub fn placed_map(&self) -> Option<(&RoutePlanner, [f64; 2])> {
        let p = self.planner.as_deref().filter(|_| self.placed)?;
        Some((p, p.map_origin_in_local()))
    }

    /// Whether PX4's horizontal position is trusted now. In localization mode PX4 flies on
    /// relax's own ODOMETRY, and in the landing's last metre the scan plane meets the floor:
    /// the match loses hold and PX4 drifts (in the real PX4 SITL by 13-25 m within seconds of
    /// the touchdown). The touchdown is then judged where the position was last trusted: the
    /// vehicle stood still over the target there, and PX4's Land goes straight down.
    pub fn set_position_trusted(&mut self, trusted: bool, v: &VehicleState) {
        if trusted {
            self.untrusted_since_xy = None;
        } else if self.untrusted_since_xy.is_none() {
            self.untrusted_since_xy = Some([v.position.x, v.position.y]);
        }
    }

    /// The heading aid's correction of PX4's heading, radians ([`crate::heading`]).
    pub fn set_heading_correction(&mut self, radians: f64) {
        self.heading_correction = radians;
    }

    /// A new scan: in Cruise, one navigator decision and its setpoint.
    pub fn on_scan(
        &mut self,
        now: Timestamp,
        scan: &Scan,
        link: &mut Link,
        nav: &mut Navigator,
    ) -> Option<NavDecision> {
        self.last_scan_at = Some(now);
        if !matches!(self.phase, Phase::Cruise | Phase::Hold { .. }) {
            return None;
        }
        let route = self.route();
        let px4_yaw = link.vehicle().yaw;
        let mut v = link.vehicle().clone();
        // The scan is turned into the map frame with the corrected heading; the setpoint keeps
        // PX4's (below), so the vehicle does not turn.
        if self.heading_correction != 0.0 {
            v.yaw = crate::frames::wrap_pi(px4_yaw + self.heading_correction);
        }
        // Look ahead along the route: skip waypoints already within `lookahead_m`, but never
        // past one the vehicle cannot see straight from here in the grid of the latest
        // re-plan (a route bending round a bar it is pressed against would otherwise put the
        // look-ahead point behind that bar).
        let here = v.position.xy();
        let sight = self.steer_grid();
        let mut idx = self.route_index;
        while idx + 1 < route.len()
            && (route[idx].xy() - here).norm() < self.opts.lookahead_m
            && sight.is_none_or(|(planner, grid)| {
                let next = route[idx + 1];
                planner.line_clear(
                    grid,
                    [here.x, here.y],
                    [next.x, next.y],
                    planner.vehicle_radius_m().min(grid.radius_m()),
                )
            })
        {
            idx += 1;
        }
        self.route_index = idx;
        let goal = *route.get(self.route_index)?;
        if nav.target() != Some(goal) {
            nav.set_target(goal);
        }
        let last = self.route_index + 1 == route.len();
        nav.set_squeeze(self.replanned_tight == Some(true));
        let mut decision = nav.step(scan, &v);
        decision.setpoint = with_yaw(decision.setpoint, px4_yaw);
        tracing::trace!(
            t = now.as_secs_f64(),
            x = here.x,
            y = here.y,
            goal_x = goal.x,
            goal_y = goal.y,
            route_index = self.route_index,
            route_len = route.len(),
            action = decision.action.index(),
            shield = ?decision.shield,
            squeeze = nav.squeeze(),
            final_approach = decision.final_approach,
            sectors = ?decision.observation.sectors,
            "decision"
        );
        if decision.reached && last {
            // Stop and hold over the target before Land: PX4's Land brakes while it descends,
            // so a vehicle still moving would touch down past the target.
            self.reach_m = nav.options().reach_radius_m;
            let sp = Setpoint::Position {
                position: goal,
                yaw: px4_yaw,
            };
            self.setpoint = Some(sp);
            link.set_setpoint(now, sp);
            self.still_since = None;
            let detail = format!("{:.2} m away", decision.distance_to_target);
            self.set_phase(link, Phase::Settle { since: now }, &detail, Severity::Info);
        } else {
            self.setpoint = Some(decision.setpoint);
            link.set_setpoint(now, decision.setpoint);
            self.replan_if_needed(now, nav, &v, &route);
        }
        Some(decision)
    }

    /// The planner and the flight grid the current route was re-planned on, if it was.
    fn steer_grid(&self) -> Option<(&RoutePlanner, &CostGrid)> {
        let planner = self.planner.as_ref()?;
        let k = usize::from(self.replanned_tight?);
        self.flight_grids[k].as_ref().map(|(g, _)| (&**planner, g))
    }

    /// After a cruise decision: record the scan in the obstacle memory and, when the route is
    /// blocked or the vehicle is stuck ([`crate::replan`]), ask for a re-plan from here: a
    /// [`ReplanJob`] for the caller to run ([`Mission::take_replan_job`]) and hand back
    /// ([`Mission::on_replan_done`]). The old route is flown meanwhile.
    fn replan_if_needed(
        &mut self,
        now: Timestamp,
        nav: &Navigator,
        v: &VehicleState,
        route: &[Vector3<f64>],
    ) {
        let Some(planner) = &self.planner else {
            return;
        };
        let rest: Vec<[f64; 2]> = route[self.route_index..]
            .iter()
            .map(|p| [p.x, p.y])
            .collect();
        let here = [v.position.x, v.position.y];
        let Some(why) = self.replanner.observe(
            now,
            here,
            v.yaw,
            nav.returns(),
            nav.options().min_range_m,
            &rest,
            self.route_index,
            planner.radius_m(),
        ) else {
            return;
        };
        self.replanner.start(now, why);
        self.replan_job = Some(ReplanJob::new(
            Arc::clone(planner),
            std::mem::take(&mut self.flight_grids),
            self.replanner.memory(),
            ReplanRequest {
                here,
                rest,
                why,
                rejoin_m: self.replanner.options().rejoin_for(why),
                close_gap: why == ReplanReason::Stalled && self.replanned_tight == Some(true),
                started: now,
            },
        ));
    }

    /// The re-plan the last scan asked for, to run ([`ReplanJob::run`]) and hand back with
    /// [`Mission::on_replan_done`]; at most one runs at a time.
    pub fn take_replan_job(&mut self) -> Option<ReplanJob> {
        self.replan_job.take()
    }

    /// A finished re-plan: its route is flown from now on, unless it came after
    /// `replan.deadline_s` (it was planned from where the vehicle was then) or the cruise is
    /// over; every outcome goes to the ground station.
    pub fn on_replan_done(&mut self, now: Timestamp, done: ReplanDone, link: &mut Link) {
        self.flight_grids = done.grids;
        self.replanner.finish();
        let why = done.why;
        for text in done.notes {
            self.note(link, Severity::Info, text);
        }
        if !matches!(self.phase, Phase::Cruise | Phase::Hold { .. }) {
            return;
        }
        let took_s = now.secs_since(done.started);
        let late = took_s > self.opts.replan.deadline_s;
        // The vehicle flew on meanwhile: it joins the new route where it is now, if it can see
        // it from there; a late route it cannot see is dropped (an on-time one starts at its
        // beginning, as when the vehicle has not moved).
        let join = match (&done.result, &self.planner) {
            (Ok(new), Some(planner)) => self.flight_grids[usize::from(new.tight)]
                .as_ref()
                .and_then(|(grid, _)| {
                    let v = link.vehicle();
                    crate::replan::rejoin_index(
                        planner,
                        grid,
                        &new.route,
                        done.from,
                        [v.position.x, v.position.y],
                        self.opts.lookahead_m,
                    )
                }),
            _ => None,
        };
        if late && done.result.is_ok() && join.is_none() {
            let text = format!(
                "relax: re-plan ({why}) took {took_s:.1} s, over mission.replan.deadline_s ({:.1} s), and the vehicle cannot see its route from where it is now: dropped, keeping the route",
                self.opts.replan.deadline_s
            );
            self.note(link, Severity::Warning, text);
            return;
        }
        let (text, severity) = match done.result {
            Ok(NewRoute {
                mut route,
                path,
                tight,
            }) => {
                let text = format!(
                    "relax: re-planned ({why}{}): {} path, {:.1} m, {} waypoints",
                    if tight { ", vehicle radius only" } else { "" },
                    path.planner,
                    path.length_m,
                    route.len()
                );
                route.pop(); // the target itself is the route's last point
                self.set_waypoints(route);
                self.route_index = join.unwrap_or(0);
                self.replanned_tight = Some(tight);
                if late {
                    let text = format!(
                        "{text}; it took {took_s:.1} s (over mission.replan.deadline_s): joined at waypoint {}",
                        self.route_index
                    );
                    (text, Severity::Warning)
                } else {
                    (text, Severity::Info)
                }
            }
            Err(e) => (
                format!(
                    "relax: re-plan failed ({why}): {}; keeping the route",
                    e.map_or_else(|| "no grid".to_string(), |e| e.to_string())
                ),
                Severity::Warning,
            ),
        };
        self.note(link, severity, text);
    }

    /// The re-plan taken with [`Mission::take_replan_job`] never came back (its thread
    /// panicked): the route is kept and the grids are built afresh for the next one.
    pub fn on_replan_lost(&mut self, link: &mut Link, why: &str) {
        self.replanner.finish();
        self.flight_grids = [None, None];
        let text = format!("relax: re-plan lost ({why}); keeping the route");
        self.note(link, Severity::Error, text);
    }

    /// A status line for the ground station and the log.
    fn note(&mut self, link: &mut Link, severity: Severity, text: String) {
        link.status_text(severity, &text);
        self.notes.push((severity, text));
    }

    /// A re-plan running past its deadline is reported once (the route it brings will be
    /// dropped).
    fn check_replan_deadline(&mut self, now: Timestamp, link: &mut Link) {
        if let Some(why) = self.replanner.overdue(now) {
            let deadline_s = self.opts.replan.deadline_s;
            let text = format!(
                "relax: re-plan ({why}) still running after {deadline_s:.1} s (mission.replan.deadline_s): flying the old route"
            );
            self.note(link, Severity::Warning, text);
        }
    }
}

/// How a command is named in the log.
fn describe(command: Command) -> String {
    match command {
        Command::Arm => "arming".into(),
        Command::SetMode(FlightMode::Offboard) => "Offboard".into(),
        Command::SetMode(m) => format!("mode {m:?}"),
        Command::Land => "Land".into(),
        other => format!("{other:?}"),
    }
}

/// `sp` with its heading replaced.
fn with_yaw(sp: Setpoint, yaw: f64) -> Setpoint {
    match sp {
        Setpoint::Position { position, .. } => Setpoint::Position { position, yaw },
        Setpoint::Velocity { velocity, .. } => Setpoint::Velocity { velocity, yaw },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// PX4's HEARTBEAT, armed, in `mode`.
    fn heartbeat(link: &mut Link, now: Timestamp, mode: crate::sim::px4::NavMode) {
        use mavlink::dialects::common::{
            HEARTBEAT_DATA, MavAutopilot, MavMessage, MavModeFlag, MavState, MavType,
        };
        let custom_mode = mode.custom_mode();
        let header = mavlink::MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        };
        let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        });
        link.handle_message(now, header, &msg);
    }

    #[test]
    fn a_pilot_taking_the_vehicle_out_of_the_landing_keeps_it() {
        use crate::sim::px4::NavMode;
        let at = Timestamp::from_secs_f64;
        for (first, then) in [
            // In Land, then the pilot's Position mode.
            (NavMode::Land, NavMode::Position),
            // Before PX4 showed Land: Position instead of relax's Offboard.
            (NavMode::Offboard, NavMode::Position),
        ] {
            let mut link = Link::new(crate::autopilot::LinkOptions::default());
            let mut m = Mission::new(MissionOptions::default(), None);
            m.phase = Phase::Landing;
            m.land_reason = Some(Outcome::Reached);
            heartbeat(&mut link, at(1.0), first);
            m.tick(at(1.0), &mut link);
            assert_eq!(m.outcome(), None, "{first:?}");
            let asked = m.request.as_ref().map(|r| (r.sent, r.attempts));
            // WHEN the mode changes to one relax did not ask for, armed
            heartbeat(&mut link, at(2.0), then);
            m.tick(at(2.0), &mut link);
            heartbeat(&mut link, at(3.0), then);
            m.tick(at(3.0), &mut link);
            // THEN relax asks for nothing more during the grace, and then hands the vehicle back
            assert_eq!(
                m.request.as_ref().map(|r| (r.sent, r.attempts)),
                asked,
                "{first:?}"
            );
            assert_eq!(m.outcome(), None, "{first:?}");
            heartbeat(&mut link, at(4.0), then);
            m.tick(at(4.0), &mut link);
            assert!(
                matches!(m.outcome(), Some(Outcome::HandedBack(why)) if why.contains("taken out of the landing")),
                "{first:?}: {:?}",
                m.outcome()
            );
            assert!(m.request.is_none(), "{first:?}: {:?}", m.request);
        }
    }

    #[test]
    fn the_touchdown_is_judged_where_the_position_was_last_trusted() {
        let opts = MissionOptions {
            target_m: Some([0.0, -14.0]),
            ..MissionOptions::default()
        };
        let mut m = Mission::new(opts, None);
        let mut v = VehicleState {
            position: Vector3::new(0.2, -13.9, 0.4),
            ..VehicleState::default()
        };
        m.set_position_trusted(true, &v);
        assert_eq!(m.judge_touchdown(&v), Outcome::Reached);
        // GIVEN the localization lost over the target, and PX4 dead-reckoning 13 m away
        m.set_position_trusted(false, &v);
        v.position.x = 13.0;
        m.set_position_trusted(false, &v);
        // THEN the touchdown is where the position was last trusted
        assert_eq!(m.judge_touchdown(&v), Outcome::Reached);
        // WHEN the position is trusted again THEN PX4's own position is judged
        m.set_position_trusted(true, &v);
        assert!(
            matches!(m.judge_touchdown(&v), Outcome::Aborted(t) if t.contains("outside the reach radius"))
        );
    }
}
