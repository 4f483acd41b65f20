//! [`Recorder`]: the writer's thread, its MCAP files, their rotation and the size budget.
//!
//! Records come over a bounded channel ([`RecordSink`]). The thread encodes them
//! ([`Encoder`]), writes them into zstd chunks, and closes a chunk, writes it and syncs the file
//! at least every `flush` (so a power cut loses at most that much: a file cut short is read
//! back by `mcap recover`). A file past `max_file_bytes` is finished and the flight goes on in
//! its next part, which starts with the same header (metadata, the configuration, the maps),
//! so that each part opens alone in Foxglove.

use super::config::RecorderConfig;
use super::encode::{Encoded, Encoder};
use super::files::{FileNames, Target, enforce_budget};
use super::record::FlightSetup;
use super::schema::{self, CHANNELS};
use super::sink::{Counters, Msg, RecordSink, SinkMode};
use crate::time::Timestamp;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{self, BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, RecvTimeoutError, TryRecvError, sync_channel};
use std::time::{Duration, Instant};

/// The recording format's version, in the `relax` metadata record.
pub const FORMAT: &str = "1";

/// Records that may wait for the writer; past this a lossy sink drops them. A flight makes about
/// 400 a second, so this is 10 s of a stalled card; the channel allocates every slot up front
/// (56 bytes each).
pub const QUEUE_RECORDS: usize = 4096;

/// How often a lossy (relaxd's) writer takes what has queued: about 20 records a time in
/// flight, well inside [`QUEUE_RECORDS`].
const DRAIN_EVERY: Duration = Duration::from_millis(50);

/// zstd's level for the chunks. mcap streams a chunk into zstd without its size, so zstd sizes
/// its tables for a large input: 11 MB of them at level 9, under 1 MB at level 3. A chunk (2 s
/// of flight, about 90 kB) is too small for the larger tables to find much more: level 9 files
/// are only about 3% smaller.
const ZSTD_LEVEL: u32 = 3;

/// Why the recorder could not record.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    /// The folder or file could not be made or opened.
    #[error("flight recorder: cannot create {path}: {source}")]
    Create {
        /// The file or folder.
        path: PathBuf,
        /// Why.
        source: io::Error,
    },
    /// Writing the MCAP file failed.
    #[error("flight recorder: writing {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        source: mcap::McapError,
    },
    /// The writer's thread could not be started, or died.
    #[error("flight recorder: the writer thread {0}")]
    Thread(String),
}

/// How a recorder writes.
#[derive(Clone, Debug)]
pub struct RecorderOptions {
    /// Where.
    pub target: Target,
    /// Rotate past this size, bytes.
    pub max_file_bytes: u64,
    /// Keep a folder's recordings within this, bytes.
    pub budget_bytes: u64,
    /// Close and sync the open chunk at least this often.
    pub flush: Duration,
    /// What a full queue does.
    pub mode: SinkMode,
    /// Which MAVLink frames from the autopilot are kept.
    pub mavlink_in: super::config::MavlinkFrames,
}

impl RecorderOptions {
    /// The options of `[recorder]` (its folder), for a sink in `mode`.
    pub fn from_config(cfg: &RecorderConfig, mode: SinkMode) -> Self {
        RecorderOptions {
            target: cfg.target(),
            max_file_bytes: cfg.max_file_bytes(),
            budget_bytes: cfg.budget_bytes(),
            flush: Duration::from_secs_f64(cfg.flush_s),
            mode,
            mavlink_in: cfg.mavlink_in,
        }
    }
}

/// What a finished recorder wrote.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct RecorderSummary {
    /// The files of the flight, in order.
    pub files: Vec<PathBuf>,
    /// Records written.
    pub records: u64,
    /// Records dropped because the queue was full.
    pub dropped: u64,
    /// Bytes written, all parts.
    pub bytes: u64,
    /// Older recordings deleted to keep the budget.
    pub deleted: Vec<PathBuf>,
}

/// A running recorder: its thread and the sink that feeds it.
pub struct Recorder {
    sink: RecordSink,
    tx: std::sync::mpsc::SyncSender<Msg>,
    thread: Option<std::thread::JoinHandle<Result<RecorderSummary, RecorderError>>>,
    first: PathBuf,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("first", &self.first)
            .finish_non_exhaustive()
    }
}

/// A `Write + Seek` that shares how far the file reaches (mcap's writer owns its sink).
struct Counted {
    inner: BufWriter<File>,
    pos: u64,
    len: Arc<std::sync::atomic::AtomicU64>,
}

impl Write for Counted {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.pos += n as u64;
        self.len.fetch_max(self.pos, Ordering::Relaxed);
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

impl Seek for Counted {
    fn seek(&mut self, to: SeekFrom) -> io::Result<u64> {
        self.pos = self.inner.seek(to)?;
        Ok(self.pos)
    }
}

/// One open part of a flight.
struct Part {
    writer: mcap::Writer<Counted>,
    path: PathBuf,
    /// The same file, to sync it.
    sync: File,
    len: Arc<std::sync::atomic::AtomicU64>,
    channels: HashMap<&'static str, u16>,
    sequence: u32,
    /// Messages since the last flush.
    dirty: bool,
}

fn write_err(path: &Path) -> impl Fn(mcap::McapError) -> RecorderError + '_ {
    move |source| RecorderError::Write {
        path: path.to_path_buf(),
        source,
    }
}

fn create_err(path: &Path) -> impl Fn(io::Error) -> RecorderError + '_ {
    move |source| RecorderError::Create {
        path: path.to_path_buf(),
        source,
    }
}

/// The `relax` metadata record: what replay needs besides the configuration.
fn setup_metadata(setup: &FlightSetup, flight: &str, part: u32) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    m.insert("format".into(), FORMAT.into());
    m.insert("version".into(), env!("CARGO_PKG_VERSION").into());
    m.insert("source".into(), setup.source.clone());
    m.insert("policy".into(), setup.policy.clone());
    m.insert(
        "background_replans".into(),
        setup.background_replans.to_string(),
    );
    m.insert("flight".into(), flight.into());
    m.insert("part".into(), part.to_string());
    if let Some(planner) = &setup.planner {
        m.insert(
            "planner".into(),
            serde_json::to_string(planner.planning()).expect("the planning settings serialise"),
        );
    }
    m.insert(
        "localization_map".into(),
        setup.localization_map.is_some().to_string(),
    );
    if let Ok(t) = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH) {
        m.insert("started_unix_s".into(), t.as_secs().to_string());
    }
    m
}

impl Part {
    /// Creates `path` and writes the flight's header into it.
    fn open(
        path: &Path,
        setup: &FlightSetup,
        encoder: &Encoder,
        flight: &str,
        part: u32,
        at: Timestamp,
    ) -> Result<Part, RecorderError> {
        let file = File::create(path).map_err(create_err(path))?;
        let sync = file.try_clone().map_err(create_err(path))?;
        let len = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let counted = Counted {
            inner: BufWriter::with_capacity(1 << 16, file),
            pos: 0,
            len: len.clone(),
        };
        let w = write_err(path);
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(ZSTD_LEVEL)
            .profile("")
            .library(concat!("relax ", env!("CARGO_PKG_VERSION")))
            // Chunks close by time (`flush`); this only bounds one chunk's memory.
            .chunk_size(Some(4 << 20))
            // On this thread alone: the other cores are the flight's.
            .compression_threads(0)
            .create(counted)
            .map_err(&w)?;
        let mut channels = HashMap::new();
        for c in CHANNELS {
            let (schema_encoding, data, message_encoding) = schema::encoding(c.schema);
            let schema_id = writer
                .add_schema(c.schema, schema_encoding, &data)
                .map_err(&w)?;
            let id = writer
                .add_channel(schema_id, c.topic, message_encoding, &BTreeMap::new())
                .map_err(&w)?;
            channels.insert(c.topic, id);
        }
        writer
            .write_metadata(&mcap::records::Metadata {
                name: "relax".into(),
                metadata: setup_metadata(setup, flight, part),
            })
            .map_err(&w)?;
        let config = toml::to_string(&setup.config).expect("the configuration serialises");
        writer
            .attach(&mcap::Attachment {
                log_time: at.0 * 1000,
                create_time: at.0 * 1000,
                name: "config.toml".into(),
                media_type: "application/toml".into(),
                data: std::borrow::Cow::Borrowed(config.as_bytes()),
            })
            .map_err(&w)?;
        let mut p = Part {
            writer,
            path: path.to_path_buf(),
            sync,
            len,
            channels,
            sequence: 0,
            dirty: false,
        };
        for (topic, at, data) in encoder.setup_messages(at, setup) {
            p.write(at, topic, &data)?;
        }
        p.flush()?;
        Ok(p)
    }

    fn write(
        &mut self,
        at: Timestamp,
        topic: &'static str,
        data: &[u8],
    ) -> Result<(), RecorderError> {
        let channel_id = self.channels[topic];
        let t = at.0 * 1000;
        self.writer
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id,
                    sequence: self.sequence,
                    log_time: t,
                    publish_time: t,
                },
                data,
            )
            .map_err(write_err(&self.path))?;
        self.sequence = self.sequence.wrapping_add(1);
        self.dirty = true;
        Ok(())
    }

    /// Closes the open chunk, writes it out and syncs the file's data to the card.
    fn flush(&mut self) -> Result<(), RecorderError> {
        self.writer.flush().map_err(write_err(&self.path))?;
        self.sync
            .sync_data()
            .map_err(|e| write_err(&self.path)(e.into()))?;
        self.dirty = false;
        Ok(())
    }

    /// Writes the summary and the footer; returns the file's size.
    fn finish(mut self) -> Result<u64, RecorderError> {
        self.writer.finish().map_err(write_err(&self.path))?;
        let w = self.writer.into_inner();
        drop(w);
        self.sync
            .sync_all()
            .map_err(|e| write_err(&self.path)(e.into()))?;
        Ok(self.len.load(Ordering::Relaxed))
    }

    fn bytes(&self) -> u64 {
        self.len.load(Ordering::Relaxed)
    }
}

/// The writer's state on its thread.
struct Thread {
    opts: RecorderOptions,
    setup: FlightSetup,
    names: FileNames,
    encoder: Encoder,
    counters: Arc<Counters>,
    part: Option<Part>,
    part_no: u32,
    summary: RecorderSummary,
    /// The time of the latest record (the flight's clock).
    at: Timestamp,
    /// Dropped records already reported on the stats channel.
    dropped_reported: u64,
    /// The flight's time at the last flush.
    flushed_at: Timestamp,
}

impl Thread {
    fn part(&mut self) -> &mut Part {
        self.part
            .as_mut()
            .expect("a part is open while the thread runs")
    }

    fn write_all(&mut self, msgs: &mut Vec<Encoded>) -> Result<(), RecorderError> {
        for (topic, at, data) in msgs.drain(..) {
            self.part().write(at, topic, &data)?;
        }
        if self.part().bytes() >= self.opts.max_file_bytes {
            self.rotate()?;
        }
        Ok(())
    }

    /// Writes the pending batches and syncs the open chunk.
    fn flush(&mut self) -> Result<(), RecorderError> {
        let mut msgs = Vec::new();
        self.encoder.flush_batches(&mut msgs);
        for (topic, at, data) in msgs {
            self.part().write(at, topic, &data)?;
        }
        if self.part().dirty {
            self.part().flush()?;
        }
        Ok(())
    }

    fn stats(&mut self) -> Result<(), RecorderError> {
        let dropped = self.counters.dropped.load(Ordering::Relaxed);
        self.dropped_reported = dropped;
        let v = serde_json::json!({
            "records": self.summary.records,
            "dropped": dropped,
            "bytes": self.summary.bytes + self.part.as_ref().map_or(0, Part::bytes),
        });
        let at = self.at;
        self.part()
            .write(at, schema::RECORDER, v.to_string().as_bytes())
    }

    fn budget(&mut self, keep: &Path) {
        let Some(dir) = self.names.budgeted_dir().map(Path::to_path_buf) else {
            return;
        };
        match enforce_budget(&dir, self.opts.budget_bytes, keep) {
            Ok(gone) => {
                for g in &gone {
                    tracing::info!(file = %g.display(), "flight recorder: deleted the oldest recording (recorder.budget_mb)");
                }
                self.summary.deleted.extend(gone);
            }
            Err(e) => tracing::warn!(
                "flight recorder: keeping the budget in {}: {e}",
                dir.display()
            ),
        }
    }

    fn rotate(&mut self) -> Result<(), RecorderError> {
        let mut msgs = Vec::new();
        self.encoder.flush_batches(&mut msgs);
        for (topic, at, data) in msgs {
            self.part().write(at, topic, &data)?;
        }
        self.stats()?;
        let old = self.part.take().expect("a part is open");
        self.summary.bytes += old.finish()?;
        self.part_no += 1;
        let path = self.names.part(self.part_no);
        let part = Part::open(
            &path,
            &self.setup,
            &self.encoder,
            self.names.stem(),
            self.part_no,
            self.at,
        )?;
        tracing::info!(file = %path.display(), "flight recorder: next part (recorder.max_file_mb)");
        self.summary.files.push(path.clone());
        self.part = Some(part);
        self.budget(&path);
        Ok(())
    }

    fn run(mut self, rx: Receiver<Msg>) -> Result<RecorderSummary, RecorderError> {
        let mut msgs = Vec::new();
        let mut next_flush = Instant::now() + self.opts.flush;
        loop {
            let wait = next_flush.saturating_duration_since(Instant::now());
            let got = if self.opts.mode == SinkMode::Lossy {
                // Drained in batches: a writer asleep on the channel would be woken (a futex
                // call and a context switch each) by every one of a flight's ~400 records a
                // second; asleep on a timer, it costs the producers nothing.
                match rx.try_recv() {
                    Ok(m) => Ok(m),
                    Err(TryRecvError::Empty) => {
                        std::thread::sleep(DRAIN_EVERY.min(wait));
                        Err(RecvTimeoutError::Timeout)
                    }
                    Err(TryRecvError::Disconnected) => Err(RecvTimeoutError::Disconnected),
                }
            } else {
                rx.recv_timeout(wait)
            };
            match got {
                Ok(Msg::Record(at, record)) => {
                    self.at = self.at.max(at);
                    self.summary.records += 1;
                    self.encoder.encode(at, &record, &mut msgs);
                    self.write_all(&mut msgs)?;
                }
                Ok(Msg::Finish) | Err(RecvTimeoutError::Disconnected) => break,
                Err(RecvTimeoutError::Timeout) => {}
            }
            // By the wall clock (what a power cut loses) or by the flight's (a lockstep flight
            // runs many seconds in one: its chunks stay as long as relaxd's).
            if Instant::now() >= next_flush || self.at >= self.flushed_at + self.opts.flush {
                self.flushed_at = self.at;
                next_flush = Instant::now() + self.opts.flush;
                if self.counters.dropped.load(Ordering::Relaxed) != self.dropped_reported {
                    self.stats()?;
                }
                self.flush()?;
            }
        }
        let mut rest = Vec::new();
        self.encoder.flush_batches(&mut rest);
        self.write_all(&mut rest)?;
        self.stats()?;
        let part = self.part.take().expect("a part is open");
        self.summary.bytes += part.finish()?;
        self.summary.dropped = self.counters.dropped.load(Ordering::Relaxed);
        Ok(self.summary)
    }
}

impl Recorder {
    /// Opens the flight's first file at `opts.target` (errors come out here, before the
    /// flight), writes its header from `setup`, and starts the writer's thread. `at` is the
    /// flight's clock now.
    pub fn start(
        opts: RecorderOptions,
        setup: FlightSetup,
        at: Timestamp,
    ) -> Result<Recorder, RecorderError> {
        let dir_of = |t: &Target| match t {
            Target::Directory(d) => d.clone(),
            Target::File(f) => f.clone(),
        };
        let names = FileNames::new(&opts.target).map_err(create_err(&dir_of(&opts.target)))?;
        let encoder = Encoder::new(&setup);
        let first = names.part(1);
        let part = Part::open(&first, &setup, &encoder, names.stem(), 1, at)?;
        let (tx, rx) = sync_channel(QUEUE_RECORDS);
        let counters = Arc::new(Counters::default());
        let all = opts.mavlink_in == super::config::MavlinkFrames::All;
        let sink = RecordSink::new(tx.clone(), counters.clone(), opts.mode, all);
        let lossy = opts.mode == SinkMode::Lossy;
        let mut thread = Thread {
            opts,
            setup,
            names,
            encoder,
            counters,
            part: Some(part),
            part_no: 1,
            summary: RecorderSummary {
                files: vec![first.clone()],
                ..RecorderSummary::default()
            },
            at,
            dropped_reported: 0,
            flushed_at: at,
        };
        thread.budget(&first);
        let handle = std::thread::Builder::new()
            .name("relax-recorder".into())
            .spawn(move || {
                if lossy {
                    lower_priority();
                }
                let r = thread.run(rx);
                if let Err(e) = &r {
                    // Said when it happens; the producers' records are dropped from here on.
                    tracing::error!("{e}: the rest of the flight is not recorded");
                }
                r
            })
            .map_err(|e| RecorderError::Thread(format!("could not start: {e}")))?;
        Ok(Recorder {
            sink,
            tx,
            thread: Some(handle),
            first,
        })
    }

    /// A handle for a producer.
    pub fn sink(&self) -> RecordSink {
        self.sink.clone()
    }

    /// The flight's first file.
    pub fn path(&self) -> &Path {
        &self.first
    }

    /// Writes what is queued, finishes the file (summary, footer, sync) and ends the thread.
    pub fn finish(mut self) -> Result<RecorderSummary, RecorderError> {
        // Blocking: at the end of a flight there is nothing left to hold up.
        let _ = self.tx.send(Msg::Finish);
        match self.thread.take().map(|h| h.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(RecorderError::Thread("panicked".into())),
            None => Err(RecorderError::Thread("was already finished".into())),
        }
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if let Some(h) = self.thread.take() {
            let _ = self.tx.send(Msg::Finish);
            let _ = h.join();
        }
    }
}

/// The writer's thread yields to the flight's: nice 10 for this thread alone (Linux).
fn lower_priority() {
    // SAFETY: plain syscalls on this thread's own id; no memory is passed.
    let r = unsafe { libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, 10) };
    if r != 0 {
        tracing::debug!(
            "flight recorder: cannot lower the writer's priority: {}",
            io::Error::last_os_error()
        );
    }
}
