//! A simulated Slamtec RPLiDAR A1, device side of the serial protocol, sans-IO: requests in
//! ([`RplidarDevice::handle_bytes`]), the bytes the device has put on the wire by `now` out
//! ([`RplidarDevice::poll_output`]), and the next instant anything changes
//! ([`RplidarDevice::poll_timeout`]). The SITL server puts it on a pseudo-terminal; the lockstep
//! harness connects it to a [`crate::lidar::LidarSession`] directly.
//!
//! # Model
//! - The head turns at `rotation_hz` once the motor has been on for `spinup_ms`; with the motor
//!   off no samples are taken (a scan request is still answered with its descriptor, as the real
//!   A1 does, and data starts once the head spins).
//! - Scan modes, as an A1M8 with firmware 1.29 advertises them through GET_LIDAR_CONF (see
//!   [`SCAN_MODES`]): 0 Standard (SCAN: 5-byte nodes, one sample every `standard_sample_us`,
//!   A1: 500 µs), 1 Express (capsules of 32 samples, one every `express_sample_us`, A1: 250 µs),
//!   2 Boost and 3 Sensitivity (ultra capsules of 96 samples, one every `boost_sample_us`, A1
//!   8 kHz), typical mode Sensitivity. EXPRESS_SCAN with working mode 0 (the legacy request) or
//!   1 starts Express, 2 or 3 the ultra capsules; Slamtec's SDK sends the mode id it read from
//!   GET_LIDAR_CONF. A capsule is sent once its last sample is measured (an ultra capsule once
//!   the first sample of the next one is, whose distance its last cabin predicts from).
//! - Each sample is taken at its own time `t` and angle: the head's angle at `t` plus a jitter of
//!   up to `angle_jitter_deg`. Standard nodes report the jittered angle (1/64°); express capsules
//!   report the jitter as the cabin's dθ (the nominal angle minus dθ/8 is where the sample was
//!   taken). Ultra capsules carry no per-sample angle: the host subtracts the A1's
//!   distance-dependent parallax ([`ultra_angle_offset_deg`]) from the interpolated head angle,
//!   so the device aims each sample there (and adds no jitter). The [`RangeSource`] is asked at
//!   exactly the angle the host will report.
//! - The wire: 10 bits per byte at `baud`; bytes are queued in order and released when their last
//!   bit would have left the UART, never faster. The queue holds at most [`TX_QUEUE_LIMIT`] bytes
//!   (more means the configured sample rate exceeds the baud; excess samples are dropped).
//! - Requests: STOP stops a scan; RESET stops everything, ignores input for `reset_ms` and then
//!   behaves as after power-up (the real A1 prints a text banner; we skip it, a host must ignore
//!   bytes after RESET anyway). GET_INFO, GET_HEALTH, GET_SAMPLERATE and GET_LIDAR_CONF are
//!   answered when not scanning. GET_LIDAR_CONF knows the mode count (0x70), the typical mode
//!   (0x7C) and, for an advertised mode id, its sample duration (0x71), maximum distance (0x74),
//!   answer type (0x75) and name (0x7F); any other entry or mode id gets no reply (an entry the
//!   A1 does not have, such as the desired motor speed 0x01, must not be answered with an empty
//!   payload: Slamtec's SDK reads the value without checking its length and crashes; what a
//!   real A1 sends there is not documented, and silence costs the SDK one 2 s reply timeout
//!   per scan start, when it asks for the desired motor speed). SCAN and
//!   FORCE_SCAN start a standard scan, EXPRESS_SCAN a scan in the mode its working mode names,
//!   when not already scanning; an unknown working mode gets no reply. While scanning,
//!   everything but STOP and RESET is ignored. SET_MOTOR_PWM is ignored (A1: the motor is on
//!   DTR, see [`RplidarDevice::set_motor`]).
//! - Fault injection: [`RplidarDevice::set_silent`] makes the device neither send nor listen
//!   (a hung core or an unplugged cable).

use crate::frames;
use crate::lidar::codec::{
    CABINS, Cabin, Descriptor, DeviceInfo, ExpressCapsule, Health, HealthStatus, LidarConf,
    Request, RequestDecoder, SampleRate, ScanNode, ULTRA_CABINS, ULTRA_SAMPLES, UltraCapsule,
    answer, ultra_angle_offset_deg, ultra_cabin,
};
use crate::time::Timestamp;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::VecDeque;
use std::time::Duration;

/// Most bytes the device queues for the wire before it drops samples.
pub const TX_QUEUE_LIMIT: usize = 4096;

/// What the device sees: the world and the sensor's noise model implement it elsewhere.
pub trait RangeSource {
    /// The range (metres, 0 = no return) and quality (0-63) of a sample taken at time `t` at
    /// bearing `angle_ccw_rad` (counter-clockwise radians in the sensor frame, `[0, 2π)`).
    fn measure(&mut self, t: Timestamp, angle_ccw_rad: f64) -> (f32, u8);
}

/// The simulated device's parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct DeviceOptions {
    /// GET_INFO reply (A1M8: model 0x18, firmware 1.29, hardware 7).
    pub info: DeviceInfo,
    /// GET_HEALTH reply.
    pub health: Health,
    /// Head rotation, Hz (A1: 5.5 typical, 1-10).
    pub rotation_hz: f64,
    /// Time per standard sample, µs (A1: 500).
    pub standard_sample_us: u16,
    /// Time per express sample, µs (A1: 250).
    pub express_sample_us: u16,
    /// Time per Boost or Sensitivity sample, µs (A1: 125, 8000 samples/s).
    pub boost_sample_us: u16,
    /// Baud rate (A1: 115200); 10 bits per byte on the wire.
    pub baud: u32,
    /// Time from motor on to a steady rotation, ms.
    pub spinup_ms: u64,
    /// Time the core is deaf after RESET, ms.
    pub reset_ms: u64,
    /// Largest angle jitter of a sample, degrees (0-3).
    pub angle_jitter_deg: f64,
    /// Motor on (and already spun up) at time zero: a pseudo-terminal carries no DTR, so the
    /// SITL device spins from the start unless told otherwise.
    pub motor_on: bool,
    /// Seed of the jitter and of the head's initial angle.
    pub seed: u64,
}

impl Default for DeviceOptions {
    fn default() -> Self {
        DeviceOptions {
            info: DeviceInfo {
                model: 0x18,
                firmware: (1, 29),
                hardware: 7,
                serial: *b"RELAXSIMA1M80001",
            },
            health: Health {
                status: HealthStatus::Good,
                error_code: 0,
            },
            rotation_hz: 5.5,
            standard_sample_us: 500,
            express_sample_us: 250,
            boost_sample_us: 125,
            baud: 115_200,
            spinup_ms: 800,
            reset_ms: 500,
            angle_jitter_deg: 0.2,
            motor_on: true,
            seed: 1,
        }
    }
}

/// The data format a scan mode sends.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum ScanKind {
    /// 5-byte nodes (answer type 0x81).
    Standard,
    /// Express capsules (0x82).
    Express,
    /// Ultra capsules (0x84).
    Ultra,
}

impl ScanKind {
    /// The descriptor's data type.
    pub fn answer_type(self) -> u8 {
        match self {
            ScanKind::Standard => answer::MEASUREMENT,
            ScanKind::Express => answer::CAPSULED,
            ScanKind::Ultra => answer::CAPSULED_ULTRA,
        }
    }

    fn descriptor(self) -> Descriptor {
        match self {
            ScanKind::Standard => Descriptor::SCAN,
            ScanKind::Express => Descriptor::EXPRESS,
            ScanKind::Ultra => Descriptor::ULTRA,
        }
    }
}

/// A scan mode the device advertises through GET_LIDAR_CONF; its index in [`SCAN_MODES`] is
/// the mode id.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct ScanModeInfo {
    /// Name (conf entry 0x7F).
    pub name: &'static str,
    /// Data format (its answer type is conf entry 0x75).
    pub kind: ScanKind,
    /// Maximum distance, metres (conf entry 0x74).
    pub max_distance_m: u32,
}

/// What an A1M8 with firmware 1.29 (hardware 7) reports: Standard, Express, Boost and
/// Sensitivity, 12 m each, typical mode Sensitivity (Slamtec's SDK lists these four for such
/// a unit and starts Sensitivity at 8 kHz as its typical scan; firmware 1.24 had only the
/// first three). Sample durations come from [`DeviceOptions`].
pub const SCAN_MODES: [ScanModeInfo; 4] = [
    ScanModeInfo {
        name: "Standard",
        kind: ScanKind::Standard,
        max_distance_m: 12,
    },
    ScanModeInfo {
        name: "Express",
        kind: ScanKind::Express,
        max_distance_m: 12,
    },
    ScanModeInfo {
        name: "Boost",
        kind: ScanKind::Ultra,
        max_distance_m: 12,
    },
    ScanModeInfo {
        name: "Sensitivity",
        kind: ScanKind::Ultra,
        max_distance_m: 12,
    },
];

/// The mode id GET_LIDAR_CONF reports as typical (Sensitivity).
pub const TYPICAL_SCAN_MODE: u16 = 3;

#[derive(Clone, Debug)]
struct ScanGen {
    kind: ScanKind,
    /// Time of sample 0.
    t0: Timestamp,
    /// Index of the next sample.
    next_k: u64,
    period_us: u64,
    /// Head angle of the previous sample (standard: start flag on wrap).
    last_angle: Option<f64>,
    /// Express: samples of the capsule being filled (mm, dθ q3).
    capsule: Vec<(u16, u8)>,
    /// Ultra: distances (mm) of the capsule being filled.
    ultra: Vec<u16>,
    /// Ultra: the last distance measured (mm), the first guess of the next sample's parallax.
    ultra_last_mm: u16,
    capsule_start_q6: u16,
    capsule_start_deg: f64,
    first_capsule: bool,
}

/// The simulated A1. See the module docs.
#[derive(Debug)]
pub struct RplidarDevice {
    opts: DeviceOptions,
    rng: ChaCha8Rng,
    decoder: RequestDecoder,
    /// Queued bytes with the time (ns) their last bit leaves the UART.
    tx: VecDeque<(u64, u8)>,
    wire_free_ns: u64,
    byte_ns: u64,
    /// When the head reaches full speed (None: motor off).
    spin_ready_at: Option<Timestamp>,
    /// Head angle at `spin_ready_at`, clockwise degrees.
    phase0_deg: f64,
    resetting_until: Option<Timestamp>,
    scan: Option<ScanGen>,
    silent: bool,
    dropped_samples: u64,
}

impl RplidarDevice {
    /// A device at power-up (idle; spinning if `opts.motor_on`).
    pub fn new(opts: DeviceOptions) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
        let phase0_deg = rng.random_range(0.0..360.0);
        let byte_ns = 10_000_000_000u64 / opts.baud.max(1) as u64;
        RplidarDevice {
            spin_ready_at: opts.motor_on.then_some(Timestamp::ZERO),
            opts,
            rng,
            decoder: RequestDecoder::new(),
            tx: VecDeque::new(),
            wire_free_ns: 0,
            byte_ns,
            phase0_deg,
            resetting_until: None,
            scan: None,
            silent: false,
            dropped_samples: 0,
        }
    }

    /// The options.
    pub fn options(&self) -> &DeviceOptions {
        &self.opts
    }

    /// Changes the health the device reports (fault injection).
    pub fn set_health(&mut self, health: Health) {
        self.opts.health = health;
    }

    /// Silent: no bytes out, requests ignored (a hung core); false resumes where time is.
    pub fn set_silent(&mut self, silent: bool) {
        self.silent = silent;
        if silent {
            self.tx.clear();
        }
    }

    /// Whether a scan is running.
    pub fn is_scanning(&self) -> bool {
        self.scan.is_some()
    }

    /// Samples dropped because the wire could not carry them.
    pub fn dropped_samples(&self) -> u64 {
        self.dropped_samples
    }

    /// The motor line (DTR on the A1's adapter): on spins the head up over `spinup_ms`.
    pub fn set_motor(&mut self, now: Timestamp, on: bool) {
        match (on, self.spin_ready_at) {
            (true, None) => {
                let ready = now + Duration::from_millis(self.opts.spinup_ms);
                self.spin_ready_at = Some(ready);
                self.phase0_deg = self.rng.random_range(0.0..360.0);
                if let Some(s) = self.scan.as_mut() {
                    Self::restart_gen(s, ready);
                }
            }
            (false, Some(_)) => self.spin_ready_at = None,
            _ => {}
        }
    }

    fn restart_gen(s: &mut ScanGen, t0: Timestamp) {
        s.t0 = t0;
        s.next_k = 0;
        s.last_angle = None;
        s.capsule.clear();
        s.ultra.clear();
    }

    fn enqueue(&mut self, t: Timestamp, bytes: &[u8]) {
        let mut free = self.wire_free_ns.max(t.0 * 1000);
        for &b in bytes {
            free += self.byte_ns;
            self.tx.push_back((free, b));
        }
        self.wire_free_ns = free;
    }

    /// Requests from the host, received at `now`.
    pub fn handle_bytes(&mut self, now: Timestamp, bytes: &[u8]) {
        if self.silent {
            return;
        }
        if let Some(until) = self.resetting_until {
            if now < until {
                return;
            }
            self.resetting_until = None;
        }
        self.decoder.push(bytes);
        while let Some(r) = self.decoder.next() {
            self.handle_request(now, r);
            if self.resetting_until.is_some() {
                // Everything after RESET in the same read is lost with the reboot.
                self.decoder = RequestDecoder::new();
                return;
            }
        }
    }

    fn handle_request(&mut self, now: Timestamp, r: Request) {
        let scanning = self.scan.is_some();
        let mut out = Vec::new();
        match r {
            Request::Stop => self.scan = None,
            Request::Reset => {
                self.scan = None;
                self.tx.clear();
                self.wire_free_ns = self.wire_free_ns.min(now.0 * 1000);
                self.resetting_until = Some(now + Duration::from_millis(self.opts.reset_ms));
            }
            _ if scanning => {}
            Request::GetInfo => self.opts.info.encode(&mut out),
            Request::GetHealth => self.opts.health.encode(&mut out),
            Request::GetSampleRate => SampleRate {
                standard_us: self.opts.standard_sample_us,
                express_us: self.opts.express_sample_us,
            }
            .encode(&mut out),
            Request::GetLidarConf { conf_type, payload } => {
                if let Some(c) = self.conf(conf_type, &payload) {
                    c.encode(&mut out)
                }
            }
            Request::Scan | Request::ForceScan => {
                self.start_scan(now, ScanKind::Standard, &mut out)
            }
            Request::ExpressScan { working_mode, .. } => {
                // Working mode 0 is the legacy express request; any other names a mode id.
                let kind = match working_mode {
                    0 => Some(ScanKind::Express),
                    m => SCAN_MODES.get(m as usize).map(|i| i.kind),
                };
                if let Some(kind) = kind {
                    self.start_scan(now, kind, &mut out);
                }
            }
            Request::SetMotorPwm(_) => {}
        }
        if !out.is_empty() {
            self.enqueue(now, &out);
        }
    }

    /// Time per sample of a data format, µs.
    pub fn sample_us(&self, kind: ScanKind) -> u16 {
        match kind {
            ScanKind::Standard => self.opts.standard_sample_us,
            ScanKind::Express => self.opts.express_sample_us,
            ScanKind::Ultra => self.opts.boost_sample_us,
        }
    }

    /// The GET_LIDAR_CONF reply to an entry, None for one the device does not answer.
    fn conf(&self, conf_type: u32, payload: &[u8]) -> Option<LidarConf> {
        // Per-mode entries name the mode id in the payload's first two bytes.
        let mode = if payload.len() >= 2 {
            u16::from_le_bytes([payload[0], payload[1]])
        } else {
            0
        };
        let info = SCAN_MODES.get(mode as usize);
        let data = match conf_type {
            0x70 => (SCAN_MODES.len() as u16).to_le_bytes().to_vec(),
            0x7C => TYPICAL_SCAN_MODE.to_le_bytes().to_vec(),
            // Q8 fixed point: µs per sample, metres.
            0x71 => ((self.sample_us(info?.kind) as u32) << 8)
                .to_le_bytes()
                .to_vec(),
            0x74 => (info?.max_distance_m << 8).to_le_bytes().to_vec(),
            0x75 => vec![info?.kind.answer_type()],
            0x7F => {
                let mut n = info?.name.as_bytes().to_vec();
                n.push(0);
                n
            }
            _ => return None,
        };
        Some(LidarConf { conf_type, data })
    }

    fn start_scan(&mut self, now: Timestamp, kind: ScanKind, out: &mut Vec<u8>) {
        kind.descriptor().encode(out);
        let period_us = self.sample_us(kind).max(1) as u64;
        let t0 = match self.spin_ready_at {
            Some(r) => r.max(now),
            None => now,
        };
        self.scan = Some(ScanGen {
            kind,
            t0,
            next_k: 0,
            period_us,
            last_angle: None,
            capsule: Vec::with_capacity(CABINS * 2),
            ultra: Vec::with_capacity(ULTRA_SAMPLES),
            ultra_last_mm: 0,
            capsule_start_q6: 0,
            capsule_start_deg: 0.0,
            first_capsule: true,
        });
    }

    /// Head angle at `t`, clockwise degrees in `[0, 360)`.
    fn head_angle(&self, t: Timestamp) -> Option<f64> {
        let ready = self.spin_ready_at?;
        let dt = t.secs_since(ready);
        Some((self.phase0_deg + 360.0 * self.opts.rotation_hz * dt).rem_euclid(360.0))
    }

    /// Takes the samples due by `now` and returns the bytes that have left the UART by `now`.
    pub fn poll_output(&mut self, now: Timestamp, source: &mut dyn RangeSource) -> Vec<u8> {
        if self.silent {
            // The head keeps turning; what it measures is lost.
            self.skip_samples(now);
            return Vec::new();
        }
        if self.resetting_until.is_some_and(|u| now >= u) {
            self.resetting_until = None;
        }
        self.take_samples(now, source);
        let now_ns = now.0 * 1000;
        let mut out = Vec::new();
        while let Some(&(done, b)) = self.tx.front() {
            if done > now_ns {
                break;
            }
            out.push(b);
            self.tx.pop_front();
        }
        out
    }

    fn skip_samples(&mut self, now: Timestamp) {
        if let Some(s) = self.scan.as_mut()
            && now >= s.t0
        {
            s.next_k = s.next_k.max((now.0 - s.t0.0) / s.period_us + 1);
            s.last_angle = None;
            s.capsule.clear();
            s.ultra.clear();
        }
    }

    fn take_samples(&mut self, now: Timestamp, source: &mut dyn RangeSource) {
        let Some(ready) = self.spin_ready_at else {
            return;
        };
        loop {
            let Some(s) = self.scan.as_ref() else {
                return;
            };
            let t = Timestamp(s.t0.0 + s.next_k * s.period_us);
            if t > now {
                return;
            }
            let kind = s.kind;
            if t < ready {
                // Still spinning up: the first sample comes at full speed.
                if let Some(s) = self.scan.as_mut() {
                    Self::restart_gen(s, ready);
                }
                continue;
            }
            let Some(head) = self.head_angle(t) else {
                return;
            };
            let jitter = self.opts.angle_jitter_deg.clamp(0.0, 3.0);
            match kind {
                ScanKind::Standard => self.standard_sample(t, head, jitter, source),
                ScanKind::Express => self.express_sample(t, head, jitter, source),
                ScanKind::Ultra => self.ultra_sample(t, head, source),
            }
            if let Some(s) = self.scan.as_mut() {
                s.next_k += 1;
            }
        }
    }

    fn standard_sample(&mut self, t: Timestamp, head: f64, jitter: f64, src: &mut dyn RangeSource) {
        let j = if jitter > 0.0 {
            self.rng.random_range(-jitter..=jitter)
        } else {
            0.0
        };
        let q6 = (((head + j).rem_euclid(360.0)) * 64.0).round() as u32 % (360 * 64);
        let angle_deg = q6 as f64 / 64.0;
        let (range_m, quality) = src.measure(t, frames::lidar_cw_deg_to_ccw_rad(angle_deg));
        let distance_q2 = if range_m.is_finite() && range_m > 0.0 {
            (range_m as f64 * 4000.0).round().min(65535.0) as u16
        } else {
            0
        };
        let Some(s) = self.scan.as_mut() else {
            return;
        };
        let start = s.last_angle.is_some_and(|last| head < last);
        s.last_angle = Some(head);
        let node = ScanNode {
            start,
            quality: if distance_q2 == 0 { 0 } else { quality.min(63) },
            angle_q6: q6 as u16,
            distance_q2,
        };
        let mut bytes = Vec::with_capacity(5);
        node.encode(&mut bytes);
        self.send_sample(t, &bytes);
    }

    fn express_sample(&mut self, t: Timestamp, head: f64, jitter: f64, src: &mut dyn RangeSource) {
        let Some(s) = self.scan.as_mut() else {
            return;
        };
        if s.capsule.is_empty() {
            s.capsule_start_q6 = ((head * 64.0).round() as u32 % (360 * 64)) as u16;
            s.capsule_start_deg = head;
        }
        // The host reconstructs nominal angles from the quantised start angles; sample the world
        // where that reconstruction (minus dθ) points.
        let nominal =
            s.capsule_start_q6 as f64 / 64.0 + (head - s.capsule_start_deg).rem_euclid(360.0);
        let max_q3 = (jitter * 16.0).round().clamp(0.0, 63.0) as u8;
        let dtheta = if max_q3 > 0 {
            self.rng.random_range(0..=max_q3)
        } else {
            0
        };
        let angle = (nominal - dtheta as f64 / 8.0).rem_euclid(360.0);
        let (range_m, _q) = src.measure(t, frames::lidar_cw_deg_to_ccw_rad(angle));
        let mm = if range_m.is_finite() && range_m > 0.0 {
            (range_m as f64 * 1000.0).round().min(16383.0) as u16
        } else {
            0
        };
        let Some(s) = self.scan.as_mut() else {
            return;
        };
        s.capsule.push((mm, dtheta));
        if s.capsule.len() < CABINS * 2 {
            return;
        }
        let mut cabins = [Cabin::default(); CABINS];
        for (i, c) in cabins.iter_mut().enumerate() {
            let (d0, a0) = s.capsule[2 * i];
            let (d1, a1) = s.capsule[2 * i + 1];
            c.distance_mm = [d0, d1];
            c.d_theta_q3 = [a0, a1];
        }
        let cap = ExpressCapsule {
            start: s.first_capsule,
            start_angle_q6: s.capsule_start_q6,
            cabins,
        };
        s.first_capsule = false;
        s.capsule.clear();
        let mut bytes = Vec::with_capacity(84);
        cap.encode(&mut bytes);
        self.send_sample(t, &bytes);
    }

    fn ultra_sample(&mut self, t: Timestamp, head: f64, src: &mut dyn RangeSource) {
        let Some(s) = self.scan.as_mut() else {
            return;
        };
        let head_q6 = ((head * 64.0).round() as u32 % (360 * 64)) as u16;
        if s.ultra.is_empty() {
            s.capsule_start_q6 = head_q6;
            s.capsule_start_deg = head;
        }
        // Where the host's interpolation between start angles will put this sample...
        let nominal = if s.ultra.len() == ULTRA_SAMPLES {
            head_q6 as f64 / 64.0
        } else {
            s.capsule_start_q6 as f64 / 64.0 + (head - s.capsule_start_deg).rem_euclid(360.0)
        };
        // ...less the parallax it subtracts for the distance it decodes. The distance depends
        // on the bearing: aim by the previous sample's distance, and where the parallax of what
        // was seen differs, look again there. The second look is kept only when it saw the same
        // surface: a first look that differs from it is a spurious reading or an edge, which
        // keeps its small aiming error rather than being measured away (so the ultra modes have
        // the noise the others have).
        let to_mm = |range_m: f32| {
            if range_m.is_finite() && range_m > 0.0 {
                (range_m as f64 * 1000.0).round().min(16383.0) as u16
            } else {
                0
            }
        };
        let aim = |mm: u16| {
            let deg = (nominal - ultra_angle_offset_deg(mm as u32 * 4)).rem_euclid(360.0);
            frames::lidar_cw_deg_to_ccw_rad(deg)
        };
        let guess = s.ultra_last_mm;
        let mut mm = to_mm(src.measure(t, aim(guess)).0);
        let parallax = |mm: u16| ultra_angle_offset_deg(mm as u32 * 4);
        if mm != 0 && (parallax(mm) - parallax(guess)).abs() > 0.05 {
            let again = to_mm(src.measure(t, aim(mm)).0);
            let same_surface = (again as f64 - mm as f64).abs() < 50.0 + 0.05 * mm as f64;
            if again != 0 && same_surface {
                mm = again;
            }
        }
        let Some(s) = self.scan.as_mut() else {
            return;
        };
        s.ultra_last_mm = mm;
        if s.ultra.len() < ULTRA_SAMPLES {
            s.ultra.push(mm);
            return;
        }
        // This sample opens the next capsule; its distance is the major the last cabin's
        // third sample is predicted from.
        let mut cabins = [0u32; ULTRA_CABINS];
        for (i, c) in cabins.iter_mut().enumerate() {
            let next = s.ultra.get(3 * i + 3).copied().unwrap_or(mm);
            *c = ultra_cabin(
                [s.ultra[3 * i], s.ultra[3 * i + 1], s.ultra[3 * i + 2]],
                next,
            );
        }
        let cap = UltraCapsule {
            start: s.first_capsule,
            start_angle_q6: s.capsule_start_q6,
            cabins,
        };
        s.first_capsule = false;
        s.ultra.clear();
        s.ultra.push(mm);
        s.capsule_start_q6 = head_q6;
        s.capsule_start_deg = head;
        let mut bytes = Vec::with_capacity(crate::lidar::codec::ULTRA_CAPSULE_LEN);
        cap.encode(&mut bytes);
        self.send_sample(t, &bytes);
    }

    fn send_sample(&mut self, t: Timestamp, bytes: &[u8]) {
        if self.tx.len() + bytes.len() > TX_QUEUE_LIMIT {
            self.dropped_samples += 1;
            return;
        }
        self.enqueue(t, bytes);
    }

    /// When [`RplidarDevice::poll_output`] has something new next (a byte leaves the wire, a
    /// sample is due, the reset pause ends).
    pub fn poll_timeout(&self) -> Option<Timestamp> {
        if self.silent {
            return None;
        }
        let byte = self.tx.front().map(|&(ns, _)| Timestamp(ns.div_ceil(1000)));
        let sample = match (&self.scan, self.spin_ready_at) {
            (Some(s), Some(ready)) => Some(Timestamp(s.t0.0 + s.next_k * s.period_us).max(ready)),
            _ => None,
        };
        crate::time::earliest(crate::time::earliest(byte, sample), self.resetting_until)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lidar::codec::{DecodeStats, Response, ResponseDecoder};

    struct Const(f32);
    impl RangeSource for Const {
        fn measure(&mut self, _t: Timestamp, _a: f64) -> (f32, u8) {
            (self.0, 40)
        }
    }

    fn run_until(dev: &mut RplidarDevice, from: Timestamp, to: Timestamp) -> Vec<u8> {
        let mut out = Vec::new();
        let mut t = from;
        while t <= to {
            out.extend(dev.poll_output(t, &mut Const(2.0)));
            t += Duration::from_micros(100);
        }
        out
    }

    #[test]
    fn replies_and_baud_limit() {
        let mut dev = RplidarDevice::new(DeviceOptions::default());
        dev.handle_bytes(Timestamp(0), &Request::GetInfo.to_bytes());
        // 27 bytes at 86.8 µs each need 2.34 ms.
        let mut out = dev.poll_output(Timestamp(2000), &mut Const(1.0));
        assert_eq!(out.len(), 23);
        out.extend(dev.poll_output(Timestamp(2400), &mut Const(1.0)));
        assert_eq!(out.len(), 27);
        let mut d = ResponseDecoder::new();
        d.push(&out);
        assert!(matches!(d.next(), Some(Response::Descriptor(_))));
        assert_eq!(d.next(), Some(Response::DeviceInfo(dev.options().info)));
    }

    #[test]
    fn standard_scan_rate_and_bytes_per_second() {
        let mut dev = RplidarDevice::new(DeviceOptions::default());
        dev.handle_bytes(Timestamp(0), &Request::Scan.to_bytes());
        let out = run_until(&mut dev, Timestamp(0), Timestamp(1_000_000));
        // 7 descriptor bytes + 2000 nodes/s × 5 bytes, within what 115200 baud carries.
        assert!(out.len() <= 11_520, "{} bytes", out.len());
        assert!(out.len() > 9_900, "{} bytes", out.len());
        let mut d = ResponseDecoder::new();
        d.push(&out);
        let nodes: Vec<ScanNode> = std::iter::from_fn(|| d.next())
            .filter_map(|r| match r {
                Response::ScanNode(n) => Some(n),
                _ => None,
            })
            .collect();
        let starts = nodes.iter().filter(|n| n.start).count();
        assert!((5..=6).contains(&starts), "{starts} revolutions");
        assert!(nodes.iter().all(|n| n.distance_q2 == 8000));
        assert_eq!(d.stats().bad_check_bit + d.stats().bad_start_flags, 0);
    }

    /// The replies to `req` sent at `t`, with the device polled every 100 µs for 20 ms.
    fn replies(dev: &mut RplidarDevice, t: Timestamp, req: Request) -> Vec<Response> {
        dev.handle_bytes(t, &req.to_bytes());
        let bytes = run_until(dev, t, t + Duration::from_millis(20));
        let mut d = ResponseDecoder::new();
        d.push(&bytes);
        std::iter::from_fn(|| d.next()).collect()
    }

    fn conf_data(dev: &mut RplidarDevice, conf_type: u32, mode: Option<u16>) -> Option<Vec<u8>> {
        let payload = mode.map(|m| m.to_le_bytes().to_vec()).unwrap_or_default();
        // After whatever the wire still carries.
        let t = Timestamp(dev.wire_free_ns / 1000 + 1000);
        let got = replies(dev, t, Request::GetLidarConf { conf_type, payload });
        match got.as_slice() {
            [] => None,
            [Response::Descriptor(_), Response::LidarConf(c)] => {
                assert_eq!(c.conf_type, conf_type);
                Some(c.data.clone())
            }
            other => panic!("conf {conf_type:#x}: {other:?}"),
        }
    }

    fn u32_le(b: &[u8]) -> u32 {
        u32::from_le_bytes(b[..4].try_into().expect("4 bytes"))
    }

    #[test]
    fn lidar_conf_advertises_the_a1_fw_1_29_modes() {
        let mut dev = RplidarDevice::new(DeviceOptions::default());
        let count = conf_data(&mut dev, 0x70, None).expect("mode count");
        assert_eq!(count, 4u16.to_le_bytes());
        let typical = conf_data(&mut dev, 0x7C, None).expect("typical mode");
        assert_eq!(typical, 3u16.to_le_bytes());
        let want = [
            ("Standard", 500, 0x81),
            ("Express", 250, 0x82),
            ("Boost", 125, 0x84),
            ("Sensitivity", 125, 0x84),
        ];
        for (id, (name, us, ans)) in want.into_iter().enumerate() {
            let id = Some(id as u16);
            let n = conf_data(&mut dev, 0x7F, id).expect("name");
            assert_eq!(n, format!("{name}\0").as_bytes());
            let d = conf_data(&mut dev, 0x71, id).expect("µs per sample");
            assert_eq!(u32_le(&d), us << 8, "{name}: µs q8");
            let d = conf_data(&mut dev, 0x74, id).expect("max distance");
            assert_eq!(u32_le(&d), 12 << 8, "{name}: metres q8");
            assert_eq!(
                conf_data(&mut dev, 0x75, id),
                Some(vec![ans]),
                "{name}: answer type"
            );
        }
        // A mode id it does not have, and entries the A1 does not have (desired motor speed,
        // MAC address): no reply, never an empty one.
        assert_eq!(conf_data(&mut dev, 0x7F, Some(4)), None);
        assert_eq!(conf_data(&mut dev, 0x01, None), None);
        assert_eq!(conf_data(&mut dev, 0x79, None), None);
    }

    /// Starts `req` and returns the descriptor and the decoded records of `secs` of scanning
    /// at a range given by `range_at(ccw bearing)`.
    fn scan_records(
        req: Request,
        secs: f64,
        range_at: fn(f64) -> f32,
    ) -> (Option<Descriptor>, Vec<Response>, DecodeStats) {
        struct F(fn(f64) -> f32);
        impl RangeSource for F {
            fn measure(&mut self, _t: Timestamp, a: f64) -> (f32, u8) {
                ((self.0)(a), 40)
            }
        }
        let mut dev = RplidarDevice::new(DeviceOptions::default());
        dev.handle_bytes(Timestamp(0), &req.to_bytes());
        let mut bytes = Vec::new();
        let end = (secs * 1e6) as u64;
        let mut t = 0;
        while t <= end {
            bytes.extend(dev.poll_output(Timestamp(t), &mut F(range_at)));
            t += 100;
        }
        assert_eq!(dev.dropped_samples(), 0, "the wire carries every sample");
        let mut d = ResponseDecoder::new();
        d.push(&bytes);
        let mut all: Vec<Response> = std::iter::from_fn(|| d.next()).collect();
        let desc = match all.first() {
            Some(Response::Descriptor(x)) => Some(*x),
            _ => None,
        };
        if desc.is_some() {
            all.remove(0);
        }
        (desc, all, d.stats())
    }

    fn express(working_mode: u8) -> Request {
        Request::ExpressScan {
            working_mode,
            flags: 0,
            param: 0,
        }
    }

    fn two_m(_a: f64) -> f32 {
        2.0
    }

    #[test]
    fn standard_mode_by_scan_request() {
        let (desc, recs, stats) = scan_records(Request::Scan, 1.0, two_m);
        assert_eq!(desc, Some(Descriptor::SCAN));
        let nodes: Vec<ScanNode> = recs
            .iter()
            .filter_map(|r| match r {
                Response::ScanNode(n) => Some(*n),
                _ => None,
            })
            .collect();
        assert_eq!(nodes.len(), recs.len());
        // 2000 samples/s less the descriptor's and the last node's wire time.
        assert!(
            (1990..=2000).contains(&nodes.len()),
            "{} nodes",
            nodes.len()
        );
        assert!(nodes.iter().all(|n| n.distance_q2 == 8000));
        assert_eq!(stats.bad_check_bit + stats.bad_start_flags, 0);
    }

    #[test]
    fn express_mode_by_legacy_and_by_mode_id() {
        for mode in [0u8, 1] {
            let (desc, recs, stats) = scan_records(express(mode), 1.0, two_m);
            assert_eq!(desc, Some(Descriptor::EXPRESS), "working mode {mode}");
            let caps: Vec<&ExpressCapsule> = recs
                .iter()
                .filter_map(|r| match r {
                    Response::ExpressCapsule(c) => Some(c),
                    _ => None,
                })
                .collect();
            assert_eq!(caps.len(), recs.len());
            // 4000 samples/s in capsules of 32.
            assert!((123..=125).contains(&caps.len()), "{} capsules", caps.len());
            assert!(caps[0].start && caps[1..].iter().all(|c| !c.start));
            assert!(
                caps.iter()
                    .flat_map(|c| c.cabins.iter())
                    .all(|c| c.distance_mm == [2000, 2000])
            );
            assert_eq!(stats.bad_capsule_checksum, 0);
        }
    }

    /// A smooth world: the range swings between 0.5 and 3.5 m around the sensor.
    fn swinging(a: f64) -> f32 {
        (2.0 + 1.5 * (2.0 * a).sin()) as f32
    }

    #[test]
    fn boost_and_sensitivity_send_ultra_capsules_the_sdk_decodes_in_place() {
        for mode in [2u8, 3] {
            let (desc, recs, stats) = scan_records(express(mode), 1.0, swinging);
            assert_eq!(desc, Some(Descriptor::ULTRA), "working mode {mode}");
            let caps: Vec<&UltraCapsule> = recs
                .iter()
                .filter_map(|r| match r {
                    Response::UltraCapsule(c) => Some(c),
                    _ => None,
                })
                .collect();
            assert_eq!(caps.len(), recs.len());
            assert_eq!(stats.bad_capsule_checksum, 0);
            // 8000 samples/s in capsules of 96 (the last one waits for the next's first).
            assert!((81..=83).contains(&caps.len()), "{} capsules", caps.len());
            assert!(caps[0].start && caps[1..].iter().all(|c| !c.start));
            // Decode as Slamtec's SDK does: interpolate between start angles, subtract the
            // parallax for the distance; the world at that bearing must be what was decoded.
            let mut worst = 0.0f64;
            let mut wraps = 0;
            for w in caps.windows(2) {
                let (a, b) = (w[0], w[1]);
                let start = a.start_angle_q6 as f64 / 64.0;
                let diff =
                    (b.start_angle_q6 as f64 - a.start_angle_q6 as f64).rem_euclid(23040.0) / 64.0;
                // 96 samples of 125 µs at 5.5 Hz.
                assert!((23.5..24.0).contains(&diff), "{diff}° per capsule");
                if b.start_angle_q6 < a.start_angle_q6 {
                    wraps += 1;
                }
                for (k, &mm) in a.distances_mm(b).iter().enumerate() {
                    assert!(mm > 0, "every sample of this world returns");
                    let raw = start + k as f64 * diff / ULTRA_SAMPLES as f64;
                    let deg = raw - ultra_angle_offset_deg(mm * 4);
                    let truth = swinging(frames::lidar_cw_deg_to_ccw_rad(deg)) as f64 * 1000.0;
                    worst = worst.max((truth - mm as f64).abs());
                }
            }
            // Distance steps of 4 mm at 2-4 m, angle steps of 1/64°: a few mm.
            assert!(
                worst < 8.0,
                "mode {mode}: worst {worst:.1} mm off the world"
            );
            assert!((5..=6).contains(&wraps), "{wraps} revolutions");
        }
    }

    #[test]
    fn unknown_working_mode_gets_no_reply() {
        let (desc, recs, _) = scan_records(express(4), 0.2, two_m);
        assert_eq!(desc, None);
        assert!(recs.is_empty());
    }

    #[test]
    fn motor_off_means_no_samples_and_spinup_delays_them() {
        let mut dev = RplidarDevice::new(DeviceOptions {
            motor_on: false,
            ..Default::default()
        });
        dev.handle_bytes(Timestamp(0), &Request::Scan.to_bytes());
        let out = run_until(&mut dev, Timestamp(0), Timestamp(500_000));
        assert_eq!(out.len(), 7, "only the descriptor");
        dev.set_motor(Timestamp(500_000), true);
        let out = run_until(&mut dev, Timestamp(500_000), Timestamp(1_250_000));
        assert!(out.is_empty(), "spinning up");
        let out = run_until(&mut dev, Timestamp(1_250_000), Timestamp(1_400_000));
        assert!(out.len() > 500);
    }

    #[test]
    fn reset_is_deaf_for_a_while_and_stops_the_scan() {
        let mut dev = RplidarDevice::new(DeviceOptions::default());
        dev.handle_bytes(Timestamp(0), &Request::Scan.to_bytes());
        run_until(&mut dev, Timestamp(0), Timestamp(100_000));
        dev.handle_bytes(Timestamp(100_000), &Request::Reset.to_bytes());
        assert!(!dev.is_scanning());
        dev.handle_bytes(Timestamp(200_000), &Request::GetHealth.to_bytes());
        assert!(run_until(&mut dev, Timestamp(200_000), Timestamp(700_000)).is_empty());
        dev.handle_bytes(Timestamp(700_000), &Request::GetHealth.to_bytes());
        let out = run_until(&mut dev, Timestamp(700_000), Timestamp(800_000));
        assert_eq!(out.len(), 10);
    }
}
