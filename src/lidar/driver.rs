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
use crate::recorder::{LidarInput, RecordSink};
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
    nix::ioctl_read_bad!(tiocoutq, nix::libc::TIOCOUTQ, nix::libc::c_int);
}
use modem::{tiocmbic, tiocmbis, tiocoutq};

/// Whether DTR is asserted for a motor wish: the A1's motor runs while DTR is low, as Slamtec's
/// SDK drives it (`setMotorSpeed`: DTR set for speed 0, cleared otherwise).
pub fn dtr_asserted(motor_on: bool) -> bool {
    !motor_on
}

/// Longest wait for written bytes to leave the UART before the motor line changes.
const DRAIN_BEFORE_MOTOR_OFF: std::time::Duration = std::time::Duration::from_millis(100);

/// The A1 motor through the USB adapter's DTR line ([`dtr_asserted`]). Turning it off first
/// waits (at most [`DRAIN_BEFORE_MOTOR_OFF`]) for the bytes written before, so the STOP sent at
/// shutdown reaches the A1 before the motor stops, as the SDK orders them. [`open_serial`]
/// clears HUPCL, so the level set last (off, at shutdown) outlives the port's close. A
/// pseudo-terminal has no modem lines (ENOTTY): that is logged once at debug level and
/// otherwise ignored.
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
        if !on {
            self.wait_sent(DRAIN_BEFORE_MOTOR_OFF);
        }
        let bits: nix::libc::c_int = nix::libc::TIOCM_DTR;
        let fd = self.port.as_raw_fd();
        // SAFETY: `fd` is the open descriptor owned by `self.port` for the whole call, and the
        // ioctl reads one c_int through a pointer to a live local.
        let r = unsafe {
            if dtr_asserted(on) {
                tiocmbis(fd, &bits)
            } else {
                tiocmbic(fd, &bits)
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

impl SerialMotor {
    /// Waits until the kernel's output queue is empty or `max` has passed (a wedged adapter
    /// must not hold up shutdown).
    fn wait_sent(&self, max: std::time::Duration) {
        let fd = self.port.as_raw_fd();
        let end = std::time::Instant::now() + max;
        loop {
            let mut queued: nix::libc::c_int = 0;
            // SAFETY: `fd` is the open descriptor owned by `self.port`, and the ioctl writes one
            // c_int through a pointer to a live local.
            match unsafe { tiocoutq(fd, &mut queued) } {
                Ok(_) if queued > 0 && std::time::Instant::now() < end => {
                    std::thread::sleep(std::time::Duration::from_millis(1))
                }
                _ => return,
            }
        }
    }
}

/// Clears HUPCL: closing a tty with it set drops DTR (and RTS), which on the A1 starts the
/// motor again after the motor-off sent at shutdown. Without it the lines keep the levels set
/// last. (Opening a tty still raises DTR, so the motor stays off until the session starts it.)
fn keep_modem_lines_on_close(fd: &OwnedFd) -> nix::Result<()> {
    use nix::sys::termios::{ControlFlags, SetArg, tcgetattr, tcsetattr};
    let mut t = tcgetattr(fd)?;
    if t.control_flags.contains(ControlFlags::HUPCL) {
        t.control_flags.remove(ControlFlags::HUPCL);
        tcsetattr(fd, SetArg::TCSANOW, &t)?;
    }
    Ok(())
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

/// Opens a serial port (a real tty or a pty slave) raw 8N1 at `baud`, exclusively, with HUPCL
/// cleared (the motor line keeps its level across close), and returns its async stream and its
/// motor line. Must be called inside a tokio runtime.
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
    keep_modem_lines_on_close(&fd).map_err(|e| setup(e.into()))?;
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
    io: S,
    motor: M,
    session: LidarSession,
    clock: Clock,
    out: mpsc::Sender<LidarOutput>,
    shutdown: impl Future<Output = ()>,
) -> Result<LidarStatus, LidarError>
where
    S: AsyncRead + AsyncWrite + Unpin,
    M: MotorControl,
{
    run_recorded(io, motor, session, clock, out, shutdown, None).await
}

/// [`run`], with every input of the session (start, bytes, timers, stop) handed to `recorder`
/// first, stamped as the session gets it, so that a replay feeds the session the same.
pub async fn run_recorded<S, M>(
    mut io: S,
    mut motor: M,
    mut session: LidarSession,
    clock: Clock,
    out: mpsc::Sender<LidarOutput>,
    shutdown: impl Future<Output = ()>,
    recorder: Option<RecordSink>,
) -> Result<LidarStatus, LidarError>
where
    S: AsyncRead + AsyncWrite + Unpin,
    M: MotorControl,
{
    let record = |now: Timestamp, input: LidarInput| {
        if let Some(r) = &recorder {
            r.lidar(now, input);
        }
    };
    let mut shutdown = std::pin::pin!(shutdown);
    let mut buf = vec![0u8; 1024];
    let mut pending_events: VecDeque<LidarEvent> = VecDeque::new();
    let mut dropped_scans: u64 = 0;
    let now = clock.now();
    record(now, LidarInput::Start);
    session.start(now);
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
                let now = clock.now();
                record(now, LidarInput::Stop);
                session.stop(now);
                flush_session(&mut io, &mut motor, &mut session).await?;
                return Ok(session.status());
            }
            r = io.read(&mut buf) => match r {
                Ok(0) => return Err(LidarError::Closed),
                Ok(n) => {
                    let now = clock.now();
                    record(now, LidarInput::Bytes(buf[..n].to_vec()));
                    session.handle_bytes(now, &buf[..n]);
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(source) => return Err(LidarError::Io { op: "read", source }),
            },
            _ = sleep_until_opt(deadline.map(|t| clock.instant(t))) => {
                let now = clock.now();
                record(now, LidarInput::Timeout);
                session.handle_timeout(now);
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
    use crate::lidar::session::{LidarOptions, LidarState, ScanMode};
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

    /// What the driver did, in its own order: bytes it wrote and motor wishes it applied.
    #[derive(Clone, Debug, PartialEq)]
    enum Did {
        Wrote(Vec<u8>),
        Motor(bool),
    }
    type Log = std::sync::Arc<std::sync::Mutex<Vec<Did>>>;

    struct LoggedIo<S> {
        inner: S,
        log: Log,
    }

    impl<S: AsyncRead + Unpin> AsyncRead for LoggedIo<S> {
        fn poll_read(
            mut self: Pin<&mut Self>,
            cx: &mut Context<'_>,
            buf: &mut ReadBuf<'_>,
        ) -> Poll<io::Result<()>> {
            Pin::new(&mut self.inner).poll_read(cx, buf)
        }
    }

    impl<S: AsyncWrite + Unpin> AsyncWrite for LoggedIo<S> {
        fn poll_write(
            mut self: Pin<&mut Self>,
            cx: &mut Context<'_>,
            data: &[u8],
        ) -> Poll<io::Result<usize>> {
            let r = Pin::new(&mut self.inner).poll_write(cx, data);
            if let Poll::Ready(Ok(n)) = r {
                let wrote = Did::Wrote(data[..n].to_vec());
                self.log.lock().expect("log").push(wrote);
            }
            r
        }

        fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
            Pin::new(&mut self.inner).poll_flush(cx)
        }

        fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
            Pin::new(&mut self.inner).poll_shutdown(cx)
        }
    }

    struct LoggedMotor<M> {
        inner: M,
        log: Log,
    }

    impl<M: MotorControl> MotorControl for LoggedMotor<M> {
        fn set_motor(&mut self, on: bool) -> io::Result<()> {
            self.log.lock().expect("log").push(Did::Motor(on));
            self.inner.set_motor(on)
        }
    }

    fn hupcl(fd: &OwnedFd) -> bool {
        use nix::sys::termios::{ControlFlags, tcgetattr};
        let t = tcgetattr(fd).expect("tcgetattr");
        t.control_flags.contains(ControlFlags::HUPCL)
    }

    /// A pty slave with HUPCL set, as a real tty has it by default (a pty starts without).
    fn pty_with_hupcl() -> (nix::pty::OpenptyResult, String) {
        use nix::sys::termios::{ControlFlags, SetArg, tcgetattr, tcsetattr};
        let pty = nix::pty::openpty(None, None).expect("openpty");
        let mut t = tcgetattr(&pty.slave).expect("tcgetattr");
        t.control_flags.insert(ControlFlags::HUPCL);
        tcsetattr(&pty.slave, SetArg::TCSANOW, &t).expect("tcsetattr");
        assert!(hupcl(&pty.slave), "the pty keeps HUPCL");
        let path = nix::unistd::ttyname(&pty.slave).expect("ttyname");
        (pty, path.to_str().expect("utf-8 pty path").to_owned())
    }

    #[tokio::test]
    async fn open_serial_clears_hupcl_so_close_leaves_the_motor_line_alone() {
        let (pty, path) = pty_with_hupcl();
        let (stream, motor) = open_serial(&path, 115_200).expect("open pty");
        assert!(!hupcl(&pty.slave), "HUPCL still set after open_serial");
        drop(stream);
        drop(motor);
        assert!(!hupcl(&pty.slave), "HUPCL set again on close");
    }

    #[test]
    fn motor_off_is_dtr_asserted() {
        // The A1 adapter: DTR low spins the motor (Slamtec's SDK clears DTR to start it).
        assert!(dtr_asserted(false));
        assert!(!dtr_asserted(true));
    }

    #[tokio::test]
    async fn shutdown_sends_stop_then_turns_the_motor_off() {
        let (pty, path) = pty_with_hupcl();
        let clock = Clock::new(std::time::Instant::now());
        let (stream, motor) = open_serial(&path, 115_200).expect("open pty");
        let log: Log = Default::default();
        // The master side: the simulated device, and a record of every byte it was sent.
        let master = File::from(pty.master);
        let flags = nix::fcntl::fcntl(&master, nix::fcntl::FcntlArg::F_GETFL).expect("getfl");
        let flags = nix::fcntl::OFlag::from_bits_truncate(flags) | nix::fcntl::OFlag::O_NONBLOCK;
        nix::fcntl::fcntl(&master, nix::fcntl::FcntlArg::F_SETFL(flags)).expect("setfl");
        let received = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let tap = LoggedDevice {
            inner: SerialStream {
                fd: register_file(master).expect("asyncfd"),
            },
            received: received.clone(),
        };
        let dev = RplidarDevice::new(DeviceOptions {
            spinup_ms: 100,
            ..Default::default()
        });
        tokio::spawn(device_task(tap, dev, clock));
        let (tx, mut rx) = mpsc::channel(8);
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let io = LoggedIo {
            inner: stream,
            log: log.clone(),
        };
        let motor = LoggedMotor {
            inner: motor,
            log: log.clone(),
        };
        let session = LidarSession::new(LidarOptions::default());
        let task = tokio::spawn(run(io, motor, session, clock, tx, async {
            let _ = stop_rx.await;
        }));
        assert!(!collect_scans(&mut rx, 1).await.is_empty(), "no scan");
        let _ = stop_tx.send(());
        let status = tokio::time::timeout(Duration::from_secs(5), task)
            .await
            .expect("driver did not stop")
            .expect("driver task panicked")
            .expect("driver failed");
        assert_eq!(status.state, LidarState::Stopped);
        let did = log.lock().expect("log").clone();
        // Start-up: the motor on before the scan request.
        let on = did.iter().position(|d| *d == Did::Motor(true));
        let scan = did.iter().position(|d| *d == Did::Wrote(vec![0xA5, 0x20]));
        assert!(on.is_some() && on < scan, "{did:?}");
        // The last two things the driver did: STOP, then the motor off. Nothing after.
        let n = did.len();
        assert!(n >= 2, "{did:?}");
        assert_eq!(
            did[n - 1],
            Did::Motor(false),
            "{:?}",
            &did[n.saturating_sub(4)..]
        );
        assert_eq!(
            did[n - 2],
            Did::Wrote(vec![0xA5, 0x25]),
            "{:?}",
            &did[n - 2..]
        );
        // The STOP reached the device.
        let end = tokio::time::Instant::now() + Duration::from_secs(2);
        while !received.lock().expect("rx").ends_with(&[0xA5, 0x25]) {
            assert!(
                tokio::time::Instant::now() < end,
                "the device never got the STOP"
            );
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        // The port is closed (run dropped it) and HUPCL stayed clear: DTR keeps "motor off".
        assert!(!hupcl(&pty.slave));
    }

    /// The device's end of a stream, recording what it receives.
    struct LoggedDevice<S> {
        inner: S,
        received: std::sync::Arc<std::sync::Mutex<Vec<u8>>>,
    }

    impl<S: AsyncRead + Unpin> AsyncRead for LoggedDevice<S> {
        fn poll_read(
            mut self: Pin<&mut Self>,
            cx: &mut Context<'_>,
            buf: &mut ReadBuf<'_>,
        ) -> Poll<io::Result<()>> {
            let before = buf.filled().len();
            let r = Pin::new(&mut self.inner).poll_read(cx, buf);
            let got = buf.filled()[before..].to_vec();
            self.received.lock().expect("rx").extend_from_slice(&got);
            r
        }
    }

    impl<S: AsyncWrite + Unpin> AsyncWrite for LoggedDevice<S> {
        fn poll_write(
            mut self: Pin<&mut Self>,
            cx: &mut Context<'_>,
            data: &[u8],
        ) -> Poll<io::Result<usize>> {
            Pin::new(&mut self.inner).poll_write(cx, data)
        }

        fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
            Pin::new(&mut self.inner).poll_flush(cx)
        }

        fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
            Pin::new(&mut self.inner).poll_shutdown(cx)
        }
    }

    #[tokio::test]
    async fn open_errors_name_the_path() {
        let e = open_serial("/dev/does-not-exist-lidar", 115_200).unwrap_err();
        assert!(e.to_string().contains("/dev/does-not-exist-lidar"), "{e}");
    }
}
