//! The real PX4 firmware as the autopilot of a simulated flight: the v1.16 SITL bundle in
//! `sitl/px4/` (unpacked by `scripts/setup-px4.sh`), which flies PX4's own SIH physics inside
//! the px4 process. The world, the simulated A1 and the judge ([`Surroundings`]) follow the
//! firmware's vehicle: its pose is SIH's truth (HIL_STATE_QUATERNION on the SIH display link,
//! 19450+i -> 19410+i, asked for at 100 Hz), never the EKF's estimate.
//!
//! This is an edge, like [`super::server`]: it starts processes, reads the wall clock and moves
//! datagrams and lidar bytes. The simulator is also the ground station on PX4's GCS link (it
//! sends GCS heartbeats, so PX4 sends it STATUSTEXT); what it receives there it relays to the
//! user's ground-station port, with the ground truth as NAMED_VALUE_FLOATs, as the stand-in
//! sends them. A scripted pilot ([`super::pilot::Pilot`]) can fly on that link too.
//!
//! Frames: the world is ENU with PX4's axes (SIH's home is the scenario's start; SIH always
//! starts facing north, whatever the scenario's start yaw).

use super::pilot::Pilot;
use super::server::{Pty, ServeEvent};
use super::surroundings::Surroundings;
use crate::autopilot::statustext::StatusTextAssembler;
use crate::autopilot::wire::{Deframer, encode};
use crate::frames::{Geodetic, attitude_from_ned_quaternion, geodetic_to_enu, ned_to_enu};
use crate::time::Timestamp;
use mavlink::dialects::common::*;
use mavlink::{MavHeader, MessageData};
use nalgebra::Vector3;
use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// The bundle's folder name.
pub const BUNDLE: &str = "px4-v1.16.0-sitl-sih";

/// What went wrong with the firmware.
#[derive(Debug, thiserror::Error)]
pub enum FirmwareError {
    /// The unpacked bundle is nowhere it was looked for.
    #[error(
        "the PX4 SITL bundle is not unpacked (looked in {}): run scripts/setup-px4.sh, or give --px4-dir / RELAX_PX4_DIR",
        tried.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
    )]
    NotFound {
        /// Where it looked.
        tried: Vec<PathBuf>,
    },
    /// PX4 could not be started.
    #[error("cannot start PX4 ({path}): {source}")]
    Spawn {
        /// What was run.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A UDP port could not be bound.
    #[error("cannot bind UDP {addr} for {what}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// Which link.
        what: &'static str,
        /// Why.
        source: std::io::Error,
    },
    /// PX4 never answered.
    #[error("PX4 sent no heartbeat within {secs} s; its console log is {log}")]
    NoHeartbeat {
        /// How long it waited.
        secs: u64,
        /// PX4's console log.
        log: PathBuf,
    },
    /// PX4 exited while starting.
    #[error(
        "PX4 exited while starting: {why} (console log {log}; a lock on /tmp/px4_lock-N means another PX4 runs that instance: give another --instance)"
    )]
    Exited {
        /// The last error line of its console log.
        why: String,
        /// Its console log.
        log: PathBuf,
    },
    /// The lidar's pseudo-terminal.
    #[error(transparent)]
    Serve(#[from] super::server::ServeError),
}

/// Finds the unpacked bundle: `explicit`, else `$RELAX_PX4_DIR`, else `.px4/` in the working
/// directory or beside the executable's `target/` (where `scripts/setup-px4.sh` puts it).
pub fn locate(explicit: Option<&Path>) -> Result<PathBuf, FirmwareError> {
    let mut tried = Vec::new();
    let mut candidates: Vec<PathBuf> = Vec::new();
    if let Some(p) = explicit {
        candidates.push(p.to_path_buf());
    } else {
        if let Some(p) = std::env::var_os("RELAX_PX4_DIR") {
            candidates.push(PathBuf::from(p));
        }
        candidates.push(PathBuf::from(".px4").join(BUNDLE));
        if let Ok(exe) = std::env::current_exe()
            && let Some(root) = exe.ancestors().nth(3)
        {
            candidates.push(root.join(".px4").join(BUNDLE));
        }
    }
    for c in candidates {
        if c.join("run-sih.sh").is_file() && c.join("bin").join("px4").is_file() {
            return Ok(c);
        }
        tried.push(c);
    }
    Err(FirmwareError::NotFound { tried })
}

/// Reads a QGroundControl parameter file (the `firmware-config/` format, `SYS COMP NAME VALUE
/// TYPE`, `#` comments) as (name, value) pairs for PX4's `PX4_PARAM_<name>` start-up variables.
pub fn params_from_file(text: &str) -> Result<Vec<(String, String)>, String> {
    let mut out = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        match line.split_whitespace().collect::<Vec<_>>()[..] {
            [_, _, name, value, _] if value.parse::<f64>().is_ok() => {
                out.push((name.to_string(), value.to_string()))
            }
            _ => {
                return Err(format!(
                    "line {}: not `SYS COMP NAME VALUE TYPE`: {line}",
                    i + 1
                ));
            }
        }
    }
    Ok(out)
}

/// How to start PX4.
#[derive(Clone, Debug)]
pub struct Px4Options {
    /// The unpacked bundle ([`locate`]).
    pub bundle: PathBuf,
    /// PX4_INSTANCE (0-9): ports shift by it, MAV_SYS_ID is it plus one.
    pub instance: u8,
    /// PX4_RUN_DIR: parameters, dataman, the console log and the ULogs (`log/`).
    pub run_dir: PathBuf,
    /// Parameters set at start (PX4_PARAM_*), after the airframe's defaults.
    pub params: Vec<(String, String)>,
    /// SIH's home (PX4_HOME_*); `None`: the bundle's (47.397742, 8.545594, 489.4 m).
    pub home: Option<Geodetic>,
}

/// A running PX4: stopped (SIGTERM, PX4 exits cleanly and closes its ULog) when dropped.
pub struct Px4Process {
    child: Option<Child>,
    run_dir: PathBuf,
}

/// The child gets SIGTERM when this process dies, however it dies: a simulated vehicle's
/// processes never outlive the simulator that judges them.
pub fn die_with_parent(cmd: &mut Command) {
    // SAFETY: prctl in the child between fork and exec touches no shared state.
    unsafe {
        use std::os::unix::process::CommandExt;
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
}

impl Px4Process {
    /// Starts PX4 with `run-sih.sh`.
    pub fn start(o: &Px4Options) -> Result<Px4Process, FirmwareError> {
        let script = o.bundle.join("run-sih.sh");
        std::fs::create_dir_all(&o.run_dir).map_err(|source| FirmwareError::Spawn {
            path: o.run_dir.clone(),
            source,
        })?;
        let mut cmd = Command::new(&script);
        cmd.env("PX4_INSTANCE", o.instance.to_string())
            .env("PX4_RUN_DIR", &o.run_dir)
            .env_remove("PX4_SIM_SPEED_FACTOR")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        for (name, value) in &o.params {
            cmd.env(format!("PX4_PARAM_{name}"), value);
        }
        if let Some(h) = o.home {
            cmd.env("PX4_HOME_LAT", format!("{:.7}", h.lat_deg))
                .env("PX4_HOME_LON", format!("{:.7}", h.lon_deg))
                .env("PX4_HOME_ALT", format!("{:.2}", h.alt_m));
        }
        // PX4 must not outlive the simulator (it would keep flying in a namespace nobody
        // can reach): the script gets SIGTERM when this process dies, and passes it on.
        die_with_parent(&mut cmd);
        let child = cmd.spawn().map_err(|source| FirmwareError::Spawn {
            path: script.clone(),
            source,
        })?;
        Ok(Px4Process {
            child: Some(child),
            run_dir: o.run_dir.clone(),
        })
    }

    /// Whether PX4 (its start script) has exited.
    pub fn exited(&mut self) -> bool {
        self.child
            .as_mut()
            .is_none_or(|c| matches!(c.try_wait(), Ok(Some(_))))
    }

    /// PX4's console log.
    pub fn console_log(&self) -> PathBuf {
        self.run_dir.join("px4.log")
    }

    /// The ULog files PX4 wrote, oldest first.
    pub fn ulogs(&self) -> Vec<PathBuf> {
        let mut v = Vec::new();
        let mut dirs = vec![self.run_dir.join("log")];
        while let Some(d) = dirs.pop() {
            for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
                let p = e.path();
                if p.is_dir() {
                    dirs.push(p);
                } else if p.extension().is_some_and(|x| x == "ulg") {
                    v.push(p);
                }
            }
        }
        v.sort();
        v
    }

    /// Stops PX4 (SIGTERM; SIGKILL after 10 s) and waits for it.
    pub fn stop(&mut self) {
        let Some(mut child) = self.child.take() else {
            return;
        };
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(child.id() as i32),
            nix::sys::signal::Signal::SIGTERM,
        );
        let until = Instant::now() + Duration::from_secs(10);
        while Instant::now() < until {
            if let Ok(Some(_)) = child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = child.kill();
        let _ = child.wait();
    }
}

impl Drop for Px4Process {
    fn drop(&mut self) {
        self.stop();
    }
}

/// SIH's truth in the world frame: position, velocity (ENU) and FLU/ENU attitude.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Truth {
    /// World position, metres (z above the ground where SIH started).
    pub position: Vector3<f64>,
    /// Velocity, ENU m/s.
    pub velocity: Vector3<f64>,
    /// Roll, pitch (FLU) and yaw (ENU), radians.
    pub attitude: (f64, f64, f64),
    /// Yaw rate, rad/s counter-clockwise.
    pub yaw_rate: f64,
}

/// Turns HIL_STATE_QUATERNION into world poses: the first one (the vehicle at rest where PX4
/// starts it, SIH's home) is the scenario's start.
#[derive(Clone, Debug)]
pub struct TruthFrame {
    start: [f64; 2],
    origin: Option<Geodetic>,
}

impl TruthFrame {
    /// A frame whose origin is the scenario's `start` (world metres).
    pub fn new(start: [f64; 2]) -> Self {
        TruthFrame {
            start,
            origin: None,
        }
    }

    /// Where SIH started, once known.
    pub fn origin(&self) -> Option<Geodetic> {
        self.origin
    }

    /// One HIL_STATE_QUATERNION in the world frame.
    pub fn truth(&mut self, m: &HIL_STATE_QUATERNION_DATA) -> Truth {
        let p = Geodetic {
            lat_deg: m.lat as f64 * 1e-7,
            lon_deg: m.lon as f64 * 1e-7,
            alt_m: m.alt as f64 * 1e-3,
        };
        let origin = *self.origin.get_or_insert(p);
        let enu = geodetic_to_enu(&origin, &p);
        let q = m.attitude_quaternion.map(f64::from);
        let vel_ned = Vector3::new(m.vx as f64, m.vy as f64, m.vz as f64) * 0.01;
        Truth {
            position: Vector3::new(enu.x + self.start[0], enu.y + self.start[1], enu.z),
            velocity: ned_to_enu(vel_ned),
            attitude: attitude_from_ned_quaternion(q),
            yaw_rate: -(m.yawspeed as f64),
        }
    }
}

/// The ports of one firmware flight.
#[derive(Clone, Debug)]
pub struct FirmwarePorts {
    /// PX4's instance (its ports shift by it, its system id is it plus one); a run's own also
    /// inside a namespace, as PX4 locks `/tmp/px4_lock-<instance>`, which namespaces share.
    pub px4_instance: u8,
    /// The user's ground-station port on this machine (PX4's GCS link is relayed there).
    pub gcs_port: u16,
    /// With `--serve` in a namespace: the companion link relayed to this machine as PX4 SITL
    /// instance `n` has it (binds 14580+n, sends to 14540+n); `None`: no relay.
    pub companion_relay: Option<u16>,
}

impl FirmwarePorts {
    /// Where relaxd (or another companion inside) listens: PX4's companion link sends there.
    pub fn companion_port(&self) -> u16 {
        14540 + self.px4_instance as u16
    }
}

struct Udp {
    socket: UdpSocket,
    remote: SocketAddr,
    latch: bool,
    deframer: Deframer,
}

/// One datagram as received: its bytes and the whole frames in it.
type Datagram = (Vec<u8>, Vec<(MavHeader, MavMessage)>);

impl Udp {
    fn bind(port: u16, remote: u16, latch: bool, what: &'static str) -> Result<Udp, FirmwareError> {
        let addr: SocketAddr = ([0, 0, 0, 0], port).into();
        let err = |source| FirmwareError::Bind { addr, what, source };
        let socket = UdpSocket::bind(addr).map_err(err)?;
        socket.set_nonblocking(true).map_err(err)?;
        Ok(Udp {
            socket,
            remote: ([127, 0, 0, 1], remote).into(),
            latch,
            deframer: Deframer::default(),
        })
    }

    fn send(&self, bytes: &[u8]) {
        // Nobody listening, or a full buffer, loses the datagram, as on a real link.
        let _ = self.socket.send_to(bytes, self.remote);
    }

    /// Every datagram received by now, with its whole frames.
    fn recv(&mut self, buf: &mut [u8]) -> Vec<Datagram> {
        let mut out = Vec::new();
        loop {
            match self.socket.recv_from(buf) {
                Ok((n, from)) => {
                    if self.latch {
                        self.remote = from;
                    }
                    self.deframer.push_datagram(&buf[..n]);
                    let mut frames = Vec::new();
                    while let Some(frame) = self.deframer.next() {
                        if let Ok(hm) = frame {
                            frames.push(hm);
                        }
                    }
                    out.push((buf[..n].to_vec(), frames));
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(_) => break,
            }
        }
        out
    }
}

/// Sockets made before the switch to a private network namespace, so that they stay on the
/// machine's own network: the user's ground-station relay and the companion relay.
pub struct OuterSockets {
    gcs: Udp,
    companion: Option<Udp>,
}

impl OuterSockets {
    /// Binds them (call before [`super::netns::isolate`]).
    pub fn bind(gcs_port: u16, companion_relay: Option<u16>) -> Result<Self, FirmwareError> {
        Ok(OuterSockets {
            gcs: Udp::bind(0, gcs_port, true, "the ground-station relay")?,
            companion: companion_relay
                .map(|n| Udp::bind(14580 + n, 14540 + n, true, "the companion relay"))
                .transpose()?,
        })
    }
}

/// The simulator's own identity on PX4's GCS link (a ground station).
const SIM_GCS: MavHeader = MavHeader {
    system_id: 254,
    component_id: 190,
    sequence: 0,
};

/// A simulated flight with the real firmware as its autopilot. See the module doc.
pub struct FirmwareSitl {
    env: Surroundings,
    frame: TruthFrame,
    truth: Udp,
    last_truth: Option<(Instant, Truth)>,
    truth_count: u64,
    truth_asked_at: Option<Instant>,
    truth_acked: bool,
    gcs: Udp,
    outer: OuterSockets,
    companion_inner: Option<Udp>,
    pty: Pty,
    pilot: Option<Pilot>,
    pilot_notes: Vec<(f64, String)>,
    px4_ids: Option<(u8, u8)>,
    armed: bool,
    /// PX4's newest LOCAL_POSITION_NED on the GCS link, ENU.
    estimate: Option<Vector3<f64>>,
    epoch: Instant,
    seq: u8,
    next_heartbeat: Instant,
    next_ground_truth: Instant,
    texts: StatusTextAssembler,
}

/// The SIH display link's rate of HIL_STATE_QUATERNION relax asks for, Hz.
pub const TRUTH_HZ: f32 = 100.0;

impl FirmwareSitl {
    /// Binds the inner links (PX4's GCS link as its partner, the SIH truth link) and the
    /// lidar's pseudo-terminal.
    pub fn new(
        env: Surroundings,
        ports: &FirmwarePorts,
        outer: OuterSockets,
        lidar_link: Option<&Path>,
    ) -> Result<Self, FirmwareError> {
        let k = ports.px4_instance as u16;
        let pty = Pty::open()?;
        if let Some(link) = lidar_link {
            let _ = std::fs::remove_file(link);
            std::os::unix::fs::symlink(&pty.path, link).map_err(|e| {
                super::server::ServeError::Pty(format!(
                    "cannot link {} -> {}: {e}",
                    link.display(),
                    pty.path.display()
                ))
            })?;
        }
        // Inside, the relay sits where PX4's companion link sends before anyone has spoken to
        // it (14540+i), so that PX4's first heartbeats reach the user's companion too.
        let companion_inner = match outer.companion {
            Some(_) => Some(Udp::bind(
                14540 + k,
                14580 + k,
                false,
                "the companion relay (inside)",
            )?),
            None => None,
        };
        let now = Instant::now();
        Ok(FirmwareSitl {
            frame: TruthFrame::new(env.start()),
            env,
            truth: Udp::bind(19410 + k, 19450 + k, false, "SIH's truth link")?,
            last_truth: None,
            truth_count: 0,
            truth_asked_at: None,
            truth_acked: false,
            gcs: Udp::bind(0, 18570 + k, false, "PX4's ground-station link")?,
            outer,
            companion_inner,
            pty,
            pilot: None,
            pilot_notes: Vec::new(),
            px4_ids: None,
            armed: false,
            estimate: None,
            epoch: now,
            seq: 0,
            next_heartbeat: now,
            next_ground_truth: now,
            texts: StatusTextAssembler::default(),
        })
    }

    /// A scripted pilot on PX4's GCS link (a survey flown by stick).
    pub fn with_pilot(mut self, pilot: Pilot) -> Self {
        self.pilot = Some(pilot);
        self
    }

    /// The pilot's phase at the end and its notes (seconds since the flight started).
    pub fn pilot_outcome(&self) -> (super::pilot::PilotPhase, Vec<(f64, String)>) {
        let phase = self
            .pilot
            .as_ref()
            .map_or(super::pilot::PilotPhase::Aborted("no pilot".into()), |p| {
                p.phase().clone()
            });
        (phase, self.pilot_notes.clone())
    }

    /// The lidar's serial device path.
    pub fn lidar_path(&self) -> &Path {
        &self.pty.path
    }

    /// Truth messages received so far.
    pub fn truth_count(&self) -> u64 {
        self.truth_count
    }

    /// Wall-clock time since the flight started.
    pub fn now(&self) -> Timestamp {
        Timestamp::from_micros(self.epoch.elapsed().as_micros() as u64)
    }

    fn frame(&mut self, header: MavHeader, msg: &MavMessage) -> Vec<u8> {
        let mut out = Vec::with_capacity(64);
        let h = MavHeader {
            sequence: self.seq,
            ..header
        };
        self.seq = self.seq.wrapping_add(1);
        encode(h, msg, &mut out);
        out
    }

    /// Waits until PX4's heartbeat comes on its GCS link (PX4 is up), at most `limit`; fails
    /// at once when `px4` has exited (its console log says why).
    pub fn wait_for_px4(
        &mut self,
        px4: &mut Px4Process,
        limit: Duration,
    ) -> Result<(), FirmwareError> {
        let until = Instant::now() + limit;
        let mut buf = vec![0u8; 4096];
        let log = px4.console_log();
        while Instant::now() < until {
            if px4.exited() {
                let text = std::fs::read_to_string(&log).unwrap_or_default();
                let why = text
                    .lines()
                    .rev()
                    .find(|l| l.contains("ERROR"))
                    .unwrap_or("no error in its console log")
                    .trim()
                    .to_string();
                return Err(FirmwareError::Exited { why, log });
            }
            self.heartbeat_if_due();
            for (h, m) in self.gcs.recv(&mut buf).into_iter().flat_map(|(_, f)| f) {
                if matches!(m, MavMessage::HEARTBEAT(ref hb) if hb.autopilot == MavAutopilot::MAV_AUTOPILOT_PX4)
                {
                    self.px4_ids = Some((h.system_id.min(255) as u8, h.component_id));
                    return Ok(());
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        Err(FirmwareError::NoHeartbeat {
            secs: limit.as_secs(),
            log,
        })
    }

    fn heartbeat_if_due(&mut self) {
        // A pilot sends its own heartbeats once PX4 is up; until then PX4 must hear a ground
        // station on this link before it talks on it.
        if Instant::now() < self.next_heartbeat || (self.pilot.is_some() && self.px4_ids.is_some())
        {
            return;
        }
        self.next_heartbeat += Duration::from_secs(1);
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        });
        let bytes = self.frame(SIM_GCS, &hb);
        self.gcs.send(&bytes);
    }

    /// Asks SIH's link for the truth at [`TRUTH_HZ`] until PX4 acknowledges.
    fn ask_for_truth(&mut self) {
        let Some((sys, comp)) = self.px4_ids else {
            return;
        };
        if self.truth_acked
            || self
                .truth_asked_at
                .is_some_and(|t| t.elapsed() < Duration::from_secs(1))
        {
            return;
        }
        self.truth_asked_at = Some(Instant::now());
        let cmd = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: HIL_STATE_QUATERNION_DATA::ID as f32,
            param2: 1e6 / TRUTH_HZ,
            param3: f32::NAN,
            param4: f32::NAN,
            param5: f32::NAN,
            param6: f32::NAN,
            param7: f32::NAN,
            command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            target_system: sys,
            target_component: comp,
            confirmation: 0,
        });
        let bytes = self.frame(SIM_GCS, &cmd);
        self.truth.send(&bytes);
    }

    /// A new truth sample: the judge scores it, the pilot sees it.
    fn observe(&mut self, now: Timestamp, t: &Truth) {
        let p = t.position;
        let (roll, pitch, yaw) = t.attitude;
        self.env.observe(now, p, roll, pitch, yaw, self.armed);
        if let Some(pilot) = &mut self.pilot {
            let s = self.env.start();
            pilot.observe(Vector3::new(p.x - s[0], p.y - s[1], p.z), yaw);
        }
    }

    /// The lidar's viewpoint now: the last truth moved on by its velocity (at most 50 ms).
    fn place_lidar(&mut self) {
        let Some((at, t)) = self.last_truth else {
            return;
        };
        let dt = at.elapsed().as_secs_f64().min(0.05);
        let p = t.position + t.velocity * dt;
        let (roll, pitch, yaw) = t.attitude;
        self.env.place_lidar(super::lidar_model::LidarPose {
            x: p.x,
            y: p.y,
            z: p.z,
            roll,
            pitch,
            yaw: crate::frames::wrap_pi(yaw + t.yaw_rate * dt),
        });
    }

    fn ground_truth(&mut self) {
        if Instant::now() < self.next_ground_truth {
            return;
        }
        self.next_ground_truth += Duration::from_millis(500);
        let p = crate::frames::enu_to_ned(self.env.position_world());
        let boot_ms = self.epoch.elapsed().as_millis() as u32;
        let values = [
            ("gt_dist", self.env.distance_to_target() as f32),
            ("gt_coll", self.env.collisions().len() as f32),
            ("gt_x", p.x as f32),
            ("gt_y", p.y as f32),
            ("gt_z", p.z as f32),
        ];
        let from = MavHeader {
            system_id: self.px4_ids.map_or(1, |(s, _)| s as u32),
            component_id: 1,
            sequence: 0,
        };
        for (name, value) in values {
            let m = MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
                time_boot_ms: boot_ms,
                value,
                name: name.into(),
            });
            let bytes = self.frame(from, &m);
            self.outer.gcs.send(&bytes);
        }
    }

    /// Runs the flight in real time until `stop` is set or `done` says so.
    pub fn run(
        &mut self,
        stop: Arc<AtomicBool>,
        progress_every: Duration,
        mut on_event: impl FnMut(ServeEvent<'_>),
        mut done: impl FnMut(&dyn super::SimView) -> bool,
    ) {
        let mut next_progress = Instant::now();
        let mut buf = vec![0u8; 4096];
        let tick = Duration::from_millis(2);
        while !stop.load(Ordering::Relaxed) && !done(&*self) {
            let now = self.now();
            self.heartbeat_if_due();
            self.ask_for_truth();

            // SIH's truth.
            for (_, m) in self.truth.recv(&mut buf).into_iter().flat_map(|(_, f)| f) {
                match m {
                    MavMessage::HIL_STATE_QUATERNION(h) => {
                        let t = self.frame.truth(&h);
                        self.observe(now, &t);
                        self.last_truth = Some((Instant::now(), t));
                        self.truth_count += 1;
                    }
                    MavMessage::COMMAND_ACK(a)
                        if a.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL
                            && a.result == MavResult::MAV_RESULT_ACCEPTED =>
                    {
                        self.truth_acked = true;
                    }
                    _ => {}
                }
            }
            self.place_lidar();

            // PX4's GCS link: to the pilot, printed, relayed out.
            for (raw, frames) in self.gcs.recv(&mut buf) {
                self.outer.gcs.send(&raw);
                for (h, m) in frames {
                    let from = (h.system_id.min(255) as u8, h.component_id);
                    match &m {
                        MavMessage::HEARTBEAT(hb) if Some(from) == self.px4_ids => {
                            self.armed = hb
                                .base_mode
                                .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                        }
                        MavMessage::LOCAL_POSITION_NED(p) if Some(from) == self.px4_ids => {
                            let ned = Vector3::new(p.x as f64, p.y as f64, p.z as f64);
                            self.estimate = Some(ned_to_enu(ned));
                        }
                        MavMessage::STATUSTEXT(st) => {
                            for (_, text) in self.texts.push(from, st) {
                                if Some(from) == self.px4_ids {
                                    on_event(ServeEvent::AutopilotText(&text));
                                } else {
                                    on_event(ServeEvent::CompanionText(&text));
                                }
                            }
                        }
                        _ => {}
                    }
                    if let Some(p) = &mut self.pilot {
                        p.handle_message(now, h, &m);
                    }
                }
            }
            // The user's ground station to PX4.
            for (raw, _) in self.outer.gcs.recv(&mut buf) {
                self.gcs.send(&raw);
            }
            self.ground_truth();
            // The pilot's sticks.
            if let Some(p) = &mut self.pilot {
                if p.poll_timeout().is_some_and(|d| d <= now) {
                    p.handle_timeout(now);
                }
                let mut out = Vec::new();
                while let Some(m) = p.poll_transmit() {
                    out.push((p.header(), m));
                }
                let notes = p.drain_notes();
                for (h, m) in out {
                    let bytes = self.frame(h, &m);
                    self.gcs.send(&bytes);
                }
                self.pilot_notes
                    .extend(notes.into_iter().map(|(t, n)| (t.as_secs_f64(), n)));
            }
            // The companion relay (--serve in a namespace).
            if let (Some(outer), Some(inner)) =
                (&mut self.outer.companion, &mut self.companion_inner)
            {
                for (raw, _) in outer.recv(&mut buf) {
                    inner.send(&raw);
                }
                for (raw, _) in inner.recv(&mut buf) {
                    outer.send(&raw);
                }
            }

            // Lidar bytes both ways.
            loop {
                match self.pty.master.read(&mut buf) {
                    Ok(0) => break,
                    Ok(n) => self.env.lidar_receive(now, &buf[..n]),
                    Err(_) => break,
                }
            }
            let bytes = self.env.lidar_poll_output(now);
            if !bytes.is_empty() {
                let _ = self.pty.master.write(&bytes);
            }

            if Instant::now() >= next_progress {
                next_progress += progress_every;
                on_event(ServeEvent::Progress(&*self));
            }
            std::thread::sleep(tick);
        }
    }

    /// Fault injection: the lidar goes silent (a cable fault).
    pub fn lidar_set_silent(&mut self, silent: bool) {
        self.env.lidar_set_silent(silent);
    }
}

impl super::SimView for FirmwareSitl {
    fn now(&self) -> Timestamp {
        FirmwareSitl::now(self)
    }
    fn surroundings(&self) -> &Surroundings {
        &self.env
    }
    fn armed(&self) -> bool {
        self.armed
    }
    fn px4_estimate(&self) -> Option<Vector3<f64>> {
        self.estimate
    }
    fn pilot_finished(&self) -> bool {
        self.pilot.as_ref().is_some_and(Pilot::finished)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truth_is_placed_at_the_scenario_start_with_px4_axes() {
        let mut f = TruthFrame::new([5.0, -3.0]);
        let at = |lat: f64, lon: f64, alt_mm: i32, q: [f32; 4]| HIL_STATE_QUATERNION_DATA {
            lat: (lat * 1e7) as i32,
            lon: (lon * 1e7) as i32,
            alt: alt_mm,
            attitude_quaternion: q,
            vx: 100,
            vy: -50,
            vz: -20,
            ..Default::default()
        };
        let level_north = [1.0, 0.0, 0.0, 0.0];
        let home = f.truth(&at(47.3977432, 8.5455942, 489_399, level_north));
        assert_eq!(home.position, Vector3::new(5.0, -3.0, 0.0));
        // Facing north is 90 degrees in ENU; velocities are cm/s NED.
        assert!((home.attitude.2 - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        assert!((home.velocity - Vector3::new(-0.5, 1.0, 0.2)).norm() < 1e-9);
        let up_north = f.truth(&at(47.3977432 + 1e-5, 8.5455942, 491_399, level_north));
        assert!(
            (up_north.position.y - (-3.0 + 1.112)).abs() < 0.01,
            "{}",
            up_north.position
        );
        assert!((up_north.position.z - 2.0).abs() < 1e-6);
    }

    #[test]
    fn the_firmware_config_file_reads_as_px4_start_parameters() {
        let text = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("firmware-config/px4-companion-telem2.params"),
        )
        .expect("shipped");
        let p = params_from_file(&text).expect("parses");
        assert!(p.contains(&("COM_OBL_RC_ACT".into(), "4".into())), "{p:?}");
        assert!(params_from_file("1 1 COM_OF_LOSS_T\n").is_err());
    }
}
