//! The software-in-the-loop stand-in: world, vehicle, PX4 and RPLiDAR, in pure Rust.
//!
//! - [`world`], [`scenario`]: 2D geometry at flight altitude and the scenario files in `sitl/`.
//! - [`lidar_model`]: ray casting with the A1's noise model.
//! - [`rplidar`]: the RPLiDAR device side of the serial protocol.
//! - [`vehicle`]: multicopter dynamics behind a PX4-like position controller.
//! - [`estimator`]: the stand-in's horizontal estimate without GPS (dead reckoning + vision).
//! - [`health`]: the stand-in's health report as PX4's EVENTs.
//! - [`px4`]: the PX4 stand-in (commander, navigator, offboard rules, MAVLink streams).
//! - [`pilot`]: a scripted manual-mode pilot (a ground station flying by stick).
//! - [`render`]: PNG pictures of the world and the flown track.
//! - [`surroundings`]: the world, the simulated A1 and the judge, following any vehicle.
//! - [`sitl`]: all of the above stepped together (pure).
//! - [`firmware`]: the real PX4 v1.16 SITL (SIH) as the autopilot, the world following it.
//! - [`netns`]: a private network namespace for one flight.
//! - [`lockstep`]: the daemon core against the SITL core in simulated time.
//! - [`server`]: the SITL on real UDP ports and a pseudo-terminal in real time (the edge).
//! - [`report`]: the ground truth's verdict on a mission.
//! - [`timesync`]: PX4's TIMESYNC filter (ODOMETRY's time on PX4's clock).
//! - [`survey`]: the survey map (surveyed obstacles only) as a ROS map.

pub mod estimator;
pub mod firmware;
pub mod health;
pub mod lidar_model;
pub mod lockstep;
pub mod netns;
pub mod pilot;
pub mod pilot_udp;
pub mod px4;
pub mod render;
pub mod report;
pub mod rplidar;
pub mod scenario;
pub mod server;
pub mod sitl;
pub mod surroundings;
pub mod survey;
pub mod timesync;
pub mod vehicle;
pub mod world;

/// What the real-time runners ([`server::Server`], [`firmware::FirmwareSitl`]) show of a
/// flight, whichever autopilot flies it.
pub trait SimView {
    /// Time since the flight started (simulated or wall clock).
    fn now(&self) -> crate::time::Timestamp;
    /// The world, the simulated A1 and the judge.
    fn surroundings(&self) -> &surroundings::Surroundings;
    /// Whether the autopilot reports the vehicle armed.
    fn armed(&self) -> bool;
    /// The autopilot's own position estimate, PX4's local frame (ENU), if it has reported one.
    fn px4_estimate(&self) -> Option<nalgebra::Vector3<f64>>;
    /// Whether a scripted pilot flying from inside the simulator has finished.
    fn pilot_finished(&self) -> bool {
        false
    }
    /// The true horizontal pose in PX4's local frame (ENU, origin at the start): what a
    /// mapper's or localizer's trajectory is scored against.
    fn true_pose(&self) -> crate::msg::Pose2 {
        let env = self.surroundings();
        let (p, s) = (env.position_world(), env.start());
        crate::msg::Pose2 {
            x: p.x - s[0],
            y: p.y - s[1],
            yaw: env.yaw(),
        }
    }
}
