//! The raw channels in protobuf (schema encoding `protobuf`: a `FileDescriptorSet`; message
//! encoding `protobuf`). The serial bytes and MAVLink frames are most of a recording; as
//! base64 in JSON they compressed to about twice their binary size.
//!
//! `relax/recorder.proto`, which [`descriptor_set`] describes. Times are microseconds on the
//! flight's clock: a batch's `t0_us`, and each event's `dt_us` after the one before it (the
//! first: after `t0_us`), which compress far better than whole stamps.
//!
//! ```text
//! syntax = "proto3";
//! package relax;
//! message LidarInput { uint64 dt_us = 1; uint32 event = 2; bytes data = 3; }
//! message LidarInputBatch { repeated LidarInput events = 1; uint64 t0_us = 2; }
//! message MavlinkIn { uint64 seq = 1; uint64 dt_us = 2; uint32 msg_id = 3; string name = 4; bytes data = 5; }
//! message MavlinkInBatch { repeated MavlinkIn events = 1; uint64 t0_us = 2; }
//! message MavlinkOut { uint64 dt_us = 2; uint32 msg_id = 3; string name = 4; bytes data = 5; }
//! message MavlinkOutBatch { repeated MavlinkOut events = 1; uint64 t0_us = 2; }
//! ```

use prost::Message as _;

/// [`LidarInput::event`]: bytes read from the port (`data`).
pub const LIDAR_BYTES: u32 = 0;
/// [`LidarInput::event`]: the session started.
pub const LIDAR_START: u32 = 1;
/// [`LidarInput::event`]: the session's timer.
pub const LIDAR_TIMEOUT: u32 = 2;
/// [`LidarInput::event`]: the session stopped.
pub const LIDAR_STOP: u32 = 3;

/// One input of the lidar session.
#[derive(Clone, PartialEq, prost::Message)]
pub struct LidarInput {
    /// Microseconds after the event before it in the batch (the first: after `t0_us`).
    #[prost(uint64, tag = "1")]
    pub dt_us: u64,
    /// What: [`LIDAR_BYTES`], [`LIDAR_START`], [`LIDAR_TIMEOUT`] or [`LIDAR_STOP`].
    #[prost(uint32, tag = "2")]
    pub event: u32,
    /// The bytes read, for [`LIDAR_BYTES`].
    #[prost(bytes = "vec", tag = "3")]
    pub data: Vec<u8>,
}

/// The lidar session's inputs of one batch.
#[derive(Clone, PartialEq, prost::Message)]
pub struct LidarInputBatch {
    /// In order.
    #[prost(message, repeated, tag = "1")]
    pub events: Vec<LidarInput>,
    /// The batch's start, microseconds on the flight's clock.
    #[prost(uint64, tag = "2")]
    pub t0_us: u64,
}

/// One MAVLink frame from the autopilot, as read.
#[derive(Clone, PartialEq, prost::Message)]
pub struct MavlinkIn {
    /// Its number among the core's inputs (shared with /relax/input).
    #[prost(uint64, tag = "1")]
    pub seq: u64,
    /// Microseconds after the event before it in the batch (the first: after `t0_us`).
    #[prost(uint64, tag = "2")]
    pub dt_us: u64,
    /// The message id.
    #[prost(uint32, tag = "3")]
    pub msg_id: u32,
    /// The message's name.
    #[prost(string, tag = "4")]
    pub name: String,
    /// The whole frame.
    #[prost(bytes = "vec", tag = "5")]
    pub data: Vec<u8>,
}

/// The MAVLink frames of one batch.
#[derive(Clone, PartialEq, prost::Message)]
pub struct MavlinkInBatch {
    /// In order.
    #[prost(message, repeated, tag = "1")]
    pub events: Vec<MavlinkIn>,
    /// The batch's start, microseconds on the flight's clock.
    #[prost(uint64, tag = "2")]
    pub t0_us: u64,
}

/// One MAVLink frame to the autopilot.
#[derive(Clone, PartialEq, prost::Message)]
pub struct MavlinkOut {
    /// Microseconds after the event before it in the batch (the first: after `t0_us`).
    #[prost(uint64, tag = "2")]
    pub dt_us: u64,
    /// The message id.
    #[prost(uint32, tag = "3")]
    pub msg_id: u32,
    /// The message's name.
    #[prost(string, tag = "4")]
    pub name: String,
    /// The whole frame.
    #[prost(bytes = "vec", tag = "5")]
    pub data: Vec<u8>,
}

/// The MAVLink frames to the autopilot of one batch.
#[derive(Clone, PartialEq, prost::Message)]
pub struct MavlinkOutBatch {
    /// In order.
    #[prost(message, repeated, tag = "1")]
    pub events: Vec<MavlinkOut>,
    /// The batch's start, microseconds on the flight's clock.
    #[prost(uint64, tag = "2")]
    pub t0_us: u64,
}

/// Turns a batch's relative times back into times on the flight's clock.
pub fn absolute(t0_us: u64, dts: impl IntoIterator<Item = u64>) -> Vec<u64> {
    let mut t = t0_us;
    dts.into_iter()
        .map(|dt| {
            t = t.saturating_add(dt);
            t
        })
        .collect()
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
const TYPE_STRING: i32 = 9;
const TYPE_MESSAGE: i32 = 11;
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

fn repeated(name: &str, number: i32, message: &str) -> FieldDescriptorProto {
    FieldDescriptorProto {
        label: Some(LABEL_REPEATED),
        type_name: Some(format!(".relax.{message}")),
        ..field(name, number, TYPE_MESSAGE)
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
                    "LidarInput",
                    vec![
                        field("dt_us", 1, TYPE_UINT64),
                        field("event", 2, TYPE_UINT32),
                        field("data", 3, TYPE_BYTES),
                    ],
                ),
                message(
                    "LidarInputBatch",
                    vec![
                        repeated("events", 1, "LidarInput"),
                        field("t0_us", 2, TYPE_UINT64),
                    ],
                ),
                message(
                    "MavlinkIn",
                    vec![
                        field("seq", 1, TYPE_UINT64),
                        field("dt_us", 2, TYPE_UINT64),
                        field("msg_id", 3, TYPE_UINT32),
                        field("name", 4, TYPE_STRING),
                        field("data", 5, TYPE_BYTES),
                    ],
                ),
                message(
                    "MavlinkInBatch",
                    vec![
                        repeated("events", 1, "MavlinkIn"),
                        field("t0_us", 2, TYPE_UINT64),
                    ],
                ),
                message(
                    "MavlinkOut",
                    vec![
                        field("dt_us", 2, TYPE_UINT64),
                        field("msg_id", 3, TYPE_UINT32),
                        field("name", 4, TYPE_STRING),
                        field("data", 5, TYPE_BYTES),
                    ],
                ),
                message(
                    "MavlinkOutBatch",
                    vec![
                        repeated("events", 1, "MavlinkOut"),
                        field("t0_us", 2, TYPE_UINT64),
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
    "relax.LidarInput",
    "relax.LidarInputBatch",
    "relax.MavlinkIn",
    "relax.MavlinkInBatch",
    "relax.MavlinkOut",
    "relax.MavlinkOutBatch",
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_batch_round_trips_and_the_descriptor_names_its_messages() {
        let b = MavlinkInBatch {
            t0_us: 1_000_000,
            events: vec![MavlinkIn {
                seq: 3,
                dt_us: 1,
                msg_id: 30,
                name: "ATTITUDE".into(),
                data: vec![0xFD, 1, 2],
            }],
        };
        assert_eq!(MavlinkInBatch::decode(&*b.encode_to_vec()).unwrap(), b);
        let set = FileDescriptorSet::decode(&*descriptor_set()).unwrap();
        let names: Vec<String> = set.file[0]
            .message_type
            .iter()
            .map(|m| format!("relax.{}", m.name.clone().unwrap()))
            .collect();
        assert_eq!(names, MESSAGES);
    }
}
