//! The recordings' file names, rotation into parts, and the folder's size budget.
//!
//! In a folder a flight is `flight-NNNNNN.mcap`, numbered one past the highest there (a Pi
//! without a real-time clock may boot in the past, so names carry no date); its further parts
//! are `flight-NNNNNN-2.mcap`, `-3`, .... The oldest is the lowest number (and part).

use std::io;
use std::path::{Path, PathBuf};

/// Where a recorder writes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Target {
    /// A folder of numbered recordings, kept within the size budget.
    Directory(PathBuf),
    /// This file (replaced if it exists); further parts beside it as `NAME-2.mcap`, .... No
    /// budget: the caller chose the name.
    File(PathBuf),
}

impl Target {
    /// A path ending in `.mcap` is a file, anything else a folder.
    pub fn from_path(path: &Path) -> Target {
        if path.extension().is_some_and(|e| e == "mcap") {
            Target::File(path.to_path_buf())
        } else {
            Target::Directory(path.to_path_buf())
        }
    }
}

/// The file names of one flight's parts.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FileNames {
    dir: PathBuf,
    stem: String,
    /// In a folder of numbered recordings (the budget applies).
    numbered: bool,
}

/// A recording in a folder: its number, part, path and size.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Recording {
    /// The flight's number.
    pub flight: u64,
    /// The part, from 1.
    pub part: u32,
    /// The file.
    pub path: PathBuf,
    /// Its size, bytes.
    pub bytes: u64,
}

/// The flight number and part of a recording's file name, if it is one.
pub fn parse_name(name: &str) -> Option<(u64, u32)> {
    let rest = name.strip_prefix("flight-")?.strip_suffix(".mcap")?;
    let (num, part) = match rest.split_once('-') {
        Some((n, p)) => (n, p.parse::<u32>().ok().filter(|&p| p >= 2)?),
        None => (rest, 1),
    };
    if num.len() < 6 || !num.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    Some((num.parse().ok()?, part))
}

/// The numbered recordings in `dir`, oldest first.
pub fn recordings(dir: &Path) -> io::Result<Vec<Recording>> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        let name = entry.file_name();
        let Some((flight, part)) = name.to_str().and_then(parse_name) else {
            continue;
        };
        let meta = entry.metadata()?;
        if meta.is_file() {
            out.push(Recording {
                flight,
                part,
                path: entry.path(),
                bytes: meta.len(),
            });
        }
    }
    out.sort_by_key(|r| (r.flight, r.part));
    Ok(out)
}

/// Deletes the oldest recordings in `dir` until they add up to at most `budget` bytes, never
/// `keep` (the one being written). Returns the files deleted.
pub fn enforce_budget(dir: &Path, budget: u64, keep: &Path) -> io::Result<Vec<PathBuf>> {
    let all = recordings(dir)?;
    let mut total: u64 = all.iter().map(|r| r.bytes).sum();
    let mut deleted = Vec::new();
    for r in all {
        if total <= budget {
            break;
        }
        if r.path == keep {
            continue;
        }
        std::fs::remove_file(&r.path)?;
        total = total.saturating_sub(r.bytes);
        deleted.push(r.path);
    }
    Ok(deleted)
}

impl FileNames {
    /// The names for a new flight at `target`; a folder is created if missing.
    pub fn new(target: &Target) -> io::Result<FileNames> {
        match target {
            Target::Directory(dir) => {
                std::fs::create_dir_all(dir)?;
                let next = recordings(dir)?.last().map_or(1, |r| r.flight + 1);
                Ok(FileNames {
                    dir: dir.clone(),
                    stem: format!("flight-{next:06}"),
                    numbered: true,
                })
            }
            Target::File(path) => {
                let dir = match path.parent() {
                    Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
                    _ => PathBuf::from("."),
                };
                std::fs::create_dir_all(&dir)?;
                let stem = path
                    .file_stem()
                    .and_then(|s| s.to_str())
                    .ok_or_else(|| {
                        io::Error::new(
                            io::ErrorKind::InvalidInput,
                            format!("{}: not a file name", path.display()),
                        )
                    })?
                    .to_string();
                Ok(FileNames {
                    dir,
                    stem,
                    numbered: false,
                })
            }
        }
    }

    /// The file of part `part` (from 1).
    pub fn part(&self, part: u32) -> PathBuf {
        if part <= 1 {
            self.dir.join(format!("{}.mcap", self.stem))
        } else {
            self.dir.join(format!("{}-{part}.mcap", self.stem))
        }
    }

    /// The folder, when the size budget applies to it.
    pub fn budgeted_dir(&self) -> Option<&Path> {
        self.numbered.then_some(self.dir.as_path())
    }

    /// The flight's name (the first part's stem).
    pub fn stem(&self) -> &str {
        &self.stem
    }
}

/// The further parts of the recording `first` (`NAME-2.mcap`, `NAME-3.mcap`, ... beside it,
/// as long as they follow on).
pub fn following_parts(first: &Path) -> Vec<PathBuf> {
    let (Some(dir), Some(stem)) = (first.parent(), first.file_stem().and_then(|s| s.to_str()))
    else {
        return Vec::new();
    };
    (2..)
        .map(|n| dir.join(format!("{stem}-{n}.mcap")))
        .take_while(|p| p.is_file())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_sort_oldest_first() {
        assert_eq!(parse_name("flight-000012.mcap"), Some((12, 1)));
        assert_eq!(parse_name("flight-000012-3.mcap"), Some((12, 3)));
        assert_eq!(parse_name("flight-12.mcap"), None);
        assert_eq!(parse_name("flight-000012-1.mcap"), None);
        assert_eq!(parse_name("other.mcap"), None);
        let dir = std::env::temp_dir().join(format!("relax-files-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        for (name, len) in [
            ("flight-000002.mcap", 10),
            ("flight-000001-2.mcap", 10),
            ("flight-000001.mcap", 10),
            ("notes.txt", 100),
        ] {
            std::fs::write(dir.join(name), vec![0u8; len]).unwrap();
        }
        let names = FileNames::new(&Target::Directory(dir.clone())).unwrap();
        assert_eq!(names.part(1), dir.join("flight-000003.mcap"));
        assert_eq!(names.part(2), dir.join("flight-000003-2.mcap"));
        std::fs::write(names.part(1), vec![0u8; 10]).unwrap();
        // 40 bytes of recordings, a budget of 25: the two oldest go, never the one written.
        let gone = enforce_budget(&dir, 25, &names.part(1)).unwrap();
        assert_eq!(
            gone,
            vec![
                dir.join("flight-000001.mcap"),
                dir.join("flight-000001-2.mcap")
            ]
        );
        assert!(dir.join("notes.txt").exists());
        let gone = enforce_budget(&dir, 0, &names.part(1)).unwrap();
        assert_eq!(gone, vec![dir.join("flight-000002.mcap")]);
        assert!(names.part(1).exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
