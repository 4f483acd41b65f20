//! [`Encoder`]: records into the channels' JSON messages. The writer and replay share it, so a
//! replayed output compares with the recorded one byte for byte.

use super::proto;
use super::record::{FlightSetup, LidarInput, Record};
use super::schema as ch;
use crate::mapping::map_file::{Cell, MapImage};
use crate::msg::{Pose2, Scan, Setpoint, Severity, VehicleState};
use crate::navigator::{NavDecision, NavigatorOptions, ShieldVerdict};
use crate::perception::{LevelOptions, LevelSample, ScanMotion, drop_speckle, level_into};
use crate::time::Timestamp;
use base64::Engine as _;
use nalgebra::UnitQuaternion;
use prost::Message as _;
use serde_json::{Value, json};

/// Bins of the levelled scan: one per degree.
pub const SCAN_BINS: usize = 360;

/// One encoded message: its topic, log time and JSON.
pub type Encoded = (&'static str, Timestamp, Vec<u8>);

/// The inputs' channels batch their events: one message holds at most this much flight time
/// (and [`BATCH_EVENTS`] events). A message of its own per MAVLink frame or serial read would
/// cost MCAP's record header and index entry, about 28 bytes compressed, 500 times a second.
pub const BATCH: std::time::Duration = std::time::Duration::from_millis(100);

/// At most this many events in one batch.
pub const BATCH_EVENTS: usize = 512;

/// One event of a columnar batch: its time step, a number of its own (the lidar event, the
/// input number's step), and its bytes.
struct Column {
    dt_us: u64,
    number: u64,
    bytes: Vec<u8>,
}

fn columns(events: Vec<Column>) -> (Vec<u64>, Vec<u64>, Vec<u32>, Vec<u8>) {
    let mut dt = Vec::with_capacity(events.len());
    let mut number = Vec::with_capacity(events.len());
    let mut size = Vec::with_capacity(events.len());
    let mut data = Vec::new();
    for e in events {
        dt.push(e.dt_us);
        number.push(e.number);
        size.push(e.bytes.len() as u32);
        data.extend_from_slice(&e.bytes);
    }
    (dt, number, size, data)
}

/// Events waiting for their batch's message.
struct Batch<T> {
    first: Timestamp,
    last: Timestamp,
    events: Vec<T>,
}

impl<T> Default for Batch<T> {
    fn default() -> Self {
        Batch {
            first: Timestamp::ZERO,
            last: Timestamp::ZERO,
            events: Vec::new(),
        }
    }
}

impl<T> Batch<T> {
    /// Whether the batch must go out before an event at `at` joins it.
    fn due(&self, at: Timestamp) -> bool {
        !self.events.is_empty()
            && (at.since(self.first) >= BATCH || self.events.len() >= BATCH_EVENTS)
    }

    /// Microseconds from the event before (or the batch's start) to one at `at`, which joins.
    fn dt(&mut self, at: Timestamp) -> u64 {
        if self.events.is_empty() {
            self.first = at;
            self.last = at;
        }
        let dt = at.0.saturating_sub(self.last.0);
        self.last = self.last.max(at);
        dt
    }

    fn push(&mut self, at: Timestamp, event: T) {
        self.dt(at);
        self.events.push(event);
    }
}

/// Turns records into messages. Built from the flight's setup: the navigator's levelling
/// options for the scan, the map frame's place in the local frame.
pub struct Encoder {
    nav: NavigatorOptions,
    level: LevelOptions,
    levelled: Vec<LevelSample>,
    /// Pending batches.
    lidar: Batch<Column>,
    mavlink: Batch<Column>,
    mavlink_out: Batch<Column>,
    inputs: Batch<Value>,
    /// The core's inputs so far (MAVLink frames and the rest share one count, so that replay
    /// puts them back in order).
    seq: u64,
    /// The number the open MAVLink batch counts from, and the last frame's in it.
    mavlink_seq0: u64,
    mavlink_seq: u64,
}

impl std::fmt::Debug for Encoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Encoder").finish_non_exhaustive()
    }
}

fn time(at: Timestamp) -> Value {
    json!({"sec": at.0 / 1_000_000, "nsec": (at.0 % 1_000_000) * 1000})
}

fn vec3(x: f64, y: f64, z: f64) -> Value {
    json!({"x": x, "y": y, "z": z})
}

fn quat(q: UnitQuaternion<f64>) -> Value {
    json!({"x": q.i, "y": q.j, "z": q.k, "w": q.w})
}

fn yaw_quat(yaw: f64) -> Value {
    quat(UnitQuaternion::from_euler_angles(0.0, 0.0, yaw))
}

fn b64(bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

fn to_json(v: &Value) -> Vec<u8> {
    serde_json::to_vec(v).expect("a JSON value serialises")
}

/// `x` to `1 / scale`: what is only looked at (the scan, the poses) keeps the digits that
/// mean something, and compresses by a third better.
fn round(x: f64, scale: f64) -> f64 {
    (x * scale).round() / scale
}

fn quat_rounded(q: UnitQuaternion<f64>) -> Value {
    let r = |v: f64| round(v, 1e5);
    json!({"x": r(q.i), "y": r(q.j), "z": r(q.k), "w": r(q.w)})
}

/// The lower-case name of a severity, as the failsafe channel gives it.
pub fn severity_name(s: Severity) -> &'static str {
    match s {
        Severity::Emergency => "emergency",
        Severity::Alert => "alert",
        Severity::Critical => "critical",
        Severity::Error => "error",
        Severity::Warning => "warning",
        Severity::Notice => "notice",
        Severity::Info => "info",
        Severity::Debug => "debug",
    }
}

/// foxglove.Log's level for a severity (1 debug, 2 info, 3 warning, 4 error, 5 fatal).
fn log_level(s: Severity) -> u8 {
    match s {
        Severity::Emergency | Severity::Alert => 5,
        Severity::Critical | Severity::Error => 4,
        Severity::Warning => 3,
        Severity::Notice | Severity::Info => 2,
        Severity::Debug => 1,
    }
}

/// A map as a foxglove.Grid in the `map` frame: one byte per cell, 0 free, 100 occupied, 255
/// unknown (ROS's occupancy values), rows from the bottom. [`grid_to_map`] reads it back.
pub fn map_grid(at: Timestamp, map: &MapImage) -> Value {
    let data: Vec<u8> = map
        .cells
        .iter()
        .map(|c| match c {
            Cell::Free => 0,
            Cell::Occupied => 100,
            Cell::Unknown => 255,
        })
        .collect();
    json!({
        "timestamp": time(at),
        "frame_id": "map",
        "pose": {
            "position": vec3(map.origin[0], map.origin[1], 0.0),
            "orientation": yaw_quat(map.origin[2]),
        },
        "column_count": map.width,
        "cell_size": {"x": map.resolution, "y": map.resolution},
        "row_stride": map.width,
        "cell_stride": 1,
        "fields": [{"name": "occupancy", "offset": 0, "type": 1}],
        "data": b64(&data),
    })
}

/// The map of a foxglove.Grid written by [`map_grid`]; `Err` names what does not fit.
pub fn grid_to_map(v: &Value) -> Result<MapImage, String> {
    let width = v["column_count"]
        .as_u64()
        .filter(|&w| w > 0)
        .ok_or("no column_count")?;
    let resolution = v["cell_size"]["x"]
        .as_f64()
        .filter(|r| *r > 0.0)
        .ok_or("no cell_size")?;
    let p = &v["pose"]["position"];
    let o = &v["pose"]["orientation"];
    let (x, y) = (
        p["x"].as_f64().ok_or("no pose")?,
        p["y"].as_f64().ok_or("no pose")?,
    );
    let q = nalgebra::Quaternion::new(
        o["w"].as_f64().unwrap_or(1.0),
        o["x"].as_f64().unwrap_or(0.0),
        o["y"].as_f64().unwrap_or(0.0),
        o["z"].as_f64().unwrap_or(0.0),
    );
    let yaw = UnitQuaternion::from_quaternion(q).euler_angles().2;
    let data = base64::engine::general_purpose::STANDARD
        .decode(v["data"].as_str().ok_or("no data")?)
        .map_err(|e| format!("data is not base64: {e}"))?;
    if !(data.len() as u64).is_multiple_of(width) {
        return Err(format!("{} cells do not fill rows of {width}", data.len()));
    }
    let cells = data
        .iter()
        .map(|&b| match b {
            0 => Cell::Free,
            100 => Cell::Occupied,
            _ => Cell::Unknown,
        })
        .collect();
    Ok(MapImage {
        width: width as u32,
        height: (data.len() as u64 / width) as u32,
        resolution,
        origin: [x, y, yaw],
        cells,
    })
}

/// The id, system, component and sequence of a raw MAVLink frame (v1 or v2).
pub fn frame_fields(frame: &[u8]) -> Option<(u32, u8, u8, u8)> {
    match frame.first()? {
        0xFD if frame.len() >= 10 => Some((
            u32::from(frame[7]) | u32::from(frame[8]) << 8 | u32::from(frame[9]) << 16,
            frame[5],
            frame[6],
            frame[4],
        )),
        0xFE if frame.len() >= 6 => Some((u32::from(frame[5]), frame[3], frame[4], frame[2])),
        _ => None,
    }
}

fn shield_name(v: ShieldVerdict) -> &'static str {
    match v {
        ShieldVerdict::Off => "off",
        ShieldVerdict::Passed => "passed",
        ShieldVerdict::Replaced => "replaced",
        ShieldVerdict::Held => "held",
    }
}

/// The local frame's transform to the map frame: the map is the local frame shifted by `origin`.
pub fn map_transform(at: Timestamp, origin: [f64; 2]) -> Value {
    json!({
        "timestamp": time(at),
        "parent_frame_id": "local",
        "child_frame_id": "map",
        "translation": vec3(origin[0], origin[1], 0.0),
        "rotation": yaw_quat(0.0),
    })
}

impl Encoder {
    /// An encoder for a flight built from `setup`.
    pub fn new(setup: &FlightSetup) -> Self {
        let nav = setup.config.navigator.clone();
        Encoder {
            level: nav.level_options(),
            nav,
            levelled: Vec::with_capacity(1024),
            lidar: Batch::default(),
            mavlink: Batch::default(),
            mavlink_out: Batch::default(),
            inputs: Batch::default(),
            seq: 0,
            mavlink_seq0: 0,
            mavlink_seq: 0,
        }
    }

    fn emit_lidar(&mut self, out: &mut Vec<Encoded>) {
        let (dt_us, event, size, data) = columns(std::mem::take(&mut self.lidar.events));
        let b = proto::LidarInputBatch {
            t0_us: self.lidar.first.0,
            dt_us,
            event: event.into_iter().map(|e| e as u32).collect(),
            size,
            data: proto::to_planes(&data, proto::LIDAR_PLANES),
            planes: proto::LIDAR_PLANES,
        };
        out.push((ch::LIDAR_RAW, self.lidar.first, b.encode_to_vec()));
    }

    fn emit_mavlink(&mut self, out: &mut Vec<Encoded>) {
        let (dt_us, seq_step, size, data) = columns(std::mem::take(&mut self.mavlink.events));
        let b = proto::MavlinkInBatch {
            t0_us: self.mavlink.first.0,
            dt_us,
            seq_step,
            size,
            data,
            seq0: self.mavlink_seq0,
        };
        out.push((ch::MAVLINK_IN, self.mavlink.first, b.encode_to_vec()));
    }

    fn emit_mavlink_out(&mut self, out: &mut Vec<Encoded>) {
        let (dt_us, _, size, data) = columns(std::mem::take(&mut self.mavlink_out.events));
        let b = proto::MavlinkOutBatch {
            t0_us: self.mavlink_out.first.0,
            dt_us,
            size,
            data,
        };
        out.push((ch::MAVLINK_OUT, self.mavlink_out.first, b.encode_to_vec()));
    }

    fn emit_inputs(&mut self, out: &mut Vec<Encoded>) {
        let events = std::mem::take(&mut self.inputs.events);
        out.push((
            ch::INPUT,
            self.inputs.first,
            to_json(&json!({ "events": events })),
        ));
    }

    /// The pending batches as messages (before a flush, a rotation, the end).
    pub fn flush_batches(&mut self, out: &mut Vec<Encoded>) {
        if !self.lidar.events.is_empty() {
            self.emit_lidar(out);
        }
        if !self.mavlink.events.is_empty() {
            self.emit_mavlink(out);
        }
        if !self.mavlink_out.events.is_empty() {
            self.emit_mavlink_out(out);
        }
        if !self.inputs.events.is_empty() {
            self.emit_inputs(out);
        }
    }

    /// The next number among the core's inputs.
    fn next_seq(&mut self) -> u64 {
        self.seq += 1;
        self.seq - 1
    }

    /// An input of the core besides MAVLink: numbered, stamped, batched.
    fn core_input(&mut self, at: Timestamp, mut event: Value, out: &mut Vec<Encoded>) {
        event["seq"] = json!(self.next_seq());
        event["t_us"] = json!(at.0);
        if self.inputs.due(at) {
            self.emit_inputs(out);
        }
        self.inputs.push(at, event);
    }

    /// What opens every file of a flight: the maps and the map frame.
    pub fn setup_messages(&self, at: Timestamp, setup: &FlightSetup) -> Vec<Encoded> {
        let mut out = Vec::new();
        let origin = match &setup.planner {
            Some(planner) => planner.planning().map_origin_in_local_m,
            None => setup.config.planning.map_origin_in_local_m,
        };
        out.push((ch::TF, at, to_json(&map_transform(at, origin))));
        if let Some(planner) = &setup.planner {
            out.push((ch::MAP, at, to_json(&map_grid(at, &planner.map_image()))));
        }
        if let Some(map) = &setup.localization_map {
            out.push((ch::LOCALIZATION_MAP, at, to_json(&map_grid(at, map))));
        }
        out
    }

    fn laser_scan(&mut self, at: Timestamp, scan: &Scan, v: &VehicleState) -> Vec<u8> {
        let mut motion = ScanMotion::from_state(scan, v);
        if !self.nav.deskew {
            motion.yaw_rate = 0.0;
        }
        level_into(&scan.samples, &motion, &self.level, &mut self.levelled);
        drop_speckle(
            &mut self.levelled,
            self.nav.speckle_below_m as f32,
            self.nav.speckle_tolerance_m as f32,
        );
        // The nearest return in each degree; 0 where there was none (the A1's own "no return").
        let mut bins = [f32::INFINITY; SCAN_BINS];
        let per_rad = SCAN_BINS as f32 / std::f32::consts::TAU;
        for s in &self.levelled {
            let i = ((s.bearing_rad * per_rad) as usize).min(SCAN_BINS - 1);
            bins[i] = bins[i].min(s.range_m);
        }
        let ranges: Vec<f64> = bins
            .iter()
            .map(|r| {
                if r.is_finite() {
                    round(f64::from(*r), 100.0)
                } else {
                    0.0
                }
            })
            .collect();
        let step = std::f64::consts::TAU / SCAN_BINS as f64;
        to_json(&json!({
            "timestamp": time(at),
            "frame_id": "base_level",
            "pose": {"position": vec3(0.0, 0.0, 0.0), "orientation": yaw_quat(0.0)},
            "start_angle": step / 2.0,
            "end_angle": step * (SCAN_BINS as f64 - 0.5),
            "ranges": ranges,
            "intensities": [],
        }))
    }

    fn vehicle(&self, at: Timestamp, v: &VehicleState, out: &mut Vec<Encoded>) {
        let mm = |x: f64| round(x, 1e3);
        let p = v.position.map(mm);
        let q = UnitQuaternion::from_euler_angles(v.roll, v.pitch, v.yaw);
        let (quat, yaw_quat) = (
            |q| quat_rounded(q),
            |yaw| quat_rounded(UnitQuaternion::from_euler_angles(0.0, 0.0, yaw)),
        );
        let rad = |x: f64| round(x, 1e4);
        out.push((
            ch::VEHICLE_POSE,
            at,
            to_json(&json!({
                "timestamp": time(at), "frame_id": "local",
                "pose": {"position": vec3(p.x, p.y, p.z), "orientation": quat(q)},
            })),
        ));
        for (child, rotation) in [("base_link", quat(q)), ("base_level", yaw_quat(v.yaw))] {
            out.push((
                ch::TF,
                at,
                to_json(&json!({
                    "timestamp": time(at), "parent_frame_id": "local", "child_frame_id": child,
                    "translation": vec3(p.x, p.y, p.z), "rotation": rotation,
                })),
            ));
        }
        let vel = v.velocity.map(mm);
        out.push((
            ch::VEHICLE,
            at,
            to_json(&json!({
                "velocity": vec3(vel.x, vel.y, vel.z), "roll": rad(v.roll), "pitch": rad(v.pitch),
                "yaw": rad(v.yaw), "yaw_rate": rad(v.yaw_rate), "armed": v.armed,
                "mode": v.mode.map_or("unknown".to_string(), |m| format!("{m:?}")),
                "landed": format!("{:?}", v.landed),
                "battery_pct": v.battery_pct,
            })),
        ));
    }

    fn decision(at: Timestamp, d: &NavDecision, out: &mut Vec<Encoded>) {
        let o = &d.observation;
        out.push((
            ch::OBSERVATION,
            at,
            to_json(&json!({
                "direction": o.direction, "sectors": o.sectors, "raw_sectors": d.raw_sectors,
                "distance_to_target_m": d.distance_to_target,
            })),
        ));
        if let Some(q) = d.q_values {
            out.push((
                ch::Q_VALUES,
                at,
                to_json(&json!({"values": q, "best": d.chosen.index()})),
            ));
        }
        out.push((
            ch::ACTION,
            at,
            to_json(&json!({
                "chosen": d.chosen.index(), "flown": d.action.index(), "shield": shield_name(d.shield),
                "final_approach": d.final_approach, "reached": d.reached,
            })),
        ));
    }

    fn setpoint(s: &Option<Setpoint>) -> Value {
        match s {
            Some(Setpoint::Position { position: p, yaw }) => {
                json!({"kind": "position", "position": vec3(p.x, p.y, p.z), "yaw": yaw})
            }
            Some(Setpoint::Velocity { velocity: v, yaw }) => {
                json!({"kind": "velocity", "velocity": vec3(v.x, v.y, v.z), "yaw": yaw})
            }
            None => json!({"kind": "none"}),
        }
    }

    fn route(at: Timestamp, route: &[[f64; 3]]) -> Value {
        let points: Vec<Value> = route.iter().map(|p| vec3(p[0], p[1], p[2])).collect();
        json!({
            "deletions": [],
            "entities": [{
                "timestamp": time(at), "frame_id": "local", "id": "route",
                "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": false,
                "metadata": [{"key": "waypoints", "value": route.len().to_string()}],
                "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
                "lines": [{
                    "type": 0, "pose": {"position": vec3(0.0, 0.0, 0.0), "orientation": yaw_quat(0.0)},
                    "thickness": 0.1, "scale_invariant": false, "points": points,
                    "color": {"r": 0.2, "g": 0.5, "b": 1.0, "a": 1.0}, "colors": [], "indices": [],
                }],
                "triangles": [], "texts": [], "models": [],
            }],
        })
    }

    /// The messages of one record, appended to `out` (an input may wait in its batch).
    pub fn encode(&mut self, at: Timestamp, record: &Record, out: &mut Vec<Encoded>) {
        let input = |kind: &str| json!({ "kind": kind });
        match record {
            Record::MavlinkIn(f) => {
                if self.mavlink.due(at) {
                    self.emit_mavlink(out);
                }
                let seq = self.next_seq();
                if self.mavlink.events.is_empty() {
                    self.mavlink_seq0 = seq;
                    self.mavlink_seq = seq;
                }
                let e = Column {
                    dt_us: self.mavlink.dt(at),
                    number: seq - self.mavlink_seq,
                    bytes: f.clone(),
                };
                self.mavlink_seq = seq;
                self.mavlink.events.push(e);
            }
            Record::MavlinkOut(f) => {
                if self.mavlink_out.due(at) {
                    self.emit_mavlink_out(out);
                }
                let e = Column {
                    dt_us: self.mavlink_out.dt(at),
                    number: 0,
                    bytes: f.clone(),
                };
                self.mavlink_out.events.push(e);
            }
            Record::Lidar(l) => {
                let (event, bytes) = match l {
                    LidarInput::Start => (proto::LIDAR_START, Vec::new()),
                    LidarInput::Bytes(b) => (proto::LIDAR_BYTES, b.clone()),
                    LidarInput::Timeout => (proto::LIDAR_TIMEOUT, Vec::new()),
                    LidarInput::Stop => (proto::LIDAR_STOP, Vec::new()),
                };
                if self.lidar.due(at) {
                    self.emit_lidar(out);
                }
                let e = Column {
                    dt_us: self.lidar.dt(at),
                    number: u64::from(event),
                    bytes,
                };
                self.lidar.events.push(e);
            }
            Record::Scan(s) => {
                let e = json!({
                    "kind": "scan", "stamp_us": s.scan.stamp.0, "samples": s.scan.samples.len(),
                });
                self.core_input(at, e, out);
                let scan = self.laser_scan(at, &s.scan, &s.vehicle);
                out.push((ch::SCAN, at, scan));
            }
            Record::Timer => self.core_input(at, input("timer"), out),
            Record::ReplanDone => self.core_input(at, input("replan_done"), out),
            Record::ReplanLost(why) => {
                let e = json!({"kind": "replan_lost", "why": why});
                self.core_input(at, e, out);
            }
            Record::Abort(why) => {
                let e = json!({"kind": "abort", "why": why});
                self.core_input(at, e, out);
            }
            Record::MapSave => self.core_input(at, input("map_save"), out),
            Record::ShutdownMapping => self.core_input(at, input("shutdown_mapping"), out),
            Record::Decision(d) => Self::decision(at, d, out),
            Record::Setpoint(s) => out.push((ch::SETPOINT, at, to_json(&Self::setpoint(s)))),
            Record::Phase(p) => out.push((ch::PHASE, at, to_json(&json!({ "phase": p })))),
            Record::Note(sev, text) => {
                out.push((
                    ch::LOG,
                    at,
                    to_json(&json!({
                        "timestamp": time(at), "level": log_level(*sev), "message": text,
                        "name": "relaxd", "file": "", "line": 0,
                    })),
                ));
                if *sev <= Severity::Warning {
                    out.push((
                        ch::FAILSAFE,
                        at,
                        to_json(&json!({"severity": severity_name(*sev), "text": text})),
                    ));
                }
            }
            Record::Vehicle(v) => self.vehicle(at, v, out),
            Record::Localizer(l) => {
                let Pose2 { x, y, yaw } = l.pose;
                out.push((
                    ch::LOCALIZER_POSE,
                    at,
                    to_json(&json!({
                        "timestamp": time(at), "frame_id": "map",
                        "pose": {"position": vec3(x, y, 0.0), "orientation": yaw_quat(yaw)},
                    })),
                ));
                out.push((
                    ch::TF,
                    at,
                    to_json(&json!({
                        "timestamp": time(at), "parent_frame_id": "map",
                        "child_frame_id": "base_localized",
                        "translation": vec3(x, y, 0.0), "rotation": yaw_quat(yaw),
                    })),
                ));
            }
            Record::Route(r) => out.push((ch::ROUTE, at, to_json(&Self::route(at, r)))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_map_comes_back_from_its_grid_cell_for_cell() {
        let mut map = MapImage::new(7, 3, 0.05, [-1.5, 2.25, 0.0], Cell::Unknown);
        map.set(0, 0, Cell::Free);
        map.set(6, 2, Cell::Occupied);
        map.set(3, 1, Cell::Free);
        let back = grid_to_map(&map_grid(Timestamp(5), &map)).unwrap();
        assert_eq!(back, map);
    }

    #[test]
    fn frame_fields_read_a_v2_header() {
        let mut f = Vec::new();
        crate::autopilot::wire::encode(
            mavlink::MavHeader {
                system_id: 1,
                component_id: 191,
                sequence: 7,
            },
            &mavlink::dialects::common::MavMessage::HEARTBEAT(Default::default()),
            &mut f,
        );
        assert_eq!(frame_fields(&f), Some((0, 1, 191, 7)));
    }
}
