//! Replay: a recording's inputs flown again through today's flight core, in simulated time at
//! the recorded log times, and its decisions compared with the recorded ones.
//!
//! The core is built from the recorded setup (configuration, policy, maps). MAVLink frames go
//! in as recorded; the lidar's serial bytes go through a new lidar session at their recorded
//! times, and each recorded scan input takes the session's scan with the same stamp (relaxd may
//! have dropped scans its loop had no time for: they are skipped here too). Re-plans run at
//! once and their results are handed in where the recording has them. Then every compared
//! channel ([`schema::COMPARED`]) is encoded as the writer encodes it and compared message by
//! message, log time included.

use super::encode::{Encoded, Encoder};
use super::proto;
use super::reader::{Message, Recording};
use super::record::Record;
use super::schema;
use super::sink::{Counters, Msg, RecordSink, SinkMode};
use crate::autopilot::wire::Deframer;
use crate::flight::Flight;
use crate::lidar::LidarSession;
use crate::msg::Scan;
use crate::replan::ReplanDone;
use crate::time::Timestamp;
use prost::Message as _;
use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, sync_channel};

/// Why a recording could not be replayed at all.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The recorded policy cannot be built here (an ONNX model file that is not there).
    #[error("the recorded policy: {0}")]
    Policy(#[from] crate::policy::onnx::OnnxError),
    /// The recorded map or options do not make a core.
    #[error("the recorded setup: {0}")]
    Setup(String),
    /// A recorded input is not what the recorder writes.
    #[error("recorded input #{index} on {topic} at {at}: {why}")]
    BadInput {
        /// Its place among the messages.
        index: usize,
        /// Its channel.
        topic: &'static str,
        /// Its time.
        at: Timestamp,
        /// What is wrong.
        why: String,
    },
}

/// One place where replay and recording part.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Difference {
    /// The channel.
    pub topic: &'static str,
    /// The message's index on its channel.
    pub index: usize,
    /// The recorded message (log time ns, JSON), if there is one at this index.
    pub recorded: Option<(u64, String)>,
    /// The replayed message, if there is one.
    pub replayed: Option<(u64, String)>,
}

/// One compared channel.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ChannelReport {
    /// The channel.
    pub topic: &'static str,
    /// Messages recorded.
    pub recorded: usize,
    /// Messages replayed.
    pub replayed: usize,
    /// Indices at which they differ (a missing message counts).
    pub differing: usize,
    /// The first few differences.
    pub first: Vec<Difference>,
}

/// What a replay found.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ReplayReport {
    /// Inputs fed to the core (and to the lidar session).
    pub inputs: usize,
    /// Scans taken by the core.
    pub scans: usize,
    /// Log time of the last input, seconds.
    pub duration_s: f64,
    /// Per compared channel.
    pub channels: Vec<ChannelReport>,
    /// Inputs that could not be fed as recorded (a scan the lidar bytes no longer give, a
    /// re-plan result that was never asked for): each is a difference too.
    pub input_mismatches: Vec<String>,
    /// Warnings that make differences expected (records dropped while recording, another
    /// policy).
    pub warnings: Vec<String>,
}

impl ReplayReport {
    /// No channel differs and every input was fed as recorded.
    pub fn identical(&self) -> bool {
        self.input_mismatches.is_empty() && self.channels.iter().all(|c| c.differing == 0)
    }
}

/// One recorded input of the core.
enum Fed {
    Mavlink(Vec<u8>),
    Core(serde_json::Value),
}

/// Differences kept per channel.
const FIRST_DIFFERENCES: usize = 3;

/// A sink that collects what the replayed core records.
fn collecting_sink() -> (RecordSink, Receiver<Msg>) {
    let (tx, rx) = sync_channel(1 << 16);
    (
        RecordSink::new(tx, Arc::new(Counters::default()), SinkMode::Lossless, true),
        rx,
    )
}

struct Replayer<'a> {
    flight: Flight,
    lidar: LidarSession,
    /// The lidar session's recorded inputs still to feed: time, event, bytes.
    lidar_events: VecDeque<(Timestamp, u32, Vec<u8>)>,
    scans: VecDeque<Scan>,
    deframer: Deframer,
    pending: VecDeque<ReplanDone>,
    rx: Receiver<Msg>,
    encoder: Encoder,
    encoded: Vec<Encoded>,
    replayed: BTreeMap<&'static str, Vec<(u64, Vec<u8>)>>,
    out: Vec<u8>,
    report: &'a mut ReplayReport,
}

impl Replayer<'_> {
    /// What the core does between two inputs, as the daemon's loop does it after each.
    fn settle(&mut self) {
        if let Some(job) = self.flight.poll_replan() {
            self.pending.push_back(job.run());
        }
        self.out.clear();
        while self.flight.poll_transmit(&mut self.out) {}
        let _ = self.flight.drain_notes();
        while let Ok(msg) = self.rx.try_recv() {
            let Msg::Record(at, record) = msg else {
                continue;
            };
            if record.is_input() {
                continue;
            }
            // Frames compare as frames (the recording batches them).
            if let Record::MavlinkOut(frame) = record {
                self.replayed
                    .entry(schema::MAVLINK_OUT)
                    .or_default()
                    .push((at.0.saturating_mul(1000), frame));
                continue;
            }
            self.encoder.encode(at, &record, &mut self.encoded);
            for (topic, t, data) in self.encoded.drain(..) {
                if schema::COMPARED.contains(&topic) {
                    self.replayed
                        .entry(topic)
                        .or_default()
                        .push((t.0.saturating_mul(1000), data));
                }
            }
        }
    }

    /// The session's scan stamped `stamp`, feeding it its recorded inputs as far as needed
    /// (the session is fed nothing else, so when it gets them does not matter).
    fn scan_stamped(&mut self, stamp: u64) -> Result<Option<Scan>, String> {
        loop {
            while self.scans.front().is_some_and(|s| s.stamp.0 < stamp) {
                self.scans.pop_front();
            }
            match self.scans.front() {
                Some(s) if s.stamp.0 == stamp => return Ok(self.scans.pop_front()),
                Some(_) => return Ok(None),
                None => {}
            }
            let Some((at, event, bytes)) = self.lidar_events.pop_front() else {
                return Ok(None);
            };
            self.report.inputs += 1;
            self.lidar(at, event, &bytes)?;
        }
    }

    fn lidar(&mut self, at: Timestamp, event: u32, bytes: &[u8]) -> Result<(), String> {
        match event {
            proto::LIDAR_START => self.lidar.start(at),
            proto::LIDAR_TIMEOUT => self.lidar.handle_timeout(at),
            proto::LIDAR_STOP => self.lidar.stop(at),
            proto::LIDAR_BYTES => self.lidar.handle_bytes(at, bytes),
            other => return Err(format!("unknown lidar event {other}")),
        }
        while let Some(s) = self.lidar.poll_scan() {
            self.scans.push_back(s);
        }
        while self.lidar.poll_transmit().is_some() {}
        while self.lidar.poll_motor().is_some() {}
        while self.lidar.poll_event().is_some() {}
        Ok(())
    }

    fn mavlink(&mut self, at: Timestamp, frame: &[u8]) -> Result<(), String> {
        self.deframer.push_datagram(frame);
        match self.deframer.next() {
            Some(Ok((h, m))) => {
                self.flight.handle_mavlink(at, h, &m);
                Ok(())
            }
            Some(Err(err)) => {
                self.report
                    .input_mismatches
                    .push(format!("{at}: a recorded frame does not decode: {err}"));
                Ok(())
            }
            None => Err("an empty frame".into()),
        }
    }

    fn input(&mut self, at: Timestamp, v: &serde_json::Value) -> Result<(), String> {
        let mismatch =
            |r: &mut ReplayReport, what: String| r.input_mismatches.push(format!("{at}: {what}"));
        match v["kind"].as_str() {
            Some("scan") => {
                let stamp = v["stamp_us"].as_u64().ok_or("a scan without stamp_us")?;
                match self.scan_stamped(stamp)? {
                    Some(scan) => {
                        self.report.scans += 1;
                        self.flight.handle_scan(at, &scan);
                    }
                    None => mismatch(
                        self.report,
                        format!(
                            "the lidar bytes no longer give the scan stamped {}",
                            Timestamp(stamp)
                        ),
                    ),
                }
            }
            Some("timer") => self.flight.handle_timeout(at),
            Some("replan_done") => match self.pending.pop_front() {
                Some(done) => self.flight.handle_replan(at, done),
                None => mismatch(
                    self.report,
                    "a re-plan result was recorded that replay never asked for".into(),
                ),
            },
            Some("replan_lost") => {
                self.pending.pop_front();
                self.flight
                    .replan_lost(v["why"].as_str().unwrap_or("lost (recorded)"));
            }
            Some("abort") => self
                .flight
                .abort(at, v["why"].as_str().unwrap_or("shutdown requested")),
            Some("map_save") => {
                if self.flight.poll_map_save(at).is_none() {
                    mismatch(
                        self.report,
                        "a map save was recorded that replay does not make".into(),
                    );
                }
            }
            Some("shutdown_mapping") => self.flight.shutdown_mapping(),
            other => return Err(format!("unknown input kind {other:?}")),
        }
        Ok(())
    }
}

/// A MAVLink frame for a person: its message and bytes.
fn describe_frame(frame: &[u8]) -> String {
    let mut d = Deframer::default();
    d.push_datagram(frame);
    let hex: String = frame.iter().map(|b| format!("{b:02x}")).collect();
    match d.next() {
        Some(Ok((_, m))) => format!("{m:?} [{hex}]"),
        _ => format!("[{hex}]"),
    }
}

/// Flies `rec`'s inputs through a new core built from its setup and compares its outputs.
pub fn replay(rec: &Recording) -> Result<ReplayReport, ReplayError> {
    let setup = &rec.setup;
    let config = &setup.config;
    let policy = Flight::policy_from_config(config)?;
    let mut report = ReplayReport::default();
    if policy.name() != setup.policy {
        report.warnings.push(format!(
            "recorded with the policy {:?}, replayed with {:?} (the configuration's): decisions will differ",
            setup.policy,
            policy.name()
        ));
    }
    if rec.dropped > 0 {
        report.warnings.push(format!(
            "the recorder dropped {} records while recording (its queue was full): the replay cannot be exact",
            rec.dropped
        ));
    }
    let planner = setup.planner.clone();
    let (sink, rx) = collecting_sink();
    let mut flight = Flight::new(config, policy, planner)
        .map_err(|e| ReplayError::Setup(e.to_string()))?
        .with_recorder(sink);
    if setup.background_replans {
        flight = flight.with_background_replans();
    }
    if let Some(map) = &setup.localization_map {
        let loc = crate::localization::LiveLocalizer::new(
            map,
            config.localization.clone(),
            config.planning.map_origin_in_local_m,
        )
        .map_err(|e| ReplayError::Setup(format!("the recorded localization map: {e}")))?;
        flight = flight.with_localizer(loc);
    }
    // The recording apart: the core's inputs (ordered by their number), the lidar session's,
    // and the compared outputs.
    let mut inputs: Vec<(u64, Timestamp, Fed)> = Vec::new();
    let mut lidar_events = VecDeque::new();
    let mut recorded: BTreeMap<&'static str, Vec<(u64, Vec<u8>)>> = BTreeMap::new();
    for (index, m) in rec.messages.iter().enumerate() {
        let Message {
            topic,
            log_time,
            data,
        } = m;
        let bad = |why: &str| ReplayError::BadInput {
            index,
            topic,
            at: Timestamp(log_time / 1000),
            why: why.into(),
        };
        if *topic == schema::MAVLINK_OUT {
            let b = proto::MavlinkOutBatch::decode(&data[..])
                .map_err(|e| bad(&format!("not a MavlinkOutBatch: {e}")))?;
            let cut = proto::pieces(&b.data, &b.size)
                .filter(|p| p.len() == b.dt_us.len())
                .ok_or_else(|| bad("its sizes do not cut its data"))?;
            let frames = recorded.entry(*topic).or_default();
            for (t, f) in proto::absolute(b.t0_us, &b.dt_us).into_iter().zip(cut) {
                frames.push((t.saturating_mul(1000), f.to_vec()));
            }
            continue;
        }
        if schema::COMPARED.contains(topic) {
            recorded
                .entry(*topic)
                .or_default()
                .push((*log_time, data.clone()));
            continue;
        }
        if !matches!(
            *topic,
            schema::MAVLINK_IN | schema::LIDAR_RAW | schema::INPUT
        ) {
            continue;
        }
        match *topic {
            schema::LIDAR_RAW => {
                let b = proto::LidarInputBatch::decode(&data[..])
                    .map_err(|e| bad(&format!("not a LidarInputBatch: {e}")))?;
                let n = b.dt_us.len();
                let bytes = proto::from_planes(&b.data, b.planes);
                let cut = proto::pieces(&bytes, &b.size)
                    .filter(|p| p.len() == n && b.event.len() == n)
                    .ok_or_else(|| bad("its columns do not agree"))?;
                let times = proto::absolute(b.t0_us, &b.dt_us);
                for ((t, e), bytes) in times.into_iter().zip(b.event).zip(cut) {
                    lidar_events.push_back((Timestamp(t), e, bytes.to_vec()));
                }
            }
            schema::MAVLINK_IN => {
                let b = proto::MavlinkInBatch::decode(&data[..])
                    .map_err(|e| bad(&format!("not a MavlinkInBatch: {e}")))?;
                let n = b.dt_us.len();
                let cut = proto::pieces(&b.data, &b.size)
                    .filter(|p| p.len() == n && b.seq_step.len() == n)
                    .ok_or_else(|| bad("its columns do not agree"))?;
                let mut seq = b.seq0;
                let times = proto::absolute(b.t0_us, &b.dt_us);
                for ((t, step), frame) in times.into_iter().zip(b.seq_step).zip(cut) {
                    seq += step;
                    inputs.push((seq, Timestamp(t), Fed::Mavlink(frame.to_vec())));
                }
            }
            _ => {
                let v = m.json().ok_or_else(|| bad("not JSON"))?;
                let serde_json::Value::Array(events) = &v["events"] else {
                    return Err(bad("no events"));
                };
                for e in events {
                    let at = e["t_us"]
                        .as_u64()
                        .ok_or_else(|| bad("an event without t_us"))?;
                    let seq = e["seq"]
                        .as_u64()
                        .ok_or_else(|| bad("an event without seq"))?;
                    inputs.push((seq, Timestamp(at), Fed::Core(e.clone())));
                }
            }
        }
    }
    inputs.sort_by_key(|i| i.0);
    let mut r = Replayer {
        flight,
        lidar: LidarSession::new(config.lidar.clone()),
        lidar_events,
        scans: VecDeque::new(),
        deframer: Deframer::default(),
        pending: VecDeque::new(),
        rx,
        encoder: Encoder::new(setup),
        encoded: Vec::new(),
        replayed: BTreeMap::new(),
        out: Vec::with_capacity(2048),
        report: &mut report,
    };
    let mut last = Timestamp::ZERO;
    for (index, (seq, at, fed)) in inputs.into_iter().enumerate() {
        r.report.inputs += 1;
        last = last.max(at);
        let (topic, result) = match &fed {
            Fed::Mavlink(e) => (schema::MAVLINK_IN, r.mavlink(at, e)),
            Fed::Core(v) => (schema::INPUT, r.input(at, v)),
        };
        result.map_err(|why| ReplayError::BadInput {
            index,
            topic,
            at,
            why: format!("input {seq}: {why}"),
        })?;
        r.settle();
    }
    let replayed = std::mem::take(&mut r.replayed);
    drop(r);
    report.duration_s = last.as_secs_f64();
    for topic in schema::COMPARED {
        let empty = Vec::new();
        let a = recorded.get(topic).unwrap_or(&empty);
        let b = replayed.get(topic).unwrap_or(&empty);
        let mut c = ChannelReport {
            topic,
            recorded: a.len(),
            replayed: b.len(),
            differing: 0,
            first: Vec::new(),
        };
        for i in 0..a.len().max(b.len()) {
            let (x, y) = (a.get(i), b.get(i));
            if x == y {
                continue;
            }
            c.differing += 1;
            if c.first.len() < FIRST_DIFFERENCES {
                let text = |m: Option<&(u64, Vec<u8>)>| {
                    m.map(|(t, d)| {
                        let shown = if *topic == schema::MAVLINK_OUT {
                            describe_frame(d)
                        } else {
                            String::from_utf8_lossy(d).into_owned()
                        };
                        (*t, shown)
                    })
                };
                c.first.push(Difference {
                    topic,
                    index: i,
                    recorded: text(x),
                    replayed: text(y),
                });
            }
        }
        report.channels.push(c);
    }
    Ok(report)
}
