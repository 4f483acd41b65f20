//! Reading a recording back: its setup (the `relax` metadata, the configuration attachment,
//! the maps) and its messages in the order they were written, across the flight's parts.
//! Every failure names the file and what is wrong with it.

use super::encode::grid_to_map;
use super::files::following_parts;
use super::record::FlightSetup;
use super::schema::{self, CHANNELS};
use super::writer::FORMAT;
use crate::config::Config;
use crate::route::{PlanningConfig, RoutePlanner};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// MCAP's magic bytes, at both ends of a whole file.
const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// Why a recording could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The file could not be read at all.
    #[error("{path}: cannot read: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not MCAP.
    #[error("{path}: not an MCAP file (it does not start with MCAP's magic bytes)")]
    NotMcap {
        /// The file.
        path: PathBuf,
    },
    /// The file is cut short or damaged.
    #[error(
        "{path}: {why}; `mcap recover {path} -o recovered.mcap` keeps the whole chunks of a file cut short"
    )]
    Damaged {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
    /// An MCAP file, but not one relax's recorder wrote (or it lacks what replay needs).
    #[error("{path}: not a relax flight recording: {why}")]
    NotRelax {
        /// The file.
        path: PathBuf,
        /// What is missing.
        why: String,
    },
    /// A later part of a flight given alone.
    #[error(
        "{path}: part {part} of flight {flight}: give the flight's first part (its parts are replayed in order)"
    )]
    NotFirstPart {
        /// The file.
        path: PathBuf,
        /// The flight's name.
        flight: String,
        /// This file's part.
        part: String,
    },
}

/// One message as written.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Message {
    /// Its channel's topic.
    pub topic: &'static str,
    /// Log time, nanoseconds on the flight's clock.
    pub log_time: u64,
    /// The JSON.
    pub data: Vec<u8>,
}

impl Message {
    /// The message as JSON; `None` when it is not.
    pub fn json(&self) -> Option<serde_json::Value> {
        serde_json::from_slice(&self.data).ok()
    }
}

/// A recording read back.
#[derive(Debug)]
pub struct Recording {
    /// The files read, in order.
    pub files: Vec<PathBuf>,
    /// What the core was built from.
    pub setup: FlightSetup,
    /// Every message, in the order written.
    pub messages: Vec<Message>,
    /// Records the recorder dropped on a full queue (its last count).
    pub dropped: u64,
}

/// One file's contents.
struct File {
    metadata: Option<HashMap<String, String>>,
    config: Option<Vec<u8>>,
    topics: Vec<&'static str>,
    messages: Vec<Message>,
}

fn read_file(path: &Path) -> Result<File, ReadError> {
    let bytes = std::fs::read(path).map_err(|source| ReadError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    if !bytes.starts_with(MAGIC) {
        return Err(ReadError::NotMcap {
            path: path.to_path_buf(),
        });
    }
    let damaged = |why: String| ReadError::Damaged {
        path: path.to_path_buf(),
        why,
    };
    if !bytes.ends_with(MAGIC) || bytes.len() < 2 * MAGIC.len() {
        return Err(damaged(
            "it ends without MCAP's footer (cut short: power lost or relaxd killed while recording?)"
                .into(),
        ));
    }
    let reader = mcap::read::ChunkFlattener::new_with_options(
        &bytes,
        mcap::read::Options::ValidateChunkCrcs.into(),
    )
    .map_err(|e| damaged(e.to_string()))?;
    let mut file = File {
        metadata: None,
        config: None,
        topics: Vec::new(),
        messages: Vec::new(),
    };
    let mut channels: HashMap<u16, &'static str> = HashMap::new();
    for record in reader {
        match record.map_err(|e| damaged(e.to_string()))? {
            mcap::records::Record::Channel(c) => {
                if let Some(known) = CHANNELS.iter().find(|k| k.topic == c.topic) {
                    channels.insert(c.id, known.topic);
                    file.topics.push(known.topic);
                }
            }
            mcap::records::Record::Message { header, data } => {
                if let Some(topic) = channels.get(&header.channel_id) {
                    file.messages.push(Message {
                        topic,
                        log_time: header.log_time,
                        data: data.into_owned(),
                    });
                }
            }
            mcap::records::Record::Metadata(m) if m.name == "relax" && file.metadata.is_none() => {
                file.metadata = Some(m.metadata.into_iter().collect());
            }
            mcap::records::Record::Attachment { header, data, .. }
                if header.name == "config.toml" && file.config.is_none() =>
            {
                file.config = Some(data.into_owned());
            }
            _ => {}
        }
    }
    Ok(file)
}

fn not_relax(path: &Path, why: impl Into<String>) -> ReadError {
    ReadError::NotRelax {
        path: path.to_path_buf(),
        why: why.into(),
    }
}

/// What replay needs from the first part: the setup.
fn setup_of(path: &Path, file: &File) -> Result<FlightSetup, ReadError> {
    let meta = file
        .metadata
        .as_ref()
        .ok_or_else(|| not_relax(path, "it has no `relax` metadata record"))?;
    let get = |k: &str| {
        meta.get(k)
            .ok_or_else(|| not_relax(path, format!("its `relax` metadata has no `{k}`")))
    };
    let format = get("format")?;
    if format != FORMAT {
        return Err(not_relax(
            path,
            format!("recording format {format}; this build reads format {FORMAT}"),
        ));
    }
    if get("part")? != "1" {
        return Err(ReadError::NotFirstPart {
            path: path.to_path_buf(),
            flight: get("flight")?.clone(),
            part: get("part")?.clone(),
        });
    }
    for topic in [schema::INPUT, schema::MAVLINK_IN, schema::LIDAR_RAW] {
        if !file.topics.contains(&topic) {
            return Err(not_relax(path, format!("it has no channel {topic}")));
        }
    }
    let text = file
        .config
        .as_ref()
        .ok_or_else(|| not_relax(path, "it has no config.toml attachment"))?;
    let text =
        std::str::from_utf8(text).map_err(|_| not_relax(path, "its config.toml is not text"))?;
    let config: Config = toml::from_str(text).map_err(|e| {
        not_relax(
            path,
            format!(
                "its config.toml does not read with this build: {}",
                e.message()
            ),
        )
    })?;
    // relaxd flew only a valid configuration; an edited one must not reach the core.
    let problems = config.problems();
    if !problems.is_empty() {
        return Err(not_relax(
            path,
            format!("its config.toml is not valid: {}", problems.join("; ")),
        ));
    }
    let grid = |topic: &str| -> Result<Option<crate::mapping::map_file::MapImage>, ReadError> {
        let Some(m) = file.messages.iter().find(|m| m.topic == topic) else {
            return Ok(None);
        };
        let v = m
            .json()
            .ok_or_else(|| not_relax(path, format!("its {topic} message is not JSON")))?;
        grid_to_map(&v)
            .map(Some)
            .map_err(|e| not_relax(path, format!("its {topic} grid: {e}")))
    };
    let planner = match meta.get("planner") {
        None => None,
        Some(p) => {
            let planning: PlanningConfig = serde_json::from_str(p)
                .map_err(|e| not_relax(path, format!("its planner settings do not read: {e}")))?;
            let map = grid(schema::MAP)?
                .ok_or_else(|| not_relax(path, "it planned on a map but has no /map message"))?;
            Some(
                RoutePlanner::from_image(&map, &planning, Path::new(schema::MAP))
                    .map_err(|e| not_relax(path, format!("its /map does not plan: {e}")))?,
            )
        }
    };
    let localization_map = if get("localization_map")? == "true" {
        Some(grid(schema::LOCALIZATION_MAP)?.ok_or_else(|| {
            not_relax(
                path,
                "it localized in a map but has no /localization_map message",
            )
        })?)
    } else {
        None
    };
    Ok(FlightSetup {
        source: get("source")?.clone(),
        config,
        policy: get("policy")?.clone(),
        background_replans: get("background_replans")? == "true",
        planner,
        localization_map,
    })
}

/// Reads the recording that starts with `first`, and its further parts beside it
/// (`NAME-2.mcap`, ...).
pub fn read(first: &Path) -> Result<Recording, ReadError> {
    let file = read_file(first)?;
    let setup = setup_of(first, &file)?;
    let flight = file
        .metadata
        .as_ref()
        .and_then(|m| m.get("flight").cloned())
        .unwrap_or_default();
    let mut files = vec![first.to_path_buf()];
    let mut messages = file.messages;
    for (n, path) in following_parts(first).into_iter().enumerate() {
        let part = read_file(&path)?;
        let meta = part.metadata.unwrap_or_default();
        let want = (n + 2).to_string();
        if meta.get("flight") != Some(&flight) || meta.get("part") != Some(&want) {
            return Err(not_relax(
                &path,
                format!(
                    "expected part {want} of flight {flight} beside {}",
                    first.display()
                ),
            ));
        }
        messages.extend(part.messages);
        files.push(path);
    }
    let dropped = messages
        .iter()
        .filter(|m| m.topic == schema::RECORDER)
        .filter_map(|m| m.json()?.get("dropped")?.as_u64())
        .max()
        .unwrap_or(0);
    Ok(Recording {
        files,
        setup,
        messages,
        dropped,
    })
}
