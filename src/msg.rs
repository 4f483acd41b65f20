//! The messages that cross module boundaries (the uORB analogue). Every message carries the time
//! it is valid at. Frames and units follow [`crate::frames`]: local ENU map frame (x east, y
//! north, z up), body FLU, metres, radians, seconds.

use crate::time::Timestamp;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// One lidar return, already converted from the sensor's clockwise degrees into the body frame
/// (with the lidar's mounting, [`crate::frames::LidarMount`]).
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScanSample {
    /// Bearing in the body frame, counter-clockwise from the vehicle's forward axis, seen from
    /// its reference point, in `[0, 2π)` radians.
    pub angle_rad: f32,
    /// Range from the vehicle's reference point in metres; `0.0` means no return (the sensor's
    /// own convention for "nothing seen").
    pub range_m: f32,
    /// Sensor quality value (0-63 for standard scan nodes, 0 when the mode has none).
    pub quality: u8,
    /// Time of this sample after [`Scan::stamp`], in microseconds.
    pub offset_us: u32,
}

impl ScanSample {
    /// Whether the sample is a real return (not a dropout).
    pub fn is_valid(&self) -> bool {
        // Two compares (NaN fails both); `is_finite` compiled to a bit-class test of about
        // twenty instructions, once per sample of every scan.
        self.range_m > 0.0 && self.range_m < f32::INFINITY
    }
}

/// One revolution of the lidar.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Scan {
    /// Time of the first sample of the revolution.
    pub stamp: Timestamp,
    /// Samples in the order the sensor produced them.
    pub samples: Vec<ScanSample>,
}

impl Scan {
    /// Time of the last sample (the end of the revolution).
    pub fn end_stamp(&self) -> Timestamp {
        let last = self.samples.last().map_or(0, |s| s.offset_us);
        Timestamp(self.stamp.0 + last as u64)
    }
}

/// A 2D pose in the map frame.
#[derive(Copy, Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose2 {
    /// East, metres.
    pub x: f64,
    /// North, metres.
    pub y: f64,
    /// Heading, radians counter-clockwise from east.
    pub yaw: f64,
}

/// Flight modes as PX4 reports them (decoded from HEARTBEAT.custom_mode).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum FlightMode {
    /// MANUAL.
    Manual,
    /// ALTCTL.
    Altitude,
    /// POSCTL.
    Position,
    /// AUTO.LOITER ("Hold"), PX4's boot mode.
    Hold,
    /// AUTO.TAKEOFF.
    Takeoff,
    /// AUTO.MISSION.
    Mission,
    /// AUTO.RTL.
    Return,
    /// AUTO.LAND.
    Land,
    /// OFFBOARD.
    Offboard,
    /// STABILIZED.
    Stabilized,
    /// ACRO.
    Acro,
    /// Any other custom mode value, kept verbatim.
    Other(u32),
}

/// PX4's landed state (EXTENDED_SYS_STATE.landed_state).
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum LandedState {
    /// Not reported yet.
    #[default]
    Undefined,
    /// On the ground.
    OnGround,
    /// Flying.
    InAir,
    /// Taking off.
    Takeoff,
    /// Landing.
    Landing,
}

/// What the companion knows about the vehicle, from the autopilot's telemetry, in our frame.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct VehicleState {
    /// When the newest telemetry that changed this state arrived.
    pub stamp: Timestamp,
    /// When the last HEARTBEAT arrived (None: never).
    pub heartbeat_at: Option<Timestamp>,
    /// When the last position arrived (None: never).
    pub position_at: Option<Timestamp>,
    /// When the last attitude arrived (None: never).
    pub attitude_at: Option<Timestamp>,
    /// Local position, ENU metres from the EKF origin.
    pub position: Vector3<f64>,
    /// Local velocity, ENU m/s.
    pub velocity: Vector3<f64>,
    /// Roll about body x (FLU, right-hand), radians.
    pub roll: f64,
    /// Pitch about body y (FLU: positive pitches the nose down), radians.
    pub pitch: f64,
    /// Heading, radians counter-clockwise from east.
    pub yaw: f64,
    /// Yaw rate, rad/s counter-clockwise.
    pub yaw_rate: f64,
    /// Armed flag from HEARTBEAT.base_mode.
    pub armed: bool,
    /// Mode from HEARTBEAT.custom_mode (None before the first heartbeat).
    pub mode: Option<FlightMode>,
    /// Landed state from EXTENDED_SYS_STATE.
    pub landed: LandedState,
    /// Battery remaining, percent (None: unknown).
    pub battery_pct: Option<f32>,
}

/// A setpoint for PX4's offboard position controller, in our frame.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Setpoint {
    /// Fly to (and hold) a position with a heading.
    Position {
        /// ENU metres.
        position: Vector3<f64>,
        /// Radians counter-clockwise from east.
        yaw: f64,
    },
    /// Fly with a velocity (used for the final descent, which PX4's land detector needs).
    Velocity {
        /// ENU m/s.
        velocity: Vector3<f64>,
        /// Radians counter-clockwise from east.
        yaw: f64,
    },
}

/// Severity of a STATUSTEXT, MAVLink's MAV_SEVERITY numbering.
#[derive(Copy, Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Severity {
    /// 0.
    Emergency,
    /// 1.
    Alert,
    /// 2.
    Critical,
    /// 3.
    Error,
    /// 4.
    Warning,
    /// 5.
    Notice,
    /// 6.
    Info,
    /// 7.
    Debug,
}
