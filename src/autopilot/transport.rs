//! The tokio edge of the MAVLink link: connection strings, UDP and serial transports, and
//! waiting for the first heartbeat.
//!
//! A [`Transport`] is a cheap handle (clone it to give a reader task and a writer task each one);
//! [`Transport::recv`] yields raw bytes (one datagram on UDP, whatever arrived on serial) for a
//! [`Deframer`], and [`Transport::send`] writes already framed bytes (one datagram per call on UDP).

use std::fmt;
use std::io::{self, Read, Write};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use mavlink::MavHeader;
use mavlink::dialects::common::{HEARTBEAT_DATA, MavAutopilot, MavMessage, MavType};
use tokio::io::unix::AsyncFd;
use tokio::net::UdpSocket;

use super::wire::Deframer;

/// Baud rate used for a bare serial path (PX4's SER_TEL2_BAUD for a companion).
pub const DEFAULT_BAUD: u32 = 921_600;

/// Where the autopilot is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ConnectionString {
    /// `udpin:HOST:PORT`: bind there, reply to whoever sent the latest datagram (PX4 SITL's
    /// onboard link sends to 14540).
    UdpIn {
        /// Local address to bind.
        host: String,
        /// Local port.
        port: u16,
    },
    /// `udpout:HOST:PORT`: send to that address (from an ephemeral local port).
    UdpOut {
        /// Remote host.
        host: String,
        /// Remote port.
        port: u16,
    },
    /// `serial:PATH:BAUD`, or a bare `/dev/...` path at [`DEFAULT_BAUD`].
    Serial {
        /// Device path.
        path: String,
        /// Baud rate.
        baud: u32,
    },
}

impl fmt::Display for ConnectionString {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ConnectionString::UdpIn { host, port } => write!(f, "udpin:{host}:{port}"),
            ConnectionString::UdpOut { host, port } => write!(f, "udpout:{host}:{port}"),
            ConnectionString::Serial { path, baud } => write!(f, "serial:{path}:{baud}"),
        }
    }
}

impl std::str::FromStr for ConnectionString {
    type Err = TransportError;

    fn from_str(s: &str) -> Result<Self, TransportError> {
        let bad = |reason: &str| TransportError::BadConnectionString {
            input: s.to_string(),
            reason: reason.to_string(),
        };
        let s_trim = s.trim();
        if s_trim.starts_with('/') {
            return Ok(ConnectionString::Serial {
                path: s_trim.to_string(),
                baud: DEFAULT_BAUD,
            });
        }
        let Some((scheme, rest)) = s_trim.split_once(':') else {
            return Err(bad(
                "expected udpin:HOST:PORT, udpout:HOST:PORT, serial:PATH:BAUD or a /dev path",
            ));
        };
        match scheme {
            "udpin" | "udpout" => {
                let Some((host, port)) = rest.rsplit_once(':') else {
                    return Err(bad("missing ':PORT' after the host"));
                };
                if host.is_empty() {
                    return Err(bad("empty host (use 0.0.0.0 to listen on every interface)"));
                }
                let port: u16 = port
                    .parse()
                    .map_err(|_| bad(&format!("port '{port}' is not a number from 0 to 65535")))?;
                if scheme == "udpout" && port == 0 {
                    return Err(bad("udpout needs a real remote port, not 0"));
                }
                let host = host
                    .trim_start_matches('[')
                    .trim_end_matches(']')
                    .to_string();
                Ok(if scheme == "udpin" {
                    ConnectionString::UdpIn { host, port }
                } else {
                    ConnectionString::UdpOut { host, port }
                })
            }
            "serial" => {
                let (path, baud) = match rest.rsplit_once(':') {
                    Some((path, baud)) => {
                        let baud: u32 = baud
                            .parse()
                            .map_err(|_| bad(&format!("baud rate '{baud}' is not a number")))?;
                        if baud == 0 {
                            return Err(bad("baud rate 0"));
                        }
                        (path, baud)
                    }
                    None => (rest, DEFAULT_BAUD),
                };
                if path.is_empty() {
                    return Err(bad("empty serial device path"));
                }
                Ok(ConnectionString::Serial {
                    path: path.to_string(),
                    baud,
                })
            }
            other => Err(bad(&format!(
                "unknown scheme '{other}' (expected udpin, udpout or serial)"
            ))),
        }
    }
}

/// Errors of the transport edge; each names the connection string, address or device.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// The connection string does not parse.
    #[error("bad MAVLink connection string '{input}': {reason}")]
    BadConnectionString {
        /// The string.
        input: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The host did not resolve.
    #[error("cannot resolve '{host}:{port}' for {conn}: {source}")]
    Resolve {
        /// Connection string.
        conn: String,
        /// Host.
        host: String,
        /// Port.
        port: u16,
        /// Resolver error.
        source: io::Error,
    },
    /// Binding (udpin) or opening a socket (udpout) failed.
    #[error("cannot bind UDP {addr} for {conn}: {source}")]
    Bind {
        /// Connection string.
        conn: String,
        /// Address.
        addr: String,
        /// Socket error.
        source: io::Error,
    },
    /// The serial device could not be opened.
    #[error("cannot open serial device {path} at {baud} baud: {reason}")]
    Serial {
        /// Device path.
        path: String,
        /// Baud rate.
        baud: u32,
        /// What went wrong (with a hint about the dialout group on permission errors).
        reason: String,
    },
    /// Reading or writing failed.
    #[error("MAVLink I/O on {conn} failed: {source}")]
    Io {
        /// Connection string.
        conn: String,
        /// The error.
        source: io::Error,
    },
    /// No autopilot heartbeat arrived in time.
    #[error("no heartbeat from {conn} within {secs} s (is PX4 running and sending to this port?)")]
    NoHeartbeat {
        /// Connection string.
        conn: String,
        /// Seconds waited.
        secs: f64,
    },
}

enum Kind {
    Udp {
        sock: UdpSocket,
        /// udpin: the latest sender; udpout: the fixed destination.
        peer: Mutex<Option<SocketAddr>>,
        follow_sender: bool,
    },
    Serial {
        reader: tokio::sync::Mutex<AsyncFd<serialport::TTYPort>>,
        writer: tokio::sync::Mutex<AsyncFd<serialport::TTYPort>>,
    },
}

/// An open MAVLink transport. Clones share the same socket or device.
#[derive(Clone)]
pub struct Transport {
    inner: Arc<Kind>,
    conn: Arc<str>,
}

impl fmt::Debug for Transport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Transport")
            .field("conn", &self.conn)
            .finish()
    }
}

impl Transport {
    /// Opens the transport. UDP: binds (udpin) or resolves the destination and binds an ephemeral
    /// port (udpout). Serial: opens the device 8N1, exclusive.
    pub async fn open(conn: &ConnectionString) -> Result<Transport, TransportError> {
        let name = conn.to_string();
        let kind = match conn {
            ConnectionString::UdpIn { host, port } => {
                let addr = resolve(&name, host, *port).await?;
                let sock = UdpSocket::bind(addr)
                    .await
                    .map_err(|source| TransportError::Bind {
                        conn: name.clone(),
                        addr: addr.to_string(),
                        source,
                    })?;
                Kind::Udp {
                    sock,
                    peer: Mutex::new(None),
                    follow_sender: true,
                }
            }
            ConnectionString::UdpOut { host, port } => {
                let dest = resolve(&name, host, *port).await?;
                let local: SocketAddr = if dest.is_ipv4() {
                    ([0, 0, 0, 0], 0).into()
                } else {
                    (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
                };
                let sock = UdpSocket::bind(local)
                    .await
                    .map_err(|source| TransportError::Bind {
                        conn: name.clone(),
                        addr: local.to_string(),
                        source,
                    })?;
                Kind::Udp {
                    sock,
                    peer: Mutex::new(Some(dest)),
                    follow_sender: false,
                }
            }
            ConnectionString::Serial { path, baud } => open_serial(path, *baud)?,
        };
        Ok(Transport {
            inner: Arc::new(kind),
            conn: name.into(),
        })
    }

    /// The connection string it was opened with (for messages).
    pub fn name(&self) -> &str {
        &self.conn
    }

    /// Whether [`recv`](Self::recv) yields whole datagrams (UDP) rather than a byte stream.
    pub fn is_datagram(&self) -> bool {
        matches!(*self.inner, Kind::Udp { .. })
    }

    /// The bound local address (UDP only).
    pub fn local_addr(&self) -> Option<SocketAddr> {
        match &*self.inner {
            Kind::Udp { sock, .. } => sock.local_addr().ok(),
            Kind::Serial { .. } => None,
        }
    }

    /// The address replies go to (UDP only; for udpin, None until someone has sent to us).
    pub fn peer(&self) -> Option<SocketAddr> {
        match &*self.inner {
            Kind::Udp { peer, .. } => *lock(peer),
            Kind::Serial { .. } => None,
        }
    }

    /// Receives bytes: one datagram (UDP) or what the device has (serial). Feed them to a
    /// [`Deframer`] with `push_datagram` or `push` (see [`is_datagram`](Self::is_datagram)).
    pub async fn recv(&self, buf: &mut [u8]) -> io::Result<usize> {
        match &*self.inner {
            Kind::Udp {
                sock,
                peer,
                follow_sender,
            } => {
                let (n, from) = sock.recv_from(buf).await?;
                if *follow_sender {
                    *lock(peer) = Some(from);
                }
                Ok(n)
            }
            Kind::Serial { reader, .. } => {
                let mut fd = reader.lock().await;
                loop {
                    let mut guard = fd.readable_mut().await?;
                    match guard.try_io(|inner| nonblocking(inner.get_mut().read(buf))) {
                        Ok(r) => return r,
                        Err(_would_block) => continue,
                    }
                }
            }
        }
    }

    /// Sends framed bytes: one datagram on UDP (dropped silently on udpin until a peer is known:
    /// nobody to send to yet), all of them on serial.
    pub async fn send(&self, bytes: &[u8]) -> io::Result<()> {
        match &*self.inner {
            Kind::Udp { sock, peer, .. } => {
                let Some(to) = *lock(peer) else {
                    return Ok(());
                };
                sock.send_to(bytes, to).await.map(|_| ())
            }
            Kind::Serial { writer, .. } => {
                let mut fd = writer.lock().await;
                let mut rest = bytes;
                while !rest.is_empty() {
                    let mut guard = fd.writable_mut().await?;
                    match guard.try_io(|inner| nonblocking(inner.get_mut().write(rest))) {
                        Ok(Ok(0)) => {
                            return Err(io::Error::new(
                                io::ErrorKind::WriteZero,
                                "serial device accepted no bytes",
                            ));
                        }
                        Ok(Ok(n)) => rest = &rest[n..],
                        Ok(Err(e)) => return Err(e),
                        Err(_would_block) => continue,
                    }
                }
                Ok(())
            }
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A poisoned peer address is still a valid address.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// serialport's TTYPort polls with its timeout (zero here) before reading: its "timed out" is our
/// "would block", which AsyncFd needs to see to clear readiness.
fn nonblocking(r: io::Result<usize>) -> io::Result<usize> {
    match r {
        Err(e) if e.kind() == io::ErrorKind::TimedOut => Err(io::ErrorKind::WouldBlock.into()),
        other => other,
    }
}

async fn resolve(conn: &str, host: &str, port: u16) -> Result<SocketAddr, TransportError> {
    let mut addrs = tokio::net::lookup_host((host, port))
        .await
        .map_err(|source| TransportError::Resolve {
            conn: conn.to_string(),
            host: host.to_string(),
            port,
            source,
        })?;
    addrs.next().ok_or_else(|| TransportError::Resolve {
        conn: conn.to_string(),
        host: host.to_string(),
        port,
        source: io::Error::new(io::ErrorKind::NotFound, "no address"),
    })
}

fn open_serial(path: &str, baud: u32) -> Result<Kind, TransportError> {
    let fail = |reason: String| TransportError::Serial {
        path: path.to_string(),
        baud,
        reason,
    };
    let describe = |e: serialport::Error| {
        let permission = matches!(
            e.kind(),
            serialport::ErrorKind::Io(io::ErrorKind::PermissionDenied)
        ) || e.description.contains("ermission denied");
        if permission {
            format!(
                "{e} (add the user to the 'dialout' group: sudo usermod -aG dialout $USER, then log in again)"
            )
        } else {
            e.to_string()
        }
    };
    let port = serialport::new(path, baud)
        .timeout(Duration::ZERO)
        .open_native()
        .map_err(|e| fail(describe(e)))?;
    let writer = port.try_clone_native().map_err(|e| fail(describe(e)))?;
    // SAFETY: each TTYPort owns its file descriptor until it is dropped (with the AsyncFd that
    // owns it), and its `as_raw_fd` always returns that same descriptor.
    let reader = unsafe { AsyncFd::register(port) }
        .map_err(|e| fail(format!("cannot register with tokio: {e}")))?;
    // SAFETY: as above, for the duplicated descriptor.
    let writer = unsafe { AsyncFd::register(writer) }
        .map_err(|e| fail(format!("cannot register with tokio: {e}")))?;
    Ok(Kind::Serial {
        reader: tokio::sync::Mutex::new(reader),
        writer: tokio::sync::Mutex::new(writer),
    })
}

/// Waits until an autopilot HEARTBEAT arrives (autopilot not INVALID, sender not a GCS or another
/// companion), feeding everything received through `deframer`. Other frames received meanwhile
/// are dropped.
pub async fn wait_for_heartbeat(
    transport: &Transport,
    deframer: &mut Deframer,
    timeout: Duration,
) -> Result<(MavHeader, HEARTBEAT_DATA), TransportError> {
    let wait = async {
        let mut buf = vec![0u8; 4096];
        loop {
            let n = transport
                .recv(&mut buf)
                .await
                .map_err(|source| TransportError::Io {
                    conn: transport.name().to_string(),
                    source,
                })?;
            if transport.is_datagram() {
                deframer.push_datagram(&buf[..n]);
            } else {
                deframer.push(&buf[..n]);
            }
            while let Some(r) = deframer.next() {
                if let Ok((h, MavMessage::HEARTBEAT(hb))) = r
                    && hb.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID
                    && !matches!(
                        hb.mavtype,
                        MavType::MAV_TYPE_GCS | MavType::MAV_TYPE_ONBOARD_CONTROLLER
                    )
                {
                    return Ok((h, hb));
                }
            }
        }
    };
    match tokio::time::timeout(timeout, wait).await {
        Ok(r) => r,
        Err(_) => Err(TransportError::NoHeartbeat {
            conn: transport.name().to_string(),
            secs: timeout.as_secs_f64(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autopilot::wire;
    use mavlink::dialects::common::*;

    #[test]
    fn parses_connection_strings() {
        let p = |s: &str| s.parse::<ConnectionString>();
        assert_eq!(
            p("udpin:0.0.0.0:14540").expect("valid"),
            ConnectionString::UdpIn {
                host: "0.0.0.0".into(),
                port: 14540
            }
        );
        assert_eq!(
            p("udpout:127.0.0.1:14580").expect("valid"),
            ConnectionString::UdpOut {
                host: "127.0.0.1".into(),
                port: 14580
            }
        );
        assert_eq!(
            p("serial:/dev/ttyAMA0:57600").expect("valid"),
            ConnectionString::Serial {
                path: "/dev/ttyAMA0".into(),
                baud: 57600
            }
        );
        assert_eq!(
            p("/dev/ttyAMA0").expect("valid"),
            ConnectionString::Serial {
                path: "/dev/ttyAMA0".into(),
                baud: DEFAULT_BAUD
            }
        );
        assert_eq!(
            p("udpin:0.0.0.0:14540").expect("valid").to_string(),
            "udpin:0.0.0.0:14540"
        );
        for (bad, needle) in [
            ("udpin:0.0.0.0", "PORT"),
            ("udpin:0.0.0.0:99999", "99999"),
            ("tcp:1.2.3.4:5", "tcp"),
            ("serial:/dev/ttyS0:fast", "fast"),
            ("nonsense", "expected"),
            ("udpout::14540", "empty host"),
        ] {
            let e = p(bad).expect_err(bad).to_string();
            assert!(e.contains(bad), "{e}");
            assert!(e.contains(needle), "{e}");
        }
    }

    #[test]
    fn serial_error_names_the_path() {
        let conn = ConnectionString::Serial {
            path: "/dev/relax-does-not-exist".into(),
            baud: 115200,
        };
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("runtime");
        let e = rt
            .block_on(Transport::open(&conn))
            .expect_err("no such device");
        assert!(e.to_string().contains("/dev/relax-does-not-exist"), "{e}");
    }

    fn px4_heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0x0304_0000,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::from_bits_retain(29),
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    #[tokio::test]
    async fn udp_loopback_heartbeat_and_reply() {
        let ours = Transport::open(&"udpin:127.0.0.1:0".parse().expect("valid"))
            .await
            .expect("bind");
        let port = ours.local_addr().expect("udp").port();
        let px4 = Transport::open(&format!("udpout:127.0.0.1:{port}").parse().expect("valid"))
            .await
            .expect("open");
        // Before anyone spoke to us, a send goes nowhere (and does not fail).
        ours.send(b"x").await.expect("dropped quietly");
        let mut frame = Vec::new();
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        };
        wire::encode(h, &px4_heartbeat(), &mut frame);
        px4.send(&frame).await.expect("send");
        let mut d = Deframer::new();
        let (hh, hb) = wait_for_heartbeat(&ours, &mut d, Duration::from_secs(5))
            .await
            .expect("heartbeat");
        assert_eq!(hh.system_id, 1);
        assert_eq!(hb.autopilot, MavAutopilot::MAV_AUTOPILOT_PX4);
        // udpin replies to the latest sender.
        assert_eq!(
            ours.peer(),
            px4.local_addr().map(|a| ([127, 0, 0, 1], a.port()).into())
        );
        ours.send(b"pong").await.expect("reply");
        let mut buf = [0u8; 16];
        let n = tokio::time::timeout(Duration::from_secs(5), px4.recv(&mut buf))
            .await
            .expect("in time")
            .expect("recv");
        assert_eq!(&buf[..n], b"pong");
    }

    #[tokio::test]
    async fn serial_over_a_pseudo_terminal() {
        use serialport::SerialPort;
        use std::io::{Read, Write};
        let (mut master, slave) = serialport::TTYPort::pair().expect("pty pair");
        let path = slave.name().expect("slave has a path");
        let ours = Transport::open(&ConnectionString::Serial {
            path: path.clone(),
            baud: 921_600,
        })
        .await
        .expect("open the pty slave");
        assert!(!ours.is_datagram());
        let mut frame = Vec::new();
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 3,
        };
        wire::encode(h, &px4_heartbeat(), &mut frame);
        master.write_all(&frame).expect("write to master");
        let mut d = Deframer::new();
        let (hh, _) = wait_for_heartbeat(&ours, &mut d, Duration::from_secs(5))
            .await
            .expect("heartbeat over the pty");
        assert_eq!(hh.sequence, 3);
        ours.send(b"hello").await.expect("send");
        let mut buf = [0u8; 5];
        let got = tokio::task::spawn_blocking(move || {
            master.set_timeout(Duration::from_secs(5)).expect("timeout");
            master.read_exact(&mut buf).map(|_| buf)
        })
        .await
        .expect("join")
        .expect("read from master");
        assert_eq!(&got, b"hello");
        drop(slave);
    }

    #[tokio::test]
    async fn no_heartbeat_error_names_the_connection() {
        let ours = Transport::open(&"udpin:127.0.0.1:0".parse().expect("valid"))
            .await
            .expect("bind");
        let mut d = Deframer::new();
        let e = wait_for_heartbeat(&ours, &mut d, Duration::from_millis(50))
            .await
            .expect_err("nobody sends");
        let s = e.to_string();
        assert!(
            s.starts_with("no heartbeat from udpin:127.0.0.1:0 within 0.05 s"),
            "{s}"
        );
    }
}
