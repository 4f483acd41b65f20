//! Lockstep: the flight daemon's core ([`crate::flight::Flight`] and the lidar session) against the
//! SITL core in one process, in simulated time, as fast as the CPU goes.
//!
//! Nothing is mocked: MAVLink crosses as real MAVLink 2 frames through the same framing code the
//! daemon's sockets use, and the lidar as real RPLiDAR bytes at the A1's baud rate. Only the
//! transports (UDP, the pseudo-terminal) and the wall clock are replaced.

use super::pilot::{Pilot, PilotPlan};
use super::px4::{LinkId, Px4Params, Px4Sim};
use super::report::MissionReport;
use super::scenario::Scenario;
use super::sitl::{Sitl, SitlOptions};
use crate::autopilot::signing::{SigningEpoch, SigningKey};
use crate::autopilot::wire::{Deframer, encode};
use crate::config::Config;
use crate::flight::Flight;
use crate::lidar::LidarSession;
use crate::mapping::live::SaveReason;
use crate::mapping::map_file::MapImage;
use crate::mission::StartMode;
use crate::msg::Pose2;
use crate::navigator::ShieldVerdict;
use crate::policy::Policy;
use crate::recorder::{FlightSetup, LidarInput, Recorder, RecorderOptions, RecorderSummary};
use crate::route::RoutePlanner;
use crate::time::Timestamp;
use mavlink::MavHeader;
use std::time::Duration;

/// One ODOMETRY the daemon core sent toward PX4.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct OdometrySent {
    /// When, s.
    pub t_s: f64,
    /// Its position, PX4's local frame, ENU metres.
    pub xy: [f64; 2],
    /// Its quality (-1 failed, 0 unknown, 1-100).
    pub quality: i8,
}

/// A fault injected into a lockstep run, between two simulated times (seconds).
#[derive(Copy, Clone, Debug, PartialEq)]
pub enum Fault {
    /// The lidar sends nothing (cable or sensor fault).
    LidarSilent {
        /// Start, s.
        from_s: f64,
        /// End, s.
        until_s: f64,
    },
    /// Everything the companion sends to PX4 is lost (link cut in one direction).
    CompanionToPx4Lost {
        /// Start, s.
        from_s: f64,
        /// End, s.
        until_s: f64,
    },
    /// Everything PX4 sends to the companion is lost (telemetry cut: heartbeat loss).
    Px4ToCompanionLost {
        /// Start, s.
        from_s: f64,
        /// End, s.
        until_s: f64,
    },
    /// Only the companion's ODOMETRY to PX4 is lost (its external vision stops).
    OdometryLost {
        /// Start, s.
        from_s: f64,
        /// End, s.
        until_s: f64,
    },
    /// Each revolution taken below `below_m` (true height above the ground) reaches relax
    /// with no returns: the scan plane in the floor, as the real PX4 SITL's vehicle touched
    /// down tilted by 2-5 degrees.
    LidarBlindBelow {
        /// Start, s.
        from_s: f64,
        /// End, s.
        until_s: f64,
        /// Height, metres.
        below_m: f64,
    },
    /// relaxd is asked to stop (SIGTERM: `systemctl stop`) at `from_s`, as the daemon asks
    /// the flight core ([`Flight::abort`]); `until_s` is not used.
    Shutdown {
        /// When, s.
        from_s: f64,
        /// Not used.
        until_s: f64,
    },
}

impl Fault {
    fn active(&self, t: f64) -> bool {
        let (a, b) = match *self {
            Fault::LidarSilent { from_s, until_s }
            | Fault::CompanionToPx4Lost { from_s, until_s }
            | Fault::Px4ToCompanionLost { from_s, until_s }
            | Fault::OdometryLost { from_s, until_s }
            | Fault::LidarBlindBelow {
                from_s, until_s, ..
            } => (from_s, until_s),
            Fault::Shutdown { from_s, .. } => (from_s, f64::INFINITY),
        };
        t >= a && t < b
    }
}

/// Lockstep settings.
#[derive(Clone, Debug)]
pub struct LockstepOptions {
    /// I/O exchange period (how often bytes and messages move between the two sides).
    pub io_dt: Duration,
    /// Extra simulated time allowed after the scenario's time limit for landing.
    pub landing_grace: Duration,
    /// Whether to time each decision with the wall clock (for the decision-time benchmark).
    pub time_decisions: bool,
    /// Faults to inject.
    pub faults: Vec<Fault>,
    /// Localization mode: the saved map to localize in (its origin at
    /// `config.planning.map_origin_in_local_m`), with `config.localization`.
    pub localization_map: Option<MapImage>,
    /// PX4 stand-in settings (estimator errors and the like); the default is PX4's.
    pub px4_sim: Px4Sim,
    /// PX4 parameters (e.g. EKF2_GPS_CTRL and EKF2_EV_CTRL for a GPS-denied flight on relax's
    /// ODOMETRY); the default is the stand-in's.
    pub px4: Px4Params,
    /// A scripted manual-mode pilot on PX4's GCS link (see [`super::pilot`]). With one, relax
    /// is not given a mission target (`config.mission.target_m` is left as it is: `None` makes
    /// relax a passenger that only maps or localizes), and the run ends once the pilot has
    /// flown the circuit and the vehicle is disarmed.
    pub pilot: Option<PilotPlan>,
    /// How long each in-flight re-plan takes, in simulated time: with `Some`, re-plans run as
    /// relaxd runs them (off the decision loop, the old route flown meanwhile) and their
    /// results come back this much later, as from a slower computer; with `None` (the
    /// default) they take no time, like every other computation here.
    pub replan_latency: Option<Duration>,
    /// The lidar's noise salt ([`super::sitl::SitlOptions::lidar_salt`]).
    pub lidar_salt: u64,
    /// Who starts the mission: [`StartMode::Auto`] (the default: the simulator's own go), or
    /// the pilot or a ground station of the test's.
    pub start: StartMode,
    /// When relaxd comes up, simulated time from PX4's boot (zero: together). Before it, the
    /// daemon core hears nothing and the lidar is not started: a relaxd started (or restarted
    /// by systemd) while a pilot already flies.
    pub daemon_start: Duration,
    /// With `config.autopilot.signing.enabled`: the key relaxd's core signs with (none:
    /// [`LOCKSTEP_SIGNING_KEY`]); its clock starts at [`SigningEpoch::LOCKSTEP`]. No key file
    /// is read.
    pub signing_key: Option<SigningKey>,
    /// Frames a ground station sends relaxd through PX4's forwarding (its MISSION_START with
    /// `--start command`): (simulated time, s, the whole frame, signed or not), handed to
    /// relaxd's core as PX4 forwards them, signature intact.
    pub gcs_frames: Vec<(f64, Vec<u8>)>,
    /// Record the flight ([`crate::recorder`]) as relaxd would; with
    /// [`crate::recorder::SinkMode::Lossless`] nothing is dropped and its replay is exact.
    pub record: Option<RecorderOptions>,
}

/// The key a lockstep run with signing on uses when [`LockstepOptions::signing_key`] is unset.
pub const LOCKSTEP_SIGNING_KEY: SigningKey = SigningKey::from_bytes([0x5a; 32]);

impl Default for LockstepOptions {
    fn default() -> Self {
        LockstepOptions {
            io_dt: Duration::from_millis(2),
            landing_grace: Duration::from_secs(30),
            time_decisions: false,
            faults: Vec::new(),
            localization_map: None,
            px4_sim: Px4Sim::default(),
            px4: Px4Params::default(),
            pilot: None,
            replan_latency: None,
            lidar_salt: super::sitl::LIDAR_SALT,
            start: StartMode::Auto,
            daemon_start: Duration::ZERO,
            signing_key: None,
            gcs_frames: Vec::new(),
            record: None,
        }
    }
}

/// What the safety shield did over a flight's decisions.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct ShieldTally {
    /// Navigator decisions made.
    pub decisions: u64,
    /// Decisions where the shield replaced the policy's move.
    pub replaced: u64,
    /// Decisions where the shield excluded every move and held the position.
    pub held: u64,
}

impl std::ops::AddAssign for ShieldTally {
    fn add_assign(&mut self, o: Self) {
        self.decisions += o.decisions;
        self.replaced += o.replaced;
        self.held += o.held;
    }
}

impl ShieldTally {
    /// Overrides (replaced or held) per 100 decisions; 0 without decisions.
    pub fn overrides_per_100(&self) -> f64 {
        100.0 * (self.replaced + self.held) as f64 / self.decisions.max(1) as f64
    }
}

/// A finished lockstep run.
#[derive(Debug)]
pub struct LockstepRun {
    /// What the shield did to the policy's decisions.
    pub shield: ShieldTally,
    /// [`super::surroundings::Surroundings::least_clearance_m`] of the flight.
    pub min_clearance_m: f64,
    /// The ground truth's verdict.
    pub report: MissionReport,
    /// The flown track in the world frame.
    pub track: Vec<[f64; 2]>,
    /// Wall-clock nanoseconds per navigator decision (empty unless `time_decisions`).
    pub decision_ns: Vec<u64>,
    /// With [`LockstepOptions::time_decisions`] and re-plans off the loop
    /// ([`LockstepOptions::replan_latency`]): each re-plan's wall time, nanoseconds.
    pub replan_ns: Vec<u64>,
    /// Status lines the daemon core produced, with simulated time.
    pub notes: Vec<(f64, String)>,
    /// The true vehicle pose in PX4's local frame every 20 ms: (time, pose).
    pub truth: Vec<(Timestamp, Pose2)>,
    /// Mapping mode: the map the daemon core built, in PX4's local frame.
    pub map: Option<MapImage>,
    /// Mapping mode: the mapper's pose per scan, in PX4's local frame, as the final map has it
    /// (after the pose graph's optimisations).
    pub map_trajectory: Vec<(Timestamp, Pose2)>,
    /// Mapping mode: the mapper's pose per scan as estimated at the time (online).
    pub map_online_trajectory: Vec<(Timestamp, Pose2)>,
    /// Mapping mode: the mapper's loop-closure counters.
    pub map_loop_stats: Option<crate::mapping::slam::LoopStats>,
    /// Mapping mode: the keyframes' stamps and the pose graph's edges (sequential and loop
    /// closures), to score the constraints against the ground truth.
    pub map_graph: Option<(Vec<Timestamp>, Vec<crate::mapping::graph::Edge>)>,
    /// Localization mode: the matched pose per scan, in the map frame.
    pub loc_trajectory: Vec<(Timestamp, Pose2)>,
    /// Mapping mode: every map the daemon core handed out for saving (as the daemon's
    /// `save_map_if_due` would write it), with simulated time and reason.
    pub map_saves: Vec<(f64, SaveReason)>,
    /// Mapping mode: the last map handed out for saving.
    pub saved_map: Option<MapImage>,
    /// Mapping mode: that map's place on Earth, as it would be saved.
    pub saved_map_geo: Option<crate::mapping::MapGeo>,
    /// With a pilot: the phase it ended in.
    pub pilot_phase: Option<super::pilot::PilotPhase>,
    /// PX4's position estimate at the times of `truth` (local frame, its heading as reported).
    pub px4_estimate: Vec<(Timestamp, Pose2)>,
    /// PX4's mode, failsafe flag and local-position validity whenever one of them changed.
    pub px4_states: Vec<(f64, super::px4::NavMode, bool, bool)>,
    /// GPS off: PX4's vision fusion counters at the end.
    pub px4_vision: Option<crate::sim::estimator::EvStats>,
    /// Every ODOMETRY the daemon core sent (before any injected loss).
    pub odometry_sent: Vec<OdometrySent>,
    /// Every message the daemon core sent toward PX4 (before any injected loss), by MAVLink
    /// name.
    pub companion_sent: std::collections::BTreeMap<&'static str, Sent>,
    /// Signing on: what relaxd's core accepted and refused.
    pub signing: Option<crate::autopilot::SigningStats>,
    /// Frames the PX4 stand-in refused on relaxd's link for their signature (`None`: it got no
    /// SETUP_SIGNING).
    pub px4_signing_refused: Option<u64>,
    /// Of the frames PX4 sent relaxd, how many were signed.
    pub px4_signed_frames: u64,
    /// With [`LockstepOptions::record`]: what the recorder wrote, or why it could not.
    pub recording: Option<Result<RecorderSummary, String>>,
}

/// What the daemon core sent of one message type in a run.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct Sent {
    /// Messages.
    pub count: u64,
    /// Bytes on the wire (whole MAVLink 2 frames).
    pub bytes: u64,
    /// The message has no target system (or targets system 0): PX4 forwards it to every other
    /// link with forwarding on, the ground station's radio among them.
    pub to_all: bool,
}

/// Pushes `bytes` through `deframer` and hands each whole frame to `to`; a corrupt frame is
/// dropped, as a real link drops it.
fn relay(
    deframer: &mut Deframer,
    bytes: &[u8],
    mut to: impl FnMut(MavHeader, &mavlink::dialects::common::MavMessage),
) {
    deframer.push(bytes);
    while let Some(frame) = deframer.next() {
        if let Ok((h, m)) = frame {
            to(h, &m);
        }
    }
}

/// [`relay`] with each frame's bytes, for a side that checks signatures.
fn relay_frames(
    deframer: &mut Deframer,
    bytes: &[u8],
    mut to: impl FnMut(&crate::autopilot::wire::Frame<'_>),
) {
    deframer.push(bytes);
    while let Some(frame) = deframer.next_frame() {
        if let Ok(f) = frame {
            to(&f);
        }
    }
}

/// Flies one mission of `scenario` with seed `seed` and returns the verdict.
///
/// `config.mission.target_m` is overwritten with the scenario's target in PX4's local frame
/// (unless a pilot flies, see [`LockstepOptions::pilot`], or the target is given in the map's
/// frame), and the altitude with the scenario's.
pub fn run_mission(
    scenario: Scenario,
    seed: u64,
    mut config: Config,
    policy: Box<dyn Policy>,
    planner: Option<RoutePlanner>,
    opts: &LockstepOptions,
) -> LockstepRun {
    let sitl_opts = SitlOptions {
        px4_sim: opts.px4_sim.clone(),
        px4: opts.px4.clone(),
        lidar_salt: opts.lidar_salt,
        ..SitlOptions::default()
    };
    let mut sitl = Sitl::new(scenario, seed, sitl_opts);
    if opts.pilot.is_none() {
        // A map-frame target is the caller's: only it knows the map's frame.
        if config.mission.target_frame != crate::mission::TargetFrame::Map
            || config.mission.target_m.is_none()
        {
            config.mission.target_m = Some(sitl.target_local());
        }
        config.mission.start = opts.start;
    }
    let mut pilot = opts.pilot.clone().map(Pilot::new);
    let mut to_pilot = Deframer::default();
    let mut from_pilot = Deframer::default();
    let mut pilot_seq = 0u8;
    let mut map_saves = Vec::new();
    let mut saved_map = None;
    let mut saved_map_geo = None;
    config.mission.altitude_m = sitl.scenario().altitude;
    config.mission.time_limit_s = sitl.scenario().time_limit_s;
    let mut notes: Vec<(f64, String)> = Vec::new();
    let deadline =
        Timestamp::from_secs_f64(sitl.scenario().time_limit_s + 30.0) + opts.landing_grace;
    let policy_name = policy.name().to_string();
    let planner_setup = opts.record.as_ref().and(planner.as_ref()).cloned();
    let mut flight = Flight::new(&config, policy, planner)
        .expect("navigator options are validated with the config");
    if opts.replan_latency.is_some() {
        flight = flight.with_background_replans();
    }
    if config.autopilot.signing.enabled {
        let key = opts.signing_key.clone().unwrap_or(LOCKSTEP_SIGNING_KEY);
        flight = flight.with_signing(key, SigningEpoch::LOCKSTEP, &config.autopilot.signing);
    }
    let mut gcs_frames: Vec<(f64, Vec<u8>)> = opts.gcs_frames.clone();
    gcs_frames.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut gcs_frames = std::collections::VecDeque::from(gcs_frames);
    let mut px4_signed_frames = 0u64;
    // A re-plan running "off the loop": when it finishes, and the job.
    let mut replan: Option<(Timestamp, crate::replan::ReplanJob)> = None;
    if let Some(map) = &opts.localization_map {
        match crate::localization::LiveLocalizer::new(
            map,
            config.localization.clone(),
            config.planning.map_origin_in_local_m,
        ) {
            Ok(loc) => flight = flight.with_localizer(loc),
            Err(e) => notes.push((0.0, format!("localization map refused: {e}"))),
        }
    }
    let mut recording: Option<Result<RecorderSummary, String>> = None;
    let mut recorder = None;
    if let Some(ropts) = &opts.record {
        let setup = FlightSetup {
            source: "lockstep".into(),
            config: config.clone(),
            policy: policy_name,
            background_replans: opts.replan_latency.is_some(),
            planner: planner_setup,
            localization_map: flight.localizer().and(opts.localization_map.clone()),
        };
        match Recorder::start(ropts.clone(), setup, Timestamp::ZERO) {
            Ok(r) => {
                flight = flight.with_recorder(r.sink());
                recorder = Some(r);
            }
            Err(e) => recording = Some(Err(e.to_string())),
        }
    }
    let sink = recorder.as_ref().map(Recorder::sink);
    let mut lidar = LidarSession::new(config.lidar.clone());
    let mut to_daemon = Deframer::default();
    let mut to_px4 = Deframer::default();
    let mut bytes = Vec::with_capacity(512);
    let mut decision_ns = Vec::new();
    let mut shield = ShieldTally::default();
    let mut replan_ns = Vec::new();
    let px4_header = |seq: u8| MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: seq,
    };
    let mut px4_seq = 0u8;
    let mut now = Timestamp::ZERO;
    let daemon_start = Timestamp::ZERO + opts.daemon_start;
    let mut daemon_up = false;
    let mut flight_due = None;
    let mut lidar_due = None;
    let mut end_at: Option<Timestamp> = None;

    let active = |t: Timestamp, pick: fn(&Fault) -> bool| {
        opts.faults
            .iter()
            .any(|f| pick(f) && f.active(t.as_secs_f64()))
    };
    let mut lidar_silent = false;
    let mut shutdown_sent = false;
    let mut truth = Vec::new();
    let mut px4_estimate = Vec::new();
    let mut px4_states: Vec<(f64, super::px4::NavMode, bool, bool)> = Vec::new();
    let mut companion_sent = std::collections::BTreeMap::<&'static str, Sent>::new();
    let mut odometry_sent = Vec::new();
    let mut next_truth = Timestamp::ZERO;
    loop {
        if !daemon_up && now >= daemon_start {
            daemon_up = true;
            if let Some(s) = &sink {
                s.lidar(now, LidarInput::Start);
            }
            lidar.start(now);
            lidar_due = lidar.poll_timeout();
            flight_due = Some(now);
        }
        now += opts.io_dt;
        sitl.advance_to(now);
        let silent = active(now, |f| matches!(f, Fault::LidarSilent { .. }));
        if silent != lidar_silent {
            lidar_silent = silent;
            sitl.lidar_set_silent(silent);
        }
        if now >= next_truth {
            next_truth = now + Duration::from_millis(20);
            let v = sitl.vehicle();
            truth.push((now, sitl.true_pose()));
            let e = sitl.px4().estimated_position();
            px4_estimate.push((
                now,
                Pose2 {
                    x: e.x,
                    y: e.y,
                    yaw: v.yaw,
                },
            ));
        }
        {
            let px4 = sitl.px4();
            let state = (px4.nav_mode(), px4.failsafe(), px4.local_position_valid());
            if px4_states.last().map(|s| (s.1, s.2, s.3)) != Some(state) {
                px4_states.push((now.as_secs_f64(), state.0, state.1, state.2));
            }
        }
        let down_lost = active(now, |f| matches!(f, Fault::Px4ToCompanionLost { .. }));
        let up_lost = active(now, |f| matches!(f, Fault::CompanionToPx4Lost { .. }));
        let odometry_lost = active(now, |f| matches!(f, Fault::OdometryLost { .. }));

        // PX4 -> companion, through real MAVLink 2 frames.
        while let Some((link, msg)) = sitl.px4_poll_transmit() {
            if link == LinkId::Gcs
                && let Some(p) = &mut pilot
            {
                bytes.clear();
                sitl.px4_encode(link, px4_header(px4_seq), &msg, &mut bytes);
                px4_seq = px4_seq.wrapping_add(1);
                relay(&mut to_pilot, &bytes, |h, m| p.handle_message(now, h, m));
                continue;
            }
            if link != LinkId::Onboard || down_lost || !daemon_up {
                continue;
            }
            bytes.clear();
            sitl.px4_encode(link, px4_header(px4_seq), &msg, &mut bytes);
            px4_seq = px4_seq.wrapping_add(1);
            relay_frames(&mut to_daemon, &bytes, |f| {
                px4_signed_frames += f.signed() as u64;
                if let Some(s) = &sink {
                    s.mavlink_in(now, f.raw);
                }
                flight.handle_mavlink_frame(now, f)
            });
        }
        // A ground station's frames, forwarded by PX4 as they are.
        while gcs_frames
            .front()
            .is_some_and(|(t, _)| *t <= now.as_secs_f64())
        {
            let (_, frame) = gcs_frames.pop_front().expect("front");
            relay_frames(&mut to_daemon, &frame, |f| {
                if let Some(s) = &sink {
                    s.mavlink_in(now, f.raw);
                }
                flight.handle_mavlink_frame(now, f)
            });
        }

        // Lidar -> companion, as RPLiDAR bytes at the A1's baud rate.
        let out = sitl.lidar_poll_output();
        if !out.is_empty() && daemon_up {
            if let Some(s) = &sink {
                s.lidar(now, LidarInput::Bytes(out.to_vec()));
            }
            lidar.handle_bytes(now, &out);
        }
        if lidar_due.is_some_and(|t| t <= now) {
            if let Some(s) = &sink {
                s.lidar(now, LidarInput::Timeout);
            }
            lidar.handle_timeout(now);
        }
        while let Some(mut scan) = lidar.poll_scan() {
            let height = sitl.vehicle().position.z;
            let blind = opts.faults.iter().any(|f| {
                matches!(*f, Fault::LidarBlindBelow { below_m, .. } if height < below_m)
                    && f.active(now.as_secs_f64())
            });
            if blind {
                scan.samples.iter_mut().for_each(|s| s.range_m = 0.0);
            }
            let t0 = opts.time_decisions.then(std::time::Instant::now);
            let d = flight.handle_scan(now, &scan);
            if let (Some(t0), Some(_)) = (t0, &d) {
                decision_ns.push(t0.elapsed().as_nanos() as u64);
            }
            if let Some(d) = &d {
                shield.decisions += 1;
                match d.shield {
                    ShieldVerdict::Replaced => shield.replaced += 1,
                    ShieldVerdict::Held => shield.held += 1,
                    ShieldVerdict::Off | ShieldVerdict::Passed => {}
                }
            }
        }
        if let (Some(latency), Some(job)) = (opts.replan_latency, flight.poll_replan()) {
            replan = Some((now + latency, job));
        }
        if replan.as_ref().is_some_and(|(due, _)| *due <= now)
            && let Some((_, job)) = replan.take()
        {
            let t0 = opts.time_decisions.then(std::time::Instant::now);
            let done = job.run();
            if let Some(t0) = t0 {
                replan_ns.push(t0.elapsed().as_nanos() as u64);
            }
            flight.handle_replan(now, done);
        }
        while lidar.poll_event().is_some() {}
        while let Some(req) = lidar.poll_transmit() {
            sitl.lidar_receive(&req);
        }
        while let Some(on) = lidar.poll_motor() {
            sitl.lidar_set_motor(on);
        }
        if daemon_up {
            lidar_due = lidar.poll_timeout();
        }

        // The pilot's sticks and commands -> PX4's GCS link.
        if let Some(p) = &mut pilot {
            let v = sitl.vehicle();
            p.observe(v.position, v.yaw);
            if p.poll_timeout().is_some_and(|t| t <= now) {
                p.handle_timeout(now);
            }
            bytes.clear();
            while let Some(m) = p.poll_transmit() {
                let mut h = p.header();
                h.sequence = pilot_seq;
                pilot_seq = pilot_seq.wrapping_add(1);
                encode(h, &m, &mut bytes);
            }
            if !bytes.is_empty() {
                relay_frames(&mut from_pilot, &bytes, |f| {
                    sitl.px4_receive_frame(LinkId::Gcs, f)
                });
            }
            for (t, text) in p.drain_notes() {
                notes.push((t.as_secs_f64(), text));
            }
        }

        // Companion timers and companion -> PX4.
        if !shutdown_sent && active(now, |f| matches!(f, Fault::Shutdown { .. })) {
            shutdown_sent = true;
            flight.abort(now, "shutdown requested (SIGTERM)");
        }
        if flight_due.is_some_and(|t| t <= now) {
            flight.handle_timeout(now);
        }
        bytes.clear();
        while flight.poll_transmit(&mut bytes) {}
        if !bytes.is_empty() {
            relay_frames(&mut to_px4, &bytes, |f| {
                use mavlink::Message;
                let m = &f.message;
                let sent = companion_sent.entry(m.message_name()).or_default();
                sent.count += 1;
                sent.bytes += f.raw.len() as u64;
                sent.to_all = m.target_system_id().is_none_or(|s| s == 0);
                let odometry = match m {
                    mavlink::dialects::common::MavMessage::ODOMETRY(o) => {
                        // NED on the wire.
                        odometry_sent.push(OdometrySent {
                            t_s: now.as_secs_f64(),
                            xy: [o.y as f64, o.x as f64],
                            quality: o.quality,
                        });
                        true
                    }
                    _ => false,
                };
                if !(up_lost || odometry_lost && odometry) {
                    sitl.px4_receive_frame(LinkId::Onboard, f);
                }
            });
        }
        flight_due = if daemon_up {
            flight.poll_timeout(now)
        } else {
            None
        };
        for (_, text) in flight.drain_notes() {
            notes.push((now.as_secs_f64(), text));
        }
        if let Some(save) = flight.poll_map_save(now) {
            map_saves.push((now.as_secs_f64(), save.reason));
            saved_map = Some(save.image);
            saved_map_geo = save.geo;
        }

        // The run ends a little after the daemon's mission is over and the vehicle is down and
        // disarmed (PX4 may still be landing by itself after a failsafe), or after a crash.
        let down = !sitl.px4().armed();
        let over = match &pilot {
            Some(p) => p.finished() && down,
            None => flight.outcome().is_some() && down,
        };
        if end_at.is_none() && (over || !sitl.collisions().is_empty()) {
            end_at = Some(now + Duration::from_secs(3));
        }
        if end_at.is_some_and(|t| now >= t) || now >= deadline {
            break;
        }
    }
    if let Some(r) = recorder {
        recording = Some(r.finish().map_err(|e| e.to_string()));
    }
    let daemon_outcome = flight.outcome().map(|o| format!("{o:?}"));
    LockstepRun {
        shield,
        min_clearance_m: sitl.surroundings().least_clearance_m(),
        report: MissionReport::from_sitl(&sitl, seed, daemon_outcome),
        track: sitl.track().to_vec(),
        decision_ns,
        replan_ns,
        notes,
        truth,
        map: flight.mapper().map(|m| m.map_image()),
        map_trajectory: flight.mapper().map(|m| m.trajectory()).unwrap_or_default(),
        map_online_trajectory: flight
            .mapper()
            .map(|m| m.online_trajectory())
            .unwrap_or_default(),
        map_loop_stats: flight.mapper().map(|m| m.loop_stats()),
        map_graph: flight.mapper().and_then(|m| m.slam()).map(|s| {
            (
                s.keyframes().iter().map(|k| k.stamp).collect(),
                s.graph().edges().to_vec(),
            )
        }),
        loc_trajectory: flight
            .localizer()
            .map(|l| l.trajectory().to_vec())
            .unwrap_or_default(),
        map_saves,
        saved_map,
        saved_map_geo,
        pilot_phase: pilot.map(|p| p.phase().clone()),
        px4_vision: sitl.px4().vision_stats(),
        px4_estimate,
        px4_states,
        companion_sent,
        odometry_sent,
        signing: flight.link().signing_stats(),
        px4_signing_refused: sitl.px4().signing(LinkId::Onboard),
        px4_signed_frames,
        recording,
    }
}
