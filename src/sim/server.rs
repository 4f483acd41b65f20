//! The SITL on real wires, in real time: PX4's two UDP links (as PX4 SITL opens them) and the
//! RPLiDAR on a pseudo-terminal. This is an edge: it reads the wall clock and moves bytes; all
//! behaviour is in [`super::sitl::Sitl`].
//!
//! Ports, as PX4 SITL instance `i`: the ground-station link binds 18570+i and sends to 14550
//! (`gcs_port`), the onboard (companion) link binds 14580+i and sends to 14540+i. Each link sends
//! to 127.0.0.1 until the first datagram arrives, then only to that sender (PX4's latching).
//! Messages the companion sends that are not addressed to the autopilot are forwarded to the
//! ground-station link, as PX4's `-f` does, so a ground station sees the companion's STATUSTEXT;
//! the ground station's, but for those addressed to the autopilot, go on to the companion.
//! A pseudo-terminal has no modem lines, so the lidar's motor cannot be switched by DTR here: the
//! simulated A1 spins from the start.

use super::px4::LinkId;
use super::sitl::Sitl;
use crate::autopilot::wire::{Deframer, Frame, encode};
use crate::time::Timestamp;
use mavlink::MavHeader;
use mavlink::Message;
use mavlink::dialects::common::MavMessage;
use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, UdpSocket};
use std::os::fd::{AsRawFd, OwnedFd};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Errors setting the server up.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// A UDP port could not be bound.
    #[error("cannot bind UDP {addr} for the {link} link: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// Which link.
        link: &'static str,
        /// Why.
        source: std::io::Error,
    },
    /// The pseudo-terminal could not be created.
    #[error("cannot create the lidar's pseudo-terminal: {0}")]
    Pty(String),
}

/// Where the server listens.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    /// PX4 SITL instance number: shifts 18570, 14580 and 14540 by this.
    pub instance: u16,
    /// Port the ground-station link sends to (PX4: 14550 for every instance).
    pub gcs_port: u16,
    /// A symlink to create to the pseudo-terminal's slave (e.g. `/tmp/rplidar-sim`).
    pub lidar_link: Option<PathBuf>,
}

impl Default for ServeOptions {
    fn default() -> Self {
        ServeOptions {
            instance: 0,
            gcs_port: 14550,
            lidar_link: None,
        }
    }
}

impl ServeOptions {
    /// The port the onboard link sends to (where the companion listens).
    pub fn companion_port(&self) -> u16 {
        14540 + self.instance
    }
    /// The port the onboard link binds.
    pub fn onboard_bind_port(&self) -> u16 {
        14580 + self.instance
    }
    /// The port the ground-station link binds.
    pub fn gcs_bind_port(&self) -> u16 {
        18570 + self.instance
    }
}

struct UdpLink {
    socket: UdpSocket,
    remote: SocketAddr,
    latched: bool,
    deframer: Deframer,
}

impl UdpLink {
    fn bind(port: u16, remote_port: u16, name: &'static str) -> Result<Self, ServeError> {
        let addr: SocketAddr = ([0, 0, 0, 0], port).into();
        let socket = UdpSocket::bind(addr).map_err(|source| ServeError::Bind {
            addr,
            link: name,
            source,
        })?;
        socket
            .set_nonblocking(true)
            .map_err(|source| ServeError::Bind {
                addr,
                link: name,
                source,
            })?;
        Ok(UdpLink {
            socket,
            remote: ([127, 0, 0, 1], remote_port).into(),
            latched: false,
            deframer: Deframer::default(),
        })
    }

    fn send(&self, bytes: &[u8]) {
        // Nobody listening is normal (PX4 sends blindly); a full buffer drops the datagram.
        let _ = self.socket.send_to(bytes, self.remote);
    }
}

/// The lidar's pseudo-terminal: we hold the master and keep the slave open so reads never see
/// a hang-up while no daemon has the port open.
pub struct Pty {
    pub(crate) master: std::fs::File,
    _slave: OwnedFd,
    /// Path of the slave device, for the daemon's `--serial`.
    pub path: PathBuf,
}

impl Pty {
    /// Opens a raw pseudo-terminal pair.
    pub fn open() -> Result<Pty, ServeError> {
        use nix::sys::termios::{SetArg, cfmakeraw, tcgetattr, tcsetattr};
        let pair = nix::pty::openpty(None, None).map_err(|e| ServeError::Pty(e.to_string()))?;
        let mut t = tcgetattr(&pair.slave).map_err(|e| ServeError::Pty(e.to_string()))?;
        cfmakeraw(&mut t);
        tcsetattr(&pair.slave, SetArg::TCSANOW, &t).map_err(|e| ServeError::Pty(e.to_string()))?;
        let path = nix::unistd::ttyname(&pair.slave).map_err(|e| ServeError::Pty(e.to_string()))?;
        let fd = pair.master.as_raw_fd();
        let flags = nix::fcntl::fcntl(&pair.master, nix::fcntl::FcntlArg::F_GETFL)
            .map_err(|e| ServeError::Pty(format!("fcntl on fd {fd}: {e}")))?;
        let flags = nix::fcntl::OFlag::from_bits_truncate(flags) | nix::fcntl::OFlag::O_NONBLOCK;
        nix::fcntl::fcntl(&pair.master, nix::fcntl::FcntlArg::F_SETFL(flags))
            .map_err(|e| ServeError::Pty(format!("fcntl on fd {fd}: {e}")))?;
        Ok(Pty {
            master: std::fs::File::from(pair.master),
            _slave: pair.slave,
            path,
        })
    }
}

/// What the server tells its caller while it runs.
pub enum ServeEvent<'a> {
    /// Once per `progress_every`: the flight as it stands.
    Progress(&'a dyn super::SimView),
    /// A STATUSTEXT the companion sent (its chunks joined).
    CompanionText(&'a str),
    /// A STATUSTEXT the autopilot sent on the ground station's link (its chunks joined).
    AutopilotText(&'a str),
}

/// The running SITL's wires.
pub struct Server {
    gcs: UdpLink,
    onboard: UdpLink,
    pty: Pty,
    opts: ServeOptions,
    texts: crate::autopilot::statustext::StatusTextAssembler,
}

impl Server {
    /// Binds the ports and opens the pseudo-terminal.
    pub fn bind(opts: ServeOptions) -> Result<Server, ServeError> {
        let gcs = UdpLink::bind(opts.gcs_bind_port(), opts.gcs_port, "ground-station")?;
        let onboard = UdpLink::bind(opts.onboard_bind_port(), opts.companion_port(), "onboard")?;
        let pty = Pty::open()?;
        if let Some(link) = &opts.lidar_link {
            let _ = std::fs::remove_file(link);
            std::os::unix::fs::symlink(&pty.path, link).map_err(|e| {
                ServeError::Pty(format!(
                    "cannot link {} -> {}: {e}",
                    link.display(),
                    pty.path.display()
                ))
            })?;
        }
        Ok(Server {
            gcs,
            onboard,
            pty,
            opts,
            texts: Default::default(),
        })
    }

    /// The lidar's serial device path.
    pub fn lidar_path(&self) -> &std::path::Path {
        &self.pty.path
    }

    /// The options in force.
    pub fn options(&self) -> &ServeOptions {
        &self.opts
    }

    /// Runs `sitl` in real time until `stop` is set or `done(&sitl)` says so.
    pub fn run(
        &mut self,
        sitl: &mut Sitl,
        stop: Arc<AtomicBool>,
        progress_every: Duration,
        mut on_event: impl FnMut(ServeEvent<'_>),
        mut done: impl FnMut(&dyn super::SimView) -> bool,
    ) {
        let epoch = Instant::now() - Duration::from_micros(sitl.now().as_micros());
        let mut next_progress = Instant::now();
        let mut buf = vec![0u8; 4096];
        let mut out = Vec::with_capacity(512);
        let mut seq = 0u8;
        let tick = Duration::from_millis(2);
        while !stop.load(Ordering::Relaxed) && !done(&*sitl) {
            let now = Timestamp::from_micros(epoch.elapsed().as_micros() as u64);
            sitl.advance_to(now);

            // Datagrams in, on both links.
            for link_id in [LinkId::Gcs, LinkId::Onboard] {
                loop {
                    let link = match link_id {
                        LinkId::Gcs => &mut self.gcs,
                        LinkId::Onboard => &mut self.onboard,
                    };
                    match link.socket.recv_from(&mut buf) {
                        Ok((n, from)) => {
                            if !link.latched {
                                link.remote = from;
                                link.latched = true;
                            }
                            link.deframer.push_datagram(&buf[..n]);
                            let mut frames = Vec::new();
                            while let Some(frame) = link.deframer.next_frame() {
                                if let Ok(f) = frame {
                                    frames.push((f.header, f.message, f.raw.to_vec()));
                                }
                            }
                            for (header, message, raw) in frames {
                                let f = Frame {
                                    header,
                                    message,
                                    raw: &raw,
                                };
                                match link_id {
                                    LinkId::Onboard => {
                                        self.forward_from_companion(&f, &mut on_event)
                                    }
                                    LinkId::Gcs => self.forward_from_gcs(&f),
                                }
                                sitl.px4_receive_frame(link_id, &f);
                            }
                        }
                        Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                        Err(_) => break,
                    }
                }
            }

            // PX4 out.
            while let Some((link_id, msg)) = sitl.px4_poll_transmit() {
                out.clear();
                let h = MavHeader {
                    system_id: 1,
                    component_id: 1,
                    sequence: seq,
                };
                seq = seq.wrapping_add(1);
                sitl.px4_encode(link_id, h, &msg, &mut out);
                match link_id {
                    LinkId::Gcs => self.gcs.send(&out),
                    LinkId::Onboard => self.onboard.send(&out),
                }
            }

            // Lidar bytes both ways.
            loop {
                match self.pty.master.read(&mut buf) {
                    Ok(0) => break,
                    Ok(n) => sitl.lidar_receive(&buf[..n]),
                    Err(_) => break,
                }
            }
            let bytes = sitl.lidar_poll_output();
            if !bytes.is_empty() {
                // A full pty buffer (no reader) loses bytes, as a real UART with nobody listening.
                let _ = self.pty.master.write(&bytes);
            }

            if Instant::now() >= next_progress {
                next_progress += progress_every;
                on_event(ServeEvent::Progress(&*sitl));
            }
            std::thread::sleep(tick);
        }
    }

    /// The ground station's messages on to the companion, as PX4's forwarding GCS link does:
    /// everything but what is addressed to the autopilot itself (MAV_CMD_MISSION_START to
    /// relaxd's component 191 reaches relaxd).
    fn forward_from_gcs(&mut self, f: &Frame<'_>) {
        let m = &f.message;
        let to_autopilot_only =
            m.target_system_id() == Some(1) && m.target_component_id() == Some(1);
        if !to_autopilot_only {
            self.onboard.send(&forwarded(f));
        }
    }

    fn forward_from_companion(&mut self, f: &Frame<'_>, on_event: &mut impl FnMut(ServeEvent<'_>)) {
        let (h, m) = (f.header, &f.message);
        if let MavMessage::STATUSTEXT(st) = m {
            let from = (h.system_id.min(255) as u8, h.component_id);
            for (_, text) in self.texts.push(from, st) {
                on_event(ServeEvent::CompanionText(&text));
            }
        }
        let to_autopilot = matches!(m.target_system_id(), Some(s) if s == 1 || s == 0)
            && !matches!(m, MavMessage::STATUSTEXT(_) | MavMessage::HEARTBEAT(_));
        if !to_autopilot {
            self.gcs.send(&forwarded(f));
        }
    }
}

/// A frame as PX4 forwards it: a signed one as it came (its signature stays valid for the
/// receiver), any other framed again as MAVLink 2.
fn forwarded(f: &Frame<'_>) -> Vec<u8> {
    if f.signed() {
        return f.raw.to_vec();
    }
    let mut out = Vec::with_capacity(300);
    encode(f.header, &f.message, &mut out);
    out
}
