//! The software-in-the-loop stand-in: world, vehicle, PX4 and RPLiDAR, in pure Rust.
//!
//! - [`world`], [`scenario`]: 2D geometry at flight altitude and the scenario files in `sitl/`.
//! - [`lidar_model`]: ray casting with the A1's noise model.
//! - [`rplidar`]: the RPLiDAR device side of the serial protocol.
//! - [`vehicle`]: multicopter dynamics behind a PX4-like position controller.
//! - [`px4`]: the PX4 stand-in (commander, navigator, offboard rules, MAVLink streams).
//! - [`render`]: PNG pictures of the world and the flown track.

pub mod lidar_model;
pub mod px4;
pub mod render;
pub mod rplidar;
pub mod scenario;
pub mod vehicle;
pub mod world;
