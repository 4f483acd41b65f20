//! The MAVLink connection to PX4.
//!
//! - [`wire`]: MAVLink 2/1 framing without I/O (an encoder and a resynchronising deframer).
//! - [`link`]: the sans-IO session (heartbeat, telemetry into [`crate::msg::VehicleState`],
//!   commands with retries, the offboard setpoint stream, obstacle and odometry senders).
//! - [`transport`]: the tokio edge (UDP in/out, serial) and connection strings.
//!
//! NED/FRD appear only inside this module, converted with [`crate::frames`].

pub mod link;
pub mod transport;
pub mod wire;

pub use link::{
    Command, CommandId, CommandOutcome, Link, LinkEvent, LinkOptions, MessageInterval,
    ObstacleBins, OdometryInput, obstacle_bins_from_sectors,
};
pub use transport::{ConnectionString, Transport, TransportError, wait_for_heartbeat};
pub use wire::{Deframer, WireError, WireStats, encode};
