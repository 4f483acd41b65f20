//! The recording's channels: their topics and their JSON schemas (schema encoding
//! `jsonschema`, message encoding `json`; the raw lidar and MAVLink input channels are protobuf,
//! [`super::proto`]). Where Foxglove has a well-known schema the channel
//! uses it by name (`foxglove.LaserScan`, ...), so its panels show the channel as it is; the
//! rest are relax's own (`relax.*`). Bytes are base64 strings, as Foxglove's JSON schemas give
//! them (`contentEncoding: base64`).
//!
//! Frames: `local` is PX4's local frame (ENU, the EKF's origin), `map` the survey map's (local
//! shifted by `planning.map_origin_in_local_m`), `base_link` the vehicle (FLU), `base_level` the
//! vehicle's position with its heading alone (the levelled scan's frame), `base_localized` the
//! localizer's pose of the vehicle in the map.

use serde_json::{Value, json};

/// A channel of the recording.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Channel {
    /// Its topic.
    pub topic: &'static str,
    /// Its schema's name.
    pub schema: &'static str,
    /// What it holds, for `relax replay --help`-like listings and docs/recorder.md.
    pub what: &'static str,
}

/// The flight core's inputs other than MAVLink and lidar bytes (scans, timers, re-plan
/// results, the operator's stop), in order: replay feeds them back.
pub const INPUT: &str = "/relax/input";
/// Raw MAVLink frames from the autopilot.
pub const MAVLINK_IN: &str = "/relax/mavlink/in";
/// Raw MAVLink frames to the autopilot.
pub const MAVLINK_OUT: &str = "/relax/mavlink/out";
/// The lidar session's inputs: raw serial bytes, start, timers, stop.
pub const LIDAR_RAW: &str = "/relax/lidar/raw";
/// The levelled scan.
pub const SCAN: &str = "/scan";
/// The vehicle's pose from the autopilot.
pub const VEHICLE_POSE: &str = "/vehicle/pose";
/// The vehicle's other telemetry (velocity, armed, mode, landed state, battery).
pub const VEHICLE: &str = "/relax/vehicle";
/// Frame transforms: local to base_link and base_level with each pose, local to map.
pub const TF: &str = "/tf";
/// The localizer's pose in the map.
pub const LOCALIZER_POSE: &str = "/localizer/pose";
/// The survey map the mission was planned on.
pub const MAP: &str = "/map";
/// Localization mode: the map localized in.
pub const LOCALIZATION_MAP: &str = "/localization_map";
/// The route still to fly: planned before takeoff, then each re-plan.
pub const ROUTE: &str = "/route";
/// The navigator's observation.
pub const OBSERVATION: &str = "/relax/observation";
/// A learned policy's Q-values.
pub const Q_VALUES: &str = "/relax/q_values";
/// The chosen and the flown (shielded) action.
pub const ACTION: &str = "/relax/action";
/// The offboard setpoint streamed to PX4.
pub const SETPOINT: &str = "/relax/setpoint";
/// Mission phase changes.
pub const PHASE: &str = "/relax/phase";
/// Status lines of severity warning or worse (failsafes, aborts, hand-backs).
pub const FAILSAFE: &str = "/relax/failsafe";
/// Every status line relaxd logs.
pub const LOG: &str = "/log";
/// The recorder's own counters (records written, dropped on a full queue).
pub const RECORDER: &str = "/relax/recorder";

/// Every channel, in the order the writer adds them.
pub const CHANNELS: &[Channel] = &[
    Channel {
        topic: INPUT,
        schema: "relax.InputBatch",
        what: "the core's inputs besides MAVLink and lidar bytes: scans, timers, re-plan results, stops",
    },
    Channel {
        topic: MAVLINK_IN,
        schema: "relax.MavlinkInBatch",
        what: "raw MAVLink 2 frames from PX4, as read",
    },
    Channel {
        topic: MAVLINK_OUT,
        schema: "relax.MavlinkOutBatch",
        what: "raw MAVLink 2 frames to PX4",
    },
    Channel {
        topic: LIDAR_RAW,
        schema: "relax.LidarInputBatch",
        what: "the lidar session's inputs: raw serial bytes, its start, timers and stop",
    },
    Channel {
        topic: SCAN,
        schema: "foxglove.LaserScan",
        what: "each revolution levelled (1 degree bins, in base_level)",
    },
    Channel {
        topic: VEHICLE_POSE,
        schema: "foxglove.PoseInFrame",
        what: "the autopilot's pose of the vehicle, in local (10 Hz)",
    },
    Channel {
        topic: VEHICLE,
        schema: "relax.Vehicle",
        what: "velocity, armed, mode, landed state, battery (10 Hz)",
    },
    Channel {
        topic: TF,
        schema: "foxglove.FrameTransform",
        what: "local -> base_link, local -> base_level with each pose; local -> map; map -> base_localized with each match",
    },
    Channel {
        topic: LOCALIZER_POSE,
        schema: "foxglove.PoseInFrame",
        what: "localization mode: the matched pose, in map",
    },
    Channel {
        topic: MAP,
        schema: "foxglove.Grid",
        what: "the survey map (0 free, 100 occupied, 255 unknown), in map",
    },
    Channel {
        topic: LOCALIZATION_MAP,
        schema: "foxglove.Grid",
        what: "localization mode: the map localized in, in map",
    },
    Channel {
        topic: ROUTE,
        schema: "foxglove.SceneUpdate",
        what: "the route still to fly, as a line in local: the plan, then each re-plan",
    },
    Channel {
        topic: OBSERVATION,
        schema: "relax.Observation",
        what: "what the policy saw: direction to the target, the 8 sectors (filtered and raw)",
    },
    Channel {
        topic: Q_VALUES,
        schema: "relax.QValues",
        what: "a learned policy's Q-values per action",
    },
    Channel {
        topic: ACTION,
        schema: "relax.Action",
        what: "the policy's choice and the action flown after the shield",
    },
    Channel {
        topic: SETPOINT,
        schema: "relax.Setpoint",
        what: "the offboard setpoint streamed to PX4, whenever it changes",
    },
    Channel {
        topic: PHASE,
        schema: "relax.Phase",
        what: "mission phase changes",
    },
    Channel {
        topic: FAILSAFE,
        schema: "relax.Failsafe",
        what: "status lines of severity warning or worse",
    },
    Channel {
        topic: LOG,
        schema: "foxglove.Log",
        what: "every status line relaxd logs",
    },
    Channel {
        topic: RECORDER,
        schema: "relax.RecorderStats",
        what: "the recorder's counters: records written, dropped on a full queue",
    },
];

/// The channels whose messages replay regenerates and compares.
pub const COMPARED: &[&str] = &[
    PHASE,
    ACTION,
    SETPOINT,
    Q_VALUES,
    OBSERVATION,
    ROUTE,
    LOG,
    MAVLINK_OUT,
];

fn obj(title: &str, props: Value) -> Value {
    json!({"title": title, "type": "object", "properties": props})
}

fn time() -> Value {
    obj(
        "time",
        json!({"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}),
    )
}

fn num() -> Value {
    json!({"type": "number"})
}

fn int() -> Value {
    json!({"type": "integer"})
}

fn string() -> Value {
    json!({"type": "string"})
}

fn bytes() -> Value {
    json!({"type": "string", "contentEncoding": "base64"})
}

fn array(items: Value) -> Value {
    json!({"type": "array", "items": items})
}

fn vec3() -> Value {
    obj(
        "foxglove.Vector3",
        json!({"x": num(), "y": num(), "z": num()}),
    )
}

fn quat() -> Value {
    obj(
        "foxglove.Quaternion",
        json!({"x": num(), "y": num(), "z": num(), "w": num()}),
    )
}

fn pose() -> Value {
    obj(
        "foxglove.Pose",
        json!({"position": vec3(), "orientation": quat()}),
    )
}

fn color() -> Value {
    obj(
        "foxglove.Color",
        json!({"r": num(), "g": num(), "b": num(), "a": num()}),
    )
}

/// Whether the schema named `name` is protobuf ([`super::proto`]); the rest are JSON schemas.
pub fn is_protobuf(name: &str) -> bool {
    super::proto::MESSAGES.contains(&name)
}

/// A channel's schema encoding, schema data and message encoding.
pub fn encoding(name: &str) -> (&'static str, Vec<u8>, &'static str) {
    if is_protobuf(name) {
        ("protobuf", super::proto::descriptor_set(), "protobuf")
    } else {
        let s = schema(name).unwrap_or_else(|| panic!("{name} has no schema"));
        ("jsonschema", s.to_string().into_bytes(), "json")
    }
}

/// The JSON schema of the schema named `name` (one of [`CHANNELS`]' JSON schemas).
pub fn schema(name: &str) -> Option<Value> {
    let props = match name {
        "foxglove.LaserScan" => json!({
            "timestamp": time(), "frame_id": string(), "pose": pose(),
            "start_angle": num(), "end_angle": num(),
            "ranges": array(num()), "intensities": array(num()),
        }),
        "foxglove.PoseInFrame" => {
            json!({"timestamp": time(), "frame_id": string(), "pose": pose()})
        }
        "foxglove.FrameTransform" => json!({
            "timestamp": time(), "parent_frame_id": string(), "child_frame_id": string(),
            "translation": vec3(), "rotation": quat(),
        }),
        "foxglove.Grid" => json!({
            "timestamp": time(), "frame_id": string(), "pose": pose(),
            "column_count": int(),
            "cell_size": obj("foxglove.Vector2", json!({"x": num(), "y": num()})),
            "row_stride": int(), "cell_stride": int(),
            "fields": array(obj("foxglove.PackedElementField", json!({
                "name": string(), "offset": int(), "type": int(),
            }))),
            "data": bytes(),
        }),
        "foxglove.SceneUpdate" => {
            let line = obj(
                "foxglove.LinePrimitive",
                json!({
                    "type": int(), "pose": pose(), "thickness": num(), "scale_invariant": {"type": "boolean"},
                    "points": array(vec3()), "color": color(), "colors": array(color()),
                    "indices": array(int()),
                }),
            );
            let entity = obj(
                "foxglove.SceneEntity",
                json!({
                    "timestamp": time(), "frame_id": string(), "id": string(),
                    "lifetime": obj("duration", json!({"sec": int(), "nsec": int()})),
                    "frame_locked": {"type": "boolean"},
                    "metadata": array(obj("foxglove.KeyValuePair", json!({"key": string(), "value": string()}))),
                    "lines": array(line),
                }),
            );
            json!({
                "deletions": array(obj("foxglove.SceneEntityDeletion", json!({
                    "timestamp": time(), "type": int(), "id": string(),
                }))),
                "entities": array(entity),
            })
        }
        "foxglove.Log" => json!({
            "timestamp": time(), "level": int(), "message": string(), "name": string(),
            "file": string(), "line": int(),
        }),
        // The inputs come in batches (`encode::BATCH`); `seq` orders the core's inputs across
        // /relax/input and /relax/mavlink/in (`proto::MavlinkIn`), `t_us` is each one's time
        // (the flight's clock).
        "relax.InputBatch" => json!({"events": array(obj("relax.Input", json!({
            "seq": int(), "t_us": int(),
            "kind": {"type": "string", "enum": ["scan", "timer", "replan_done", "replan_lost", "abort", "map_save", "shutdown_mapping"]},
            "stamp_us": int(), "samples": int(), "why": string(),
        })))}),

        "relax.Vehicle" => json!({
            "velocity": vec3(), "roll": num(), "pitch": num(), "yaw": num(), "yaw_rate": num(),
            "armed": {"type": "boolean"}, "mode": string(), "landed": string(), "battery_pct": num(),
        }),
        "relax.Observation" => json!({
            "direction": array(num()), "sectors": array(num()), "raw_sectors": array(num()),
            "distance_to_target_m": num(),
        }),
        "relax.QValues" => json!({"values": array(num()), "best": int()}),
        "relax.Action" => json!({
            "chosen": int(), "flown": int(),
            "shield": {"type": "string", "enum": ["off", "passed", "replaced", "held"]},
            "final_approach": {"type": "boolean"}, "reached": {"type": "boolean"},
        }),
        "relax.Setpoint" => json!({
            "kind": {"type": "string", "enum": ["position", "velocity", "none"]},
            "position": vec3(), "velocity": vec3(), "yaw": num(),
        }),
        "relax.Phase" => json!({"phase": string()}),
        "relax.Failsafe" => json!({"severity": string(), "text": string()}),
        "relax.RecorderStats" => json!({"records": int(), "dropped": int(), "bytes": int()}),
        _ => return None,
    };
    let mut v = obj(name, props);
    v["$comment"] = json!("written by relax's flight recorder");
    Some(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_channel_has_a_schema_and_a_unique_topic() {
        let mut topics = std::collections::HashSet::new();
        for c in CHANNELS {
            assert!(
                schema(c.schema).is_some() || is_protobuf(c.schema),
                "{} has no schema",
                c.schema
            );
            assert!(topics.insert(c.topic), "{} twice", c.topic);
        }
        for t in COMPARED {
            assert!(topics.contains(t), "{t} is compared but not a channel");
        }
    }
}
