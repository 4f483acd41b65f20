//! The RPLiDAR serial protocol as bytes: requests (host -> device), response descriptors,
//! single replies and streamed scan data (device -> host). Pure and sans-IO: decoders take
//! whatever bytes arrived (`push`) and hand out whole messages (`next`).
//!
//! # Framing
//! ```text
//! request, no payload (cmd < 0x80):  A5 CMD
//! request with payload (cmd & 0x80): A5 CMD LEN PAYLOAD[LEN] CHK    CHK = XOR of all earlier bytes
//! response descriptor:               A5 5A  u32 LE (len & 0x3FFF_FFFF | mode << 30)  TYPE
//!                                    mode 0: one reply of `len` bytes; mode 1: records of `len`
//!                                    bytes until the next request
//! standard scan node (type 0x81, 5 bytes):
//!   b0 = quality << 2 | !S << 1 | S     b1 = (angle_q6 & 0x7F) << 1 | C(=1)
//!   b2 = angle_q6 >> 7                  b3..b4 = distance_q2 u16 LE (mm × 4, 0 = no return)
//! express capsule (type 0x82, 84 bytes):
//!   b0 = 0xA0 | chk & 0xF   b1 = 0x50 | chk >> 4   chk = XOR of b2..b83
//!   b2..b3 = start_angle_q6 (bits 0-14) | S << 15
//!   16 cabins × 5 bytes: u16 LE dist1_mm << 2 | dθ1 >> 4 & 3, u16 LE dist2_mm << 2 | dθ2 >> 4 & 3,
//!                        u8 dθ1 & 0xF | (dθ2 & 0xF) << 4     (dθ: q3 degrees, subtracted)
//! ultra capsule (type 0x84, 132 bytes; the A1's Boost and Sensitivity modes):
//!   b0..b3 as the express capsule (sync nibbles, checksum of b4..b131, start angle | S << 15)
//!   32 cabins × u32 LE: predict2 (10 bits, signed) << 22 | predict1 (10 bits, signed) << 12
//!                       | major (12 bits, variable bit scale)
//! ```
//! Angles on the wire are clockwise degrees; conversion to our frame happens in
//! [`crate::lidar::scan`] through [`crate::frames`].
//!
//! # Resynchronisation
//! Serial lines drop and corrupt bytes. Both decoders hunt byte by byte: a stream record that
//! fails its check bit, its S/!S pair or its capsule checksum costs exactly one byte, and the
//! decoder tries again at the next offset. Every such event is counted in [`DecodeStats`].
//! A standard node has only two check bits (a misaligned record passes one time in four), so
//! after a failure the node decoder accepts an alignment only when two consecutive records pass;
//! once locked, single records are accepted.

use std::collections::VecDeque;

/// First byte of every request and of every response descriptor.
pub const SYNC: u8 = 0xA5;
/// Second byte of a response descriptor.
pub const SYNC2: u8 = 0x5A;

/// Command bytes.
pub mod cmd {
    /// Stop scanning (no reply).
    pub const STOP: u8 = 0x25;
    /// Reboot the core (no reply; a text banner follows on the A1).
    pub const RESET: u8 = 0x40;
    /// Standard scan.
    pub const SCAN: u8 = 0x20;
    /// Scan without waiting for a stable rotation speed.
    pub const FORCE_SCAN: u8 = 0x21;
    /// Device info.
    pub const GET_INFO: u8 = 0x50;
    /// Health.
    pub const GET_HEALTH: u8 = 0x52;
    /// Sample durations.
    pub const GET_SAMPLERATE: u8 = 0x59;
    /// Express scan (payload: mode, flags, param).
    pub const EXPRESS_SCAN: u8 = 0x82;
    /// Configuration query (firmware 1.24 and later).
    pub const GET_LIDAR_CONF: u8 = 0x84;
    /// Motor PWM (A2/A3 only; the A1 motor is switched by DTR).
    pub const SET_MOTOR_PWM: u8 = 0xF0;
}

/// Response data types (the descriptor's last byte).
pub mod answer {
    /// Device info reply (20 bytes).
    pub const DEVINFO: u8 = 0x04;
    /// Health reply (3 bytes).
    pub const HEALTH: u8 = 0x06;
    /// Sample rate reply (4 bytes).
    pub const SAMPLE_RATE: u8 = 0x15;
    /// Configuration reply (u32 type + data).
    pub const LIDAR_CONF: u8 = 0x20;
    /// Standard scan node stream (5-byte records).
    pub const MEASUREMENT: u8 = 0x81;
    /// Express (legacy) capsule stream (84-byte records).
    pub const CAPSULED: u8 = 0x82;
    /// Ultra capsule stream (132-byte records, three samples per cabin).
    pub const CAPSULED_ULTRA: u8 = 0x84;
}

/// Length of a standard scan node.
pub const NODE_LEN: usize = 5;
/// Length of an express capsule.
pub const CAPSULE_LEN: usize = 84;
/// Cabins per express capsule (two samples each).
pub const CABINS: usize = 16;
/// Length of an ultra capsule.
pub const ULTRA_CAPSULE_LEN: usize = 132;
/// Cabins per ultra capsule (three samples each).
pub const ULTRA_CABINS: usize = 32;
/// Samples per ultra capsule.
pub const ULTRA_SAMPLES: usize = ULTRA_CABINS * 3;

/// Longest single reply we accept; anything longer is taken for a corrupted descriptor.
const MAX_SINGLE_LEN: u32 = 1024;

/// A request from the host.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Request {
    /// STOP 0x25.
    Stop,
    /// RESET 0x40.
    Reset,
    /// SCAN 0x20.
    Scan,
    /// FORCE_SCAN 0x21.
    ForceScan,
    /// GET_INFO 0x50.
    GetInfo,
    /// GET_HEALTH 0x52.
    GetHealth,
    /// GET_SAMPLERATE 0x59.
    GetSampleRate,
    /// EXPRESS_SCAN 0x82; working mode 0 is the legacy express capsule the A1 supports.
    ExpressScan {
        /// Working mode (0 = legacy express capsules).
        working_mode: u8,
        /// Working flags (0).
        flags: u16,
        /// Parameter (0).
        param: u16,
    },
    /// GET_LIDAR_CONF 0x84: u32 LE type, then `payload` (e.g. a u16 LE scan mode id).
    GetLidarConf {
        /// Configuration entry (0x70 mode count, 0x71 µs per sample, ...).
        conf_type: u32,
        /// Extra payload after the type.
        payload: Vec<u8>,
    },
    /// SET_MOTOR_PWM 0xF0 (A2/A3 only).
    SetMotorPwm(u16),
}

impl Request {
    /// The command byte.
    pub fn command(&self) -> u8 {
        match self {
            Request::Stop => cmd::STOP,
            Request::Reset => cmd::RESET,
            Request::Scan => cmd::SCAN,
            Request::ForceScan => cmd::FORCE_SCAN,
            Request::GetInfo => cmd::GET_INFO,
            Request::GetHealth => cmd::GET_HEALTH,
            Request::GetSampleRate => cmd::GET_SAMPLERATE,
            Request::ExpressScan { .. } => cmd::EXPRESS_SCAN,
            Request::GetLidarConf { .. } => cmd::GET_LIDAR_CONF,
            Request::SetMotorPwm(_) => cmd::SET_MOTOR_PWM,
        }
    }

    /// Appends the request's bytes to `out`.
    pub fn encode(&self, out: &mut Vec<u8>) {
        let payload: Vec<u8> = match self {
            Request::ExpressScan {
                working_mode,
                flags,
                param,
            } => {
                let mut p = vec![*working_mode];
                p.extend_from_slice(&flags.to_le_bytes());
                p.extend_from_slice(&param.to_le_bytes());
                p
            }
            Request::GetLidarConf { conf_type, payload } => {
                let mut p = conf_type.to_le_bytes().to_vec();
                p.extend_from_slice(payload);
                p
            }
            Request::SetMotorPwm(pwm) => pwm.to_le_bytes().to_vec(),
            _ => {
                out.extend_from_slice(&[SYNC, self.command()]);
                return;
            }
        };
        // The length byte caps the payload at 255 bytes; longer conf payloads are truncated.
        let len = payload.len().min(255);
        let start = out.len();
        out.extend_from_slice(&[SYNC, self.command(), len as u8]);
        out.extend_from_slice(&payload[..len]);
        let chk = out[start..].iter().fold(0u8, |a, b| a ^ b);
        out.push(chk);
    }

    /// The request's bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut v = Vec::new();
        self.encode(&mut v);
        v
    }

    /// A request from its command byte and payload (None: unknown command or bad payload).
    fn from_parts(command: u8, payload: &[u8]) -> Option<Request> {
        Some(match command {
            cmd::STOP => Request::Stop,
            cmd::RESET => Request::Reset,
            cmd::SCAN => Request::Scan,
            cmd::FORCE_SCAN => Request::ForceScan,
            cmd::GET_INFO => Request::GetInfo,
            cmd::GET_HEALTH => Request::GetHealth,
            cmd::GET_SAMPLERATE => Request::GetSampleRate,
            cmd::EXPRESS_SCAN if payload.len() == 5 => Request::ExpressScan {
                working_mode: payload[0],
                flags: u16::from_le_bytes([payload[1], payload[2]]),
                param: u16::from_le_bytes([payload[3], payload[4]]),
            },
            cmd::GET_LIDAR_CONF if payload.len() >= 4 => Request::GetLidarConf {
                conf_type: u32::from_le_bytes([payload[0], payload[1], payload[2], payload[3]]),
                payload: payload[4..].to_vec(),
            },
            cmd::SET_MOTOR_PWM if payload.len() == 2 => {
                Request::SetMotorPwm(u16::from_le_bytes([payload[0], payload[1]]))
            }
            _ => return None,
        })
    }
}

/// Counters of what a decoder saw and threw away.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct DecodeStats {
    /// Bytes pushed in.
    pub bytes: u64,
    /// Bytes skipped while hunting for a sync byte or descriptor.
    pub junk_bytes: u64,
    /// Standard nodes rejected for a check bit C = 0.
    pub bad_check_bit: u64,
    /// Standard nodes rejected because S and !S were equal.
    pub bad_start_flags: u64,
    /// Express capsules rejected for a bad sync nibble or checksum.
    pub bad_capsule_checksum: u64,
    /// Requests rejected for a bad checksum, unknown command or bad payload length.
    pub bad_requests: u64,
    /// Descriptors rejected as implausible (too long a single reply).
    pub bad_descriptors: u64,
    /// Messages decoded.
    pub messages: u64,
}

/// Device side: turns the bytes a host wrote into [`Request`]s.
#[derive(Debug, Default)]
pub struct RequestDecoder {
    buf: VecDeque<u8>,
    out: VecDeque<Request>,
    stats: DecodeStats,
}

impl RequestDecoder {
    /// An empty decoder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Feeds bytes from the wire.
    pub fn push(&mut self, bytes: &[u8]) {
        self.stats.bytes += bytes.len() as u64;
        self.buf.extend(bytes);
        self.parse();
    }

    /// The next whole request, if any.
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> Option<Request> {
        self.out.pop_front()
    }

    /// What the decoder saw.
    pub fn stats(&self) -> DecodeStats {
        self.stats
    }

    fn parse(&mut self) {
        loop {
            while self.buf.front().is_some_and(|&b| b != SYNC) {
                self.buf.pop_front();
                self.stats.junk_bytes += 1;
            }
            if self.buf.len() < 2 {
                return;
            }
            let command = self.buf[1];
            if command & 0x80 == 0 {
                match Request::from_parts(command, &[]) {
                    Some(r) => {
                        self.buf.drain(..2);
                        self.stats.messages += 1;
                        self.out.push_back(r);
                    }
                    None => {
                        self.buf.pop_front();
                        self.stats.bad_requests += 1;
                    }
                }
                continue;
            }
            // Payload lengths the protocol allows; anything else is junk, rejected before we
            // wait for a payload that never comes.
            let lens = match command {
                cmd::EXPRESS_SCAN => Some(5..=5),
                cmd::GET_LIDAR_CONF => Some(4..=64),
                cmd::SET_MOTOR_PWM => Some(2..=2),
                _ => None,
            };
            let Some(lens) = lens else {
                self.buf.pop_front();
                self.stats.bad_requests += 1;
                continue;
            };
            if self.buf.len() < 3 {
                return;
            }
            let len = self.buf[2] as usize;
            if !lens.contains(&len) {
                self.buf.pop_front();
                self.stats.bad_requests += 1;
                continue;
            }
            if self.buf.len() < 4 + len {
                return;
            }
            let frame: Vec<u8> = self.buf.range(..4 + len).copied().collect();
            let chk = frame[..3 + len].iter().fold(0u8, |a, b| a ^ b);
            let req = if chk == frame[3 + len] {
                Request::from_parts(command, &frame[3..3 + len])
            } else {
                None
            };
            match req {
                Some(r) => {
                    self.buf.drain(..4 + len);
                    self.stats.messages += 1;
                    self.out.push_back(r);
                }
                None => {
                    self.buf.pop_front();
                    self.stats.bad_requests += 1;
                }
            }
        }
    }
}

/// Whether a descriptor announces one reply or an endless stream of records.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum SendMode {
    /// One reply of `len` bytes.
    Single,
    /// Records of `len` bytes until the next request.
    Stream,
}

/// A response descriptor (`A5 5A len|mode type`).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Descriptor {
    /// Reply or record length in bytes (30 bits).
    pub len: u32,
    /// Single reply or stream.
    pub mode: SendMode,
    /// Data type (see [`answer`]).
    pub data_type: u8,
}

impl Descriptor {
    /// The descriptor before standard scan nodes (`A5 5A 05 00 00 40 81`).
    pub const SCAN: Descriptor = Descriptor {
        len: NODE_LEN as u32,
        mode: SendMode::Stream,
        data_type: answer::MEASUREMENT,
    };
    /// The descriptor before express capsules (`A5 5A 54 00 00 40 82`).
    pub const EXPRESS: Descriptor = Descriptor {
        len: CAPSULE_LEN as u32,
        mode: SendMode::Stream,
        data_type: answer::CAPSULED,
    };

    /// The descriptor before ultra capsules (`A5 5A 84 00 00 40 84`).
    pub const ULTRA: Descriptor = Descriptor {
        len: ULTRA_CAPSULE_LEN as u32,
        mode: SendMode::Stream,
        data_type: answer::CAPSULED_ULTRA,
    };

    /// Appends the 7 descriptor bytes.
    pub fn encode(&self, out: &mut Vec<u8>) {
        let mode = match self.mode {
            SendMode::Single => 0u32,
            SendMode::Stream => 1u32,
        };
        let word = (self.len & 0x3FFF_FFFF) | (mode << 30);
        out.extend_from_slice(&[SYNC, SYNC2]);
        out.extend_from_slice(&word.to_le_bytes());
        out.push(self.data_type);
    }

    fn single(len: usize, data_type: u8) -> Descriptor {
        Descriptor {
            len: len as u32,
            mode: SendMode::Single,
            data_type,
        }
    }
}

/// GET_INFO reply.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct DeviceInfo {
    /// Model byte (`model >> 4 == 1` is an A1; 0x18 is an A1M8).
    pub model: u8,
    /// Firmware (major, minor).
    pub firmware: (u8, u8),
    /// Hardware revision.
    pub hardware: u8,
    /// Serial number (16 bytes).
    pub serial: [u8; 16],
}

impl DeviceInfo {
    /// Whether the model byte says A1.
    pub fn is_a1(&self) -> bool {
        self.model >> 4 == 1
    }

    /// The serial number as the SDK prints it (32 upper-case hex digits).
    pub fn serial_hex(&self) -> String {
        self.serial.iter().map(|b| format!("{b:02X}")).collect()
    }

    /// Appends descriptor and reply (device side).
    pub fn encode(&self, out: &mut Vec<u8>) {
        Descriptor::single(20, answer::DEVINFO).encode(out);
        out.extend_from_slice(&[self.model, self.firmware.1, self.firmware.0, self.hardware]);
        out.extend_from_slice(&self.serial);
    }

    fn decode(p: &[u8]) -> Option<DeviceInfo> {
        if p.len() < 20 {
            return None;
        }
        let mut serial = [0u8; 16];
        serial.copy_from_slice(&p[4..20]);
        Some(DeviceInfo {
            model: p[0],
            firmware: (p[2], p[1]),
            hardware: p[3],
            serial,
        })
    }
}

/// Health status byte.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum HealthStatus {
    /// 0.
    Good,
    /// 1: working, but a problem may come.
    Warning,
    /// 2 (and any unknown value): the core needs a RESET.
    Error,
}

/// GET_HEALTH reply.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Health {
    /// Status.
    pub status: HealthStatus,
    /// Device-specific error code.
    pub error_code: u16,
}

impl Health {
    /// Appends descriptor and reply (device side).
    pub fn encode(&self, out: &mut Vec<u8>) {
        Descriptor::single(3, answer::HEALTH).encode(out);
        let s = match self.status {
            HealthStatus::Good => 0,
            HealthStatus::Warning => 1,
            HealthStatus::Error => 2,
        };
        out.push(s);
        out.extend_from_slice(&self.error_code.to_le_bytes());
    }

    fn decode(p: &[u8]) -> Option<Health> {
        if p.len() < 3 {
            return None;
        }
        let status = match p[0] {
            0 => HealthStatus::Good,
            1 => HealthStatus::Warning,
            _ => HealthStatus::Error,
        };
        Some(Health {
            status,
            error_code: u16::from_le_bytes([p[1], p[2]]),
        })
    }
}

/// GET_SAMPLERATE reply: time per sample.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct SampleRate {
    /// Standard scan, µs per sample.
    pub standard_us: u16,
    /// Express scan, µs per sample.
    pub express_us: u16,
}

impl SampleRate {
    /// Appends descriptor and reply (device side).
    pub fn encode(&self, out: &mut Vec<u8>) {
        Descriptor::single(4, answer::SAMPLE_RATE).encode(out);
        out.extend_from_slice(&self.standard_us.to_le_bytes());
        out.extend_from_slice(&self.express_us.to_le_bytes());
    }

    fn decode(p: &[u8]) -> Option<SampleRate> {
        if p.len() < 4 {
            return None;
        }
        Some(SampleRate {
            standard_us: u16::from_le_bytes([p[0], p[1]]),
            express_us: u16::from_le_bytes([p[2], p[3]]),
        })
    }
}

/// GET_LIDAR_CONF reply: the type echoed, then its data (layout per type, see protocols.md).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LidarConf {
    /// Configuration entry.
    pub conf_type: u32,
    /// Raw data after the type.
    pub data: Vec<u8>,
}

impl LidarConf {
    /// Appends descriptor and reply (device side).
    pub fn encode(&self, out: &mut Vec<u8>) {
        Descriptor::single(4 + self.data.len(), answer::LIDAR_CONF).encode(out);
        out.extend_from_slice(&self.conf_type.to_le_bytes());
        out.extend_from_slice(&self.data);
    }

    fn decode(p: &[u8]) -> Option<LidarConf> {
        if p.len() < 4 {
            return None;
        }
        Some(LidarConf {
            conf_type: u32::from_le_bytes([p[0], p[1], p[2], p[3]]),
            data: p[4..].to_vec(),
        })
    }
}

/// One standard scan sample.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct ScanNode {
    /// First node of a new revolution.
    pub start: bool,
    /// Quality, 0-63.
    pub quality: u8,
    /// Clockwise angle in 1/64 degree (15 bits).
    pub angle_q6: u16,
    /// Distance in 1/4 mm; 0 = no return.
    pub distance_q2: u16,
}

impl ScanNode {
    /// Appends the 5 node bytes (quality clamps to 63, angle to 15 bits).
    pub fn encode(&self, out: &mut Vec<u8>) {
        let s = self.start as u8;
        let a = self.angle_q6 & 0x7FFF;
        out.push((self.quality.min(63) << 2) | ((s ^ 1) << 1) | s);
        out.push((((a & 0x7F) as u8) << 1) | 1);
        out.push((a >> 7) as u8);
        out.extend_from_slice(&self.distance_q2.to_le_bytes());
    }

    /// The clockwise angle in degrees.
    pub fn angle_deg(&self) -> f64 {
        self.angle_q6 as f64 / 64.0
    }

    /// The distance in metres (0 = no return).
    pub fn distance_m(&self) -> f64 {
        self.distance_q2 as f64 / 4000.0
    }

    fn decode(b: &[u8], stats: &mut DecodeStats) -> Option<ScanNode> {
        let s = b[0] & 1;
        let ns = (b[0] >> 1) & 1;
        if s == ns {
            stats.bad_start_flags += 1;
            return None;
        }
        if b[1] & 1 != 1 {
            stats.bad_check_bit += 1;
            return None;
        }
        Some(ScanNode {
            start: s == 1,
            quality: b[0] >> 2,
            angle_q6: ((b[1] >> 1) as u16) | ((b[2] as u16) << 7),
            distance_q2: u16::from_le_bytes([b[3], b[4]]),
        })
    }
}

/// One express cabin: two samples.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct Cabin {
    /// Distances in mm (14 bits; 0 = no return).
    pub distance_mm: [u16; 2],
    /// Angle corrections in 1/8 degree (6 bits, unsigned as in Slamtec's SDK), subtracted from
    /// the interpolated angle.
    pub d_theta_q3: [u8; 2],
}

/// One express capsule: 32 samples whose angles are known only once the next capsule arrives.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct ExpressCapsule {
    /// First capsule after the scan started.
    pub start: bool,
    /// Clockwise angle of the first sample in 1/64 degree (15 bits).
    pub start_angle_q6: u16,
    /// The cabins.
    pub cabins: [Cabin; CABINS],
}

impl ExpressCapsule {
    /// Appends the 84 capsule bytes (distances clamp to 14 bits, dθ to 6 bits).
    pub fn encode(&self, out: &mut Vec<u8>) {
        let mut body = Vec::with_capacity(CAPSULE_LEN - 2);
        let a = (self.start_angle_q6 & 0x7FFF) | ((self.start as u16) << 15);
        body.extend_from_slice(&a.to_le_bytes());
        for c in &self.cabins {
            let d0 = c.d_theta_q3[0].min(63);
            let d1 = c.d_theta_q3[1].min(63);
            let w0 = (c.distance_mm[0].min(0x3FFF) << 2) | ((d0 >> 4) & 3) as u16;
            let w1 = (c.distance_mm[1].min(0x3FFF) << 2) | ((d1 >> 4) & 3) as u16;
            body.extend_from_slice(&w0.to_le_bytes());
            body.extend_from_slice(&w1.to_le_bytes());
            body.push((d0 & 0xF) | ((d1 & 0xF) << 4));
        }
        let chk = body.iter().fold(0u8, |a, b| a ^ b);
        out.push(0xA0 | (chk & 0xF));
        out.push(0x50 | (chk >> 4));
        out.extend_from_slice(&body);
    }

    /// The start angle in clockwise degrees.
    pub fn start_angle_deg(&self) -> f64 {
        self.start_angle_q6 as f64 / 64.0
    }

    fn decode(b: &[u8], stats: &mut DecodeStats) -> Option<ExpressCapsule> {
        let chk = b[2..CAPSULE_LEN].iter().fold(0u8, |a, b| a ^ b);
        if b[0] >> 4 != 0xA || b[1] >> 4 != 0x5 || (b[0] & 0xF) | ((b[1] & 0xF) << 4) != chk {
            stats.bad_capsule_checksum += 1;
            return None;
        }
        let a = u16::from_le_bytes([b[2], b[3]]);
        let mut cabins = [Cabin::default(); CABINS];
        for (i, c) in cabins.iter_mut().enumerate() {
            let o = 4 + i * 5;
            let w0 = u16::from_le_bytes([b[o], b[o + 1]]);
            let w1 = u16::from_le_bytes([b[o + 2], b[o + 3]]);
            let off = b[o + 4];
            c.distance_mm = [w0 >> 2, w1 >> 2];
            c.d_theta_q3 = [
                (off & 0xF) | (((w0 & 3) as u8) << 4),
                (off >> 4) | (((w1 & 3) as u8) << 4),
            ];
        }
        Some(ExpressCapsule {
            start: a & 0x8000 != 0,
            start_angle_q6: a & 0x7FFF,
            cabins,
        })
    }
}

/// The variable bit scale of an ultra cabin's 12-bit major distance, as Slamtec's SDK decodes it
/// (`_varbitscale_decode`): `(first scaled value, first distance in mm, scale level)` of each
/// band, widest first. A scaled value `s` in a band stands for `mm + ((s - first) << level)`.
const VARBITSCALE: [(u32, u32, u32); 5] = [
    (3328, 1 << 14, 4),
    (1792, 1 << 12, 3),
    (1280, 1 << 11, 2),
    (512, 1 << 9, 1),
    (0, 0, 0),
];

/// A major distance (12-bit scaled value) in mm and its scale level.
pub fn varbitscale_decode(scaled: u32) -> (u32, u32) {
    for (first, mm, level) in VARBITSCALE {
        if scaled >= first {
            return (mm + ((scaled - first) << level), level);
        }
    }
    (0, 0)
}

/// The 12-bit scaled value nearest to `mm` (distances beyond the top band clamp to 4095).
pub fn varbitscale_encode(mm: u32) -> u32 {
    for (first, base, level) in VARBITSCALE {
        if mm >= base {
            // Rounding up past a band's top lands on the next band's first value, which
            // stands for exactly that distance: the bands are contiguous.
            let half = (1u32 << level) >> 1;
            return (first + ((mm - base + half) >> level)).min(0xFFF);
        }
    }
    0
}

/// The two values a 10-bit predict field reserves for "no return" (`0x1FF` and `-512`).
const PREDICT_NONE: i32 = 0x1FF;

/// One ultra cabin from its three distances (mm, 0 = no return) and the next cabin's first
/// distance (its major), which the second and third predictions are relative to, exactly as
/// the SDK decodes them ([`UltraCapsule::distances_mm`]). A prediction that does not fit its
/// 10 bits (a jump of more than about 511 mm × 2^level from its base) is sent as no return.
pub fn ultra_cabin(mm: [u16; 3], next_major_mm: u16) -> u32 {
    let major = varbitscale_encode(mm[0] as u32);
    let next = varbitscale_encode(next_major_mm as u32);
    let (major_mm, major_lvl) = varbitscale_decode(major);
    let (next_mm, next_lvl) = varbitscale_decode(next);
    // The SDK takes the next major as the first prediction's base when this one is empty.
    let (base1, lvl1) = if major_mm == 0 && next_mm != 0 {
        (next_mm, next_lvl)
    } else {
        (major_mm, major_lvl)
    };
    let predict = |d: u16, base: u32, lvl: u32| -> i32 {
        if d == 0 {
            return PREDICT_NONE;
        }
        let step = (1u32 << lvl) as f64;
        let p = ((d as f64 - base as f64) / step).round() as i64;
        // 511 and -512 mean no return; a prediction that decodes to 0 would read as one too.
        if !(-511..=510).contains(&p) || base as i64 + (p << lvl) <= 0 {
            return PREDICT_NONE;
        }
        p as i32
    };
    let p1 = predict(mm[1], base1, lvl1);
    let p2 = predict(mm[2], next_mm, next_lvl);
    ((p2 as u32 & 0x3FF) << 22) | ((p1 as u32 & 0x3FF) << 12) | (major & 0xFFF)
}

/// How far (degrees) Slamtec's SDK turns an ultra-capsule sample back from the angle it
/// interpolates between capsule start angles, given the sample's distance in mm × 4
/// (`_onScanNodeUltraCapsuleData`): the triangulation parallax of the A1's laser and camera,
/// which the firmware leaves to the host in this format (express capsules carry a dθ instead).
/// Integer steps as in the SDK, so a device can aim where the host will put the sample.
pub fn ultra_angle_offset_deg(dist_q2: u32) -> f64 {
    use std::f64::consts::PI;
    let offset_q16: i64 = if dist_q2 >= 50 * 4 {
        let k2 = 98_361 / dist_q2 as i64;
        (8.0 * PI * 65536.0 / 180.0) as i64 - (k2 << 6) - (k2 * k2 * k2) / 98_304
    } else {
        (7.5 * PI * 65536.0 / 180.0) as i64
    };
    // The SDK converts back to degrees with a shorter π than the one it converted with; the
    // same constant keeps the integer result the same.
    #[allow(clippy::approx_constant)]
    const SDK_PI_SHORT: f64 = 3.141_592_65;
    let deg_q16 = (offset_q16 as f64 * 180.0 / SDK_PI_SHORT) as i64;
    deg_q16 as f64 / 65536.0
}

/// One ultra capsule: 96 samples whose angles are known once the next capsule arrives.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct UltraCapsule {
    /// First capsule after the scan started.
    pub start: bool,
    /// Clockwise angle of the first sample in 1/64 degree (15 bits).
    pub start_angle_q6: u16,
    /// The cabins as sent (see [`ultra_cabin`]).
    pub cabins: [u32; ULTRA_CABINS],
}

impl UltraCapsule {
    /// Appends the 132 capsule bytes.
    pub fn encode(&self, out: &mut Vec<u8>) {
        let mut body = Vec::with_capacity(ULTRA_CAPSULE_LEN - 2);
        let a = (self.start_angle_q6 & 0x7FFF) | ((self.start as u16) << 15);
        body.extend_from_slice(&a.to_le_bytes());
        for c in &self.cabins {
            body.extend_from_slice(&c.to_le_bytes());
        }
        let chk = body.iter().fold(0u8, |a, b| a ^ b);
        out.push(0xA0 | (chk & 0xF));
        out.push(0x50 | (chk >> 4));
        out.extend_from_slice(&body);
    }

    fn decode(b: &[u8], stats: &mut DecodeStats) -> Option<UltraCapsule> {
        let chk = b[2..ULTRA_CAPSULE_LEN].iter().fold(0u8, |a, b| a ^ b);
        if b[0] >> 4 != 0xA || b[1] >> 4 != 0x5 || (b[0] & 0xF) | ((b[1] & 0xF) << 4) != chk {
            stats.bad_capsule_checksum += 1;
            return None;
        }
        let a = u16::from_le_bytes([b[2], b[3]]);
        let mut cabins = [0u32; ULTRA_CABINS];
        for (i, c) in cabins.iter_mut().enumerate() {
            let o = 4 + i * 4;
            *c = u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
        }
        Some(UltraCapsule {
            start: a & 0x8000 != 0,
            start_angle_q6: a & 0x7FFF,
            cabins,
        })
    }

    /// The 96 distances (mm, 0 = no return) as Slamtec's SDK decodes them; the last cabin's
    /// third sample is relative to the first cabin of `next`.
    pub fn distances_mm(&self, next: &UltraCapsule) -> [u32; ULTRA_SAMPLES] {
        let mut out = [0u32; ULTRA_SAMPLES];
        for pos in 0..ULTRA_CABINS {
            let c = self.cabins[pos];
            let next_major = if pos + 1 < ULTRA_CABINS {
                self.cabins[pos + 1] & 0xFFF
            } else {
                next.cabins[0] & 0xFFF
            };
            let (major, mut lvl1) = varbitscale_decode(c & 0xFFF);
            let (major2, lvl2) = varbitscale_decode(next_major);
            let mut base1 = major;
            if major == 0 && major2 != 0 {
                base1 = major2;
                lvl1 = lvl2;
            }
            // Sign-extend the two 10-bit fields.
            let p1 = ((c << 10) as i32) >> 22;
            let p2 = (c as i32) >> 22;
            let predicted = |p: i32, base: u32, lvl: u32| -> u32 {
                if p == PREDICT_NONE || p == -512 {
                    0
                } else {
                    (base as i64 + ((p as i64) << lvl)).max(0) as u32
                }
            };
            out[pos * 3] = major;
            out[pos * 3 + 1] = predicted(p1, base1, lvl1);
            out[pos * 3 + 2] = predicted(p2, major2, lvl2);
        }
        out
    }
}

/// Something the device sent.
#[derive(Clone, Debug, PartialEq)]
pub enum Response {
    /// A descriptor (the session uses it to know a scan has started).
    Descriptor(Descriptor),
    /// GET_INFO reply.
    DeviceInfo(DeviceInfo),
    /// GET_HEALTH reply.
    Health(Health),
    /// GET_SAMPLERATE reply.
    SampleRate(SampleRate),
    /// GET_LIDAR_CONF reply.
    LidarConf(LidarConf),
    /// A standard scan node.
    ScanNode(ScanNode),
    /// An express capsule.
    ExpressCapsule(ExpressCapsule),
    /// An ultra capsule.
    UltraCapsule(UltraCapsule),
    /// A reply or record of a type we do not decode (kept raw).
    Unknown {
        /// Descriptor data type.
        data_type: u8,
        /// Raw bytes.
        payload: Vec<u8>,
    },
}

#[derive(Copy, Clone, Debug, PartialEq, Eq)]
enum RxState {
    /// Hunting for `A5 5A`.
    Descriptor,
    /// Reading one reply or a stream of records described by the descriptor.
    Body(Descriptor),
}

/// Host side: turns device bytes into [`Response`]s.
///
/// After a single reply the decoder hunts for the next descriptor; after a stream descriptor it
/// stays in the stream until [`ResponseDecoder::reset`] (call it when sending a new request).
#[derive(Debug)]
pub struct ResponseDecoder {
    buf: VecDeque<u8>,
    state: RxState,
    /// Decoded responses with the number of bytes that were buffered behind each.
    out: VecDeque<(Response, usize)>,
    stats: DecodeStats,
    /// A standard node stream is aligned: the last record passed its checks.
    node_locked: bool,
}

impl Default for ResponseDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl ResponseDecoder {
    /// A decoder waiting for a descriptor.
    pub fn new() -> Self {
        ResponseDecoder {
            buf: VecDeque::new(),
            state: RxState::Descriptor,
            out: VecDeque::new(),
            stats: DecodeStats::default(),
            node_locked: false,
        }
    }

    /// Drops buffered bytes and waits for a descriptor again (statistics are kept).
    pub fn reset(&mut self) {
        self.stats.junk_bytes += self.buf.len() as u64;
        self.buf.clear();
        self.out.clear();
        self.state = RxState::Descriptor;
        self.node_locked = false;
    }

    /// Feeds bytes from the wire.
    pub fn push(&mut self, bytes: &[u8]) {
        self.stats.bytes += bytes.len() as u64;
        self.buf.extend(bytes);
        self.parse();
    }

    /// The next decoded response, if any.
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> Option<Response> {
        self.out.pop_front().map(|(r, _)| r)
    }

    /// The next decoded response and how many bytes arrived after its last byte (all of them in
    /// the latest [`ResponseDecoder::push`] if the response ended there): at a known baud rate
    /// that dates the response more finely than the read that delivered it.
    pub fn next_with_lag(&mut self) -> Option<(Response, usize)> {
        self.out.pop_front()
    }

    /// What the decoder saw and dropped.
    pub fn stats(&self) -> DecodeStats {
        self.stats
    }

    /// Whether the decoder is inside a stream of the given data type.
    pub fn in_stream(&self) -> Option<u8> {
        match self.state {
            RxState::Body(d) if d.mode == SendMode::Stream => Some(d.data_type),
            _ => None,
        }
    }

    fn emit(&mut self, r: Response) {
        self.stats.messages += 1;
        self.out.push_back((r, self.buf.len()));
    }

    fn parse(&mut self) {
        loop {
            match self.state {
                RxState::Descriptor => {
                    while self.buf.len() >= 2 && !(self.buf[0] == SYNC && self.buf[1] == SYNC2) {
                        self.buf.pop_front();
                        self.stats.junk_bytes += 1;
                    }
                    if self.buf.len() < 7 {
                        return;
                    }
                    let word =
                        u32::from_le_bytes([self.buf[2], self.buf[3], self.buf[4], self.buf[5]]);
                    let len = word & 0x3FFF_FFFF;
                    let mode = match word >> 30 {
                        0 => Some(SendMode::Single),
                        1 => Some(SendMode::Stream),
                        _ => None,
                    };
                    let d = match mode {
                        Some(mode)
                            if len > 0
                                && (len <= MAX_SINGLE_LEN)
                                && (mode == SendMode::Single || len <= CAPSULE_LEN as u32 * 2) =>
                        {
                            Descriptor {
                                len,
                                mode,
                                data_type: self.buf[6],
                            }
                        }
                        _ => {
                            self.stats.bad_descriptors += 1;
                            self.buf.pop_front();
                            continue;
                        }
                    };
                    self.buf.drain(..7);
                    self.state = RxState::Body(d);
                    self.emit(Response::Descriptor(d));
                }
                RxState::Body(d) => {
                    let len = d.len as usize;
                    if self.buf.len() < len {
                        return;
                    }
                    match d.mode {
                        SendMode::Single => {
                            let p: Vec<u8> = self.buf.drain(..len).collect();
                            self.state = RxState::Descriptor;
                            let r = match d.data_type {
                                answer::DEVINFO => DeviceInfo::decode(&p).map(Response::DeviceInfo),
                                answer::HEALTH => Health::decode(&p).map(Response::Health),
                                answer::SAMPLE_RATE => {
                                    SampleRate::decode(&p).map(Response::SampleRate)
                                }
                                answer::LIDAR_CONF => {
                                    LidarConf::decode(&p).map(Response::LidarConf)
                                }
                                _ => None,
                            };
                            self.emit(r.unwrap_or(Response::Unknown {
                                data_type: d.data_type,
                                payload: p,
                            }));
                        }
                        SendMode::Stream => {
                            let rec: Vec<u8> = self.buf.range(..len).copied().collect();
                            let r = match (d.data_type, len) {
                                (answer::MEASUREMENT, NODE_LEN) => {
                                    match ScanNode::decode(&rec, &mut self.stats) {
                                        Some(n) if self.node_locked => Some(Response::ScanNode(n)),
                                        Some(n) => {
                                            // Not locked (start or after a bad record): two
                                            // check bits are weak, so the following record
                                            // must pass too before we trust this alignment.
                                            if self.buf.len() < 2 * NODE_LEN {
                                                return;
                                            }
                                            let next: Vec<u8> = self
                                                .buf
                                                .range(NODE_LEN..2 * NODE_LEN)
                                                .copied()
                                                .collect();
                                            let mut scratch = DecodeStats::default();
                                            if ScanNode::decode(&next, &mut scratch).is_some() {
                                                self.node_locked = true;
                                                Some(Response::ScanNode(n))
                                            } else {
                                                self.stats.junk_bytes += 1;
                                                None
                                            }
                                        }
                                        None => {
                                            self.node_locked = false;
                                            None
                                        }
                                    }
                                }
                                (answer::CAPSULED, CAPSULE_LEN) => {
                                    ExpressCapsule::decode(&rec, &mut self.stats)
                                        .map(Response::ExpressCapsule)
                                }
                                (answer::CAPSULED_ULTRA, ULTRA_CAPSULE_LEN) => {
                                    UltraCapsule::decode(&rec, &mut self.stats)
                                        .map(Response::UltraCapsule)
                                }
                                _ => Some(Response::Unknown {
                                    data_type: d.data_type,
                                    payload: rec,
                                }),
                            };
                            match r {
                                Some(r) => {
                                    self.buf.drain(..len);
                                    self.emit(r);
                                }
                                None => {
                                    // Byte-wise resync: try the record at the next offset.
                                    self.buf.pop_front();
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node_bytes(n: ScanNode) -> Vec<u8> {
        let mut v = Vec::new();
        n.encode(&mut v);
        v
    }

    #[test]
    fn golden_nodes_from_protocols_md() {
        let n0 = ScanNode {
            start: true,
            quality: 15,
            angle_q6: 0,
            distance_q2: 4000,
        };
        assert_eq!(node_bytes(n0), [0x3d, 0x01, 0x00, 0xa0, 0x0f]);
        let n1 = ScanNode {
            start: false,
            quality: 15,
            angle_q6: 64,
            distance_q2: 4020,
        };
        assert_eq!(node_bytes(n1), [0x3e, 0x81, 0x00, 0xb4, 0x0f]);

        let mut d = ResponseDecoder::new();
        d.push(&[0xA5, 0x5A, 0x05, 0x00, 0x00, 0x40, 0x81]);
        d.push(&[0x3d, 0x01, 0x00, 0xa0, 0x0f, 0x3e, 0x81, 0x00, 0xb4, 0x0f]);
        assert_eq!(d.next(), Some(Response::Descriptor(Descriptor::SCAN)));
        assert_eq!(d.next(), Some(Response::ScanNode(n0)));
        let got = d.next();
        assert_eq!(got, Some(Response::ScanNode(n1)));
        if let Some(Response::ScanNode(n)) = got {
            assert_eq!(n.angle_deg(), 1.0);
            assert!((n.distance_m() - 1.005).abs() < 1e-12);
        }
        assert_eq!(d.next(), None);
    }

    #[test]
    fn golden_descriptors_and_requests() {
        let mut v = Vec::new();
        Descriptor::SCAN.encode(&mut v);
        assert_eq!(v, [0xA5, 0x5A, 0x05, 0x00, 0x00, 0x40, 0x81]);
        v.clear();
        Descriptor::EXPRESS.encode(&mut v);
        assert_eq!(v, [0xA5, 0x5A, 0x54, 0x00, 0x00, 0x40, 0x82]);
        v.clear();
        Health {
            status: HealthStatus::Good,
            error_code: 0,
        }
        .encode(&mut v);
        assert_eq!(v, [0xA5, 0x5A, 0x03, 0, 0, 0, 0x06, 0, 0, 0]);
        assert_eq!(Request::Stop.to_bytes(), [0xA5, 0x25]);
        assert_eq!(Request::GetHealth.to_bytes(), [0xA5, 0x52]);
        // Express legacy: A5 82 05 00 00 00 00 00 CHK, CHK = A5 ^ 82 ^ 05 = 22.
        let e = Request::ExpressScan {
            working_mode: 0,
            flags: 0,
            param: 0,
        };
        assert_eq!(e.to_bytes(), [0xA5, 0x82, 0x05, 0, 0, 0, 0, 0, 0x22]);
        // PWM 660 = 0x0294: A5 F0 02 94 02 CHK (= A5^F0^02^94^02 = C1).
        assert_eq!(
            Request::SetMotorPwm(660).to_bytes(),
            [0xA5, 0xF0, 0x02, 0x94, 0x02, 0xC1]
        );
    }

    #[test]
    fn info_layout_and_round_trip() {
        let info = DeviceInfo {
            model: 0x18,
            firmware: (1, 29),
            hardware: 7,
            serial: *b"0123456789abcdef",
        };
        let mut v = Vec::new();
        info.encode(&mut v);
        assert_eq!(&v[..7], &[0xA5, 0x5A, 0x14, 0, 0, 0, 0x04]);
        assert_eq!(&v[7..11], &[0x18, 29, 1, 7]);
        let mut d = ResponseDecoder::new();
        d.push(&v);
        assert!(matches!(d.next(), Some(Response::Descriptor(_))));
        let got = d.next();
        assert_eq!(got, Some(Response::DeviceInfo(info)));
        assert!(info.is_a1());
        assert_eq!(&info.serial_hex()[..4], "3031");
    }

    #[test]
    fn requests_round_trip_through_junk_and_bad_checksum() {
        let reqs = vec![
            Request::Stop,
            Request::Reset,
            Request::Scan,
            Request::ForceScan,
            Request::GetInfo,
            Request::GetHealth,
            Request::GetSampleRate,
            Request::ExpressScan {
                working_mode: 0,
                flags: 0x1234,
                param: 0xBEEF,
            },
            Request::GetLidarConf {
                conf_type: 0x71,
                payload: vec![1, 0],
            },
            Request::SetMotorPwm(660),
        ];
        let mut bytes = vec![0x00, 0xFF, 0xA5];
        // A corrupted payload request: checksum wrong, must be skipped.
        let mut bad = Request::SetMotorPwm(1).to_bytes();
        *bad.last_mut().unwrap() ^= 0xFF; // non-empty: just encoded
        bytes.extend_from_slice(&bad);
        for r in &reqs {
            r.encode(&mut bytes);
        }
        let mut d = RequestDecoder::new();
        for chunk in bytes.chunks(3) {
            d.push(chunk);
        }
        let mut got = Vec::new();
        while let Some(r) = d.next() {
            got.push(r);
        }
        assert_eq!(got, reqs);
        assert!(d.stats().bad_requests >= 1);
    }

    #[test]
    fn capsule_round_trip_and_checksum_resync() {
        let mut cabins = [Cabin::default(); CABINS];
        for (i, c) in cabins.iter_mut().enumerate() {
            c.distance_mm = [1000 + i as u16, 16383 - i as u16];
            c.d_theta_q3 = [i as u8 * 4, 63 - i as u8];
        }
        let cap = ExpressCapsule {
            start: true,
            start_angle_q6: 359 * 64 + 17,
            cabins,
        };
        let mut v = Vec::new();
        Descriptor::EXPRESS.encode(&mut v);
        let mut c1 = Vec::new();
        cap.encode(&mut c1);
        assert_eq!(c1.len(), CAPSULE_LEN);
        let mut corrupt = c1.clone();
        corrupt[40] ^= 0x10;
        v.extend_from_slice(&corrupt);
        v.extend_from_slice(&c1);
        let mut d = ResponseDecoder::new();
        d.push(&v);
        assert!(matches!(d.next(), Some(Response::Descriptor(_))));
        assert_eq!(d.next(), Some(Response::ExpressCapsule(cap)));
        assert_eq!(d.next(), None);
        assert!(d.stats().bad_capsule_checksum >= 1);
    }

    #[test]
    fn varbitscale_bands_match_the_sdk() {
        // Band starts (SDK: X2 at 512 -> 2^9, X4 at 1280 -> 2^11, X8 at 1792 -> 2^12,
        // X16 at 3328 -> 2^14) and the top of the 12-bit field.
        assert_eq!(varbitscale_decode(511), (511, 0));
        assert_eq!(varbitscale_decode(512), (512, 1));
        assert_eq!(varbitscale_decode(1280), (2048, 2));
        assert_eq!(varbitscale_decode(1792), (4096, 3));
        assert_eq!(varbitscale_decode(3328), (16384, 4));
        assert_eq!(varbitscale_decode(4095), (16384 + (767 << 4), 4));
        for mm in (0..20_000u32).step_by(7) {
            let (back, lvl) = varbitscale_decode(varbitscale_encode(mm));
            assert!(back.abs_diff(mm) <= (1 << lvl) / 2 + 1, "{mm} mm -> {back}");
        }
    }

    #[test]
    fn ultra_capsule_round_trip_with_gaps_and_jumps() {
        // Three capsules of distances: smooth, with no-returns, a jump too far to predict.
        let mut mm = [[0u16; ULTRA_SAMPLES]; 3];
        for (c, caps) in mm.iter_mut().enumerate() {
            for (k, d) in caps.iter_mut().enumerate() {
                *d = 3000 + (c * 96 + k) as u16 * 11;
            }
        }
        mm[0][4] = 0; // a no-return in a predicted slot
        mm[0][6] = 0; // ...and as a major, with the next major present
        mm[0][10] = 400; // a jump of 3 m from its major: cannot be predicted at 8 mm steps
        let mut caps = Vec::new();
        for c in 0..3 {
            let mut cabins = [0u32; ULTRA_CABINS];
            for (i, cab) in cabins.iter_mut().enumerate() {
                let next = if i + 1 < ULTRA_CABINS {
                    mm[c][3 * i + 3]
                } else {
                    mm.get(c + 1).map_or(0, |n| n[0])
                };
                *cab = ultra_cabin([mm[c][3 * i], mm[c][3 * i + 1], mm[c][3 * i + 2]], next);
            }
            caps.push(UltraCapsule {
                start: c == 0,
                start_angle_q6: (c as u16 * 1521) % 23040,
                cabins,
            });
        }
        let mut bytes = Vec::new();
        Descriptor::ULTRA.encode(&mut bytes);
        assert_eq!(bytes, [0xA5, 0x5A, 0x84, 0x00, 0x00, 0x40, 0x84]);
        let mut corrupt = Vec::new();
        caps[1].encode(&mut corrupt);
        corrupt[60] ^= 0x01;
        bytes.extend_from_slice(&corrupt);
        for c in &caps {
            c.encode(&mut bytes);
        }
        let mut d = ResponseDecoder::new();
        d.push(&bytes);
        assert!(matches!(d.next(), Some(Response::Descriptor(_))));
        let got: Vec<UltraCapsule> = std::iter::from_fn(|| d.next())
            .filter_map(|r| match r {
                Response::UltraCapsule(c) => Some(c),
                _ => None,
            })
            .collect();
        assert_eq!(got, caps, "the corrupted copy is dropped, the rest decode");
        assert!(d.stats().bad_capsule_checksum >= 1);
        for c in 0..2 {
            let back = caps[c].distances_mm(&caps[c + 1]);
            for k in 0..ULTRA_SAMPLES {
                let want = mm[c][k] as u32;
                if (c, k) == (0, 10) {
                    assert_eq!(back[k], 0, "an unpredictable jump reads as no return");
                } else if (c, k) == (0, 5) {
                    // A cabin's third sample is predicted from the next major, a no-return
                    // here: the SDK gives it no other base, so it is lost.
                    assert_eq!(back[k], 0);
                } else {
                    // 3-6 m: steps of 4 mm below 4.096 m, 8 mm above; half a step off at most.
                    let tol = if want < 4096 { 2 } else { 4 };
                    let got = back[k];
                    assert!(
                        got.abs_diff(want) <= tol,
                        "capsule {c} sample {k}: {want} -> {got}"
                    );
                }
            }
        }
    }

    #[test]
    fn ultra_parallax_follows_the_sdk_formula() {
        // No return or nearer than 50 mm: 7.5 degrees. Farther: 8 degrees less a term that
        // shrinks with distance (about 6.7 at 1 m, 7.7 at 4 m, 7.9 at 10 m).
        assert!((ultra_angle_offset_deg(0) - 7.5).abs() < 0.01);
        let at = |m: f64| ultra_angle_offset_deg((m * 4000.0) as u32);
        assert!((at(1.0) - 6.66).abs() < 0.02, "{}", at(1.0));
        assert!((at(4.0) - 7.66).abs() < 0.02, "{}", at(4.0));
        assert!(at(0.3) < at(1.0) && at(1.0) < at(4.0) && at(4.0) < at(10.0) && at(10.0) < 8.0);
    }

    #[test]
    fn node_stream_resyncs_after_a_dropped_byte() {
        let mut v = Vec::new();
        Descriptor::SCAN.encode(&mut v);
        // Realistic nodes: the angle advances about 1° per node, distances vary.
        let nodes: Vec<ScanNode> = (0..50u16)
            .map(|i| ScanNode {
                start: i == 0,
                quality: 47 - (i % 5) as u8,
                angle_q6: i * 64 + (i * 7) % 13,
                distance_q2: 4000 + i * 37,
            })
            .collect();
        let mut stream = Vec::new();
        for n in &nodes {
            n.encode(&mut stream);
        }
        stream.remove(12); // a byte lost in node 2
        v.extend_from_slice(&stream);
        let mut d = ResponseDecoder::new();
        d.push(&v);
        let mut got = Vec::new();
        while let Some(r) = d.next() {
            if let Response::ScanNode(n) = r {
                got.push(n);
            }
        }
        // A node has only two check bits, so a misaligned decoder may accept a bogus record or
        // two before a check fails and it shifts; here nodes 2-4 are lost, all later ones kept.
        assert!(
            got.ends_with(&nodes[5..]),
            "got {} nodes: {:?}",
            got.len(),
            &got[..8]
        );
        assert!(got.len() <= nodes.len());
        let s = d.stats();
        assert!(s.bad_check_bit + s.bad_start_flags >= 1);
    }
}
