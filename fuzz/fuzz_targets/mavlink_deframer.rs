//! The MAVLink deframer on streams and datagrams built from raw bytes and from frames whose
//! checksums the target computes: no input panics, a stream decodes the same whatever its read
//! boundaries, and every decoded message encodes back to a frame that decodes to it.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, Message};
use relax::autopilot::wire::{self, Deframer};
use relax_fuzz::{Bytes, deframer as op};

/// One frame from the script, with a checksum that holds unless `BAD_CRC` says otherwise.
fn frame(b: &mut Bytes, out: &mut Vec<u8>) {
    let flags = b.u8();
    let (sys, comp, seq) = (b.u8(), b.u8(), b.u8());
    let id = [b.u8(), b.u8(), b.u8()];
    let payload = b.chunk();
    let start = out.len();
    let msg_id = if flags & op::V1 != 0 {
        out.extend_from_slice(&[0xFE, payload.len() as u8, seq, sys, comp, id[0]]);
        id[0] as u32
    } else {
        let iflags = if flags & op::SIGNED != 0 { 0x01 } else { 0 };
        out.extend_from_slice(&[0xFD, payload.len() as u8, iflags, 0, seq, sys, comp]);
        out.extend_from_slice(&id);
        u32::from_le_bytes([id[0], id[1], id[2], 0])
    };
    out.extend_from_slice(payload);
    let mut crc = mavlink::calculate_crc(&out[start + 1..], MavMessage::extra_crc(msg_id));
    if flags & op::BAD_CRC != 0 {
        crc ^= 0x5a5a;
    }
    out.extend_from_slice(&crc.to_le_bytes());
    if flags & op::V1 == 0 && flags & op::SIGNED != 0 {
        let sig = b.take(13);
        out.extend_from_slice(sig);
    }
}

type Decoded = Vec<Result<(MavHeader, MavMessage), wire::WireError>>;

fn drain(d: &mut Deframer, out: &mut Decoded) {
    while let Some(r) = d.next() {
        out.push(r);
    }
}

fuzz_target!(|data: &[u8]| {
    let mut b = Bytes::new(data);
    let mode = b.u8();
    let mut segments: Vec<Vec<u8>> = Vec::new();
    while !b.is_empty() {
        let mut seg = Vec::new();
        if b.u8() % 2 == op::RAW {
            seg.extend_from_slice(b.chunk());
        } else {
            frame(&mut b, &mut seg);
        }
        segments.push(seg);
    }

    if mode & op::DATAGRAMS != 0 {
        let mut d = Deframer::new();
        let mut got = Decoded::new();
        for seg in &segments {
            d.push_datagram(seg);
            drain(&mut d, &mut got);
            // A datagram is decoded whole: nothing of it waits for the next one.
            assert_eq!(d.pending(), 0, "bytes of a datagram left pending");
        }
        check_round_trip(&got);
        return;
    }

    let stream: Vec<u8> = segments.concat();
    let mut whole = Deframer::new();
    whole.push(&stream);
    let mut all = Decoded::new();
    drain(&mut whole, &mut all);
    let step = (mode as usize >> 1) + 1;
    let mut pieces = Deframer::new();
    let mut got = Decoded::new();
    for c in stream.chunks(step) {
        pieces.push(c);
        drain(&mut pieces, &mut got);
    }
    assert_eq!(
        comparable(&all),
        comparable(&got),
        "decoding depends on read boundaries (reads of {step})"
    );
    assert_eq!(whole.stats(), pieces.stats());
    pieces.finish();
    drain(&mut pieces, &mut got);
    assert_eq!(
        pieces.pending(),
        0,
        "bytes left pending after the end of the input"
    );
    check_round_trip(&got);
});

/// Decoded messages as their MAVLink 2 encoding: payloads may hold NaNs, which `==` on the
/// messages would call different from themselves.
fn comparable(decoded: &Decoded) -> Vec<Result<Vec<u8>, wire::WireError>> {
    decoded
        .iter()
        .map(|r| {
            r.as_ref().map_err(Clone::clone).map(|(h, m)| {
                let mut bytes = Vec::new();
                wire::encode(*h, m, &mut bytes);
                bytes
            })
        })
        .collect()
}

fn check_round_trip(decoded: &Decoded) {
    for (h, m) in decoded.iter().filter_map(|r| r.as_ref().ok()) {
        let mut bytes = Vec::new();
        wire::encode(*h, m, &mut bytes);
        let mut d = Deframer::new();
        d.push_datagram(&bytes);
        match d.next() {
            Some(Ok((h2, m2))) => {
                let mut again = Vec::new();
                wire::encode(h2, &m2, &mut again);
                assert_eq!(
                    again,
                    bytes,
                    "{} does not survive a round trip",
                    m.message_name()
                );
            }
            other => panic!("{} re-encoded does not decode: {other:?}", m.message_name()),
        }
    }
}
