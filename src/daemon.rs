//! The flight daemon's tokio edge: the only place that spawns tasks and touches the serial port
//! and the MAVLink transport. It moves bytes and messages into [`Flight`] and out again; every
//! decision is made there.
//!
//! Tasks: the lidar driver (reads the serial port, runs the lidar session, hands over whole
//! scans through a channel of depth 2 with `try_send`, so a slow decision loop drops old scans
//! and never blocks the reader), in-flight re-plans and map writes on tokio's blocking pool (a
//! plan over the whole site can outlast PX4's offboard-loss timeout, an `fsync` on an SD card
//! can take most of a second), and the decision loop here (MAVLink in and out, scans, re-plan
//! results, timers, systemd readiness and watchdog). The flight recorder writes on a thread of
//! its own, fed through a queue that drops rather than waits. If the decision loop hangs, the
//! setpoint stream stops with it and PX4 runs its offboard-loss failsafe; the systemd watchdog
//! then restarts the service.

use crate::autopilot::transport::{
    ConnectionString, Transport, TransportError, wait_for_heartbeat,
};
use crate::autopilot::wire::Deframer;
use crate::config::Config;
use crate::flight::Flight;
use crate::lidar::driver::{Clock, LidarOutput, open_serial};
use crate::lidar::{LidarError, LidarSession};
use crate::mission::Outcome;
use crate::msg::Severity;
use std::future::Future;
use std::time::{Duration, Instant};
use tracing::{debug, error, info, warn};

/// relaxd's exit statuses, as `relaxd --help` lists them. `systemd/relaxd.service` restarts
/// relaxd after none of [`exit_status::NO_RESTART`] (`RestartPreventExitStatus=`): a mission
/// outcome is not a failure, and a restart could fly the mission again.
pub mod exit_status {
    /// The target was reached, or relaxd was stopped with no mission.
    pub const REACHED: u8 = 0;
    /// A runtime error: a port failed, the autopilot link broke, a map or model did not load.
    /// The one status systemd restarts relaxd after (besides crashes and the watchdog).
    pub const RUNTIME_ERROR: u8 = 1;
    /// A usage or configuration error: running again would not fix it.
    pub const USAGE: u8 = 2;
    /// The mission was aborted: the vehicle landed, or never flew.
    pub const ABORTED: u8 = 3;
    /// The pilot or PX4 took the vehicle out of Offboard: relax handed it back.
    pub const HANDED_BACK: u8 = 4;
    /// The time limit ran out: the vehicle landed where it was.
    pub const TIMED_OUT: u8 = 5;
    /// Every documented status, in order.
    pub const ALL: [u8; 6] = [
        REACHED,
        RUNTIME_ERROR,
        USAGE,
        ABORTED,
        HANDED_BACK,
        TIMED_OUT,
    ];
    /// The statuses after which the service must not restart, besides 0 (a clean exit, which
    /// `Restart=on-failure` never restarts).
    pub const NO_RESTART: [u8; 4] = [USAGE, ABORTED, HANDED_BACK, TIMED_OUT];
}

/// Why the daemon could not run.
#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    /// The autopilot connection string or transport failed.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// The lidar's serial port failed.
    #[error(transparent)]
    Lidar(#[from] LidarError),
    /// The configured policy (an ONNX model) could not be loaded.
    #[error(transparent)]
    Policy(#[from] crate::policy::onnx::OnnxError),
    /// The survey map could not be loaded: relaxd refuses to fly on a map it cannot read.
    #[error(transparent)]
    Route(#[from] crate::route::RouteError),
    /// Localization mode needs a map.
    #[error("localization.enabled needs planning.map (or --map): the survey map to localize in")]
    NoLocalizationMap,
    /// The saved map cannot be localized in.
    #[error("localization map: {0}")]
    Localizer(String),
    /// The navigator options are invalid.
    #[error("navigator: {0}")]
    Navigator(#[from] crate::navigator::NavigatorError),
    /// `[autopilot.signing]` is on and its key file cannot be used.
    #[error(transparent)]
    SigningKey(#[from] crate::autopilot::signing::KeyFileError),
    /// The MAVLink transport failed while running.
    #[error("autopilot link {connection}: {source}")]
    Io {
        /// The connection string.
        connection: String,
        /// Why.
        source: std::io::Error,
    },
}

impl DaemonError {
    /// relaxd's exit status for it: a key file to fix is a configuration error.
    pub fn exit_status(&self) -> u8 {
        match self {
            DaemonError::SigningKey(_) => exit_status::USAGE,
            _ => exit_status::RUNTIME_ERROR,
        }
    }
}

/// `[autopilot.signing]` on: its key, read before any port opens (a key to fix stops relaxd at
/// once).
fn signing_key(
    config: &Config,
) -> Result<Option<crate::autopilot::signing::SigningKey>, DaemonError> {
    let s = &config.autopilot.signing;
    if !s.enabled {
        return Ok(None);
    }
    let key = crate::autopilot::signing::load_key_file(&s.key_file)?;
    info!(key_file = %s.key_file.display(), link_id = s.link_id, "MAVLink signing on");
    Ok(Some(key))
}

/// Signing time is wall-clock time: where the clock's zero is on the Unix clock.
fn signing_epoch(clock: &Clock) -> crate::autopilot::signing::SigningEpoch {
    let unix_us = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
        .saturating_sub(clock.now().as_micros());
    crate::autopilot::signing::SigningEpoch::from_unix_us(unix_us)
}

/// What signing accepted and refused in the flight, at shutdown.
fn log_signing_stats(flight: &Flight) {
    if let Some(s) = flight.link().signing_stats() {
        info!(
            valid = s.valid,
            refused_commands = s.refused_commands,
            refused_other = s.refused_other,
            unsigned_accepted = s.unsigned_accepted,
            "MAVLink signing"
        );
    }
}

fn log_note(sev: Severity, text: &str) {
    match sev {
        Severity::Emergency | Severity::Alert | Severity::Critical | Severity::Error => {
            error!("{text}")
        }
        Severity::Warning => warn!("{text}"),
        _ => info!("{text}"),
    }
}

/// The message of a caught panic.
fn panic_text(payload: &(dyn std::any::Any + Send)) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| (*s).to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic without a message".to_string())
}

/// Mapping mode: writes the maps the core hands out, one write at a time, on tokio's blocking
/// pool. A write ends with `fsync` (`map_file::save_map` is atomic), which on a Pi's SD card can
/// take most of a second; inside the decision loop that would stall the setpoints, the obstacle
/// distances and the scans. A failed write is logged and retried at the next checkpoint; it
/// never stops the flight.
#[derive(Default)]
struct MapWriter {
    running: Option<tokio::task::JoinHandle<()>>,
}

impl MapWriter {
    /// Starts writing the map if one is due and no write is running. While one runs the core
    /// keeps the next save due, so a checkpoint or the disarm's save is delayed, never lost.
    fn poll(&mut self, flight: &mut Flight, now: crate::time::Timestamp, config: &Config) {
        if self.running.as_ref().is_some_and(|h| !h.is_finished()) {
            return;
        }
        self.running = None;
        // Rendering the image stays here (it reads the live grid); only the file work moves.
        let t0 = Instant::now();
        let Some(save) = flight.poll_map_save(now) else {
            return;
        };
        let render_ms = t0.elapsed().as_secs_f64() * 1e3;
        let path = config.mapping.yaml_path();
        let dir = config.mapping.maps_dir.clone();
        self.running = Some(tokio::task::spawn_blocking(move || {
            // Caught here: a finished handle is dropped unread, so a panic would go unlogged.
            let write = std::panic::AssertUnwindSafe(|| write_map(&dir, &path, save, render_ms));
            if let Err(p) = std::panic::catch_unwind(write) {
                error!("map not saved: {}", panic_text(&*p));
            }
        }));
    }

    /// Waits for the running write, if any (at shutdown).
    async fn finish(&mut self) {
        if let Some(h) = self.running.take()
            && let Err(e) = h.await
        {
            error!("map write failed: {e}");
        }
    }
}

/// Writes one map save (PGM + YAML and the trajectory) and logs how it went and how long the
/// render (in the loop, `render_ms`) and the write (here) took.
fn write_map(
    dir: &std::path::Path,
    path: &std::path::Path,
    save: crate::mapping::live::MapSave,
    render_ms: f64,
) {
    use crate::mapping::map_file::{save_map_geo, save_trajectory, trajectory_path};
    let t0 = Instant::now();
    let reason = save.reason;
    let result = std::fs::create_dir_all(dir)
        .map_err(|e| format!("cannot create {}: {e}", dir.display()))
        .and_then(|_| {
            save_map_geo(path, &save.image, save.geo.as_ref())
                .and_then(|_| save_trajectory(trajectory_path(path), save.trajectory))
                .map_err(|e| e.to_string())
        });
    let write_ms = format_args!("{:.1}", t0.elapsed().as_secs_f64() * 1e3);
    let render_ms = format_args!("{render_ms:.1}");
    match result {
        Ok(()) => match save.geo {
            Some(g) => info!(
                path = %path.display(), ?reason, render_ms, write_ms,
                lat = g.origin.lat_deg, lon = g.origin.lon_deg, "map saved"
            ),
            None => warn!(
                path = %path.display(), ?reason, render_ms, write_ms,
                "map saved without a place on Earth: PX4 reported no global origin (no GPS fix?); a later flight needs --map-origin"
            ),
        },
        Err(e) => error!(?reason, render_ms, write_ms, "map not saved: {e}"),
    }
}

/// Runs the daemon until the mission ends (or, with no target, until `shutdown`).
///
/// On `shutdown` (SIGTERM) in flight it lands first and returns when the vehicle is down (or
/// after 60 s).
pub async fn run(
    config: Config,
    shutdown: impl Future<Output = ()>,
) -> Result<Option<Outcome>, DaemonError> {
    let clock = Clock::new(Instant::now());
    let signing_key = signing_key(&config)?;
    let planner = crate::route::RoutePlanner::load(&config.planning)?;
    if let Some(map) = &config.planning.map {
        info!(map = %map.display(), planner = %config.planning.planner, "survey map loaded");
    }
    let port = config.lidar.port.clone();
    let (io, motor) = open_serial(&port, config.lidar.baud)?;
    info!(port = %port, baud = config.lidar.baud, "lidar port open");
    let conn: ConnectionString = config.autopilot.connection.parse()?;
    let transport = Transport::open(&conn).await?;
    let mut deframer = Deframer::default();
    info!(connection = %config.autopilot.connection, "waiting for the autopilot's heartbeat");
    let wait = Duration::from_secs_f64(config.autopilot.heartbeat_wait_s);
    let (hb_header, _) = wait_for_heartbeat(&transport, &mut deframer, wait).await?;
    info!(
        system = hb_header.system_id,
        component = hb_header.component_id,
        "autopilot heard"
    );

    // Before the lidar starts, so that the recording holds the session's every input.
    let policy = Flight::policy_from_config(&config)?;
    let recorder =
        crate::recorder::for_daemon(&config, policy.name(), planner.as_ref(), clock.now());
    let tap = recorder.as_ref().map(|r| r.sink());
    let (lidar_tx, mut lidar_rx) = tokio::sync::mpsc::channel::<LidarOutput>(2);
    let (lidar_stop_tx, lidar_stop_rx) = tokio::sync::oneshot::channel::<()>();
    let session = LidarSession::new(config.lidar.clone());
    let lidar_task = tokio::spawn(crate::lidar::driver::run_recorded(
        io,
        motor,
        session,
        clock,
        lidar_tx,
        async move {
            let _ = lidar_stop_rx.await;
        },
        tap.clone(),
    ));

    info!(
        policy = policy.name(),
        shield_m = config.navigator.shield_m,
        "re-planner policy"
    );
    // Re-plans run on tokio's blocking pool: a whole-site plan can take longer than PX4's
    // offboard-loss timeout (COM_OF_LOSS_T, 1 s), and this loop must keep streaming setpoints.
    let mut flight = Flight::new(&config, policy, planner)?.with_background_replans();
    if let Some(key) = signing_key {
        flight = flight.with_signing(key, signing_epoch(&clock), &config.autopilot.signing);
    }
    let (replan_tx, mut replan_rx) =
        tokio::sync::mpsc::channel::<Result<crate::replan::ReplanDone, String>>(1);
    if config.localization.enabled {
        let path = config
            .planning
            .map
            .clone()
            .ok_or(DaemonError::NoLocalizationMap)?;
        let image = crate::mapping::map_file::load_map(&path)
            .map_err(|e| DaemonError::Route(crate::route::RouteError::Map(e)))?;
        let loc = crate::localization::LiveLocalizer::new(
            &image,
            config.localization.clone(),
            config.planning.map_origin_in_local_m,
        )
        .map_err(|e| DaemonError::Localizer(e.to_string()))?;
        info!(map = %path.display(), odometry = ?config.localization.odometry, "localization mode: ODOMETRY to PX4");
        flight = flight.with_localizer(loc);
    }
    if let Some(t) = &tap {
        flight = flight.with_recorder(t.clone());
    }
    let mut buf = vec![0u8; 2048];
    let mut out = Vec::with_capacity(2048);
    let mut ready_sent = false;
    let mut last_watchdog = Instant::now();
    let mut abort_deadline: Option<Instant> = None;
    tokio::pin!(shutdown);
    let mut shutdown_seen = false;
    let mut map_writer = MapWriter::default();

    loop {
        let now = clock.now();
        let wake = flight
            .poll_timeout(now)
            .map(|t| clock.instant(t))
            .unwrap_or_else(|| tokio::time::Instant::now() + Duration::from_millis(200));
        tokio::select! {
            r = transport.recv(&mut buf) => {
                let n = r.map_err(|source| DaemonError::Io {
                    connection: config.autopilot.connection.clone(),
                    source,
                })?;
                if transport.is_datagram() {
                    deframer.push_datagram(&buf[..n]);
                } else {
                    deframer.push(&buf[..n]);
                }
                let now = clock.now();
                while let Some(frame) = deframer.next_frame() {
                    match frame {
                        Ok(f) => {
                            if let Some(t) = &tap {
                                t.mavlink_in(now, f.raw);
                            }
                            flight.handle_mavlink_frame(now, &f)
                        }
                        Err(e) => debug!("mavlink frame dropped: {e}"),
                    }
                }
            }
            Some(item) = lidar_rx.recv() => {
                match item {
                    LidarOutput::Scan(scan) => {
                        let now = clock.now();
                        let t0 = Instant::now();
                        if let Some(d) = flight.handle_scan(now, &scan) {
                            let us = t0.elapsed().as_secs_f64() * 1e6;
                            debug!(
                                decision_us = format_args!("{us:.1}"),
                                action = d.action.index(),
                                distance_m = format_args!("{:.2}", d.distance_to_target),
                                "decision"
                            );
                        }
                    }
                    // The driver logs lidar events itself; staleness is the mission's business.
                    LidarOutput::Event(ev) => debug!("lidar event: {ev:?}"),
                }
            }
            Some(done) = replan_rx.recv() => {
                match done {
                    Ok(done) => {
                        let took_s = clock.now().secs_since(done.started);
                        debug!(took_s = format_args!("{took_s:.3}"), "re-plan finished");
                        flight.handle_replan(clock.now(), done);
                    }
                    Err(why) => flight.replan_lost(&why),
                }
            }
            _ = tokio::time::sleep_until(wake) => {
                flight.handle_timeout(clock.now());
            }
            _ = &mut shutdown, if !shutdown_seen => {
                shutdown_seen = true;
                if flight.passenger() {
                    info!("shutdown requested: stopping (a passenger: the pilot keeps the vehicle)");
                } else {
                    warn!("shutdown requested: landing if airborne");
                }
                flight.abort(clock.now(), "shutdown requested (SIGTERM)");
                abort_deadline = Some(Instant::now() + Duration::from_secs(60));
            }
        }

        if let Some(job) = flight.poll_replan() {
            let tx = replan_tx.clone();
            tokio::task::spawn_blocking(move || {
                let done = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job.run()))
                    .map_err(|p| panic_text(&*p));
                let _ = tx.blocking_send(done);
            });
        }
        out.clear();
        while flight.poll_transmit(&mut out) {}
        if !out.is_empty() {
            transport
                .send(&out)
                .await
                .map_err(|source| DaemonError::Io {
                    connection: config.autopilot.connection.clone(),
                    source,
                })?;
        }
        for (sev, text) in flight.drain_notes() {
            log_note(sev, &text);
        }
        map_writer.poll(&mut flight, clock.now(), &config);
        if !ready_sent
            && !matches!(
                flight.phase(),
                crate::mission::Phase::WaitAutopilot | crate::mission::Phase::WaitLidar
            )
        {
            ready_sent = true;
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
        }
        if last_watchdog.elapsed() >= Duration::from_secs(1) {
            last_watchdog = Instant::now();
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
        }
        if flight.outcome().is_some() || abort_deadline.is_some_and(|d| Instant::now() >= d) {
            break;
        }
        if shutdown_seen
            && (flight.passenger() || !flight.link().vehicle().armed)
            && flight.outcome().is_none()
        {
            break;
        }
    }
    // The last save: after the running write, so that it is the one left on disk.
    map_writer.finish().await;
    flight.shutdown_mapping();
    map_writer.poll(&mut flight, clock.now(), &config);
    map_writer.finish().await;
    let (scans, decisions) = flight.counters();
    info!(scans, decisions, "daemon stopping");
    log_signing_stats(&flight);
    let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
    let _ = lidar_stop_tx.send(());
    let _ = tokio::time::timeout(Duration::from_secs(2), lidar_task).await;
    if let Some(r) = recorder {
        match tokio::task::spawn_blocking(move || r.finish()).await {
            Ok(Ok(s)) => info!(
                files = ?s.files, records = s.records, dropped = s.dropped, bytes = s.bytes,
                "flight recorder: closed"
            ),
            Ok(Err(e)) => error!("{e}"),
            Err(e) => error!("flight recorder: {e}"),
        }
    }
    Ok(flight.outcome().cloned())
}
