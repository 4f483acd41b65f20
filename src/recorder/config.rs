//! The `[recorder]` section of the daemon configuration.

use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// `[recorder] mavlink_in`: which frames from the autopilot are recorded.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MavlinkFrames {
    /// The messages the link reads (`Link::reads_message`).
    Read,
    /// Every frame.
    All,
}

/// Where and how relaxd records its flights ([`crate::recorder`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecorderConfig {
    /// Record every flight (one MCAP file per flight, more when it rotates).
    pub enabled: bool,
    /// The folder of the recordings (created if missing): `flight-NNNNNN.mcap`, the number one
    /// past the highest already there, so the order survives a clock without a real-time
    /// battery. systemd's `StateDirectory=relaxd` makes `/var/lib/relaxd` relaxd's own.
    pub directory: PathBuf,
    /// A file that grows past this many megabytes (10^6 bytes) is closed and the flight goes on
    /// in its next part (`flight-NNNNNN-2.mcap`, ...).
    pub max_file_mb: f64,
    /// When the folder's recordings add up to more than this many megabytes, the oldest are
    /// deleted (never the one being written).
    pub budget_mb: f64,
    /// The open chunk is compressed, written and synced to the card at least this often, in
    /// seconds: a power cut loses at most this much of the flight.
    pub flush_s: f64,
    /// Which MAVLink frames from PX4 are kept: `read`, the messages relax's link reads (what
    /// replay needs; PX4's ODOMETRY, ATTITUDE_QUATERNION and GLOBAL_POSITION_INT streams are
    /// the rest: about 0.2 MB more a minute), or `all`.
    pub mavlink_in: MavlinkFrames,
    /// Not in the file: `relaxd --record FILE.mcap` records into this file (replaced if it
    /// exists, further parts beside it) instead of a numbered one in `directory`.
    #[serde(skip)]
    pub file: Option<PathBuf>,
}

impl Default for RecorderConfig {
    fn default() -> Self {
        RecorderConfig {
            enabled: true,
            directory: PathBuf::from("/var/lib/relaxd/flights"),
            max_file_mb: 64.0,
            budget_mb: 1024.0,
            flush_s: 2.0,
            mavlink_in: MavlinkFrames::Read,
            file: None,
        }
    }
}

impl RecorderConfig {
    /// Problems with the values, each naming its key under `recorder`.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        if self.directory.as_os_str().is_empty() {
            p.push("recorder.directory must name a folder".into());
        }
        if !(self.max_file_mb >= 1.0 && self.max_file_mb <= 4096.0) {
            p.push(format!(
                "recorder.max_file_mb must be 1-4096 MB, got {}",
                self.max_file_mb
            ));
        }
        // The file being written is never deleted, so a budget below one file cannot be kept.
        if !(self.budget_mb.is_finite() && self.budget_mb >= self.max_file_mb) {
            p.push(format!(
                "recorder.budget_mb must be a finite number >= recorder.max_file_mb ({}), got {}",
                self.max_file_mb, self.budget_mb
            ));
        }
        if !(self.flush_s >= 0.1 && self.flush_s <= 60.0) {
            p.push(format!(
                "recorder.flush_s must be 0.1-60 s, got {}",
                self.flush_s
            ));
        }
        p
    }

    /// Where the flight goes: [`RecorderConfig::file`], else a numbered file in
    /// [`RecorderConfig::directory`].
    pub fn target(&self) -> super::Target {
        match &self.file {
            Some(f) => super::Target::File(f.clone()),
            None => super::Target::Directory(self.directory.clone()),
        }
    }

    /// [`RecorderConfig::max_file_mb`] in bytes.
    pub fn max_file_bytes(&self) -> u64 {
        (self.max_file_mb * 1e6) as u64
    }

    /// [`RecorderConfig::budget_mb`] in bytes.
    pub fn budget_bytes(&self) -> u64 {
        (self.budget_mb * 1e6) as u64
    }
}
