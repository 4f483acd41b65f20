//! The host side of a RPLiDAR link as a sans-IO state machine: start-up, health checks, the scan
//! itself, stall detection and restarts. The tokio [`crate::lidar::driver`] and the in-process
//! lockstep simulator both drive it the same way:
//!
//! 1. [`LidarSession::start`] once;
//! 2. feed every byte read with [`LidarSession::handle_bytes`], and call
//!    [`LidarSession::handle_timeout`] when the deadline of [`LidarSession::poll_timeout`] passes;
//! 3. after every `handle_*` call drain, in this order, [`LidarSession::poll_transmit`] (bytes to
//!    write), [`LidarSession::poll_motor`] (the DTR wish), [`LidarSession::poll_scan`] and
//!    [`LidarSession::poll_event`], then ask [`LidarSession::poll_timeout`] again.
//!
//! # Start-up sequence
//! motor on, STOP, settle `settle_ms` (bytes arriving meanwhile are discarded: leftovers of an
//! earlier scan) -> GET_HEALTH (status Error: RESET, wait `reset_ms`, start over, at most
//! `max_health_resets` times, then [`LidarEvent::Error`] and [`LidarState::Failed`]) ->
//! GET_INFO -> GET_SAMPLERATE (optional: without a reply the A1's 500/250 µs are assumed; the
//! durations date the records of one read) -> SCAN or EXPRESS_SCAN (per [`ScanMode`]) -> wait for the stream descriptor -> the
//! first data must come within `first_data_timeout_ms` (the motor spins up) and then data must
//! keep coming: a gap of `stall_timeout_ms` is a stall. Every reply has `reply_timeout_ms` and
//! `reply_retries` resends. A stall or an exhausted retry restarts the whole sequence (STOP
//! first), reported as [`LidarEvent::Restarting`]; after `max_restarts` consecutive restarts
//! without a completed revolution the session fails.

use crate::lidar::codec::{
    CAPSULE_LEN, DecodeStats, Descriptor, DeviceInfo, Health, HealthStatus, NODE_LEN, Request,
    Response, ResponseDecoder, SampleRate, answer,
};
use crate::lidar::scan::ScanAssembler;
use crate::msg::Scan;
use crate::time::Timestamp;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::time::Duration;

/// Which scan the session asks for.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScanMode {
    /// SCAN 0x20: 5-byte nodes with quality, 2000 samples/s on the A1.
    #[default]
    Standard,
    /// EXPRESS_SCAN 0x82 (legacy capsules): 4000 samples/s on the A1, no quality.
    Express,
}

/// The `[lidar]` section of the daemon configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LidarOptions {
    /// Serial device (used by the daemon, not the session). Default `/dev/rplidar`: the udev
    /// alias `firmware-config/99-rplidar.rules` gives the A1's CP210x adapter, which is the
    /// same adapter whatever order USB enumerates in (`/dev/ttyUSB0` may be another device).
    pub port: String,
    /// Baud rate (A1: 115200). The session also uses it to date the records of one read by the
    /// bytes that followed them on the wire.
    pub baud: u32,
    /// `standard` or `express`.
    pub mode: ScanMode,
    /// Wait after STOP before the next request, ms (10-2000). Bytes in flight are dropped.
    pub settle_ms: u64,
    /// Wait after RESET before talking again, ms (100-5000).
    pub reset_ms: u64,
    /// Time allowed for each reply (health, info, scan descriptor), ms (50-10000).
    pub reply_timeout_ms: u64,
    /// Resends of a request whose reply timed out before a restart (0-10).
    pub reply_retries: u32,
    /// Time allowed from the scan descriptor to the first sample (motor spin-up), ms (100-20000).
    pub first_data_timeout_ms: u64,
    /// A gap without data this long while scanning is a stall, ms (100-10000).
    pub stall_timeout_ms: u64,
    /// Consecutive restarts (without a completed revolution in between) before the session gives
    /// up and reports an error; 0 = never give up.
    pub max_restarts: u32,
    /// RESETs tried when GET_HEALTH reports Error before giving up (0-10).
    pub max_health_resets: u32,
    /// `[lidar.mount]`: how the A1 sits on the vehicle (yaw, upside down, offset from the
    /// vehicle's reference point). Every scan is turned into the body frame with it
    /// ([`crate::frames::LidarMount`]).
    pub mount: crate::frames::LidarMount,
}

impl Default for LidarOptions {
    fn default() -> Self {
        LidarOptions {
            port: "/dev/rplidar".into(),
            baud: 115_200,
            mode: ScanMode::Standard,
            settle_ms: 50,
            reset_ms: 800,
            reply_timeout_ms: 1000,
            reply_retries: 2,
            first_data_timeout_ms: 3000,
            stall_timeout_ms: 1000,
            max_restarts: 0,
            max_health_resets: 3,
            mount: crate::frames::LidarMount::default(),
        }
    }
}

impl LidarOptions {
    /// Problems with the values, each naming its key under `lidar`.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        if self.port.is_empty() {
            p.push("lidar.port must name the lidar's serial device".into());
        }
        if self.baud == 0 {
            p.push("lidar.baud must be > 0".into());
        }
        for (key, v, lo, hi) in [
            ("settle_ms", self.settle_ms, 10, 2000),
            ("reset_ms", self.reset_ms, 100, 5000),
            ("reply_timeout_ms", self.reply_timeout_ms, 50, 10_000),
            (
                "first_data_timeout_ms",
                self.first_data_timeout_ms,
                100,
                20_000,
            ),
            ("stall_timeout_ms", self.stall_timeout_ms, 100, 10_000),
            ("reply_retries", self.reply_retries as u64, 0, 10),
            ("max_health_resets", self.max_health_resets as u64, 0, 10),
        ] {
            if !(lo..=hi).contains(&v) {
                p.push(format!("lidar.{key} must be within {lo}..={hi}, got {v}"));
            }
        }
        p.extend(self.mount.problems("lidar.mount"));
        p
    }
}

/// What the session reports besides scans.
#[derive(Clone, Debug, PartialEq)]
pub enum LidarEvent {
    /// GET_HEALTH answered.
    Health(Health),
    /// GET_INFO answered.
    Info(DeviceInfo),
    /// The scan stream's descriptor arrived.
    ScanStarted(ScanMode),
    /// No data for `stall_timeout_ms` while scanning.
    Stalled,
    /// The start-up sequence begins again.
    Restarting {
        /// Consecutive restart count (1 = first).
        attempt: u32,
        /// Why.
        reason: String,
    },
    /// The session gave up (see [`LidarState::Failed`]).
    Error(String),
    /// [`LidarSession::stop`] completed.
    Stopped,
}

/// Coarse state for status reports.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum LidarState {
    /// Not started.
    Idle,
    /// Start-up sequence in progress.
    Starting,
    /// Scan descriptor seen; data flowing (or spinning up).
    Scanning,
    /// Gave up; call [`LidarSession::start`] to try again.
    Failed,
    /// Stopped on request.
    Stopped,
}

/// A snapshot for health reporting.
#[derive(Clone, Debug, PartialEq)]
pub struct LidarStatus {
    /// Coarse state.
    pub state: LidarState,
    /// Device info, once known.
    pub info: Option<DeviceInfo>,
    /// Last health reply.
    pub health: Option<Health>,
    /// Revolutions delivered.
    pub scans: u64,
    /// Time of the last revolution delivered.
    pub last_scan_at: Option<Timestamp>,
    /// Restarts since [`LidarSession::start`].
    pub restarts_total: u64,
    /// Decoder counters (bytes, resyncs).
    pub decode: DecodeStats,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq)]
enum Phase {
    Idle,
    /// After STOP: wait, discard input.
    Settling {
        until: Timestamp,
    },
    /// After RESET: wait, discard input.
    Resetting {
        until: Timestamp,
    },
    AwaitHealth {
        deadline: Timestamp,
        tries: u32,
    },
    AwaitInfo {
        deadline: Timestamp,
        tries: u32,
    },
    /// Optional: on timeout the A1 defaults are kept.
    AwaitSampleRate {
        deadline: Timestamp,
    },
    AwaitDescriptor {
        deadline: Timestamp,
        tries: u32,
    },
    /// Streaming; `deadline` is the stall deadline.
    Scanning {
        deadline: Timestamp,
    },
    Failed,
    Stopped,
}

/// The host session. See the module docs for the call order.
#[derive(Debug)]
pub struct LidarSession {
    opts: LidarOptions,
    phase: Phase,
    decoder: ResponseDecoder,
    assembler: ScanAssembler,
    transmit: VecDeque<Vec<u8>>,
    motor: Option<bool>,
    scans: VecDeque<Scan>,
    events: VecDeque<LidarEvent>,
    info: Option<DeviceInfo>,
    health: Option<Health>,
    health_resets: u32,
    restarts: u32,
    restarts_total: u64,
    scan_count: u64,
    last_scan_at: Option<Timestamp>,
    got_data: bool,
    /// Arrival time given to the latest decoded record (keeps record times monotonic).
    last_record_at: Timestamp,
    /// Sample durations (GET_SAMPLERATE, A1 defaults until answered).
    sample_rate: SampleRate,
}

/// Scans kept for a consumer that does not poll; older ones are dropped first.
const MAX_QUEUED_SCANS: usize = 4;

impl LidarSession {
    /// A session that does nothing until [`LidarSession::start`].
    pub fn new(opts: LidarOptions) -> Self {
        let mount = opts.mount;
        LidarSession {
            opts,
            phase: Phase::Idle,
            decoder: ResponseDecoder::new(),
            assembler: ScanAssembler::with_mount(mount),
            transmit: VecDeque::new(),
            motor: None,
            scans: VecDeque::new(),
            events: VecDeque::new(),
            info: None,
            health: None,
            health_resets: 0,
            restarts: 0,
            restarts_total: 0,
            scan_count: 0,
            last_scan_at: None,
            got_data: false,
            last_record_at: Timestamp::ZERO,
            sample_rate: SampleRate {
                standard_us: 500,
                express_us: 250,
            },
        }
    }

    /// The options the session runs with.
    pub fn options(&self) -> &LidarOptions {
        &self.opts
    }

    /// Starts (or, after a failure, restarts) the start-up sequence.
    pub fn start(&mut self, now: Timestamp) {
        self.restarts = 0;
        self.health_resets = 0;
        self.motor = Some(true);
        self.stop_and_settle(now);
    }

    /// Stops scanning and the motor (for shutdown). Reports [`LidarEvent::Stopped`].
    pub fn stop(&mut self, _now: Timestamp) {
        self.send(Request::Stop);
        self.motor = Some(false);
        self.assembler.reset();
        self.decoder.reset();
        self.phase = Phase::Stopped;
        self.events.push_back(LidarEvent::Stopped);
    }

    fn ms(ms: u64) -> Duration {
        Duration::from_millis(ms)
    }

    fn send(&mut self, r: Request) {
        self.transmit.push_back(r.to_bytes());
    }

    /// Sends a request that expects a descriptor: stale input is dropped first.
    fn request(&mut self, r: Request) {
        self.decoder.reset();
        self.send(r);
    }

    fn stop_and_settle(&mut self, now: Timestamp) {
        self.send(Request::Stop);
        self.assembler.reset();
        self.decoder.reset();
        self.got_data = false;
        self.phase = Phase::Settling {
            until: now + Self::ms(self.opts.settle_ms),
        };
    }

    fn ask_health(&mut self, now: Timestamp, tries: u32) {
        self.request(Request::GetHealth);
        self.phase = Phase::AwaitHealth {
            deadline: now + Self::ms(self.opts.reply_timeout_ms),
            tries,
        };
    }

    fn ask_info(&mut self, now: Timestamp, tries: u32) {
        self.request(Request::GetInfo);
        self.phase = Phase::AwaitInfo {
            deadline: now + Self::ms(self.opts.reply_timeout_ms),
            tries,
        };
    }

    fn ask_scan(&mut self, now: Timestamp, tries: u32) {
        let r = match self.opts.mode {
            ScanMode::Standard => Request::Scan,
            ScanMode::Express => Request::ExpressScan {
                working_mode: 0,
                flags: 0,
                param: 0,
            },
        };
        self.request(r);
        self.phase = Phase::AwaitDescriptor {
            deadline: now + Self::ms(self.opts.reply_timeout_ms),
            tries,
        };
    }

    fn fail(&mut self, reason: String) {
        self.send(Request::Stop);
        self.motor = Some(false);
        self.decoder.reset();
        self.assembler.reset();
        self.phase = Phase::Failed;
        self.events.push_back(LidarEvent::Error(reason));
    }

    fn restart(&mut self, now: Timestamp, reason: String) {
        self.restarts += 1;
        self.restarts_total += 1;
        if self.opts.max_restarts != 0 && self.restarts > self.opts.max_restarts {
            self.fail(format!(
                "lidar gave up after {} restarts: {reason}",
                self.opts.max_restarts
            ));
            return;
        }
        self.events.push_back(LidarEvent::Restarting {
            attempt: self.restarts,
            reason,
        });
        self.motor = Some(true);
        self.stop_and_settle(now);
    }

    /// Feeds bytes read from the serial port at `now`.
    pub fn handle_bytes(&mut self, now: Timestamp, bytes: &[u8]) {
        match self.phase {
            // Leftovers of an earlier scan or a reset banner.
            Phase::Idle
            | Phase::Settling { .. }
            | Phase::Resetting { .. }
            | Phase::Failed
            | Phase::Stopped => return,
            _ => {}
        }
        self.decoder.push(bytes);
        // One read may carry many records: date each by the stream time of the bytes behind it,
        // never earlier than the record before it. A stream byte stands for the longer of its
        // wire time (10 bits at `baud`) and its share of the samples it carries.
        let wire_us = 10_000_000.0 / self.opts.baud.max(1) as f64;
        let data_us = match self.opts.mode {
            ScanMode::Standard => self.sample_rate.standard_us as f64 / NODE_LEN as f64,
            ScanMode::Express => self.sample_rate.express_us as f64 * 32.0 / CAPSULE_LEN as f64,
        };
        let byte_us = if matches!(self.phase, Phase::Scanning { .. }) {
            wire_us.max(data_us)
        } else {
            wire_us
        };
        let lag_limit = now.0.saturating_sub(self.last_record_at.0);
        while let Some((r, behind)) = self.decoder.next_with_lag() {
            let lag = ((behind as f64 * byte_us) as u64).min(lag_limit);
            let at = Timestamp(now.0 - lag).max(self.last_record_at);
            self.last_record_at = at;
            self.handle_response(at, r);
        }
        self.last_record_at = now;
    }

    fn handle_response(&mut self, now: Timestamp, r: Response) {
        match (self.phase, r) {
            (Phase::AwaitHealth { .. }, Response::Health(h)) => {
                self.health = Some(h);
                self.events.push_back(LidarEvent::Health(h));
                if h.status == HealthStatus::Error {
                    if self.health_resets >= self.opts.max_health_resets {
                        self.fail(format!(
                            "lidar health Error (code {:#06x}) after {} resets",
                            h.error_code, self.health_resets
                        ));
                        return;
                    }
                    self.health_resets += 1;
                    self.send(Request::Reset);
                    self.decoder.reset();
                    self.phase = Phase::Resetting {
                        until: now + Self::ms(self.opts.reset_ms),
                    };
                } else {
                    self.ask_info(now, 0);
                }
            }
            (Phase::AwaitInfo { .. }, Response::DeviceInfo(i)) => {
                self.info = Some(i);
                self.events.push_back(LidarEvent::Info(i));
                self.request(Request::GetSampleRate);
                self.phase = Phase::AwaitSampleRate {
                    deadline: now + Self::ms(self.opts.reply_timeout_ms),
                };
            }
            (Phase::AwaitSampleRate { .. }, Response::SampleRate(r)) => {
                if r.standard_us > 0 && r.express_us > 0 {
                    self.sample_rate = r;
                }
                self.ask_scan(now, 0);
            }
            (Phase::AwaitDescriptor { .. }, Response::Descriptor(d)) => {
                let want = match self.opts.mode {
                    ScanMode::Standard => Descriptor::SCAN,
                    ScanMode::Express => Descriptor::EXPRESS,
                };
                if d == want {
                    self.events
                        .push_back(LidarEvent::ScanStarted(self.opts.mode));
                    self.got_data = false;
                    self.phase = Phase::Scanning {
                        deadline: now + Self::ms(self.opts.first_data_timeout_ms),
                    };
                }
            }
            (Phase::Scanning { .. }, Response::ScanNode(n)) => {
                self.data_arrived(now);
                if let Some(s) = self.assembler.push_node(now, n) {
                    self.deliver(s);
                }
            }
            (Phase::Scanning { .. }, Response::ExpressCapsule(c)) => {
                self.data_arrived(now);
                if let Some(s) = self.assembler.push_capsule(now, c) {
                    self.deliver(s);
                }
            }
            // Anything else (a stray reply, a descriptor of the wrong type) is ignored; the
            // phase's deadline catches a reply that never comes.
            _ => {}
        }
    }

    fn data_arrived(&mut self, now: Timestamp) {
        self.got_data = true;
        self.phase = Phase::Scanning {
            deadline: now + Self::ms(self.opts.stall_timeout_ms),
        };
    }

    fn deliver(&mut self, s: Scan) {
        self.restarts = 0;
        self.scan_count += 1;
        self.last_scan_at = Some(s.end_stamp());
        if self.scans.len() >= MAX_QUEUED_SCANS {
            self.scans.pop_front();
        }
        self.scans.push_back(s);
    }

    /// Call when the deadline of [`LidarSession::poll_timeout`] has passed (early calls are
    /// harmless).
    pub fn handle_timeout(&mut self, now: Timestamp) {
        match self.phase {
            Phase::Settling { until } if now >= until => {
                self.decoder.reset();
                self.ask_health(now, 0);
            }
            Phase::Resetting { until } if now >= until => {
                self.stop_and_settle(now);
            }
            Phase::AwaitHealth { deadline, tries } if now >= deadline => {
                if tries < self.opts.reply_retries {
                    self.ask_health(now, tries + 1);
                } else {
                    self.restart(now, "no reply to GET_HEALTH".into());
                }
            }
            Phase::AwaitInfo { deadline, tries } if now >= deadline => {
                if tries < self.opts.reply_retries {
                    self.ask_info(now, tries + 1);
                } else {
                    self.restart(now, "no reply to GET_INFO".into());
                }
            }
            Phase::AwaitSampleRate { deadline } if now >= deadline => {
                // Old firmware may not know GET_SAMPLERATE: keep the A1 defaults.
                self.ask_scan(now, 0);
            }
            Phase::AwaitDescriptor { deadline, tries } if now >= deadline => {
                if tries < self.opts.reply_retries {
                    // A scan request may have been half-heard: STOP before asking again.
                    self.send(Request::Stop);
                    self.ask_scan(now, tries + 1);
                } else {
                    self.restart(now, "no scan descriptor".into());
                }
            }
            Phase::Scanning { deadline } if now >= deadline => {
                self.events.push_back(LidarEvent::Stalled);
                let reason = if self.got_data {
                    format!("no scan data for {} ms", self.opts.stall_timeout_ms)
                } else {
                    format!(
                        "no scan data {} ms after the scan started (motor not spinning?)",
                        self.opts.first_data_timeout_ms
                    )
                };
                self.restart(now, reason);
            }
            _ => {}
        }
    }

    /// The next request bytes to write to the port.
    pub fn poll_transmit(&mut self) -> Option<Vec<u8>> {
        self.transmit.pop_front()
    }

    /// The motor wish, when it changed: `true` = spin (the driver clears DTR on an A1).
    pub fn poll_motor(&mut self) -> Option<bool> {
        self.motor.take()
    }

    /// The next complete revolution.
    pub fn poll_scan(&mut self) -> Option<Scan> {
        self.scans.pop_front()
    }

    /// The next event.
    pub fn poll_event(&mut self) -> Option<LidarEvent> {
        self.events.pop_front()
    }

    /// When [`LidarSession::handle_timeout`] must be called next (None: only input matters).
    pub fn poll_timeout(&self) -> Option<Timestamp> {
        match self.phase {
            Phase::Settling { until } | Phase::Resetting { until } => Some(until),
            Phase::AwaitHealth { deadline, .. }
            | Phase::AwaitInfo { deadline, .. }
            | Phase::AwaitSampleRate { deadline }
            | Phase::AwaitDescriptor { deadline, .. }
            | Phase::Scanning { deadline } => Some(deadline),
            Phase::Idle | Phase::Failed | Phase::Stopped => None,
        }
    }

    /// A status snapshot.
    pub fn status(&self) -> LidarStatus {
        let state = match self.phase {
            Phase::Idle => LidarState::Idle,
            Phase::Scanning { .. } => LidarState::Scanning,
            Phase::Failed => LidarState::Failed,
            Phase::Stopped => LidarState::Stopped,
            _ => LidarState::Starting,
        };
        LidarStatus {
            state,
            info: self.info,
            health: self.health,
            scans: self.scan_count,
            last_scan_at: self.last_scan_at,
            restarts_total: self.restarts_total,
            decode: self.decoder.stats(),
        }
    }

    /// Whether the decoder currently sits in a scan stream (for diagnostics).
    pub fn streaming(&self) -> bool {
        matches!(
            self.decoder.in_stream(),
            Some(answer::MEASUREMENT | answer::CAPSULED)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lidar::codec::{RequestDecoder, ScanNode};

    fn requests(s: &mut LidarSession) -> Vec<Request> {
        let mut d = RequestDecoder::new();
        while let Some(b) = s.poll_transmit() {
            d.push(&b);
        }
        let mut v = Vec::new();
        while let Some(r) = d.next() {
            v.push(r);
        }
        v
    }

    fn reply(s: &mut LidarSession, now: Timestamp, f: impl FnOnce(&mut Vec<u8>)) {
        let mut v = Vec::new();
        f(&mut v);
        s.handle_bytes(now, &v);
    }

    fn events(s: &mut LidarSession) -> Vec<LidarEvent> {
        std::iter::from_fn(|| s.poll_event()).collect()
    }

    #[test]
    fn options_parse_from_toml_and_reject_unknown_keys() {
        let o: LidarOptions =
            toml::from_str("port = \"/dev/rplidar\"\nmode = \"express\"\nstall_timeout_ms = 500\n")
                .expect("valid [lidar] section");
        assert_eq!(o.mode, ScanMode::Express);
        assert_eq!(o.stall_timeout_ms, 500);
        assert_eq!(o.baud, 115_200);
        assert!(toml::from_str::<LidarOptions>("stall_timeout = 5").is_err());
        assert_eq!(
            toml::from_str::<LidarOptions>("").ok(),
            Some(LidarOptions::default())
        );
    }

    #[test]
    fn bytes_during_settle_are_discarded() {
        let mut s = LidarSession::new(LidarOptions::default());
        s.start(Timestamp(0));
        requests(&mut s);
        // Leftover scan data and a descriptor-looking pair while settling.
        reply(&mut s, Timestamp(10), |v| {
            Descriptor::SCAN.encode(v);
            v.extend_from_slice(&[0x3d, 0x01, 0x00, 0xa0, 0x0f, 0xA5]);
        });
        let t = s.poll_timeout().unwrap();
        s.handle_timeout(t);
        assert_eq!(requests(&mut s), vec![Request::GetHealth]);
        reply(&mut s, t, |v| {
            Health {
                status: HealthStatus::Good,
                error_code: 0,
            }
            .encode(v)
        });
        assert_eq!(requests(&mut s), vec![Request::GetInfo]);
    }

    #[test]
    fn startup_sequence_and_health_error_resets_then_fails() {
        let opts = LidarOptions {
            max_health_resets: 2,
            ..Default::default()
        };
        let mut s = LidarSession::new(opts);
        let mut now = Timestamp(0);
        s.start(now);
        assert_eq!(s.poll_motor(), Some(true));
        assert_eq!(requests(&mut s), vec![Request::Stop]);
        let bad = Health {
            status: HealthStatus::Error,
            error_code: 0x8001,
        };
        let mut resets = 0;
        loop {
            now = s.poll_timeout().unwrap(); // settle over
            s.handle_timeout(now);
            assert_eq!(requests(&mut s), vec![Request::GetHealth]);
            reply(&mut s, now, |v| bad.encode(v));
            if s.status().state == LidarState::Failed {
                break;
            }
            assert_eq!(requests(&mut s), vec![Request::Reset]);
            resets += 1;
            now = s.poll_timeout().unwrap(); // reset pause over
            s.handle_timeout(now);
            assert_eq!(requests(&mut s), vec![Request::Stop]);
        }
        assert_eq!(resets, 2);
        assert_eq!(s.status().state, LidarState::Failed);
        assert_eq!(s.poll_motor(), Some(false));
        assert!(
            events(&mut s)
                .iter()
                .any(|e| matches!(e, LidarEvent::Error(m) if m.contains("health")))
        );
        assert_eq!(s.poll_timeout(), None);
    }

    #[test]
    fn reply_timeouts_retry_then_restart_and_give_up() {
        let opts = LidarOptions {
            reply_retries: 1,
            max_restarts: 2,
            ..Default::default()
        };
        let mut s = LidarSession::new(opts);
        s.start(Timestamp(0));
        let mut sent = Vec::new();
        for _ in 0..100 {
            let Some(t) = s.poll_timeout() else { break };
            s.handle_timeout(t);
            sent.extend(requests(&mut s));
        }
        let health = sent.iter().filter(|r| **r == Request::GetHealth).count();
        // 3 rounds (start + 2 restarts), each asking twice.
        assert_eq!(health, 6);
        let ev = events(&mut s);
        let restarts = ev
            .iter()
            .filter(|e| matches!(e, LidarEvent::Restarting { .. }))
            .count();
        assert_eq!(restarts, 2);
        assert!(matches!(ev.last(), Some(LidarEvent::Error(_))));
    }

    #[test]
    fn scanning_delivers_and_stall_restarts() {
        let mut s = LidarSession::new(LidarOptions::default());
        let mut now = Timestamp(0);
        s.start(now);
        now = s.poll_timeout().unwrap();
        s.handle_timeout(now);
        requests(&mut s);
        reply(&mut s, now, |v| {
            Health {
                status: HealthStatus::Warning,
                error_code: 1,
            }
            .encode(v)
        });
        assert_eq!(requests(&mut s), vec![Request::GetInfo]);
        let info = DeviceInfo {
            model: 0x18,
            firmware: (1, 29),
            hardware: 7,
            serial: [7; 16],
        };
        reply(&mut s, now, |v| info.encode(v));
        assert_eq!(requests(&mut s), vec![Request::GetSampleRate]);
        reply(&mut s, now, |v| {
            SampleRate {
                standard_us: 500,
                express_us: 250,
            }
            .encode(v)
        });
        assert_eq!(requests(&mut s), vec![Request::Scan]);
        reply(&mut s, now, |v| Descriptor::SCAN.encode(v));
        assert_eq!(s.status().state, LidarState::Scanning);
        for rev in 0..3u16 {
            for k in 0..360u16 {
                now += Duration::from_micros(500);
                reply(&mut s, now, |v| {
                    ScanNode {
                        start: k == 0,
                        quality: 20 + rev as u8,
                        angle_q6: k * 64,
                        distance_q2: 4000,
                    }
                    .encode(v)
                });
            }
        }
        let scans: Vec<_> = std::iter::from_fn(|| s.poll_scan()).collect();
        assert_eq!(scans.len(), 2);
        assert_eq!(scans[0].samples.len(), 360);
        let ev = events(&mut s);
        assert!(ev.contains(&LidarEvent::Info(info)));
        assert!(ev.contains(&LidarEvent::ScanStarted(ScanMode::Standard)));
        // Silence: a stall after 1 s.
        let t = s.poll_timeout().unwrap();
        assert_eq!(t, now + Duration::from_secs(1));
        s.handle_timeout(t);
        let ev = events(&mut s);
        assert_eq!(ev[0], LidarEvent::Stalled);
        assert!(matches!(ev[1], LidarEvent::Restarting { attempt: 1, .. }));
        assert_eq!(requests(&mut s), vec![Request::Stop]);
        assert_eq!(s.status().restarts_total, 1);
        assert_eq!(s.status().scans, 2);
    }
}
