//! The Slamtec RPLiDAR (A1) serial protocol, host side, written from the protocol description
//! (see `docs` / protocols.md) rather than on top of the `rplidar-drv` crate: rplidar-drv 0.6 does
//! not compile on rustc 1.95, reconstructs express-scan angles wrongly, does not resynchronise
//! after a dropped byte, sends a start-up command that firmware older than 1.24 rejects, and has
//! no A1 motor control (the A1 motor is switched by the USB adapter's DTR line).
//!
//! # Layout
//! - [`codec`]: requests, descriptors, replies, standard nodes and express capsules as bytes;
//!   byte-wise resynchronising decoders for both directions (the device side is used by
//!   [`crate::sim::rplidar`]). Pure.
//! - [`scan`]: [`scan::ScanAssembler`], nodes/capsules in, one [`crate::msg::Scan`] per revolution
//!   out, in our frame (counter-clockwise radians, metres). Pure.
//! - [`session`]: [`session::LidarSession`], the host state machine (start-up, health, info,
//!   scan, reply timeouts, stall restart). Pure, quinn-style `handle_*`/`poll_*`.
//! - [`driver`]: the tokio edge: serial port opening, DTR motor control, and the pump loop.
//!
//! Wire angles are clockwise degrees in the A1's own frame; they become body-frame
//! counter-clockwise radians (and ranges from the vehicle's reference point) in [`scan`] through
//! [`crate::frames::LidarMount::reading_to_body`] and nowhere else.

pub mod codec;
pub mod driver;
pub mod scan;
pub mod session;

pub use codec::{DecodeStats, DeviceInfo, Health, HealthStatus, Request, Response};
pub use driver::{
    Clock, LidarError, LidarOutput, MotorControl, NoMotor, SerialMotor, SerialStream, open_serial,
    run,
};
pub use scan::ScanAssembler;
pub use session::{LidarEvent, LidarOptions, LidarSession, LidarState, LidarStatus, ScanMode};
