//! The tokio edge of the lidar: opening the serial port, switching the A1 motor with DTR, and
//! [`run`], the loop that pumps bytes between a port and a [`LidarSession`]. This is the only
//! lidar file that reads a clock ([`Clock`]) or touches a file descriptor.
//!
//! [`run`] works on any `AsyncRead + AsyncWrite` (a real serial port from [`open_serial`], a
//! pseudo-terminal slave, `tokio::io::duplex` in tests). Scans go out with `try_send`: a consumer
//! that falls behind loses the newest scans while the channel is full (size the channel 1-2 so
//! what it reads is never old), and the reader never blocks on it.

use crate::lidar::session::{LidarEvent, LidarSession, LidarStatus};
use crate::msg::Scan;
use crate::time::Timestamp;
use std::collections::VecDeque;
use std::fs::File;
use std::future::Future;
use std::io::{self, Read, Write};
use std::os::fd::{AsRawFd, FromRawFd, IntoRawFd, OwnedFd};
use std::pin::Pin;
use std::task::{Context, Poll, ready};
use tokio::io::unix::AsyncFd;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::sync::mpsc;

/// Errors of the lidar edge.
#[derive(Debug, thiserror::Error)]
pub enum LidarError {
    /// The port could not be opened or configured.
    #[error("cannot open lidar serial port {path}: {source}")]
    Open {
        /// Device path.
        path: String,
        /// Cause.
        source: serialport::Error,
    },
    /// EACCES on open.
    #[error(
        "permission denied opening lidar serial port {path}: add the user to the `dialout` group \
         (or fix the udev rule's GROUP/MODE)"
    )]
    PermissionDenied {
        /// Device path.
        path: String,
    },
    /// Setting up non-blocking I/O on the port failed.
    #[error("cannot set up lidar serial port {path} for async I/O: {source}")]
    Setup {
        /// Device path.
        path: String,
        /// Cause.
        source: io::Error,
    },
    /// Reading or writing the port failed.
    #[error("lidar serial {op} failed: {source}")]
    Io {
        /// "read" or "write".
        op: &'static str,
        /// Cause.
        source: io::Error,
    },
    /// The port reported end of file (adapter unplugged, pty closed).
    #[error("lidar serial port closed (end of file)")]
    Closed,
}

/// Converts the runtime clock into [`Timestamp`]s relative to an epoch the caller chooses (the
/// daemon's start), so the lidar's stamps share a time base with everything else.
#[derive(Copy, Clone, Debug)]
pub struct Clock {
    epoch: tokio::time::Instant,
}

impl Clock {
    /// A clock whose [`Timestamp::ZERO`] is `epoch`.
    pub fn new(epoch: std::time::Instant) -> Self {
        Clock {
            epoch: tokio::time::Instant::from_std(epoch),
        }
    }

    /// Now, as a [`Timestamp`] (tokio's clock, so paused test time works too).
    pub fn now(&self) -> Timestamp {
        Timestamp(
            tokio::time::Instant::now()
                .duration_since(self.epoch)
                .as_micros() as u64,
        )
    }

    /// The runtime instant of a [`Timestamp`].
    pub fn instant(&self, t: Timestamp) -> tokio::time::Instant {
        self.epoch + std::time::Duration::from_micros(t.0)
    }
}

/// Switches the lidar motor.
pub trait MotorControl {
    /// `true` = spin.
    fn set_motor(&mut self, on: bool) -> io::Result<()>;
}

/// For links without a motor line (an in-memory pipe, a lidar with its motor always on).
#[derive(Debug, Default)]
pub struct NoMotor;

impl MotorControl for NoMotor {
    fn set_motor(&mut self, _on: bool) -> io::Result<()> {
        Ok(())
    }
}

/// Modem-line ioctls (serialport's own return errors without the errno we need for ENOTTY).
mod modem {
    nix::ioctl_write_ptr_bad!(tiocmbis, nix::libc::TIOCMBIS, nix::libc::c_int);
    nix::ioctl_write_ptr_bad!(tiocmbic, nix::libc::TIOCMBIC, nix::libc::c_int);
}
use modem::{tiocmbic, tiocmbis};

/// The A1 motor through the USB adapter's DTR line. Polarity follows Slamtec's SDK
/// (`startMotor` clears DTR, `stopMotor` sets it). A pseudo-terminal has no modem lines
/// (ENOTTY): that is logged once at debug level and otherwise ignored.
#[derive(Debug)]
pub struct SerialMotor {
    port: serialport::TTYPort,
    path: String,
    no_modem_lines: bool,
}

impl SerialMotor {
    /// Whether the port turned out to have no modem lines (a pty).
    pub fn has_no_modem_lines(&self) -> bool {
        self.no_modem_lines
    }
}

impl MotorControl for SerialMotor {
    fn set_motor(&mut self, on: bool) -> io::Result<()> {
        if self.no_modem_lines {
            return Ok(());
        }
        let bits: nix::libc::c_int = nix::libc::TIOCM_DTR;
        let fd = self.port.as_raw_fd();
        // SAFETY: `fd` is the open descriptor owned by `self.port` for the whole call, and the
        // ioctl reads one c_int through a pointer to a live local.
        let r = unsafe {
            if on {
                tiocmbic(fd, &bits)
            } else {
                tiocmbis(fd, &bits)
            }
        };
        match r {
            Ok(_) => Ok(()),
            Err(nix::errno::Errno::ENOTTY) | Err(nix::errno::Errno::EINVAL) => {
                tracing::debug!(path = %self.path, "no modem lines (pseudo-terminal?): motor DTR ignored");
                self.no_modem_lines = true;
                Ok(())
            }
            Err(e) => Err(io::Error::other(format!("DTR on {}: {e}", self.path))),
        }
    }
}

/// A serial port as a tokio stream (non-blocking fd in [`AsyncFd`]).
#[derive(Debug)]
pub struct SerialStream {
    fd: AsyncFd<File>,
}

impl AsyncRead for SerialStream {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        loop {
            let mut guard = ready!(self.fd.poll_read_ready(cx))?;
            let unfilled = buf.initialize_unfilled();
            match guard.try_io(|f| {
                let mut file: &File = f.get_ref();
                file.read(unfilled)
            }) {
                Ok(Ok(n)) => {
                    buf.advance(n);
                    return Poll::Ready(Ok(()));
                }
                Ok(Err(e)) => return Poll::Ready(Err(e)),
                Err(_would_block) => continue,
            }
        }
    }
}

impl AsyncWrite for SerialStream {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        data: &[u8],
    ) -> Poll<io::Result<usize>> {
        loop {
            let mut guard = ready!(self.fd.poll_write_ready(cx))?;
            match guard.try_io(|f| {
                let mut file: &File = f.get_ref();
                file.write(data)
            }) {
                Ok(r) => return Poll::Ready(r),
                Err(_would_block) => continue,
            }
        }
    }

    fn poll_flush(self: Pin<&mut Self>, _cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Poll::Ready(Ok(()))
    }

    fn poll_shutdown(self: Pin<&mut Self>, _cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Poll::Ready(Ok(()))
    }
}

/// Registers a non-blocking file with the tokio reactor.
fn register_file(file: File) -> io::Result<AsyncFd<File>> {
    // SAFETY: a `File` owns its descriptor, keeps it open until dropped and always returns the
    // same one from `as_raw_fd`; the `AsyncFd` owns the `File` and we never hand it out.
    unsafe { AsyncFd::register(file) }.map_err(io::Error::from)
}

/// Opens a serial port (a real tty or a pty slave) raw 8N1 at `baud`, exclusively, and returns
/// its async stream and its motor line. Must be called inside a tokio runtime.
pub fn open_serial(path: &str, baud: u32) -> Result<(SerialStream, SerialMotor), LidarError> {
    let port = serialport::new(path, baud)
        .data_bits(serialport::DataBits::Eight)
        .parity(serialport::Parity::None)
        .stop_bits(serialport::StopBits::One)
        .flow_control(serialport::FlowControl::None)
        .open_native()
        .map_err(|source| {
            if source.kind() == serialport::ErrorKind::Io(io::ErrorKind::PermissionDenied) {
                LidarError::PermissionDenied { path: path.into() }
            } else {
                LidarError::Open {
                    path: path.into(),
                    source,
                }
            }
        })?;
    let setup = |source: io::Error| LidarError::Setup {
        path: path.into(),
        source,
    };
    let dup = port.try_clone_native().map_err(|source| LidarError::Open {
        path: path.into(),
        source,
    })?;
    // SAFETY: `into_raw_fd` hands over ownership of a valid, open descriptor; nothing else
    // closes it.
    let fd = unsafe { OwnedFd::from_raw_fd(dup.into_raw_fd()) };
    let flags =
        nix::fcntl::fcntl(&fd, nix::fcntl::FcntlArg::F_GETFL).map_err(|e| setup(e.into()))?;
    let flags = nix::fcntl::OFlag::from_bits_truncate(flags) | nix::fcntl::OFlag::O_NONBLOCK;
    nix::fcntl::fcntl(&fd, nix::fcntl::FcntlArg::F_SETFL(flags)).map_err(|e| setup(e.into()))?;
    let fd = register_file(File::from(fd)).map_err(setup)?;
    Ok((
        SerialStream { fd },
        SerialMotor {
            port,
            path: path.into(),
            no_modem_lines: false,
        },
    ))
}

/// What [`run`] sends to the rest of the daemon.
#[derive(Clone, Debug, PartialEq)]
pub enum LidarOutput {
    /// One revolution.
    Scan(Scan),
    /// A session event.
    Event(LidarEvent),
}

/// Events kept while the channel is full; beyond this the oldest is dropped.
const MAX_PENDING_EVENTS: usize = 64;

/// Pumps bytes between `io` and `session` until `shutdown` completes, `out` is closed, or the
/// port fails. On shutdown it sends STOP and turns the motor off. Returns the final status.
pub async fn run<S, M>(
    mut io: S,
    mut motor: M,
    mut session: LidarSession,
    clock: Clock,
    out: mpsc::Sender<LidarOutput>,
    shutdown: impl Future<Output = ()>,
) -> Result<LidarStatus, LidarError>
where
    S: AsyncRead + AsyncWrite + Unpin,
    M: MotorControl,
{
    let mut shutdown = std::pin::pin!(shutdown);
    let mut buf = vec![0u8; 1024];
    let mut pending_events: VecDeque<LidarEvent> = VecDeque::new();
    let mut dropped_scans: u64 = 0;
    session.start(clock.now());
    loop {
        flush_session(&mut io, &mut motor, &mut session).await?;
        while let Some(s) = session.poll_scan() {
            match out.try_send(LidarOutput::Scan(s)) {
                Ok(()) => {}
                Err(mpsc::error::TrySendError::Full(_)) => {
                    dropped_scans += 1;
                    if dropped_scans.is_power_of_two() {
                        tracing::debug!(dropped_scans, "lidar consumer slow: scans dropped");
                    }
                }
                Err(mpsc::error::TrySendError::Closed(_)) => return Ok(session.status()),
            }
        }
        while let Some(e) = session.poll_event() {
            match &e {
                LidarEvent::Error(m) => tracing::error!("{m}"),
                LidarEvent::Restarting { attempt, reason } => {
                    tracing::warn!(attempt, "lidar restarting: {reason}")
                }
                other => tracing::info!("lidar: {other:?}"),
            }
            if pending_events.len() >= MAX_PENDING_EVENTS {
                pending_events.pop_front();
            }
            pending_events.push_back(e);
        }
        while let Some(e) = pending_events.pop_front() {
            match out.try_send(LidarOutput::Event(e)) {
                Ok(()) => {}
                Err(mpsc::error::TrySendError::Full(LidarOutput::Event(e))) => {
                    pending_events.push_front(e);
                    break;
                }
                Err(mpsc::error::TrySendError::Full(_)) => break,
                Err(mpsc::error::TrySendError::Closed(_)) => return Ok(session.status()),
            }
        }
        let deadline = session.poll_timeout();
        // Retry undelivered events soon rather than waiting for the next byte.
        let deadline = if pending_events.is_empty() {
            deadline
        } else {
            crate::time::earliest(
                deadline,
                Some(clock.now() + std::time::Duration::from_millis(20)),
            )
        };
        tokio::select! {
            _ = &mut shutdown => {
                session.stop(clock.now());
                flush_session(&mut io, &mut motor, &mut session).await?;
                return Ok(session.status());
            }
            r = io.read(&mut buf) => match r {
                Ok(0) => return Err(LidarError::Closed),
                Ok(n) => session.handle_bytes(clock.now(), &buf[..n]),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(source) => return Err(LidarError::Io { op: "read", source }),
            },
            _ = sleep_until_opt(deadline.map(|t| clock.instant(t))) => {
                session.handle_timeout(clock.now());
            }
        }
    }
}

async fn sleep_until_opt(t: Option<tokio::time::Instant>) {
    match t {
        Some(t) => tokio::time::sleep_until(t).await,
        None => std::future::pending().await,
    }
}

async fn flush_session<S: AsyncWrite + Unpin, M: MotorControl>(
    io: &mut S,
    motor: &mut M,
    session: &mut LidarSession,
) -> Result<(), LidarError> {
    while let Some(bytes) = session.poll_transmit() {
        io.write_all(&bytes)
            .await
            .map_err(|source| LidarError::Io {
                op: "write",
                source,
            })?;
    }
    io.flush().await.map_err(|source| LidarError::Io {
        op: "write",
        source,
    })?;
    while let Some(on) = session.poll_motor() {
        if let Err(e) = motor.set_motor(on) {
            tracing::warn!("lidar motor {}: {e}", if on { "on" } else { "off" });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lidar::session::{LidarOptions, ScanMode};
    use crate::sim::rplidar::{DeviceOptions, RangeSource, RplidarDevice};
    use std::time::Duration;

    struct Circle;
    impl RangeSource for Circle {
        fn measure(&mut self, _t: Timestamp, _angle_ccw_rad: f64) -> (f32, u8) {
            (3.0, 47)
        }
    }

    /// Runs the simulated device on real time over one end of a stream.
    async fn device_task<S: AsyncRead + AsyncWrite + Unpin>(
        mut io: S,
        mut dev: RplidarDevice,
        clock: Clock,
    ) {
        let mut src = Circle;
        let mut buf = [0u8; 256];
        loop {
            let out = dev.poll_output(clock.now(), &mut src);
            if !out.is_empty() && io.write_all(&out).await.is_err() {
                return;
            }
            let next = dev.poll_timeout().map(|t| clock.instant(t));
            tokio::select! {
                r = io.read(&mut buf) => match r {
                    Ok(0) | Err(_) => return,
                    Ok(n) => dev.handle_bytes(clock.now(), &buf[..n]),
                },
                _ = sleep_until_opt(next) => {}
            }
        }
    }

    async fn collect_scans(rx: &mut mpsc::Receiver<LidarOutput>, n: usize) -> Vec<Scan> {
        let mut scans = Vec::new();
        while scans.len() < n {
            match tokio::time::timeout(Duration::from_secs(10), rx.recv()).await {
                Ok(Some(LidarOutput::Scan(s))) => scans.push(s),
                Ok(Some(LidarOutput::Event(_))) => {}
                Ok(None) | Err(_) => break,
            }
        }
        scans
    }

    fn check_circle(scans: &[Scan]) {
        assert!(!scans.is_empty(), "no scans");
        for s in scans {
            assert!(s.samples.len() > 300, "{} samples", s.samples.len());
            for smp in &s.samples {
                assert!((smp.range_m - 3.0).abs() < 0.005, "range {}", smp.range_m);
            }
        }
    }

    #[tokio::test]
    async fn driver_over_duplex_against_simulated_device() {
        let clock = Clock::new(std::time::Instant::now());
        let (host, device) = tokio::io::duplex(4096);
        let dev = RplidarDevice::new(DeviceOptions {
            spinup_ms: 100,
            ..Default::default()
        });
        tokio::spawn(device_task(device, dev, clock));
        let (tx, mut rx) = mpsc::channel(8);
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let opts = LidarOptions {
            mode: ScanMode::Express,
            ..Default::default()
        };
        let task = tokio::spawn(run(
            host,
            NoMotor,
            LidarSession::new(opts),
            clock,
            tx,
            async {
                let _ = stop_rx.await;
            },
        ));
        let scans = collect_scans(&mut rx, 2).await;
        check_circle(&scans);
        let _ = stop_tx.send(());
        let status = task
            .await
            .expect("driver task panicked")
            .expect("driver failed");
        assert!(status.scans >= 2);
        assert_eq!(status.info.map(|i| i.model), Some(0x18));
    }

    #[tokio::test]
    async fn driver_over_a_real_pty() {
        let pty = nix::pty::openpty(None, None).expect("openpty");
        let slave_path = nix::unistd::ttyname(&pty.slave).expect("ttyname");
        let clock = Clock::new(std::time::Instant::now());
        let (stream, mut motor) =
            open_serial(slave_path.to_str().expect("utf-8 pty path"), 115_200).expect("open pty");
        // A pty has no modem lines: the motor call must succeed anyway.
        motor.set_motor(true).expect("motor on a pty");
        assert!(motor.has_no_modem_lines());
        // The master side, raw, as the simulated device's end.
        let master = File::from(pty.master);
        let flags = nix::fcntl::fcntl(&master, nix::fcntl::FcntlArg::F_GETFL).expect("getfl");
        let flags = nix::fcntl::OFlag::from_bits_truncate(flags) | nix::fcntl::OFlag::O_NONBLOCK;
        nix::fcntl::fcntl(&master, nix::fcntl::FcntlArg::F_SETFL(flags)).expect("setfl");
        let master = SerialStream {
            fd: register_file(master).expect("asyncfd"),
        };
        let dev = RplidarDevice::new(DeviceOptions {
            spinup_ms: 100,
            ..Default::default()
        });
        tokio::spawn(device_task(master, dev, clock));
        let (tx, mut rx) = mpsc::channel(8);
        let task = tokio::spawn(run(
            stream,
            motor,
            LidarSession::new(LidarOptions::default()),
            clock,
            tx,
            std::future::pending(),
        ));
        let scans = collect_scans(&mut rx, 2).await;
        check_circle(&scans);
        drop(rx);
        // With the receiver gone the driver ends at its next scan.
        let status = tokio::time::timeout(Duration::from_secs(5), task)
            .await
            .expect("driver did not end")
            .expect("driver task panicked")
            .expect("driver failed");
        assert!(status.scans >= 2);
        drop(pty.slave);
    }

    #[tokio::test]
    async fn open_errors_name_the_path() {
        let e = open_serial("/dev/does-not-exist-lidar", 115_200).unwrap_err();
        assert!(e.to_string().contains("/dev/does-not-exist-lidar"), "{e}");
    }
}
