//! relax: a companion-computer service for a PX4 drone with one 2D lidar (after the RELAX paper).
//!
//! # Layout
//! - [`time`], [`msg`], [`frames`]: the shared vocabulary: timestamps, the messages that cross
//!   module boundaries, and every frame conversion (ENU/FLU inside, NED/FRD at the autopilot,
//!   clockwise degrees at the lidar).
//! - [`lidar`]: the Slamtec RPLiDAR protocol as a sans-IO codec, the per-revolution scan
//!   assembler, the host session (start-up, health, stall restart) and its tokio driver.
//! - [`autopilot`]: the MAVLink session with PX4 (heartbeat, telemetry into
//!   [`msg::VehicleState`], commands with acknowledgement, the offboard setpoint stream) and its
//!   transports.
//! - [`perception`]: the paper's lidar noise filter (Algorithm 2), 8-sector min-pooling (Eq. 3)
//!   and the flight's obstacle memory.
//! - [`policy`]: observations, actions, reward shared by the daemon and the trainer, and the
//!   policies (the classical reactive baseline, the learned D3QN/DQN run with tract).
//! - [`rl`]: the lockstep training environment and the trainer.
//! - [`navigator`]: one decision per scan: observation -> policy -> position setpoint.
//! - [`route`]: the mission planner's part of a mission: survey map, planner, map-to-local shift.
//! - [`replan`]: when to plan the route again in flight (obstacles seen on it, no progress).
//! - [`mission`]: the mission executive (preflight, arm, offboard, climb, cruise, land, failsafes).
//! - [`flight`]: the daemon's whole pure core (lidar session + autopilot link + mission), the one
//!   thing the tokio daemon and the lockstep simulator both drive.
//! - [`localization`]: localization mode: the pose in the saved map, ODOMETRY to PX4.
//! - [`heading`]: the heading aid: PX4's heading checked against the survey map in GPS missions.
//! - [`mapping`], [`planning`]: occupancy grids and map files; mission planners.
//! - [`sim`]: the software-in-the-loop stand-in for PX4, the RPLiDAR and the world.
//! - [`config`]: the daemon's TOML configuration.
//! - [`daemon`]: the only place that spawns tasks and touches sockets and serial ports for the
//!   flight daemon.
//! - [`recorder`]: the flight recorder: every flight as an MCAP file (Foxglove's schemas where it
//!   has them, the raw MAVLink and lidar bytes), and its replay through today's core.
//! - [`preflight`]: `relaxd check`, the preflight check: facts from the lidar, PX4, the map and
//!   the model judged OK, WARN or FAIL; it only reads.
//!
//! # The sans-IO rule
//! Everything but `daemon`, the `*::driver`/`*::transport` edges, `preflight::probe`, the
//! recorder's files (`recorder::writer`, `recorder::files`, `recorder::reader`) and
//! `sim::server` is plain synchronous Rust that takes `now` as an argument and never reads a
//! clock or a socket.
#![warn(missing_docs)]

pub mod autopilot;
pub mod config;
pub mod daemon;
pub mod flight;
pub mod frames;
pub mod heading;
pub mod lidar;
pub mod localization;
pub mod mapping;
pub mod mission;
pub mod msg;
pub mod navigator;
pub mod perception;
pub mod planning;
pub mod policy;
pub mod preflight;
pub mod recorder;
pub mod replan;
pub mod rl;
pub mod route;
pub mod sim;
pub mod time;
