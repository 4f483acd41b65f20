//! The raw channels in protobuf (schema encoding `protobuf`: a `FileDescriptorSet`; message
//! encoding `protobuf`). The serial bytes and MAVLink frames are most of a recording; as
//! base64 in JSON they compressed to about twice their binary size.
//!
//! `relax/recorder.proto`, which [`descriptor_set`] describes. A batch holds up to 0.1 s of
//! events column by column: the bytes of all its reads (or frames) in one `data`, cut by
//! `size`; each event's time as `dt_us` after the one before it (the first: after `t0_us`,
//! microseconds on the flight's clock). Columns compress far better than one message per read:
//! the serial bytes stay contiguous, and the small, repetitive numbers apart.
//!
//! ```text
//! syntax = "proto3";
//! package relax;
//! // event: 0 bytes read (size > 0), 1 the session started, 2 its timer, 3 it stopped.
//! // planes: data holds the bytes read as this many byte planes (every planes-th byte from the
//! // first, then from the second, ...; 0 or 1: as read). The A1's 5-byte scan nodes put its
//! // quality, angle and distance bytes each in a plane of their own: a third smaller.
//! message LidarInputBatch { uint64 t0_us = 1; repeated uint64 dt_us = 2; repeated uint32 event = 3;
//!                           repeated uint32 size = 4; bytes data = 5; uint32 planes = 6; }
//! // seq: each frame's number among the core's inputs (shared with /relax/input), as the step
//! // from the frame before (the first: from seq0).
//! message MavlinkInBatch { uint64 t0_us = 1; repeated uint64 dt_us = 2; repeated uint64 seq_step = 3;
//!                          repeated uint32 size = 4; bytes data = 5; uint64 seq0 = 6; }
//! message MavlinkOutBatch { uint64 t0_us = 1; repeated uint64 dt_us = 2; repeated uint32 size = 4;
//!                           bytes data = 5; }
//! ```

use prost::Message as _;

/// [`LidarInputBatch::event`]: bytes read from the port.
pub const LIDAR_BYTES: u32 = 0;
/// [`LidarInputBatch::event`]: the session started.
pub const LIDAR_START: u32 = 1;
/// [`LidarInputBatch::event`]: the session's timer.
pub const LIDAR_TIMEOUT: u32 = 2;
/// [`LidarInputBatch::event`]: the session stopped.
pub const LIDAR_STOP: u32 = 3;

/// The lidar session's inputs of one batch, column by column.
#[derive(Clone, PartialEq, prost::Message)]
pub struct LidarInputBatch {
    /// The batch's start, microseconds on the flight's clock.
    #[prost(uint64, tag = "1")]
    pub t0_us: u64,
    /// Each event's time after the one before (the first: after `t0_us`), microseconds.
    #[prost(uint64, repeated, tag = "2")]
    pub dt_us: Vec<u64>,
    /// Each event: [`LIDAR_BYTES`], [`LIDAR_START`], [`LIDAR_TIMEOUT`] or [`LIDAR_STOP`].
    #[prost(uint32, repeated, tag = "3")]
    pub event: Vec<u32>,
    /// Each event's share of `data`, bytes (0 but for reads).
    #[prost(uint32, repeated, tag = "4")]
    pub size: Vec<u32>,
    /// The bytes read, one read after the other, as `planes` byte planes ([`to_planes`]).
    #[prost(bytes = "vec", tag = "5")]
    pub data: Vec<u8>,
    /// How many byte planes `data` is cut into (0 or 1: as read).
    #[prost(uint32, tag = "6")]
    pub planes: u32,
}

/// The byte planes the lidar's bytes are written in: the size of an A1 scan node.
pub const LIDAR_PLANES: u32 = 5;

/// `data` as `n` byte planes: every `n`-th byte from the first, then from the second, ...
pub fn to_planes(data: &[u8], n: u32) -> Vec<u8> {
    let n = n.max(1) as usize;
    (0..n)
        .flat_map(|k| data.iter().skip(k).step_by(n).copied())
        .collect()
}

/// The bytes [`to_planes`] made `planes` of.
pub fn from_planes(planes: &[u8], n: u32) -> Vec<u8> {
    let n = n.max(1) as usize;
    let len = planes.len();
    let mut out = vec![0u8; len];
    let mut at = 0;
    for k in 0..n.min(len) {
        let count = (len - k).div_ceil(n);
        for (i, b) in planes[at..at + count].iter().enumerate() {
            out[k + i * n] = *b;
        }
        at += count;
    }
    out
}

/// The MAVLink frames from the autopilot of one batch, column by column.
#[derive(Clone, PartialEq, prost::Message)]
pub struct MavlinkInBatch {
    /// The batch's start, microseconds on the flight's clock.
    #[prost(uint64, tag = "1")]
    pub t0_us: u64,
    /// Each frame's time after the one before (the first: after `t0_us`), microseconds.
    #[prost(uint64, repeated, tag = "2")]
    pub dt_us: Vec<u64>,
    /// Each frame's number among the core's inputs, as the step from the frame before (the
    /// first: from `seq0`).
    #[prost(uint64, repeated, tag = "3")]
    pub seq_step: Vec<u64>,
    /// Each frame's length, bytes.
    #[prost(uint32, repeated, tag = "4")]
    pub size: Vec<u32>,
    /// The whole frames, one after the other.
    #[prost(bytes = "vec", tag = "5")]
    pub data: Vec<u8>,
    /// The number before the first frame's (its `seq_step` counts from here).
    #[prost(uint64, tag = "6")]
    pub seq0: u64,
}

/// The MAVLink frames to the autopilot of one batch, column by column.
#[derive(Clone, PartialEq, prost::Message)]
pub struct MavlinkOutBatch {
    /// The batch's start, microseconds on the flight's clock.
    #[prost(uint64, tag = "1")]
    pub t0_us: u64,
    /// Each frame's time after the one before (the first: after `t0_us`), microseconds.
    #[prost(uint64, repeated, tag = "2")]
    pub dt_us: Vec<u64>,
    /// Each frame's length, bytes.
    #[prost(uint32, repeated, tag = "4")]
    pub size: Vec<u32>,
    /// The whole frames, one after the other.
    #[prost(bytes = "vec", tag = "5")]
    pub data: Vec<u8>,
}

/// Turns a batch's relative times back into times on the flight's clock.
pub fn absolute(t0_us: u64, dts: &[u64]) -> Vec<u64> {
    let mut t = t0_us;
    dts.iter()
        .map(|dt| {
            t = t.saturating_add(*dt);
            t
        })
        .collect()
}

/// `data` cut into pieces of `sizes`; `None` when they do not add up to it.
pub fn pieces<'a>(data: &'a [u8], sizes: &[u32]) -> Option<Vec<&'a [u8]>> {
    let mut at = 0usize;
    let mut out = Vec::with_capacity(sizes.len());
    for &n in sizes {
        let end = at.checked_add(n as usize)?;
        out.push(data.get(at..end)?);
        at = end;
    }
    (at == data.len()).then_some(out)
}

// descriptor.proto, as far as a schema needs it.
#[derive(Clone, PartialEq, prost::Message)]
struct FileDescriptorSet {
    #[prost(message, repeated, tag = "1")]
    file: Vec<FileDescriptorProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct FileDescriptorProto {
    #[prost(string, optional, tag = "1")]
    name: Option<String>,
    #[prost(string, optional, tag = "2")]
    package: Option<String>,
    #[prost(message, repeated, tag = "4")]
    message_type: Vec<DescriptorProto>,
    #[prost(string, optional, tag = "12")]
    syntax: Option<String>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct DescriptorProto {
    #[prost(string, optional, tag = "1")]
    name: Option<String>,
    #[prost(message, repeated, tag = "2")]
    field: Vec<FieldDescriptorProto>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct FieldDescriptorProto {
    #[prost(string, optional, tag = "1")]
    name: Option<String>,
    #[prost(int32, optional, tag = "3")]
    number: Option<i32>,
    #[prost(int32, optional, tag = "4")]
    label: Option<i32>,
    #[prost(int32, optional, tag = "5")]
    r#type: Option<i32>,
    #[prost(string, optional, tag = "6")]
    type_name: Option<String>,
}

const LABEL_OPTIONAL: i32 = 1;
const LABEL_REPEATED: i32 = 3;
const TYPE_UINT64: i32 = 4;
const TYPE_BYTES: i32 = 12;
const TYPE_UINT32: i32 = 13;

fn field(name: &str, number: i32, ty: i32) -> FieldDescriptorProto {
    FieldDescriptorProto {
        name: Some(name.into()),
        number: Some(number),
        label: Some(LABEL_OPTIONAL),
        r#type: Some(ty),
        type_name: None,
    }
}

/// A repeated scalar (packed, as proto3 packs them).
fn repeated(name: &str, number: i32, ty: i32) -> FieldDescriptorProto {
    FieldDescriptorProto {
        label: Some(LABEL_REPEATED),
        ..field(name, number, ty)
    }
}

fn message(name: &str, field: Vec<FieldDescriptorProto>) -> DescriptorProto {
    DescriptorProto {
        name: Some(name.into()),
        field,
    }
}

/// The schema data of the protobuf channels: `relax/recorder.proto` as a `FileDescriptorSet`.
pub fn descriptor_set() -> Vec<u8> {
    FileDescriptorSet {
        file: vec![FileDescriptorProto {
            name: Some("relax/recorder.proto".into()),
            package: Some("relax".into()),
            message_type: vec![
                message(
                    "LidarInputBatch",
                    vec![
                        field("t0_us", 1, TYPE_UINT64),
                        repeated("dt_us", 2, TYPE_UINT64),
                        repeated("event", 3, TYPE_UINT32),
                        repeated("size", 4, TYPE_UINT32),
                        field("data", 5, TYPE_BYTES),
                        field("planes", 6, TYPE_UINT32),
                    ],
                ),
                message(
                    "MavlinkInBatch",
                    vec![
                        field("t0_us", 1, TYPE_UINT64),
                        repeated("dt_us", 2, TYPE_UINT64),
                        repeated("seq_step", 3, TYPE_UINT64),
                        repeated("size", 4, TYPE_UINT32),
                        field("data", 5, TYPE_BYTES),
                        field("seq0", 6, TYPE_UINT64),
                    ],
                ),
                message(
                    "MavlinkOutBatch",
                    vec![
                        field("t0_us", 1, TYPE_UINT64),
                        repeated("dt_us", 2, TYPE_UINT64),
                        repeated("size", 4, TYPE_UINT32),
                        field("data", 5, TYPE_BYTES),
                    ],
                ),
            ],
            syntax: Some("proto3".into()),
        }],
    }
    .encode_to_vec()
}

/// The message names [`descriptor_set`] holds.
pub const MESSAGES: &[&str] = &[
    "relax.LidarInputBatch",
    "relax.MavlinkInBatch",
    "relax.MavlinkOutBatch",
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_batch_round_trips_and_the_descriptor_names_its_messages() {
        let b = MavlinkInBatch {
            t0_us: 1_000_000,
            dt_us: vec![1, 0, 5],
            seq_step: vec![1, 3, 1],
            size: vec![2, 1, 0],
            data: vec![0xFD, 1, 2],
            seq0: 7,
        };
        assert_eq!(MavlinkInBatch::decode(&*b.encode_to_vec()).unwrap(), b);
        assert_eq!(
            absolute(b.t0_us, &b.dt_us),
            [1_000_001, 1_000_001, 1_000_006]
        );
        let cut: &[&[u8]] = &[&[0xFD, 1], &[2], &[]];
        assert_eq!(pieces(&b.data, &b.size).as_deref(), Some(cut));
        assert_eq!(pieces(&b.data, &[1, 1]), None);
        for len in [0, 1, 4, 5, 6, 23] {
            let data: Vec<u8> = (0..len).collect();
            let planes = to_planes(&data, LIDAR_PLANES);
            assert_eq!(from_planes(&planes, LIDAR_PLANES), data, "{len} bytes");
        }
        assert_eq!(to_planes(&[1, 2, 3, 4, 5, 6, 7], 5), [1, 6, 2, 7, 3, 4, 5]);
        let set = FileDescriptorSet::decode(&*descriptor_set()).unwrap();
        let names: Vec<String> = set.file[0]
            .message_type
            .iter()
            .map(|m| format!("relax.{}", m.name.clone().unwrap()))
            .collect();
        assert_eq!(names, MESSAGES);
    }
}
