//! What the recorder records: [`Record`], one thing the flight core took in or put out at one
//! time, and [`FlightSetup`], what the core was built from.
//!
//! The inputs are what [`crate::recorder::replay`] feeds back into a new core: every call the
//! core took (MAVLink frames, scans, timers, re-plan results, the operator's stop) and the
//! lidar session's own inputs (the serial bytes and its timers), in the order they came. The
//! outputs are what a person looks at in Foxglove and what replay compares.

use crate::config::Config;
use crate::mapping::localizer::Localization;
use crate::mapping::map_file::MapImage;
use crate::msg::{Scan, Setpoint, Severity, VehicleState};
use crate::navigator::NavDecision;
use crate::route::RoutePlanner;

/// An input of the lidar session (`lidar::LidarSession`), as its edge hands it over.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum LidarInput {
    /// `start`: the session begins (motor on, settle, ask for health).
    Start,
    /// `handle_bytes`: bytes read from the serial port.
    Bytes(Vec<u8>),
    /// `handle_timeout`.
    Timeout,
    /// `stop`.
    Stop,
}

/// A scan handed to the core, with the vehicle state it was levelled against (the levelled
/// scan for Foxglove is made on the writer's thread, not in the decision loop).
#[derive(Clone, Debug, PartialEq)]
pub struct ScanIn {
    /// The revolution.
    pub scan: Scan,
    /// The vehicle state when the core took it.
    pub vehicle: VehicleState,
}

/// One thing the flight core took in or put out; the time goes beside it.
#[derive(Clone, Debug, PartialEq)]
pub enum Record {
    /// Input: one whole MAVLink frame from the autopilot, as read (`Flight::handle_mavlink`).
    MavlinkIn(Vec<u8>),
    /// Input of the lidar session.
    Lidar(LidarInput),
    /// Input: `Flight::handle_scan`; replay finds the scan again by its stamp.
    Scan(Box<ScanIn>),
    /// Input: `Flight::handle_timeout`.
    Timer,
    /// Input: `Flight::handle_replan`, the result of the re-plan asked for last.
    ReplanDone,
    /// Input: `Flight::replan_lost`.
    ReplanLost(String),
    /// Input: `Flight::abort` (SIGTERM), with its reason.
    Abort(String),
    /// Input: `Flight::poll_map_save` handed out a map.
    MapSave,
    /// Input: `Flight::shutdown_mapping`.
    ShutdownMapping,
    /// Output: one MAVLink frame to the autopilot.
    MavlinkOut(Vec<u8>),
    /// Output: a navigator decision.
    Decision(Box<NavDecision>),
    /// Output: the offboard setpoint streamed from now on (`None`: the stream stopped).
    Setpoint(Option<Setpoint>),
    /// Output: the mission's phase changed; its name.
    Phase(&'static str),
    /// Output: a status line (phase changes, failsafes, PX4's events), as relaxd logs it.
    Note(Severity, String),
    /// Output: the vehicle state from the autopilot's telemetry (at most 10 per second).
    Vehicle(Box<VehicleState>),
    /// Output: a localization-mode match, in the map frame.
    Localizer(Box<Localization>),
    /// Output: the route still to fly, in PX4's local frame (planned or re-planned).
    Route(Vec<[f64; 3]>),
}

impl Record {
    /// Whether this is one of the core's inputs (what replay feeds back).
    pub fn is_input(&self) -> bool {
        matches!(
            self,
            Record::MavlinkIn(_)
                | Record::Lidar(_)
                | Record::Scan(_)
                | Record::Timer
                | Record::ReplanDone
                | Record::ReplanLost(_)
                | Record::Abort(_)
                | Record::MapSave
                | Record::ShutdownMapping
        )
    }
}

/// What a flight core was built from: replay builds the same core from it.
#[derive(Clone, Debug)]
pub struct FlightSetup {
    /// Who flew: `relaxd` or `lockstep`.
    pub source: String,
    /// The effective configuration (file, defaults and command line).
    pub config: Config,
    /// The policy's name (`Policy::name`); replay builds it from the configuration and checks
    /// that the name agrees.
    pub policy: String,
    /// Re-plans ran off the decision loop (relaxd) rather than inside the scan that asked.
    pub background_replans: bool,
    /// The survey map the mission was planned on, loaded with its planning settings: the
    /// flight's own planner (its grids are shared, not copied), the map image made from it
    /// only when a file is opened.
    pub planner: Option<RoutePlanner>,
    /// Localization mode: the map localized in.
    pub localization_map: Option<MapImage>,
}
