//! The RPLiDAR byte decoders, both directions: no input panics, and how the bytes are split
//! into reads does not change what is decoded.
#![no_main]

use libfuzzer_sys::fuzz_target;
use relax::lidar::codec::{RequestDecoder, Response, ResponseDecoder};

fuzz_target!(|data: &[u8]| {
    let Some((&split, bytes)) = data.split_first() else {
        return;
    };
    // Reads of 1 to 64 bytes, as a serial port delivers them.
    let step = (split as usize % 64) + 1;

    let mut whole = ResponseDecoder::new();
    whole.push(bytes);
    let all: Vec<Response> = std::iter::from_fn(|| whole.next()).collect();
    let mut pieces = ResponseDecoder::new();
    let mut got = Vec::new();
    for c in bytes.chunks(step) {
        pieces.push(c);
        while let Some((r, behind)) = pieces.next_with_lag() {
            assert!(behind <= c.len() + bytes.len());
            got.push(r);
        }
    }
    assert_eq!(
        all, got,
        "decoding depends on read boundaries (reads of {step})"
    );
    let s = pieces.stats();
    assert_eq!(s.bytes, bytes.len() as u64);
    let _ = pieces.in_stream();

    let mut whole = RequestDecoder::new();
    whole.push(bytes);
    let all: Vec<_> = std::iter::from_fn(|| whole.next()).collect();
    let mut pieces = RequestDecoder::new();
    let mut got = Vec::new();
    for c in bytes.chunks(step) {
        pieces.push(c);
        got.extend(std::iter::from_fn(|| pieces.next()));
    }
    assert_eq!(all, got, "request decoding depends on read boundaries");
    // Every request decoded encodes back to bytes that decode to it.
    for r in &all {
        let mut d = RequestDecoder::new();
        d.push(&r.to_bytes());
        assert_eq!(d.next().as_ref(), Some(r));
    }
});
