//! The MAVLink connection to PX4.
//!
//! - [`wire`]: MAVLink 2/1 framing without I/O (an encoder and a resynchronising deframer).
//! - [`link`]: the sans-IO session (heartbeat, telemetry into [`crate::msg::VehicleState`],
//!   commands with retries, the offboard setpoint stream, obstacle and odometry senders).
//! - [`events`]: PX4's events decoded with its own definitions ([`px4_events`]), and its
//!   latest health report (why it refuses to arm).
//! - [`params`]: PX4's parameters as relaxd reads them, and the failsafe rules.
//! - [`signing`]: MAVLink 2 message signing (signer, verifier, key file), clock passed in.
//! - [`statustext`]: STATUSTEXT chunks put back together.
//! - [`transport`]: the tokio edge (UDP in/out, serial) and connection strings.
//!
//! NED/FRD appear only inside this module, converted with [`crate::frames`].

pub mod events;
pub mod link;
pub mod params;
pub mod px4_events;
pub mod signing;
pub mod statustext;
pub mod transport;
pub mod wire;

pub use link::{
    Command, CommandId, CommandOutcome, Link, LinkEvent, LinkOptions, MessageInterval,
    ObstacleBins, OdometryInput, SigningStats, obstacle_bins_from_sectors,
};
pub use transport::{ConnectionString, Transport, TransportError, wait_for_heartbeat};
pub use wire::{Deframer, Frame, WireError, WireStats, encode, encode_signed};
