//! What the fuzz targets share with the seed generator (`examples/seeds.rs`): the byte formats of
//! the inputs that are scripts of calls rather than plain files, so the seeds and the targets
//! read them the same way.

/// Reads a fuzz input front to back; every read past the end yields zeros or nothing, so any
/// byte string is a valid script.
pub struct Bytes<'a> {
    data: &'a [u8],
}

impl<'a> Bytes<'a> {
    /// A reader over `data`.
    pub fn new(data: &'a [u8]) -> Self {
        Bytes { data }
    }

    /// Whether everything has been read.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The next byte (0 past the end).
    pub fn u8(&mut self) -> u8 {
        match self.data.split_first() {
            Some((&b, rest)) => {
                self.data = rest;
                b
            }
            None => 0,
        }
    }

    /// The next little-endian u16.
    pub fn u16(&mut self) -> u16 {
        u16::from_le_bytes([self.u8(), self.u8()])
    }

    /// The next little-endian u32.
    pub fn u32(&mut self) -> u32 {
        u32::from_le_bytes([self.u8(), self.u8(), self.u8(), self.u8()])
    }

    /// The next little-endian f32 (any bit pattern, NaN and infinities included).
    pub fn f32(&mut self) -> f32 {
        f32::from_bits(self.u32())
    }

    /// Up to `n` bytes.
    pub fn take(&mut self, n: usize) -> &'a [u8] {
        let (a, b) = self.data.split_at(n.min(self.data.len()));
        self.data = b;
        a
    }

    /// A byte giving a length, then that many bytes.
    pub fn chunk(&mut self) -> &'a [u8] {
        let n = self.u8() as usize;
        self.take(n)
    }

    /// The rest.
    pub fn rest(&mut self) -> &'a [u8] {
        self.take(self.data.len())
    }
}

/// `lidar_session` scripts: one options byte ([`lidar_session::EXPRESS`] and two-bit retry and
/// restart counts), then operations, each a tag byte (taken modulo [`lidar_session::OPS`]) and
/// its operands.
pub mod lidar_session {
    /// Options byte: ask for express scans.
    pub const EXPRESS: u8 = 0x01;
    /// `[BYTES, len, bytes..]`: `handle_bytes` at the current time.
    pub const BYTES: u8 = 0;
    /// `[DEADLINE]`: jump to `poll_timeout` (if any) and `handle_timeout`.
    pub const DEADLINE: u8 = 1;
    /// `[WAIT, ms]`: advance the clock by `ms` milliseconds and `handle_timeout`.
    pub const WAIT: u8 = 2;
    /// `[STOP]`: `stop`.
    pub const STOP: u8 = 3;
    /// `[START]`: `start`.
    pub const START: u8 = 4;
    /// Number of operations.
    pub const OPS: u8 = 5;

    /// Appends a `BYTES` operation for each chunk of at most 255 bytes of `bytes`.
    pub fn bytes(out: &mut Vec<u8>, bytes: &[u8]) {
        for c in bytes.chunks(255) {
            out.push(BYTES);
            out.push(c.len() as u8);
            out.extend_from_slice(c);
        }
    }
}

/// `mavlink_deframer` inputs: one mode byte ([`deframer::DATAGRAMS`], and the chunk length in
/// stream mode in the upper bits), then segments `[kind, ...]`: [`deframer::RAW`] `len, bytes`
/// is copied as is; [`deframer::FRAME`] `flags, sysid, compid, seq, msgid (3 bytes), len,
/// payload` becomes a frame whose checksum the target computes, so the fuzzer gets past the CRC
/// (flags bit 0: MAVLink 1, bit 1: signed, bit 2: a wrong CRC after all).
pub mod deframer {
    /// Mode byte: push each segment as a datagram instead of a stream.
    pub const DATAGRAMS: u8 = 0x01;
    /// Segment kind: raw bytes.
    pub const RAW: u8 = 0;
    /// Segment kind: a frame with its checksum computed.
    pub const FRAME: u8 = 1;
    /// Frame flag: MAVLink 1.
    pub const V1: u8 = 0x01;
    /// Frame flag: MAVLink 2 signed (13 signature bytes follow from the input).
    pub const SIGNED: u8 = 0x02;
    /// Frame flag: spoil the checksum.
    pub const BAD_CRC: u8 = 0x04;
}

/// `mavlink_link` scripts: operations, each a tag byte (modulo [`link::OPS`]) and its operands.
pub mod link {
    /// `[MESSAGE, sysid, compid, msgid (3 bytes), len, payload..]`: the payload decoded by the
    /// mavlink crate as a MAVLink 2 message (as the deframer does once a checksum holds) and fed
    /// to `handle_message`.
    pub const MESSAGE: u8 = 0;
    /// `[DEADLINE]`: jump to `poll_timeout` and `handle_timeout`.
    pub const DEADLINE: u8 = 1;
    /// `[WAIT, ms_lo, ms_hi]`: advance the clock and `handle_timeout`.
    pub const WAIT: u8 = 2;
    /// `[COMMAND, which, f32]`: `command`.
    pub const COMMAND: u8 = 3;
    /// `[SETPOINT, kind, x f32, y f32, z f32, yaw f32]`: `set_setpoint` (kind bit 0: velocity,
    /// bit 1: `clear_setpoint` instead).
    pub const SETPOINT: u8 = 4;
    /// `[STATUSTEXT, severity, len, text..]`: `status_text`.
    pub const STATUSTEXT: u8 = 5;
    /// Number of operations.
    pub const OPS: u8 = 6;
}
