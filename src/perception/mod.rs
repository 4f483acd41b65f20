//! Perception: from one lidar revolution to the paper's eight sector distances.
//!
//! The chain, per scan, all pure functions or plain state machines (no clock, no I/O):
//! 1. [`level`]: project each return onto the horizontal plane with the vehicle's roll and pitch,
//!    drop returns that are the ground seen by a tilted scan plane, and deskew the bearings by the
//!    yaw rate over the revolution.
//! 2. [`sectors`]: Eq. 3 of the paper, `d_i = min(ranges in sector i, det_range)`, over eight
//!    45° sectors fixed in the MAP frame, sector `i` centred on action `i`'s direction.
//! 3. [`filter`]: the paper's Algorithm 2 noise filter over successive sector vectors.
//!
//!
//! [`memory`] keeps what the scans showed over the flight, for the mission's re-planning.
//!
//! [`crate::navigator::Navigator`] chains the first three; the RL trainer's environment calls the same
//! navigator, so there is exactly one copy of this pipeline.

pub mod filter;
pub mod level;
pub mod memory;
pub mod sectors;

pub use filter::NoiseFilter;
pub use level::{LevelOptions, LevelSample, LevelStats, ScanMotion, level_into};
pub use sectors::{SECTORS, drop_speckle, min_pool, sector_centre_rad, sector_of};

/// Errors of the perception options.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PerceptionError {
    /// An option is outside its documented range.
    #[error("perception option `{field}` = {value} is out of range: {why}")]
    OutOfRange {
        /// The option's name.
        field: &'static str,
        /// The offending value.
        value: f64,
        /// The allowed range, in words.
        why: &'static str,
    },
}
