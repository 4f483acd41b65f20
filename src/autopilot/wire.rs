//! MAVLink framing, without I/O: [`encode`] one message into MAVLink 2 bytes, and a [`Deframer`]
//! that finds frames in a byte stream (serial) or in datagrams (UDP).
//!
//! The deframer understands MAVLink 2 (`0xFD`, optional 13-byte signature trailer, also the
//! mavlink crate's 32-bit system id extension) and MAVLink 1 (`0xFE`). It checks each frame's CRC
//! with the message's CRC_EXTRA from the common dialect, so a frame is only decoded when its
//! checksum holds. Anything that is not a valid frame is skipped one byte at a time, so a damaged
//! or unknown frame never hides the frames that follow it. Errors are returned (and counted in
//! [`WireStats`]) so the caller can log them; none of them is fatal.
//!
//! Signed frames (MAVLink 2 signing, [`super::signing`]) are decoded like any other;
//! [`Deframer::next_frame`] hands out each frame's bytes with it so that the session holding the
//! key can check the signature ([`super::signing::Verifier`]), and [`encode_signed`] signs.

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message};

/// The largest MAVLink frame: MAVLink 2 with the longest header, a 255-byte payload and a
/// signature.
pub const MAX_FRAME_LEN: usize = 1 + 12 + 255 + 2 + 13;

const STX_V1: u8 = 0xFE;
const STX_V2: u8 = 0xFD;
const IFLAG_SIGNED: u8 = 0x01;
const IFLAG_SYSID32: u8 = 0x02;
const SIGNATURE_LEN: usize = 13;
/// The buffer is compacted once this many consumed bytes sit at its front.
const COMPACT_AFTER: usize = 4096;

/// Appends `msg` as one MAVLink 2 frame (unsigned) to `out`.
///
/// A `header.system_id` above 255 is written with the mavlink crate's 32-bit system id flag, which
/// PX4 does not understand: use ids 1-255 on a real link.
pub fn encode(header: MavHeader, msg: &MavMessage, out: &mut Vec<u8>) {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message(header, msg);
    out.extend_from_slice(raw.raw_bytes());
}

/// [`encode`], then signed by `signer` at `now` (MAVLink 2 signing).
pub fn encode_signed(
    header: MavHeader,
    msg: &MavMessage,
    signer: &mut super::signing::Signer,
    now: crate::time::Timestamp,
    out: &mut Vec<u8>,
) {
    let start = out.len();
    encode(header, msg, out);
    signer.sign(now, out, start);
}

/// One decoded frame and its bytes on the wire (STX through the signature, if any).
#[derive(Debug, Clone, PartialEq)]
pub struct Frame<'a> {
    /// The header.
    pub header: MavHeader,
    /// The message.
    pub message: MavMessage,
    /// The whole frame as received, for [`super::signing::Verifier::check`].
    pub raw: &'a [u8],
}

impl Frame<'_> {
    /// Whether the frame carries a signature (MAVLink 2, incompatibility flag 0x01).
    pub fn signed(&self) -> bool {
        self.raw.len() > 2 && self.raw[0] == STX_V2 && self.raw[2] & IFLAG_SIGNED != 0
    }
}

/// Why a candidate frame was not decoded. Each is counted in [`WireStats`]; decoding continues
/// with the next byte.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// The checksum did not match (line noise, a lost byte, or garbage that looked like a start).
    #[error(
        "MAVLink frame for message id {msg_id} has a bad CRC (got {got:#06x}, expected {expected:#06x})"
    )]
    BadCrc {
        /// Message id the frame claimed.
        msg_id: u32,
        /// Checksum computed over the frame.
        expected: u16,
        /// Checksum found in the frame.
        got: u16,
    },
    /// The message id is not in the common dialect, so its checksum cannot be checked.
    #[error("MAVLink frame with message id {msg_id}, which the common dialect does not define")]
    UnknownMessage {
        /// Message id the frame claimed.
        msg_id: u32,
    },
    /// The checksum held but the payload did not decode (e.g. an enum value out of range).
    #[error("MAVLink message {name} (id {msg_id}) did not decode: {detail}")]
    Payload {
        /// Message id.
        msg_id: u32,
        /// Message name.
        name: &'static str,
        /// What the decoder said.
        detail: String,
    },
    /// A MAVLink 2 frame had incompatibility flags we do not understand.
    #[error("MAVLink 2 frame with unsupported incompatibility flags {flags:#04x}")]
    UnsupportedFlags {
        /// The flags byte.
        flags: u8,
    },
    /// The input ended (end of a datagram or of a file) in the middle of a frame.
    #[error("MAVLink frame cut short: {have} of {need} bytes before the end of the input")]
    Truncated {
        /// Bytes present.
        have: usize,
        /// Bytes the header announced.
        need: usize,
    },
}

/// Counters of what the deframer saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WireStats {
    /// Frames decoded.
    pub frames: u64,
    /// Of those, MAVLink 1 frames.
    pub frames_v1: u64,
    /// Of those, signed MAVLink 2 frames (checked by whoever holds the key, not here).
    pub signed: u64,
    /// Bytes skipped while looking for a frame start (including the start byte of every rejected
    /// candidate).
    pub skipped_bytes: u64,
    /// Candidates with a bad checksum.
    pub bad_crc: u64,
    /// Candidates with a message id outside the dialect.
    pub unknown_id: u64,
    /// Frames with a good checksum whose payload did not decode.
    pub payload_errors: u64,
    /// Candidates with unsupported incompatibility flags.
    pub unsupported_flags: u64,
    /// Candidates cut short by the end of a datagram or of the input.
    pub truncated: u64,
}

impl WireStats {
    /// All rejected candidates, of every kind.
    pub fn errors(&self) -> u64 {
        self.bad_crc
            + self.unknown_id
            + self.payload_errors
            + self.unsupported_flags
            + self.truncated
    }
}

/// Finds and decodes MAVLink frames in pushed bytes.
///
/// Stream use (serial): [`push`](Self::push) whatever arrived, then call [`next`](Self::next)
/// until it returns `None`. A frame split across pushes is decoded once its last byte arrives.
/// Datagram use (UDP): [`push_datagram`](Self::push_datagram), then drain `next`; MAVLink frames
/// never span datagrams, so an incomplete candidate at the end of one is rejected at once instead
/// of waiting for bytes that will never come.
#[derive(Debug, Default)]
pub struct Deframer {
    buf: Vec<u8>,
    /// Start of the unconsumed bytes in `buf`.
    pos: usize,
    /// No frame may extend past this index of `buf` (the end of the last datagram or of the input).
    boundary: Option<usize>,
    stats: WireStats,
    /// Where in `buf` the frame [`Deframer::next`] returned last lies (start, length).
    last: Option<(usize, usize)>,
}

// Transient, on the stack only: boxing the message would cost an allocation per frame.
#[allow(clippy::large_enum_variant)]
enum Step {
    /// Need more bytes.
    Wait,
    /// Reject the candidate at `pos` (skip its start byte) with this error.
    Reject(WireError),
    /// A decoded frame of this many bytes.
    Frame(usize, MavHeader, MavMessage),
    /// A frame with a valid checksum whose payload failed: skip the whole frame.
    BadPayload(usize, WireError),
}

impl Deframer {
    /// An empty deframer.
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends bytes from a stream.
    pub fn push(&mut self, bytes: &[u8]) {
        self.last = None;
        if self.pos >= COMPACT_AFTER || (self.pos > 0 && self.pos == self.buf.len()) {
            self.buf.drain(..self.pos);
            self.boundary = self.boundary.map(|b| b.saturating_sub(self.pos));
            self.pos = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// Appends one whole datagram. Drain [`next`](Self::next) before pushing the next one.
    pub fn push_datagram(&mut self, datagram: &[u8]) {
        self.push(datagram);
        self.finish();
    }

    /// Declares that no more bytes follow the ones pushed so far (end of a datagram or of a file):
    /// a frame that has not completed by then is rejected as truncated.
    pub fn finish(&mut self) {
        self.boundary = Some(self.buf.len());
    }

    /// Counters so far.
    pub fn stats(&self) -> WireStats {
        self.stats
    }

    /// The raw bytes of the frame [`Deframer::next`] decoded last, as they came (until the next
    /// push); empty when its last answer was not a frame.
    pub fn last_frame(&self) -> &[u8] {
        match self.last {
            Some((start, len)) => &self.buf[start..start + len],
            None => &[],
        }
    }

    /// Bytes held that have not been decoded or skipped yet.
    pub fn pending(&self) -> usize {
        self.buf.len() - self.pos
    }

    /// The next frame or error, `None` when the buffered bytes hold no complete frame.
    #[allow(clippy::should_implement_trait)] // a fallible pull over pushed input, not an iterator
    pub fn next(&mut self) -> Option<Result<(MavHeader, MavMessage), WireError>> {
        self.next_frame()
            .map(|r| r.map(|frame| (frame.header, frame.message)))
    }

    /// [`next`](Self::next) with the frame's bytes, to check its signature.
    pub fn next_frame(&mut self) -> Option<Result<Frame<'_>, WireError>> {
        self.last = None;
        let rest = &self.buf[self.pos..];
        let Some(start) = rest.iter().position(|&b| b == STX_V1 || b == STX_V2) else {
            self.stats.skipped_bytes += rest.len() as u64;
            self.pos = self.buf.len();
            return None;
        };
        self.stats.skipped_bytes += start as u64;
        self.pos += start;
        let limit = match self.boundary {
            Some(b) if b > self.pos => b,
            _ => self.buf.len(),
        };
        let avail = &self.buf[self.pos..limit];
        let step = if avail[0] == STX_V2 {
            Self::try_v2(avail)
        } else {
            Self::try_v1(avail)
        };
        let at_boundary = self.boundary.is_some_and(|b| b > self.pos);
        match step {
            Step::Wait if at_boundary => {
                let (have, need) = (avail.len(), Self::announced_len(avail));
                self.stats.truncated += 1;
                self.reject_start();
                Some(Err(WireError::Truncated { have, need }))
            }
            Step::Wait => None,
            Step::Reject(e) => {
                match e {
                    WireError::BadCrc { .. } => self.stats.bad_crc += 1,
                    WireError::UnknownMessage { .. } => self.stats.unknown_id += 1,
                    WireError::UnsupportedFlags { .. } => self.stats.unsupported_flags += 1,
                    WireError::Payload { .. } => self.stats.payload_errors += 1,
                    WireError::Truncated { .. } => self.stats.truncated += 1,
                }
                self.reject_start();
                Some(Err(e))
            }
            Step::BadPayload(len, e) => {
                self.stats.payload_errors += 1;
                self.pos += len;
                Some(Err(e))
            }
            Step::Frame(len, header, msg) => {
                let first = self.buf[self.pos];
                self.stats.frames += 1;
                if first == STX_V1 {
                    self.stats.frames_v1 += 1;
                } else if self.buf[self.pos + 2] & IFLAG_SIGNED != 0 {
                    self.stats.signed += 1;
                }
                let start = self.pos;
                self.last = Some((start, len));
                self.pos += len;
                Some(Ok(Frame {
                    header,
                    message: msg,
                    raw: &self.buf[start..start + len],
                }))
            }
        }
    }

    fn reject_start(&mut self) {
        self.stats.skipped_bytes += 1;
        self.pos += 1;
    }

    /// The frame length the header announces (as far as it is readable).
    fn announced_len(avail: &[u8]) -> usize {
        match (avail.first(), avail.get(1), avail.get(2)) {
            (Some(&STX_V2), Some(&len), Some(&flags)) => {
                let hs = if flags & IFLAG_SYSID32 != 0 { 12 } else { 9 };
                let sig = if flags & IFLAG_SIGNED != 0 {
                    SIGNATURE_LEN
                } else {
                    0
                };
                1 + hs + len as usize + 2 + sig
            }
            (Some(&STX_V1), Some(&len), _) => 6 + len as usize + 2,
            _ => 2,
        }
    }

    fn try_v2(avail: &[u8]) -> Step {
        if avail.len() < 10 {
            return Step::Wait;
        }
        let len = avail[1] as usize;
        let flags = avail[2];
        if flags & !(IFLAG_SIGNED | IFLAG_SYSID32) != 0 {
            return Step::Reject(WireError::UnsupportedFlags { flags });
        }
        let hs = if flags & IFLAG_SYSID32 != 0 { 12 } else { 9 };
        let sig = if flags & IFLAG_SIGNED != 0 {
            SIGNATURE_LEN
        } else {
            0
        };
        let total = 1 + hs + len + 2 + sig;
        if avail.len() < 1 + hs {
            return Step::Wait;
        }
        let (system_id, component_id, id_at) = if flags & IFLAG_SYSID32 != 0 {
            (
                u32::from_le_bytes([avail[5], avail[6], avail[7], avail[8]]),
                avail[9],
                10,
            )
        } else {
            (avail[5] as u32, avail[6], 7)
        };
        let msg_id = u32::from_le_bytes([avail[id_at], avail[id_at + 1], avail[id_at + 2], 0]);
        let header = MavHeader {
            system_id,
            component_id,
            sequence: avail[4],
        };
        Self::check_and_parse(avail, MavlinkVersion::V2, hs, len, total, msg_id, header)
    }

    fn try_v1(avail: &[u8]) -> Step {
        if avail.len() < 6 {
            return Step::Wait;
        }
        let len = avail[1] as usize;
        let header = MavHeader {
            system_id: avail[3] as u32,
            component_id: avail[4],
            sequence: avail[2],
        };
        let msg_id = avail[5] as u32;
        Self::check_and_parse(
            avail,
            MavlinkVersion::V1,
            5,
            len,
            6 + len + 2,
            msg_id,
            header,
        )
    }

    fn check_and_parse(
        avail: &[u8],
        version: MavlinkVersion,
        header_len: usize,
        len: usize,
        total: usize,
        msg_id: u32,
        header: MavHeader,
    ) -> Step {
        if !is_known(msg_id) {
            return Step::Reject(WireError::UnknownMessage { msg_id });
        }
        if avail.len() < total {
            return Step::Wait;
        }
        let crc_at = 1 + header_len + len;
        let expected = mavlink::calculate_crc(&avail[1..crc_at], MavMessage::extra_crc(msg_id));
        let got = u16::from_le_bytes([avail[crc_at], avail[crc_at + 1]]);
        if expected != got {
            return Step::Reject(WireError::BadCrc {
                msg_id,
                expected,
                got,
            });
        }
        let payload = &avail[1 + header_len..crc_at];
        match MavMessage::parse(version, msg_id, payload) {
            Ok(msg) => Step::Frame(total, header, msg),
            Err(e) => Step::BadPayload(
                total,
                WireError::Payload {
                    msg_id,
                    name: MavMessage::default_message_from_id(msg_id)
                        .map_or("?", |m| m.message_name()),
                    detail: e.to_string(),
                },
            ),
        }
    }
}

/// Whether the common dialect defines `msg_id`.
fn is_known(msg_id: u32) -> bool {
    MavMessage::default_message_from_id(msg_id).is_some()
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::*;

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0x0304_0000,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::from_bits_retain(29),
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    fn hdr(seq: u8) -> MavHeader {
        MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: seq,
        }
    }

    #[test]
    fn round_trip_heartbeat() {
        let mut out = Vec::new();
        encode(hdr(7), &heartbeat(), &mut out);
        assert_eq!(out[0], 0xFD);
        let mut d = Deframer::new();
        d.push(&out);
        let (h, m) = d.next().expect("one frame").expect("valid");
        assert_eq!(h, hdr(7));
        assert_eq!(m, heartbeat());
        assert!(d.next().is_none());
        assert_eq!(d.stats().frames, 1);
        assert_eq!(d.stats().errors(), 0);
    }

    #[test]
    fn bad_crc_is_reported_and_next_frame_survives() {
        let mut a = Vec::new();
        encode(hdr(1), &heartbeat(), &mut a);
        let n = a.len();
        a[n - 1] ^= 0x55;
        encode(hdr(2), &heartbeat(), &mut a);
        let mut d = Deframer::new();
        d.push(&a);
        assert!(matches!(
            d.next(),
            Some(Err(WireError::BadCrc { msg_id: 0, .. }))
        ));
        let mut ok = Vec::new();
        while let Some(r) = d.next() {
            if let Ok((h, _)) = r {
                ok.push(h.sequence);
            }
        }
        assert_eq!(ok, vec![2]);
        assert!(d.stats().bad_crc >= 1);
    }

    #[test]
    fn unknown_id_is_counted() {
        // A syntactically fine v2 frame with message id 0xABCDEF (not in common).
        let mut f = vec![0xFD, 1, 0, 0, 0, 1, 1, 0xEF, 0xCD, 0xAB, 0x00, 0x12, 0x34];
        encode(hdr(3), &heartbeat(), &mut f);
        let mut d = Deframer::new();
        d.push(&f);
        assert!(matches!(
            d.next(),
            Some(Err(WireError::UnknownMessage { msg_id: 0xABCDEF }))
        ));
        let rest: Vec<_> = std::iter::from_fn(|| d.next())
            .filter_map(Result::ok)
            .collect();
        assert_eq!(rest.len(), 1);
        assert_eq!(d.stats().unknown_id, 1);
    }

    #[test]
    fn v1_frame_decodes() {
        // MAVLink 1 HEARTBEAT built by hand: 9-byte payload, CRC_EXTRA 50.
        let mut payload = vec![0u8; 9];
        payload[4] = 2; // type quadrotor
        payload[5] = 12; // PX4
        payload[8] = 3;
        let mut f = vec![0xFE, 9, 5, 1, 1, 0];
        f.extend_from_slice(&payload);
        let crc = mavlink::calculate_crc(&f[1..], MavMessage::extra_crc(0));
        f.extend_from_slice(&crc.to_le_bytes());
        let mut d = Deframer::new();
        d.push(&f);
        let (h, m) = d.next().expect("frame").expect("valid");
        assert_eq!(h.sequence, 5);
        match m {
            MavMessage::HEARTBEAT(hb) => assert_eq!(hb.autopilot, MavAutopilot::MAV_AUTOPILOT_PX4),
            other => panic!("unexpected {other:?}"),
        }
        assert_eq!(d.stats().frames_v1, 1);
    }

    #[test]
    fn signed_frame_is_accepted() {
        let mut f = Vec::new();
        encode(hdr(9), &heartbeat(), &mut f);
        f[2] |= 0x01;
        // The incompatibility flags are covered by the CRC: recompute it.
        let len = f[1] as usize;
        let crc_at = 10 + len;
        let crc = mavlink::calculate_crc(&f[1..crc_at], MavMessage::extra_crc(0));
        f[crc_at..crc_at + 2].copy_from_slice(&crc.to_le_bytes());
        f.extend_from_slice(&[0u8; 13]);
        let mut d = Deframer::new();
        d.push(&f);
        assert!(d.next().expect("frame").is_ok());
        assert_eq!(d.stats().signed, 1);
        assert_eq!(d.pending(), 0);
    }

    #[test]
    fn datagram_end_rejects_a_truncated_candidate() {
        let mut f = vec![0x11, 0xFD, 200, 0, 0, 1, 1, 1, 0, 0, 0];
        let mut d = Deframer::new();
        d.push(&f);
        assert!(d.next().is_none(), "a stream waits for more bytes");
        f.clear();
        encode(hdr(4), &heartbeat(), &mut f);
        d.push_datagram(&f);
        // The 0xFD candidate claims 200 payload bytes and cannot complete before the boundary.
        let out: Vec<_> = std::iter::from_fn(|| d.next()).collect();
        assert!(
            out.iter()
                .any(|r| matches!(r, Err(WireError::Truncated { .. })))
        );
        assert_eq!(out.iter().filter(|r| r.is_ok()).count(), 1);
    }
}
