//! [`RecordSink`]: how records reach the writer's thread.
//!
//! A bounded channel. In relaxd a full channel drops the record and counts it
//! ([`SinkMode::Lossy`]): the decision loop never waits for the SD card. In simulated time the
//! producer waits instead ([`SinkMode::Lossless`]), so that a lockstep recording is whole and
//! its replay exact.

use super::record::{LidarInput, Record};
use crate::time::Timestamp;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError};

/// What a full channel does.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum SinkMode {
    /// Drop the record and count it: for real time, where nothing may wait for the disk.
    Lossy,
    /// Wait for room: for simulated time.
    Lossless,
}

/// What crosses to the writer's thread.
pub(crate) enum Msg {
    Record(Timestamp, Record),
    /// Close the file and end the thread.
    Finish,
}

/// Counters shared by every clone of a sink and the writer.
#[derive(Debug, Default)]
pub(crate) struct Counters {
    /// Records handed over.
    pub(crate) sent: AtomicU64,
    /// Records dropped on a full (or closed) channel.
    pub(crate) dropped: AtomicU64,
}

/// A handle to the recorder's channel; clone it for each producer (the flight core, the lidar
/// edge, the MAVLink edge). Recording never fails for the producer: a record that cannot be
/// handed over is counted as dropped.
#[derive(Clone)]
pub struct RecordSink {
    tx: SyncSender<Msg>,
    counters: Arc<Counters>,
    mode: SinkMode,
    /// Every MAVLink frame from the autopilot, not only those the link reads.
    all_mavlink: bool,
}

impl std::fmt::Debug for RecordSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RecordSink")
            .field("mode", &self.mode)
            .field("dropped", &self.dropped())
            .finish()
    }
}

impl RecordSink {
    pub(crate) fn new(
        tx: SyncSender<Msg>,
        counters: Arc<Counters>,
        mode: SinkMode,
        all_mavlink: bool,
    ) -> Self {
        RecordSink {
            tx,
            counters,
            mode,
            all_mavlink,
        }
    }

    /// Hands `record`, valid at `at`, to the writer.
    pub fn record(&self, at: Timestamp, record: Record) {
        let msg = Msg::Record(at, record);
        let ok = match self.mode {
            SinkMode::Lossless => self.tx.send(msg).is_ok(),
            SinkMode::Lossy => match self.tx.try_send(msg) {
                Ok(()) => true,
                Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => false,
            },
        };
        let counter = if ok {
            &self.counters.sent
        } else {
            &self.counters.dropped
        };
        counter.fetch_add(1, Ordering::Relaxed);
    }

    /// One MAVLink frame from the autopilot, as read, before the core takes it; left out
    /// (unless `[recorder] mavlink_in = "all"`) when the link does not read its message.
    pub fn mavlink_in(&self, at: Timestamp, frame: &[u8]) {
        let read = || {
            super::encode::frame_fields(frame)
                .is_some_and(|(id, ..)| crate::autopilot::Link::reads_message(id))
        };
        if self.all_mavlink || read() {
            self.record(at, Record::MavlinkIn(frame.to_vec()));
        }
    }

    /// One input of the lidar session, before the session takes it.
    pub fn lidar(&self, at: Timestamp, input: LidarInput) {
        self.record(at, Record::Lidar(input));
    }

    /// Records dropped so far (the channel was full).
    pub fn dropped(&self) -> u64 {
        self.counters.dropped.load(Ordering::Relaxed)
    }
}
