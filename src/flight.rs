//! The flight daemon's whole pure core: the MAVLink session, the mission executive and the
//! navigator, fed with scans and MAVLink messages, producing MAVLink bytes.
//!
//! This is the single code path that flies: `daemon` drives it from tokio tasks on the drone and
//! in real-time SITL, and `sim::lockstep` drives it in simulated time for tests and evaluation.

use crate::autopilot::params::VisionFusion;
use crate::autopilot::{Link, LinkEvent};
use crate::config::Config;
use crate::heading::{HeadingAid, HeadingAidConfig};
use crate::localization::{LANDING_HOLD_BELOW_M, LandingHold, LiveLocalizer, OdometrySend};
use crate::mapping::live::{LiveMapper, MapSave};
use crate::mapping::localizer::LocStatus;
use crate::mission::{Mission, Outcome, Phase, StartReply};
use crate::msg::{FlightMode, Scan, Severity};
use crate::navigator::{NavDecision, Navigator, NavigatorError};
use crate::policy::Policy;
use crate::recorder::{FlightTap, Record, RecordSink, ScanIn};
use crate::replan::{ReplanDone, ReplanJob};
use crate::route::RoutePlanner;
use crate::time::{Timestamp, earliest};
use mavlink::MavHeader;
use mavlink::dialects::common::{MavCmd, MavMessage, MavResult};

/// The daemon core. See the module doc.
pub struct Flight {
    link: Link,
    mission: Mission,
    nav: Navigator,
    /// Mapping mode, when enabled.
    mapper: Option<LiveMapper>,
    /// Localization mode, when enabled.
    localizer: Option<LiveLocalizer>,
    /// `[heading_aid]`, and the aid once the mission flies on a placed survey map (GPS
    /// missions only); `heading_off` once it could not be made.
    heading_cfg: HeadingAidConfig,
    heading: Option<HeadingAid>,
    heading_off: bool,
    /// `[localization] odometry`.
    odometry: OdometrySend,
    /// The pose PX4 fuses, held in Land near the floor.
    landing_hold: LandingHold,
    /// Localization mode: whether PX4 fuses the ODOMETRY, from EKF2_EV_CTRL; None until it
    /// is asked for (with the link's first timer, once the localizer is set).
    vision: Option<VisionFusion>,
    /// Whether PX4's parameters may be read (`[autopilot.params] enabled`).
    read_params: bool,
    /// Status lines of the core itself (localization), merged with the mission's.
    notes: Vec<(Severity, String)>,
    scans: u64,
    decisions: u64,
    /// Re-plans are handed to the caller ([`Flight::poll_replan`]) instead of run at once.
    background_replans: bool,
    /// PX4's global origin is needed: to save a survey map with its place on Earth, to place
    /// a geo-referenced map, or to tell a GPS-less PX4 where the map is.
    origin_wanted: bool,
    /// When GPS_GLOBAL_ORIGIN is asked for next, and how often it has been.
    next_origin_request: Option<Timestamp>,
    origin_requests: u32,
    /// Localization mode with a geo-referenced map: where PX4's local origin is on Earth,
    /// sent to a PX4 that has no origin of its own (no GPS) once.
    origin_for_px4: Option<crate::frames::Geodetic>,
    origin_sent: bool,
    /// The flight recorder ([`Flight::with_recorder`]); it only observes.
    recorder: Option<FlightTap>,
}

/// How often GPS_GLOBAL_ORIGIN is asked for while PX4 has none, and while mapping once it has
/// one (EKF2 may move it), seconds.
const ORIGIN_REQUEST_S: (f64, f64) = (2.0, 10.0);
/// Unanswered GPS_GLOBAL_ORIGIN requests after which a GPS-less PX4 is told the map's origin.
const ORIGIN_REQUESTS_BEFORE_SET: u32 = 3;

impl Flight {
    /// A core for `config`, deciding with `policy`. Fails only on navigator options that
    /// [`Config::validate`] would also have refused.
    ///
    /// `planner` is the survey map to plan the mission on before takeoff (see
    /// [`RoutePlanner::load`]).
    pub fn new(
        config: &Config,
        policy: Box<dyn Policy>,
        planner: Option<RoutePlanner>,
    ) -> Result<Self, NavigatorError> {
        // Localization places the map by scan matching; the map's geodetic origin then only
        // tells a GPS-less PX4 where on Earth its local frame is.
        let planner = match planner {
            Some(p) if config.localization.enabled => Some(p.placed_by_offset()),
            p => p,
        };
        let origin_for_px4 = planner
            .as_ref()
            .filter(|_| config.localization.enabled)
            .and_then(|p| p.local_origin_on_earth());
        let origin_wanted = config.mapping.enabled
            || origin_for_px4.is_some()
            || planner.as_ref().is_some_and(|p| p.wants_global_origin());
        Ok(Flight {
            link: Link::new(config.autopilot.link.clone()),
            mission: Mission::new(config.mission.clone(), planner).with_param_check(
                config.autopilot.params.clone(),
                config.localization.enabled,
                config.autopilot.link.setpoint_liveness_s,
            ),
            nav: Navigator::new(config.navigator.clone(), policy)?,
            mapper: config
                .mapping
                .enabled
                .then(|| LiveMapper::new(config.mapping.clone())),
            localizer: None,
            heading_cfg: config.heading_aid.clone(),
            heading: None,
            heading_off: false,
            odometry: config.localization.odometry,
            landing_hold: LandingHold::default(),
            vision: None,
            read_params: config.autopilot.params.enabled,
            notes: Vec::new(),
            scans: 0,
            decisions: 0,
            background_replans: false,
            origin_wanted,
            next_origin_request: None,
            origin_requests: 0,
            origin_for_px4,
            origin_sent: false,
            recorder: None,
        })
    }

    /// Localization mode: match every scan in the saved map and send ODOMETRY to PX4.
    pub fn with_localizer(mut self, localizer: LiveLocalizer) -> Self {
        self.localizer = Some(localizer);
        self
    }

    /// Records every input and output to `sink` ([`crate::recorder`]); decides nothing.
    pub fn with_recorder(mut self, sink: RecordSink) -> Self {
        self.recorder = Some(FlightTap::new(sink));
        self
    }

    /// After a call: the recorder sees what changed.
    fn observe(&mut self, now: Timestamp) {
        if let Some(r) = &mut self.recorder {
            r.observe(now, &self.mission, &self.link, &self.notes);
        }
    }

    /// An input for the recorder.
    fn record(&mut self, now: Timestamp, input: impl FnOnce() -> Record) {
        if let Some(r) = &mut self.recorder {
            r.input(now, input());
        }
    }

    /// The live localizer, in localization mode (its `status()` is the failsafe hook).
    pub fn localizer(&self) -> Option<&LiveLocalizer> {
        self.localizer.as_ref()
    }

    /// The policy the configuration names; an ONNX model is loaded and its shapes and layout
    /// version checked here, so a bad model stops the daemon before it flies.
    pub fn policy_from_config(
        config: &Config,
    ) -> Result<Box<dyn Policy>, crate::policy::onnx::OnnxError> {
        Ok(match config.policy.kind.as_str() {
            "onnx" => {
                use crate::policy::onnx::{BUILTIN_D3QN, BUILTIN_MODEL, OnnxPolicy};
                let p = if config.policy.model.as_os_str() == BUILTIN_MODEL {
                    OnnxPolicy::from_bytes_with(BUILTIN_D3QN, BUILTIN_MODEL, config.policy.engine)?
                } else {
                    OnnxPolicy::load_with(&config.policy.model, config.policy.engine)?
                };
                tracing::info!(model = %p.file(), engine = p.engine(), "onnx policy loaded");
                Box::new(p)
            }
            _ => Box::new(crate::policy::ReactiveBaseline::new(
                config.policy.baseline.clone(),
            )),
        })
    }

    /// A MAVLink message from the autopilot.
    pub fn handle_mavlink(&mut self, now: Timestamp, header: MavHeader, msg: &MavMessage) {
        self.link.handle_message(now, header, msg);
        self.drain_link_events(now);
        self.observe(now);
    }

    /// A MAVLink frame from the autopilot, with its bytes: what a signed link needs
    /// ([`Flight::with_signing`]); otherwise the same as [`Flight::handle_mavlink`].
    pub fn handle_mavlink_frame(&mut self, now: Timestamp, frame: &crate::autopilot::Frame<'_>) {
        self.link.handle_frame(now, frame);
        self.drain_link_events(now);
        self.observe(now);
    }

    /// MAVLink 2 signing on the autopilot link (`[autopilot.signing]`, its key read by the
    /// caller): see [`Link::enable_signing`].
    pub fn with_signing(
        mut self,
        key: crate::autopilot::signing::SigningKey,
        epoch: crate::autopilot::signing::SigningEpoch,
        opts: &crate::autopilot::signing::SigningOptions,
    ) -> Self {
        self.link.enable_signing(key, epoch, opts);
        self
    }

    /// A new lidar revolution. Returns the navigator's decision when one was made.
    pub fn handle_scan(&mut self, now: Timestamp, scan: &Scan) -> Option<NavDecision> {
        if let Some(r) = &mut self.recorder {
            let vehicle = self.link.vehicle().clone();
            r.input(
                now,
                Record::Scan(Box::new(ScanIn {
                    scan: scan.clone(),
                    vehicle,
                })),
            );
        }
        self.scans += 1;
        if let Some(m) = &mut self.mapper {
            m.on_scan(now, scan, self.link.vehicle());
        }
        // The localizer's prior is the autopilot's pose: without PX4's attitude yet, a scan
        // would be matched at a made-up heading (and counted against the localization).
        if let Some(l) = &mut self.localizer
            && self.link.vehicle().attitude_at.is_some()
        {
            let (loc, note) = l.on_scan(scan, self.link.vehicle());
            if let Some(r) = &self.recorder {
                r.output(Record::Localizer(Box::new(loc)));
            }
            if let Some(text) = note {
                let sev = match l.status() {
                    Some(LocStatus::Diverged) => Severity::Critical,
                    Some(LocStatus::Degraded) => Severity::Warning,
                    _ => Severity::Info,
                };
                announce(&mut self.link, &mut self.notes, sev, text);
            }
            // From the landing on the scan plane meets the floor: the few returns left hold
            // the match along one wall at most, and it slides with PX4's own drift.
            let trusted = l.status() == Some(LocStatus::Tracking)
                && !matches!(self.mission.phase(), Phase::Landing);
            self.mission
                .set_position_trusted(trusted, self.link.vehicle());
            // The failsafe on the hook: without a position source the only safe thing is down,
            // and before takeoff, to stay there.
            if l.status() == Some(LocStatus::Diverged) && l.land_on_divergence() {
                if self.mission.flying() {
                    self.mission.land(
                        now,
                        &mut self.link,
                        Outcome::Aborted("localization diverged".into()),
                        "localization diverged: landing",
                    );
                } else if self.mission.before_takeoff() {
                    self.mission.abort(
                        now,
                        &mut self.link,
                        "localization diverged before takeoff: not taking off",
                    );
                }
            }
        }
        self.heading_aid(scan);
        let d = self
            .mission
            .on_scan(now, scan, &mut self.link, &mut self.nav);
        if let Some(d) = &d {
            self.decisions += 1;
            if let Some(r) = &self.recorder {
                r.output(Record::Decision(Box::new(*d)));
            }
        }
        if !self.background_replans
            && let Some(job) = self.mission.take_replan_job()
        {
            let done = job.run();
            self.mission.on_replan_done(now, done, &mut self.link);
        }
        self.observe(now);
        d
    }

    /// The heading aid's scan ([`crate::heading`]): made when the mission starts flying on a
    /// placed survey map (PX4's heading is best on the ground), then one match per scan, its
    /// correction handed to the mission.
    fn heading_aid(&mut self, scan: &Scan) {
        if !self.heading_cfg.enabled
            || self.localizer.is_some()
            || !self.mission.flying()
            || self.link.vehicle().attitude_at.is_none()
        {
            return;
        }
        if self.heading.is_none()
            && !self.heading_off
            && let Some((planner, origin)) = self.mission.placed_map()
        {
            match HeadingAid::new(&planner.map_image(), self.heading_cfg.clone(), origin) {
                Ok(aid) => self.heading = Some(aid),
                Err(e) => {
                    self.heading_off = true;
                    let text =
                        format!("relax: heading aid off: the planning map cannot be matched: {e}");
                    announce(&mut self.link, &mut self.notes, Severity::Warning, text);
                }
            }
        }
        let Some(aid) = &mut self.heading else {
            return;
        };
        if let Some(text) = aid.on_scan(scan, self.link.vehicle()) {
            let sev = if aid.tracking() {
                Severity::Info
            } else {
                Severity::Warning
            };
            announce(&mut self.link, &mut self.notes, sev, text);
        }
        self.mission.set_heading_correction(aid.correction());
    }

    /// Hands re-plans to the caller ([`Flight::poll_replan`], [`Flight::handle_replan`]) to
    /// run off its decision loop, instead of running them inside [`Flight::handle_scan`]
    /// (the default, for simulated time, where a plan takes no time).
    pub fn with_background_replans(mut self) -> Self {
        self.background_replans = true;
        self.mission.set_replans_elsewhere(true);
        self
    }

    /// With [`Flight::with_background_replans`]: a re-plan to run now ([`ReplanJob::run`],
    /// pure and `Send`); its result goes to [`Flight::handle_replan`]. One at a time: the next
    /// is asked for only after that.
    pub fn poll_replan(&mut self) -> Option<ReplanJob> {
        if self.background_replans {
            self.mission.take_replan_job()
        } else {
            None
        }
    }

    /// A re-plan from [`Flight::poll_replan`] has finished.
    pub fn handle_replan(&mut self, now: Timestamp, done: ReplanDone) {
        self.record(now, || Record::ReplanDone);
        self.mission.on_replan_done(now, done, &mut self.link);
        self.observe(now);
    }

    /// A re-plan from [`Flight::poll_replan`] will never finish (its thread panicked).
    pub fn replan_lost(&mut self, why: &str) {
        if let Some(r) = &mut self.recorder {
            r.output(Record::ReplanLost(why.into()));
        }
        self.mission.on_replan_lost(&mut self.link, why);
        self.observe(Timestamp::ZERO);
    }

    /// Timers: the link's streams and retries, the mission's tick.
    pub fn handle_timeout(&mut self, now: Timestamp) {
        self.record(now, || Record::Timer);
        if self.localizer.is_some() && self.vision.is_none() {
            // Asked at once, also for a passenger (which reads no other parameter); the link
            // sends it when it has heard the autopilot.
            self.vision = Some(if self.read_params {
                self.link.read_param(now, "EKF2_EV_CTRL");
                VisionFusion::Pending
            } else {
                VisionFusion::Unknown
            });
        }
        self.global_origin_timer(now);
        self.link.handle_timeout(now);
        self.drain_link_events(now);
        self.mission.tick(now, &mut self.link);
        if let Some(l) = &mut self.localizer
            && let Some(odo) = l.poll_odometry(now, self.link.vehicle())
        {
            // From relax's Land request on: PX4's heartbeat shows Land up to a second later,
            // when the vehicle may already be on the floor. A pilot's mode ends the hold.
            let in_land = matches!(self.mission.phase(), Phase::Landing)
                && matches!(
                    self.link.vehicle().mode,
                    Some(FlightMode::Land | FlightMode::Offboard)
                );
            let matching = l.status() == Some(LocStatus::Tracking)
                && self.link.vehicle().position.z > LANDING_HOLD_BELOW_M;
            let (odo, began) = self.landing_hold.apply(odo, in_land, matching);
            if let Some(h) = began {
                let text = format!(
                    "relax: landing: the scan plane nears the floor; PX4 is told the vehicle stays at ({:.2}, {:.2}) until it leaves Land",
                    h.position.x, h.position.y
                );
                announce(&mut self.link, &mut self.notes, Severity::Info, text);
            }
            // Polled either way, so that the localizer's schedule moves on.
            if self.odometry_wanted() {
                self.link.odometry(&odo);
            }
        }
        self.observe(now);
    }

    /// Asks PX4 for its global origin while it is needed; tells a GPS-less PX4 the map's.
    fn global_origin_timer(&mut self, now: Timestamp) {
        if !self.origin_wanted
            || self.link.autopilot_ids().is_none()
            || self.next_origin_request.is_some_and(|t| now < t)
        {
            return;
        }
        let known = self.link.global_origin().is_some();
        if known && self.mapper.is_none() {
            return;
        }
        let period = if known {
            ORIGIN_REQUEST_S.1
        } else {
            ORIGIN_REQUEST_S.0
        };
        self.next_origin_request = Some(now + std::time::Duration::from_secs_f64(period));
        if !known
            && !self.origin_sent
            && self.origin_requests >= ORIGIN_REQUESTS_BEFORE_SET
            && let Some(o) = self.origin_for_px4
        {
            self.link.set_global_origin(now, &o);
            self.origin_sent = true;
            self.notes.push((
                Severity::Info,
                format!(
                    "relax: PX4 has no global origin (no GPS): set it from the map, {:.7}, {:.7}",
                    o.lat_deg, o.lon_deg
                ),
            ));
        }
        self.link.command(
            now,
            crate::autopilot::Command::RequestMessage(
                crate::autopilot::link::msg_id::GPS_GLOBAL_ORIGIN,
            ),
        );
        self.origin_requests += 1;
    }

    /// Whether the localizer's poses go to PX4. ODOMETRY has no target, so PX4 forwards each
    /// one to the ground station's link too: worth it only while EKF2 uses it. Held while
    /// EKF2_EV_CTRL is being read (a few tenths of a second after PX4 is heard: on the
    /// ground), sent when it cannot be known.
    fn odometry_wanted(&self) -> bool {
        match self.odometry {
            OdometrySend::Always => true,
            OdometrySend::Fused => {
                matches!(
                    self.vision,
                    Some(VisionFusion::Fused | VisionFusion::Unknown)
                )
            }
        }
    }

    /// EKF2_EV_CTRL's answer (or none) for [`Flight::odometry_wanted`].
    fn on_vision_param(&mut self, fusion: VisionFusion) {
        if self.vision != Some(VisionFusion::Pending) {
            return;
        }
        self.vision = Some(fusion);
        let text = match (fusion, self.odometry) {
            (VisionFusion::Ignored, OdometrySend::Fused) => {
                "relax: PX4 does not fuse external vision (EKF2_EV_CTRL has none of bits 0-3): localization runs, its ODOMETRY is not sent ([localization] odometry = \"always\" sends it)"
            }
            (VisionFusion::Unknown, _) => {
                "relax: EKF2_EV_CTRL unknown (not answered, or not an integer): ODOMETRY is sent as if PX4 fused it"
            }
            _ => return,
        };
        self.notes.push((Severity::Info, text.into()));
    }

    /// Ends the mission safely from outside (SIGTERM): lands if flying; a passenger leaves
    /// the vehicle to its pilot.
    pub fn abort(&mut self, now: Timestamp, why: &str) {
        self.record(now, || Record::Abort(why.into()));
        self.mission.abort(now, &mut self.link, why);
        self.observe(now);
    }

    /// Whether relax flies no mission here (no target): a passenger that maps or localizes.
    pub fn passenger(&self) -> bool {
        self.mission.passenger()
    }

    fn drain_link_events(&mut self, now: Timestamp) {
        while let Some(ev) = self.link.poll_event() {
            match &ev {
                LinkEvent::ArmedChanged(armed) => {
                    if let Some(m) = &mut self.mapper {
                        m.on_armed(*armed);
                    }
                }
                LinkEvent::Param { name, value } if name == "EKF2_EV_CTRL" => {
                    self.on_vision_param(VisionFusion::from_ev_ctrl(*value));
                    self.mission.on_link_event(now, &ev, &mut self.link);
                }
                LinkEvent::ParamUnanswered { name } if name == "EKF2_EV_CTRL" => {
                    self.on_vision_param(VisionFusion::Unknown);
                    self.mission.on_link_event(now, &ev, &mut self.link);
                }
                LinkEvent::CommandResult { .. }
                | LinkEvent::HeartbeatLost
                | LinkEvent::Param { .. }
                | LinkEvent::ParamUnanswered { .. } => {
                    self.mission.on_link_event(now, &ev, &mut self.link);
                }
                LinkEvent::GlobalOrigin(o) => {
                    self.notes.push((
                        Severity::Info,
                        format!(
                            "relax: PX4's global origin: {:.7}, {:.7}, {:.1} m",
                            o.lat_deg, o.lon_deg, o.alt_m
                        ),
                    ));
                }
                LinkEvent::FrameRefused {
                    from_system,
                    from_component,
                    message,
                    why,
                } => {
                    self.notes.push((
                        Severity::Warning,
                        format!(
                            "relax: MAVLink signing: ignored {message} from system {from_system} component {from_component}: {} (further ones from it are counted, not logged)",
                            why.reason()
                        ),
                    ));
                }
                LinkEvent::Px4Event { severity, text } => {
                    // What PX4 would have told a ground station, for relaxd's journal.
                    self.notes.push((*severity, format!("PX4: {text}")));
                }
                LinkEvent::CommandReceived {
                    from_system,
                    from_component,
                    command,
                    ..
                } => self.on_command(now, (*from_system, *from_component), *command),
                _ => {}
            }
        }
    }

    /// A command to relaxd's own component: MISSION_START is the ground station's go.
    fn on_command(&mut self, now: Timestamp, from: (u8, u8), command: MavCmd) {
        let result = match command {
            MavCmd::MAV_CMD_MISSION_START => {
                match self.mission.start_command(now, &mut self.link) {
                    StartReply::Accepted => MavResult::MAV_RESULT_ACCEPTED,
                    StartReply::NotReady(_) => MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
                    StartReply::Denied(_) => MavResult::MAV_RESULT_DENIED,
                }
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        };
        self.link.answer_command(from, command, result);
    }

    /// Mapping mode: a map due for saving (checkpoint, disarm, shutdown) and why. The caller
    /// writes it (`map_file::save_map` is atomic).
    pub fn poll_map_save(&mut self, now: Timestamp) -> Option<MapSave> {
        let mut save = self.mapper.as_mut()?.poll_save(now)?;
        // The map is in PX4's local frame: its origin is PX4's global origin.
        save.geo = self
            .link
            .global_origin()
            .map(|origin| crate::mapping::MapGeo {
                origin,
                heading_deg: 0.0,
            });
        self.record(now, || Record::MapSave);
        Some(save)
    }

    /// Mapping mode: the daemon is stopping; the next [`Flight::poll_map_save`] hands out the
    /// unsaved map.
    pub fn shutdown_mapping(&mut self) {
        if let Some(m) = &mut self.mapper {
            m.on_shutdown();
            if let Some(r) = &mut self.recorder {
                r.output(Record::ShutdownMapping);
            }
        }
    }

    /// The live mapper, in mapping mode.
    pub fn mapper(&self) -> Option<&LiveMapper> {
        self.mapper.as_ref()
    }

    /// Appends the next outgoing MAVLink frame to `out`; false when nothing is queued.
    pub fn poll_transmit(&mut self, out: &mut Vec<u8>) -> bool {
        let start = out.len();
        let sent = self.link.poll_transmit_frame(out);
        if sent && let Some(r) = &self.recorder {
            r.output(Record::MavlinkOut(out[start..].to_vec()));
        }
        sent
    }

    /// The next time [`Flight::handle_timeout`] must be called.
    pub fn poll_timeout(&self, now: Timestamp) -> Option<Timestamp> {
        // The localizer's own schedule; never in the past, so a loop that is late does not spin.
        let odometry = self
            .localizer
            .as_ref()
            .and_then(|l| l.next_odometry_due())
            .map(|t| t.max(now));
        earliest(
            earliest(self.link.poll_timeout(), self.mission.poll_timeout(now)),
            odometry,
        )
    }

    /// Status lines (phase changes, failsafes) since the last call, for the log.
    pub fn drain_notes(&mut self) -> Vec<(Severity, String)> {
        let mut notes = std::mem::take(&mut self.notes);
        notes.extend(self.mission.drain_notes());
        if let Some(r) = &mut self.recorder {
            r.notes_drained();
        }
        notes
    }

    /// The mission phase.
    pub fn phase(&self) -> &Phase {
        self.mission.phase()
    }

    /// The outcome once the mission is over.
    pub fn outcome(&self) -> Option<&Outcome> {
        self.mission.outcome()
    }

    /// The MAVLink session (vehicle state, connection).
    pub fn link(&self) -> &Link {
        &self.link
    }

    /// Scans received and decisions made so far.
    pub fn counters(&self) -> (u64, u64) {
        (self.scans, self.decisions)
    }
}

/// A status line for the ground station (STATUSTEXT) and the log: the core's own lines.
fn announce(link: &mut Link, notes: &mut Vec<(Severity, String)>, sev: Severity, text: String) {
    link.status_text(sev, &text);
    notes.push((sev, text));
}
