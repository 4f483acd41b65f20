//! The flight recorder: every flight as an MCAP file that Foxglove opens and `relax replay`
//! flies again.
//!
//! # Layout
//! - [`record`]: [`Record`], what the core took in or put out at one time, and
//!   [`FlightSetup`], what the core was built from.
//! - [`tap`]: [`FlightTap`], the flight core's side: [`crate::flight::Flight`] calls it at each
//!   input and after each call, so the daemon and the lockstep simulator record alike.
//! - [`sink`]: [`RecordSink`], the bounded channel to the writer's thread. In relaxd a full
//!   channel drops (and counts) rather than block the decision loop.
//! - [`schema`], [`encode`], [`proto`]: the channels, their schemas (Foxglove's where it has
//!   one; protobuf for the raw bytes) and the messages.
//! - [`writer`], [`files`]: [`Recorder`], the writer's thread: zstd chunks closed and synced at
//!   least every `flush_s`, rotation by size, the folder's budget.
//! - [`config`]: the `[recorder]` section.
//! - [`reader`], [`replay`]: reading a recording back and flying its inputs through today's
//!   core, to report where the decisions differ.
//!
//! The edges record what only they see: the raw MAVLink frames as read
//! ([`RecordSink::mavlink_in`]) and the lidar session's serial bytes and timers
//! ([`RecordSink::lidar`]).

pub mod config;
pub mod encode;
pub mod files;
pub mod proto;
pub mod reader;
pub mod record;
pub mod replay;
pub mod schema;
pub mod sink;
pub mod tap;
pub mod writer;

pub use config::RecorderConfig;
pub use files::Target;
pub use record::{FlightSetup, LidarInput, Record, ScanIn};
pub use sink::{RecordSink, SinkMode};
pub use tap::FlightTap;
pub use writer::{Recorder, RecorderError, RecorderOptions, RecorderSummary};

use crate::config::Config;
use crate::mapping::map_file::MapImage;
use crate::route::RoutePlanner;

/// relaxd's recorder, when `[recorder] enabled`: its first file is open (the flight is named
/// in the log) before the lidar starts. A recorder that cannot start is a warning, never a
/// reason not to fly.
pub fn for_daemon(
    config: &Config,
    policy: &str,
    planner: Option<&RoutePlanner>,
    at: crate::time::Timestamp,
) -> Option<Recorder> {
    if !config.recorder.enabled {
        return None;
    }
    // relaxd localizes in its survey map: the planner's.
    let localization_map = config
        .localization
        .enabled
        .then(|| planner.map(RoutePlanner::map_image))
        .flatten();
    let setup = FlightSetup::new("relaxd", config, policy, true, planner, localization_map);
    let opts = RecorderOptions::from_config(&config.recorder, SinkMode::Lossy);
    match Recorder::start(opts, setup, at) {
        Ok(r) => {
            tracing::info!(file = %r.path().display(), "flight recorder: recording");
            Some(r)
        }
        Err(e) => {
            tracing::warn!("{e}: flying without a recording");
            None
        }
    }
}

impl FlightSetup {
    /// The setup of a core built from `config` with `policy`, planning on `planner` and
    /// localizing in `localization_map`.
    pub fn new(
        source: &str,
        config: &Config,
        policy: &str,
        background_replans: bool,
        planner: Option<&RoutePlanner>,
        localization_map: Option<MapImage>,
    ) -> Self {
        FlightSetup {
            source: source.into(),
            config: config.clone(),
            policy: policy.into(),
            background_replans,
            planner: planner.cloned(),
            localization_map,
        }
    }
}
