//! ROS `map_server` map files: a PGM image plus a flat YAML description.
//!
//! This is one of the modules whose job is file I/O, so it reads and writes files directly.
//! Conventions (as `map_server` / `map_saver` use them):
//! - `origin: [x, y, yaw]` is the pose of the lower-left corner of the lower-left pixel.
//! - The PGM stores the top row first; [`MapImage::cells`] stores the bottom row first (row index
//!   grows with map y), so rows are flipped on read and on write.
//! - Loading classifies each pixel by `p = (maxval - v) / maxval` (or `v / maxval` with
//!   `negate: 1`): `p > occupied_thresh` occupied, `p < free_thresh` free, otherwise unknown.
//!   With the usual `maxval = 255` this is `map_server`'s `(255 - v) / 255`.
//! - Saving writes 254 for free, 0 for occupied and 205 for unknown, `mode: trinary`.
//!
//! The YAML is parsed by hand (flat `key: value` lines, `#` comments, `[a, b, c]` lists) so
//! errors can name the line.

use std::fmt::Write as _;
use std::fs;
use std::io::Write as _;
use std::path::{Path, PathBuf};

/// One cell of a three-state map.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Cell {
    /// Known to be free space.
    Free,
    /// Known to hold an obstacle.
    Occupied,
    /// Never observed (or observed without a clear verdict).
    Unknown,
}

/// A three-state map as `map_server` loads it.
#[derive(Clone, Debug, PartialEq)]
pub struct MapImage {
    /// Cells per row.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Cell edge length, metres per cell (> 0).
    pub resolution: f64,
    /// Map-frame pose `[x m, y m, yaw rad]` of the lower-left corner of the lower-left cell.
    pub origin: [f64; 3],
    /// Row-major cells; row 0 is the BOTTOM row, so map y grows with the row index.
    /// Length `width * height`.
    pub cells: Vec<Cell>,
}

impl MapImage {
    /// A map of `width` x `height` cells all set to `fill`.
    pub fn new(width: u32, height: u32, resolution: f64, origin: [f64; 3], fill: Cell) -> Self {
        MapImage {
            width,
            height,
            resolution,
            origin,
            cells: vec![fill; width as usize * height as usize],
        }
    }

    /// Index into [`MapImage::cells`] of cell `(ix, iy)`, `None` outside the map.
    pub fn index(&self, ix: i64, iy: i64) -> Option<usize> {
        if ix < 0 || iy < 0 || ix >= self.width as i64 || iy >= self.height as i64 {
            return None;
        }
        Some(iy as usize * self.width as usize + ix as usize)
    }

    /// The cell in column `ix`, row `iy` (row 0 at the bottom); `None` outside the map.
    pub fn get(&self, ix: i64, iy: i64) -> Option<Cell> {
        self.index(ix, iy).and_then(|i| self.cells.get(i).copied())
    }

    /// Sets cell `(ix, iy)`; returns false (and does nothing) outside the map.
    pub fn set(&mut self, ix: i64, iy: i64, cell: Cell) -> bool {
        match self.index(ix, iy).and_then(|i| self.cells.get_mut(i)) {
            Some(c) => {
                *c = cell;
                true
            }
            None => false,
        }
    }

    /// Unbounded cell coordinates of world point `(x, y)` (may lie outside the map).
    pub fn world_to_cell_unbounded(&self, x: f64, y: f64) -> (i64, i64) {
        let (s, c) = self.origin[2].sin_cos();
        let dx = x - self.origin[0];
        let dy = y - self.origin[1];
        // Rotate into the image frame (inverse of the origin's yaw).
        let lx = c * dx + s * dy;
        let ly = -s * dx + c * dy;
        (
            (lx / self.resolution).floor() as i64,
            (ly / self.resolution).floor() as i64,
        )
    }

    /// The cell `(ix, iy)` that contains world point `(x, y)`, `None` outside the map.
    pub fn world_to_cell(&self, x: f64, y: f64) -> Option<(u32, u32)> {
        let (ix, iy) = self.world_to_cell_unbounded(x, y);
        self.index(ix, iy)?;
        Some((ix as u32, iy as u32))
    }

    /// World coordinates of the centre of cell `(ix, iy)` (any indices, also outside the map).
    pub fn cell_center(&self, ix: i64, iy: i64) -> (f64, f64) {
        let lx = (ix as f64 + 0.5) * self.resolution;
        let ly = (iy as f64 + 0.5) * self.resolution;
        let (s, c) = self.origin[2].sin_cos();
        (
            self.origin[0] + c * lx - s * ly,
            self.origin[1] + s * lx + c * ly,
        )
    }

    fn check(&self) -> Result<(), String> {
        if !(self.resolution.is_finite() && self.resolution > 0.0) {
            return Err(format!(
                "resolution {} must be finite and > 0",
                self.resolution
            ));
        }
        if self.origin.iter().any(|v| !v.is_finite()) {
            return Err(format!("origin {:?} must be finite", self.origin));
        }
        if self.width == 0 || self.height == 0 {
            return Err(format!("empty map ({} x {})", self.width, self.height));
        }
        let n = self.width as usize * self.height as usize;
        if self.cells.len() != n {
            return Err(format!(
                "{} cells for a {} x {} map (expected {n})",
                self.cells.len(),
                self.width,
                self.height
            ));
        }
        Ok(())
    }
}

/// How pixel values become cells (`mode:` in the YAML).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum MapMode {
    /// Thresholds give free / occupied / unknown (the default).
    Trinary,
    /// Like trinary for this three-state map: values between the thresholds, which map_server
    /// scales to an occupancy percentage, become [`Cell::Unknown`].
    Scale,
    /// The pixel value is an occupancy percentage (0-100, anything else unknown), classified
    /// with the thresholds; `negate` is ignored, as in map_server.
    Raw,
}

/// Everything the YAML file says, parsed.
#[derive(Clone, Debug, PartialEq)]
pub struct MapMeta {
    /// Image path as written in the YAML (relative paths are relative to the YAML's folder).
    pub image: PathBuf,
    /// Metres per cell.
    pub resolution: f64,
    /// `[x, y, yaw]` of the lower-left pixel's corner.
    pub origin: [f64; 3],
    /// Whether white means occupied.
    pub negate: bool,
    /// Occupancy probability above which a pixel is occupied (default 0.65).
    pub occupied_thresh: f64,
    /// Occupancy probability below which a pixel is free (default 0.196).
    pub free_thresh: f64,
    /// Pixel interpretation.
    pub mode: MapMode,
    /// Where the map frame is on Earth (relax's `geo_origin` and `geo_heading` keys), when
    /// the survey had a global origin.
    pub geo: Option<MapGeo>,
}

/// Where a map's frame lies on Earth: the geodetic position of its (0, 0, 0) and the bearing
/// of its +y axis. Written by relax beside map_server's keys, which ROS tools ignore.
#[derive(Copy, Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MapGeo {
    /// The map frame's origin: latitude, longitude, and the altitude of its z = 0, AMSL.
    pub origin: crate::frames::Geodetic,
    /// Bearing of the map's +y axis, degrees clockwise from true north. A survey map's axes
    /// are PX4's east and north, so relax writes 0 (and places only such maps).
    pub heading_deg: f64,
}

/// Errors of map file loading and saving; each names the file, and the line or key where known.
#[derive(Debug, thiserror::Error)]
pub enum MapFileError {
    /// A file could not be read, written or renamed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The image named in the YAML does not exist.
    #[error("{yaml}:{line}: image file {image} not found")]
    MissingImage {
        /// The YAML file.
        yaml: PathBuf,
        /// Line of the `image:` key.
        line: usize,
        /// The resolved image path.
        image: PathBuf,
    },
    /// A line of the YAML is not `key: value`, or a key appears twice.
    #[error("{path}:{line}: {msg}")]
    YamlSyntax {
        /// The YAML file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// A required key is absent.
    #[error("{path}: missing key `{key}`")]
    MissingKey {
        /// The YAML file.
        path: PathBuf,
        /// The key.
        key: &'static str,
    },
    /// A key has a value that is not valid for it.
    #[error("{path}:{line}: key `{key}`: {msg}")]
    BadValue {
        /// The YAML file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The key.
        key: String,
        /// What is wrong.
        msg: String,
    },
    /// The PGM is corrupt, truncated or of an unsupported kind.
    #[error("{path}:{line}: {msg}")]
    Pgm {
        /// The PGM file.
        path: PathBuf,
        /// 1-based line number where the problem was found (header or P2 data).
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// A line of a trajectory file ([`load_trajectory`]) is malformed.
    #[error("{path}:{line}: {msg}")]
    Trajectory {
        /// The CSV file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// The map handed to [`save_map`] is inconsistent.
    #[error("cannot save {path}: {msg}")]
    InvalidMap {
        /// The YAML file that was to be written.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> MapFileError + '_ {
    move |source| MapFileError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Strips a `#` comment that is not inside quotes.
fn strip_comment(line: &str) -> &str {
    let mut quote: Option<char> = None;
    for (i, ch) in line.char_indices() {
        match (quote, ch) {
            (None, '#') => return &line[..i],
            (None, '"' | '\'') => quote = Some(ch),
            (Some(q), c) if c == q => quote = None,
            _ => {}
        }
    }
    line
}

fn unquote(v: &str) -> &str {
    let v = v.trim();
    for q in ['"', '\''] {
        if v.len() >= 2 && v.starts_with(q) && v.ends_with(q) {
            return &v[1..v.len() - 1];
        }
    }
    v
}

struct Entry {
    line: usize,
    value: String,
}

/// Parses the flat YAML into `key -> (line, value)`.
fn parse_yaml(path: &Path, text: &str) -> Result<Vec<(String, Entry)>, MapFileError> {
    let mut out: Vec<(String, Entry)> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let body = strip_comment(raw).trim_end();
        if body.trim().is_empty() || body.trim() == "---" {
            continue;
        }
        let Some((k, v)) = body.split_once(':') else {
            return Err(MapFileError::YamlSyntax {
                path: path.to_path_buf(),
                line,
                msg: format!("expected `key: value`, found `{}`", body.trim()),
            });
        };
        let key = unquote(k).to_string();
        if key.is_empty() {
            return Err(MapFileError::YamlSyntax {
                path: path.to_path_buf(),
                line,
                msg: "empty key".into(),
            });
        }
        if let Some((_, prev)) = out.iter().find(|(pk, _)| *pk == key) {
            return Err(MapFileError::YamlSyntax {
                path: path.to_path_buf(),
                line,
                msg: format!("key `{key}` repeated (first on line {})", prev.line),
            });
        }
        out.push((
            key,
            Entry {
                line,
                value: v.trim().to_string(),
            },
        ));
    }
    Ok(out)
}

fn parse_f64(path: &Path, key: &str, e: &Entry, text: &str) -> Result<f64, MapFileError> {
    let t = unquote(text);
    match t.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        _ => Err(MapFileError::BadValue {
            path: path.to_path_buf(),
            line: e.line,
            key: key.to_string(),
            msg: format!("`{t}` is not a finite number"),
        }),
    }
}

/// Reads and checks the YAML file of a map.
pub fn load_meta(yaml_path: &Path) -> Result<(MapMeta, usize), MapFileError> {
    let text = fs::read_to_string(yaml_path).map_err(io_err(yaml_path))?;
    parse_meta(yaml_path, &text)
}

/// Checks the text of a map's YAML file (`yaml_path` only names it in errors); also returns the
/// line of the `image:` key.
pub fn parse_meta(yaml_path: &Path, text: &str) -> Result<(MapMeta, usize), MapFileError> {
    let entries = parse_yaml(yaml_path, text)?;
    let get = |key: &str| entries.iter().find(|(k, _)| k == key).map(|(_, e)| e);
    let bad = |e: &Entry, key: &str, msg: String| MapFileError::BadValue {
        path: yaml_path.to_path_buf(),
        line: e.line,
        key: key.to_string(),
        msg,
    };
    let missing = |key: &'static str| MapFileError::MissingKey {
        path: yaml_path.to_path_buf(),
        key,
    };

    let image_e = get("image").ok_or_else(|| missing("image"))?;
    let image = unquote(&image_e.value);
    if image.is_empty() {
        return Err(bad(image_e, "image", "empty image path".into()));
    }

    let res_e = get("resolution").ok_or_else(|| missing("resolution"))?;
    let resolution = parse_f64(yaml_path, "resolution", res_e, &res_e.value)?;
    if resolution <= 0.0 {
        return Err(bad(
            res_e,
            "resolution",
            format!("{resolution} must be > 0"),
        ));
    }

    let or_e = get("origin").ok_or_else(|| missing("origin"))?;
    let origin = parse_list::<3>(yaml_path, "origin", or_e, "[x, y, yaw]")?;

    let negate = match get("negate") {
        None => false,
        Some(e) => match unquote(&e.value) {
            "0" | "false" | "False" => false,
            "1" | "true" | "True" => true,
            other => return Err(bad(e, "negate", format!("`{other}` is not 0 or 1"))),
        },
    };
    let thresh = |key: &'static str, default: f64| -> Result<f64, MapFileError> {
        match get(key) {
            None => Ok(default),
            Some(e) => {
                let v = parse_f64(yaml_path, key, e, &e.value)?;
                if !(0.0..=1.0).contains(&v) {
                    return Err(bad(e, key, format!("{v} is outside [0, 1]")));
                }
                Ok(v)
            }
        }
    };
    let occupied_thresh = thresh("occupied_thresh", 0.65)?;
    let free_thresh = thresh("free_thresh", 0.196)?;
    if free_thresh > occupied_thresh {
        let e = get("free_thresh").or(get("occupied_thresh"));
        let line = e.map_or(0, |e| e.line);
        return Err(MapFileError::BadValue {
            path: yaml_path.to_path_buf(),
            line,
            key: "free_thresh".into(),
            msg: format!("free_thresh {free_thresh} exceeds occupied_thresh {occupied_thresh}"),
        });
    }
    let mode = match get("mode") {
        None => MapMode::Trinary,
        Some(e) => match unquote(&e.value) {
            "trinary" => MapMode::Trinary,
            "scale" => MapMode::Scale,
            "raw" => MapMode::Raw,
            other => {
                return Err(bad(
                    e,
                    "mode",
                    format!("unknown mode `{other}` (trinary, scale or raw)"),
                ));
            }
        },
    };
    let geo = match (get("geo_origin"), get("geo_heading")) {
        (None, None) => None,
        (None, Some(e)) => {
            return Err(bad(
                e,
                "geo_heading",
                "given without `geo_origin: [lat, lon, alt]`".into(),
            ));
        }
        (Some(e), heading) => {
            let v = parse_list::<3>(yaml_path, "geo_origin", e, "[lat, lon, alt]")?;
            if !(-90.0..=90.0).contains(&v[0]) {
                return Err(bad(
                    e,
                    "geo_origin",
                    format!("latitude {} is outside [-90, 90] degrees", v[0]),
                ));
            }
            if !(-180.0..=180.0).contains(&v[1]) {
                return Err(bad(
                    e,
                    "geo_origin",
                    format!("longitude {} is outside [-180, 180] degrees", v[1]),
                ));
            }
            let heading_deg = match heading {
                None => 0.0,
                Some(h) => parse_f64(yaml_path, "geo_heading", h, &h.value)?,
            };
            Some(MapGeo {
                origin: crate::frames::Geodetic {
                    lat_deg: v[0],
                    lon_deg: v[1],
                    alt_m: v[2],
                },
                heading_deg,
            })
        }
    };
    Ok((
        MapMeta {
            image: PathBuf::from(image),
            resolution,
            origin,
            negate,
            occupied_thresh,
            free_thresh,
            mode,
            geo,
        },
        image_e.line,
    ))
}

/// A `[a, b, c]` list of `N` finite numbers (`shape` names it in errors).
fn parse_list<const N: usize>(
    path: &Path,
    key: &str,
    e: &Entry,
    shape: &str,
) -> Result<[f64; N], MapFileError> {
    let bad = |msg: String| MapFileError::BadValue {
        path: path.to_path_buf(),
        line: e.line,
        key: key.to_string(),
        msg,
    };
    let v = e.value.trim();
    let Some(inner) = v.strip_prefix('[').and_then(|s| s.strip_suffix(']')) else {
        return Err(bad(format!("expected `{shape}`, found `{v}`")));
    };
    let parts: Vec<&str> = inner.split(',').map(str::trim).collect();
    if parts.len() != N {
        return Err(bad(format!("expected {N} numbers, found {}", parts.len())));
    }
    let mut out = [0.0; N];
    for (o, p) in out.iter_mut().zip(&parts) {
        *o = parse_f64(path, key, e, p)?;
    }
    Ok(out)
}

/// A decoded PGM: dimensions, maxval and pixel values, top row first.
struct Pgm {
    width: u32,
    height: u32,
    maxval: u32,
    pixels: Vec<u8>,
}

/// Tokenizer over a PGM header (and P2 body) that tracks line numbers and skips comments.
struct PgmTokens<'a> {
    data: &'a [u8],
    pos: usize,
    line: usize,
}

impl<'a> PgmTokens<'a> {
    /// The next whitespace-separated token, skipping `#` comments.
    fn next_token(&mut self) -> Option<&'a [u8]> {
        loop {
            let &b = self.data.get(self.pos)?;
            if b == b'#' {
                while let Some(&c) = self.data.get(self.pos) {
                    if c == b'\n' {
                        break;
                    }
                    self.pos += 1;
                }
            } else if b.is_ascii_whitespace() {
                if b == b'\n' {
                    self.line += 1;
                }
                self.pos += 1;
            } else {
                break;
            }
        }
        let start = self.pos;
        while let Some(&c) = self.data.get(self.pos) {
            if c.is_ascii_whitespace() || c == b'#' {
                break;
            }
            self.pos += 1;
        }
        Some(&self.data[start..self.pos])
    }
}

fn decode_pgm(path: &Path, data: &[u8]) -> Result<Pgm, MapFileError> {
    let err = |line: usize, msg: String| MapFileError::Pgm {
        path: path.to_path_buf(),
        line,
        msg,
    };
    let mut t = PgmTokens {
        data,
        pos: 0,
        line: 1,
    };
    let magic = t.next_token().unwrap_or(b"");
    let binary = match magic {
        b"P5" => true,
        b"P2" => false,
        other => {
            return Err(err(
                1,
                format!(
                    "bad magic `{}` (only P5 binary and P2 ASCII greymaps are supported)",
                    String::from_utf8_lossy(other)
                ),
            ));
        }
    };
    let mut header = [0u32; 3];
    for (field, name) in header.iter_mut().zip(["width", "height", "maxval"]) {
        let line = t.line;
        let tok = t
            .next_token()
            .ok_or_else(|| err(line, format!("header truncated before {name}")))?;
        let line = t.line;
        *field = std::str::from_utf8(tok)
            .ok()
            .and_then(|s| s.parse::<u32>().ok())
            .ok_or_else(|| {
                err(
                    line,
                    format!(
                        "header {name} `{}` is not a number",
                        String::from_utf8_lossy(tok)
                    ),
                )
            })?;
    }
    let [width, height, maxval] = header;
    if width == 0 || height == 0 {
        return Err(err(t.line, format!("empty image ({width} x {height})")));
    }
    if maxval == 0 || maxval > 255 {
        return Err(err(
            t.line,
            format!("maxval {maxval} unsupported (1 to 255 only)"),
        ));
    }
    let n = (width as u64) * (height as u64);
    let pixels = if binary {
        // Exactly one whitespace byte separates maxval from the raster.
        let start = t.pos + 1;
        let avail = data.len().saturating_sub(start) as u64;
        if avail < n {
            return Err(err(
                t.line,
                format!("truncated raster: {avail} bytes for {width} x {height} = {n} pixels"),
            ));
        }
        let px = data[start..start + n as usize].to_vec();
        if let Some(&v) = px.iter().find(|&&v| v as u32 > maxval) {
            return Err(err(
                t.line,
                format!("pixel value {v} exceeds maxval {maxval}"),
            ));
        }
        px
    } else {
        // Each ASCII value takes at least two bytes, so a short file cannot ask for a huge
        // allocation.
        if n > data.len() as u64 {
            return Err(err(
                t.line,
                format!("truncated raster: file too short for {width} x {height} pixels"),
            ));
        }
        let mut px = Vec::with_capacity(n as usize);
        for k in 0..n {
            let line = t.line;
            let tok = t.next_token().ok_or_else(|| {
                err(
                    line,
                    format!("truncated raster: {k} of {n} pixel values present"),
                )
            })?;
            let line = t.line;
            let v = std::str::from_utf8(tok)
                .ok()
                .and_then(|s| s.parse::<u32>().ok())
                .ok_or_else(|| {
                    err(
                        line,
                        format!(
                            "pixel value `{}` is not a number",
                            String::from_utf8_lossy(tok)
                        ),
                    )
                })?;
            if v > maxval {
                return Err(err(
                    line,
                    format!("pixel value {v} exceeds maxval {maxval}"),
                ));
            }
            px.push(v as u8);
        }
        px
    };
    Ok(Pgm {
        width,
        height,
        maxval,
        pixels,
    })
}

fn classify(meta: &MapMeta, v: u8, maxval: u32) -> Cell {
    let p = match meta.mode {
        MapMode::Raw => {
            if v > 100 {
                return Cell::Unknown;
            }
            v as f64 / 100.0
        }
        MapMode::Trinary | MapMode::Scale => {
            let shade = v as f64 / maxval as f64;
            if meta.negate { shade } else { 1.0 - shade }
        }
    };
    if p > meta.occupied_thresh {
        Cell::Occupied
    } else if p < meta.free_thresh {
        Cell::Free
    } else {
        Cell::Unknown
    }
}

/// Loads a map from its YAML file (the image path is taken relative to the YAML's folder).
pub fn load_map(yaml_path: impl AsRef<Path>) -> Result<MapImage, MapFileError> {
    Ok(load_map_geo(yaml_path)?.0)
}

/// [`load_map`], and where the map is on Earth when its YAML says so.
pub fn load_map_geo(
    yaml_path: impl AsRef<Path>,
) -> Result<(MapImage, Option<MapGeo>), MapFileError> {
    let yaml_path = yaml_path.as_ref();
    let (meta, image_line) = load_meta(yaml_path)?;
    let image_path = if meta.image.is_absolute() {
        meta.image.clone()
    } else {
        yaml_path
            .parent()
            .unwrap_or_else(|| Path::new(""))
            .join(&meta.image)
    };
    let data = match fs::read(&image_path) {
        Ok(d) => d,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(MapFileError::MissingImage {
                yaml: yaml_path.to_path_buf(),
                line: image_line,
                image: image_path,
            });
        }
        Err(e) => return Err(io_err(&image_path)(e)),
    };
    Ok((map_from_pgm(&meta, &image_path, &data)?, meta.geo))
}

/// Decodes the PGM bytes of a map described by `meta` (`image_path` only names it in errors).
pub fn map_from_pgm(
    meta: &MapMeta,
    image_path: &Path,
    data: &[u8],
) -> Result<MapImage, MapFileError> {
    let pgm = decode_pgm(image_path, data)?;
    let w = pgm.width as usize;
    let h = pgm.height as usize;
    let mut cells = Vec::with_capacity(w * h);
    // PGM row 0 is the top; our row 0 is the bottom.
    for row in (0..h).rev() {
        cells.extend(
            pgm.pixels[row * w..(row + 1) * w]
                .iter()
                .map(|&v| classify(meta, v, pgm.maxval)),
        );
    }
    Ok(MapImage {
        width: pgm.width,
        height: pgm.height,
        resolution: meta.resolution,
        origin: meta.origin,
        cells,
    })
}

/// `map_saver`'s pixel values.
const PIXEL_FREE: u8 = 254;
const PIXEL_OCCUPIED: u8 = 0;
const PIXEL_UNKNOWN: u8 = 205;

/// Encodes the map as a P5 PGM (top row first).
fn encode_pgm(map: &MapImage, comment: &str) -> Vec<u8> {
    let w = map.width as usize;
    let h = map.height as usize;
    let mut out = format!("P5\n# {comment}\n{} {}\n255\n", map.width, map.height).into_bytes();
    out.reserve(w * h);
    for row in (0..h).rev() {
        out.extend(map.cells[row * w..(row + 1) * w].iter().map(|c| match c {
            Cell::Free => PIXEL_FREE,
            Cell::Occupied => PIXEL_OCCUPIED,
            Cell::Unknown => PIXEL_UNKNOWN,
        }));
    }
    out
}

/// Writes `bytes` to a temporary file beside `path`, syncs it and renames it over `path`.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), MapFileError> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.tmp"));
    let result = (|| {
        let mut f = fs::File::create(&tmp).map_err(io_err(&tmp))?;
        f.write_all(bytes).map_err(io_err(&tmp))?;
        f.sync_all().map_err(io_err(&tmp))?;
        drop(f);
        fs::rename(&tmp, path).map_err(io_err(path))
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// Saves `map` as `yaml_path` plus a PGM of the same stem beside it (`map.yaml` -> `map.pgm`).
///
/// Both files go to temporary names first and are renamed into place, the image first and the
/// YAML last, so a crash leaves either the old map or the new one, never a torn one.
pub fn save_map(yaml_path: impl AsRef<Path>, map: &MapImage) -> Result<(), MapFileError> {
    save_map_geo(yaml_path, map, None)
}

/// [`save_map`], with the map frame's place on Earth in the YAML when `geo` is given.
pub fn save_map_geo(
    yaml_path: impl AsRef<Path>,
    map: &MapImage,
    geo: Option<&MapGeo>,
) -> Result<(), MapFileError> {
    let yaml_path = yaml_path.as_ref();
    if let Some(g) = geo {
        let o = &g.origin;
        let ok = [o.lat_deg, o.lon_deg, o.alt_m, g.heading_deg]
            .iter()
            .all(|v| v.is_finite())
            && o.lat_deg.abs() <= 90.0
            && o.lon_deg.abs() <= 180.0;
        if !ok {
            return Err(MapFileError::InvalidMap {
                path: yaml_path.to_path_buf(),
                msg: format!("geodetic origin {g:?} is not a place on Earth"),
            });
        }
    }
    map.check().map_err(|msg| MapFileError::InvalidMap {
        path: yaml_path.to_path_buf(),
        msg,
    })?;
    let stem = yaml_path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .filter(|s| !s.is_empty())
        .ok_or_else(|| MapFileError::InvalidMap {
            path: yaml_path.to_path_buf(),
            msg: "the YAML path has no file name".into(),
        })?;
    let image_name = format!("{stem}.pgm");
    let pgm_path = yaml_path.with_file_name(&image_name);
    write_atomic(&pgm_path, &encode_pgm(map, "relax map"))?;

    let mut yaml = String::new();
    // `{}` on f64 prints the shortest text that parses back to the same value.
    let _ = writeln!(yaml, "image: {image_name}");
    let _ = writeln!(yaml, "mode: trinary");
    let _ = writeln!(yaml, "resolution: {}", map.resolution);
    let _ = writeln!(
        yaml,
        "origin: [{}, {}, {}]",
        map.origin[0], map.origin[1], map.origin[2]
    );
    let _ = writeln!(yaml, "negate: 0");
    let _ = writeln!(yaml, "occupied_thresh: 0.65");
    let _ = writeln!(yaml, "free_thresh: 0.196");
    if let Some(g) = geo {
        // 1e-9 degrees is 0.1 mm: the place survives the round trip through text.
        let _ = writeln!(
            yaml,
            "# relax: the map frame on Earth (WGS-84 lat, lon degrees, alt m AMSL of its (0, 0, 0); its +y axis's bearing, degrees from true north); map_server ignores these keys"
        );
        let _ = writeln!(
            yaml,
            "geo_origin: [{:.9}, {:.9}, {:.3}]",
            g.origin.lat_deg, g.origin.lon_deg, g.origin.alt_m
        );
        let _ = writeln!(yaml, "geo_heading: {}", g.heading_deg);
    }
    write_atomic(yaml_path, yaml.as_bytes())
}

/// The trajectory file saved beside the map `yaml_path`: `<stem>.trajectory.csv`.
pub fn trajectory_path(yaml_path: impl AsRef<Path>) -> PathBuf {
    let yaml_path = yaml_path.as_ref();
    let stem = yaml_path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    yaml_path.with_file_name(format!("{stem}.trajectory.csv"))
}

/// A trajectory as CSV: a `stamp_s,x_m,y_m,yaw_rad` header, then one pose per line (the time
/// in seconds, the position in metres, the heading in radians, ENU).
pub fn trajectory_csv(poses: impl IntoIterator<Item = (f64, crate::msg::Pose2)>) -> String {
    let mut csv = String::from("stamp_s,x_m,y_m,yaw_rad\n");
    for (t, p) in poses {
        let _ = writeln!(csv, "{t:.6},{:.4},{:.4},{:.5}", p.x, p.y, p.yaw);
    }
    csv
}

/// Writes [`trajectory_csv`] to `path` the way maps are written: a temporary file renamed
/// into place, so a crash leaves the old trajectory or the new one.
pub fn save_trajectory(
    path: impl AsRef<Path>,
    poses: impl IntoIterator<Item = (f64, crate::msg::Pose2)>,
) -> Result<(), MapFileError> {
    write_atomic(path.as_ref(), trajectory_csv(poses).as_bytes())
}

/// Reads a [`trajectory_csv`] file; a malformed line is an error naming the file and line.
pub fn load_trajectory(
    path: impl AsRef<Path>,
) -> Result<Vec<(f64, crate::msg::Pose2)>, MapFileError> {
    let path = path.as_ref();
    let text = fs::read_to_string(path).map_err(io_err(path))?;
    let bad = |line: usize, msg: String| MapFileError::Trajectory {
        path: path.to_path_buf(),
        line,
        msg,
    };
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, "stamp_s,x_m,y_m,yaw_rad")) => {}
        other => {
            return Err(bad(
                1,
                format!(
                    "expected the header stamp_s,x_m,y_m,yaw_rad, found {:?}",
                    other.map_or("", |(_, l)| l)
                ),
            ));
        }
    }
    let mut out = Vec::new();
    for (i, line) in lines {
        if line.trim().is_empty() {
            continue;
        }
        let v: Vec<f64> = line
            .split(',')
            .map(|f| f.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|e| bad(i + 1, format!("{e} in {line:?}")))?;
        match v[..] {
            [t, x, y, yaw] if v.iter().all(|f| f.is_finite()) => {
                out.push((t, crate::msg::Pose2 { x, y, yaw }))
            }
            _ => {
                return Err(bad(
                    i + 1,
                    format!("expected 4 finite numbers, found {line:?}"),
                ));
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh scratch folder per test (no extra crate for temp dirs).
    fn scratch(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("relax-map-file-{}-{name}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).expect("temp dir is writable");
        dir
    }

    #[test]
    fn trajectory_round_trips_and_a_bad_line_is_named() {
        let dir = scratch("trajectory");
        let yaml = dir.join("site.yaml");
        let path = trajectory_path(&yaml);
        assert_eq!(path, dir.join("site.trajectory.csv"));
        let poses = vec![
            (
                1.5,
                crate::msg::Pose2 {
                    x: 1.0,
                    y: -2.25,
                    yaw: 0.5,
                },
            ),
            (
                1.7,
                crate::msg::Pose2 {
                    x: 1.125,
                    y: -2.0,
                    yaw: -3.0,
                },
            ),
        ];
        save_trajectory(&path, poses.clone()).expect("written");
        assert_eq!(load_trajectory(&path).expect("read back"), poses);
        fs::write(
            &path,
            "stamp_s,x_m,y_m,yaw_rad\n1.0,2.0,3.0,0.1\n2.0,x,3.0,0.1\n",
        )
        .unwrap();
        let e = load_trajectory(&path).unwrap_err().to_string();
        assert!(e.contains("site.trajectory.csv:3:"), "{e}");
        fs::write(&path, "t,x\n").unwrap();
        let e = load_trajectory(&path).unwrap_err().to_string();
        assert!(e.contains("site.trajectory.csv:1:"), "{e}");
    }

    fn sample_map() -> MapImage {
        let mut m = MapImage::new(5, 3, 0.05, [-1.25, 2.5, 0.0], Cell::Unknown);
        m.set(0, 0, Cell::Occupied);
        m.set(1, 0, Cell::Free);
        m.set(4, 2, Cell::Occupied);
        m.set(2, 1, Cell::Free);
        m
    }

    const YAML_OK: &str = "image: m.pgm\nresolution: 0.5\norigin: [1.0, 2.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n";

    fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
        let p = dir.join(name);
        fs::write(&p, bytes).expect("scratch write");
        p
    }

    #[test]
    fn geodetic_origin_round_trips_and_bad_ones_are_named() {
        let dir = scratch("geo");
        let m = sample_map();
        let y = dir.join("site.yaml");
        let geo = MapGeo {
            origin: crate::frames::Geodetic {
                lat_deg: 47.397_742_123,
                lon_deg: -8.545_594_987,
                alt_m: 488.125,
            },
            heading_deg: 0.0,
        };
        save_map_geo(&y, &m, Some(&geo)).expect("save");
        let (back, g) = load_map_geo(&y).expect("load");
        assert_eq!(back, m);
        assert_eq!(g, Some(geo));
        // map_server's own keys are unchanged; a map without the keys has no place.
        save_map(&y, &m).expect("save");
        assert_eq!(load_map_geo(&y).expect("load").1, None);
        for (extra, key, what) in [
            ("geo_origin: [91, 8, 400]\n", "geo_origin", "latitude 91"),
            (
                "geo_origin: [47, 181, 400]\n",
                "geo_origin",
                "longitude 181",
            ),
            ("geo_origin: [47, 8]\n", "geo_origin", "expected 3 numbers"),
            ("geo_heading: 0\n", "geo_heading", "without `geo_origin"),
            (
                "geo_origin: [47, 8, 400]\ngeo_heading: north\n",
                "geo_heading",
                "not a finite number",
            ),
        ] {
            let text = format!("{YAML_OK}{extra}");
            let e = parse_meta(Path::new("m.yaml"), &text)
                .unwrap_err()
                .to_string();
            assert!(e.contains(key) && e.contains(what), "{extra}: {e}");
        }
        let bad = MapGeo {
            heading_deg: f64::NAN,
            ..geo
        };
        assert!(save_map_geo(&y, &m, Some(&bad)).is_err());
    }

    #[test]
    fn round_trip() {
        let dir = scratch("round_trip");
        let m = sample_map();
        let y = dir.join("room.yaml");
        save_map(&y, &m).expect("save");
        assert!(dir.join("room.pgm").exists());
        assert!(!dir.join(".room.pgm.tmp").exists());
        assert!(!dir.join(".room.yaml.tmp").exists());
        let back = load_map(&y).expect("load");
        assert_eq!(back, m);
        // A yaw and odd origin survive exactly too.
        let mut m2 = m.clone();
        m2.origin = [0.1 + 0.2, -3.333333333333, 0.3];
        save_map(&y, &m2).expect("save");
        assert_eq!(load_map(&y).expect("load"), m2);
    }

    #[test]
    fn map_saver_values_and_row_flip() {
        let dir = scratch("conventions");
        let m = sample_map();
        let y = dir.join("c.yaml");
        save_map(&y, &m).expect("save");
        let bytes = fs::read(dir.join("c.pgm")).expect("pgm written");
        let header = b"P5\n# relax map\n5 3\n255\n";
        assert_eq!(&bytes[..header.len()], header);
        let px = &bytes[header.len()..];
        assert_eq!(px.len(), 15);
        // The top PGM row is our row 2: only (4, 2) occupied, the rest unknown.
        assert_eq!(&px[0..5], &[205, 205, 205, 205, 0]);
        assert_eq!(&px[5..10], &[205, 205, 254, 205, 205]);
        // The bottom PGM row is our row 0.
        assert_eq!(&px[10..15], &[0, 254, 205, 205, 205]);
        let yaml = fs::read_to_string(&y).expect("yaml written");
        assert!(yaml.contains("image: c.pgm"));
        assert!(yaml.contains("origin: [-1.25, 2.5, 0]"));
    }

    #[test]
    fn origin_is_lower_left_corner() {
        let m = MapImage::new(10, 4, 0.5, [1.0, 2.0, 0.0], Cell::Free);
        assert_eq!(m.world_to_cell(1.0, 2.0), Some((0, 0)));
        assert_eq!(m.world_to_cell(1.49, 2.49), Some((0, 0)));
        assert_eq!(m.world_to_cell(1.51, 2.0), Some((1, 0)));
        assert_eq!(m.world_to_cell(0.99, 2.0), None);
        assert_eq!(m.world_to_cell(5.99, 3.99), Some((9, 3)));
        assert_eq!(m.world_to_cell(6.0, 3.0), None);
        assert_eq!(m.cell_center(0, 0), (1.25, 2.25));
        assert_eq!(m.cell_center(9, 3), (5.75, 3.75));
        // A rotated origin: +90 degrees turns the image's x axis to world y.
        let r = MapImage::new(
            4,
            4,
            1.0,
            [0.0, 0.0, std::f64::consts::FRAC_PI_2],
            Cell::Free,
        );
        let (cx, cy) = r.cell_center(2, 0);
        assert!((cx + 0.5).abs() < 1e-12 && (cy - 2.5).abs() < 1e-12);
        assert_eq!(r.world_to_cell(cx, cy), Some((2, 0)));
        assert_eq!(m.get(-1, 0), None);
        assert_eq!(m.get(0, 4), None);
    }

    #[test]
    fn loads_map_server_classification_and_p2() {
        let dir = scratch("classify");
        // Top row: 0 (occupied), 205 (unknown), 254 (free); bottom row: 100, 128, 255.
        write(
            &dir,
            "m.pgm",
            b"P2\n# comment\n3 2\n255\n0 205 254\n100 128 255\n",
        );
        let y = write(&dir, "m.yaml", YAML_OK.as_bytes());
        let m = load_map(&y).expect("load");
        assert_eq!((m.width, m.height), (3, 2));
        // Bottom row (ours 0): p(100) = 0.608 unknown, p(128) = 0.498 unknown, p(255) = 0 free.
        assert_eq!(m.get(0, 0), Some(Cell::Unknown));
        assert_eq!(m.get(1, 0), Some(Cell::Unknown));
        assert_eq!(m.get(2, 0), Some(Cell::Free));
        assert_eq!(m.get(0, 1), Some(Cell::Occupied));
        assert_eq!(m.get(1, 1), Some(Cell::Unknown));
        assert_eq!(m.get(2, 1), Some(Cell::Free));
        // Negate swaps black and white.
        let neg = YAML_OK.replace("negate: 0", "negate: 1");
        let y2 = write(&dir, "n.yaml", neg.as_bytes());
        let n = load_map(&y2).expect("load");
        assert_eq!(n.get(0, 1), Some(Cell::Free));
        assert_eq!(n.get(2, 0), Some(Cell::Occupied));
        // Raw: values are percentages, > 100 unknown.
        write(&dir, "r.pgm", b"P2 3 1 255 0 100 200");
        let raw = YAML_OK.replace("m.pgm", "r.pgm") + "mode: raw\n";
        let r = load_map(write(&dir, "r.yaml", raw.as_bytes())).expect("load");
        assert_eq!(r.cells, vec![Cell::Free, Cell::Occupied, Cell::Unknown]);
        // Quoted values and comments are accepted.
        let q = "image: \"m.pgm\" # the picture\nresolution: '0.5'\norigin: [1, 2, 0]\n";
        assert_eq!(
            load_map(write(&dir, "q.yaml", q.as_bytes())).expect("load"),
            m
        );
    }

    #[test]
    fn maxval_below_255_scales() {
        let dir = scratch("maxval");
        write(&dir, "m.pgm", b"P5\n2 1\n15\n\x00\x0f");
        let m = load_map(write(&dir, "m.yaml", YAML_OK.as_bytes())).expect("load");
        assert_eq!(m.cells, vec![Cell::Occupied, Cell::Free]);
    }

    fn load_err(dir: &Path, yaml: &str, pgm: &[u8]) -> String {
        write(dir, "m.pgm", pgm);
        let y = write(dir, "m.yaml", yaml.as_bytes());
        load_map(&y).expect_err("must fail").to_string()
    }

    const PGM_OK: &[u8] = b"P5\n2 2\n255\n\x00\xfe\xcd\x00";

    #[test]
    fn bad_yaml_inputs_name_file_and_line() {
        let dir = scratch("bad_yaml");
        assert!(load_map(write(&dir, "ok.yaml", YAML_OK.as_bytes())).is_err());
        write(&dir, "m.pgm", PGM_OK);
        load_map(dir.join("ok.yaml")).expect("the good one loads");

        let e = load_err(
            &dir,
            &YAML_OK.replace("origin: [1.0, 2.0, 0.0]\n", ""),
            PGM_OK,
        );
        assert!(
            e.contains("m.yaml") && e.contains("missing key `origin`"),
            "{e}"
        );
        let e = load_err(&dir, &YAML_OK.replace("0.5", "0"), PGM_OK);
        assert!(e.contains("m.yaml:2") && e.contains("resolution"), "{e}");
        let e = load_err(&dir, &YAML_OK.replace("0.5", "-1"), PGM_OK);
        assert!(e.contains("m.yaml:2") && e.contains("must be > 0"), "{e}");
        let e = load_err(&dir, &YAML_OK.replace("0.5", "fine"), PGM_OK);
        assert!(
            e.contains("m.yaml:2") && e.contains("not a finite number"),
            "{e}"
        );
        let e = load_err(&dir, &YAML_OK.replace("2.0", "two"), PGM_OK);
        assert!(e.contains("m.yaml:3") && e.contains("origin"), "{e}");
        let e = load_err(
            &dir,
            &YAML_OK.replace("[1.0, 2.0, 0.0]", "[1.0, 2.0]"),
            PGM_OK,
        );
        assert!(e.contains("m.yaml:3") && e.contains("3 numbers"), "{e}");
        let e = load_err(&dir, &YAML_OK.replace("[1.0, 2.0, 0.0]", "1.0"), PGM_OK);
        assert!(e.contains("m.yaml:3") && e.contains("[x, y, yaw]"), "{e}");
        let e = load_err(&dir, &(YAML_OK.to_string() + "mode: fuzzy\n"), PGM_OK);
        assert!(e.contains("m.yaml:7") && e.contains("unknown mode"), "{e}");
        let e = load_err(&dir, &YAML_OK.replace("negate: 0", "negate: maybe"), PGM_OK);
        assert!(e.contains("m.yaml:4") && e.contains("negate"), "{e}");
        let e = load_err(&dir, &YAML_OK.replace("0.65", "1.5"), PGM_OK);
        assert!(
            e.contains("m.yaml:5") && e.contains("occupied_thresh"),
            "{e}"
        );
        let e = load_err(&dir, &YAML_OK.replace("0.196", "0.9"), PGM_OK);
        assert!(e.contains("exceeds occupied_thresh"), "{e}");
        let e = load_err(&dir, &(YAML_OK.to_string() + "just words\n"), PGM_OK);
        assert!(e.contains("m.yaml:7") && e.contains("key: value"), "{e}");
        let e = load_err(&dir, &(YAML_OK.to_string() + "resolution: 0.1\n"), PGM_OK);
        assert!(e.contains("m.yaml:7") && e.contains("repeated"), "{e}");
        let e = load_err(&dir, &YAML_OK.replace("m.pgm", "absent.pgm"), PGM_OK);
        assert!(
            e.contains("m.yaml:1") && e.contains("absent.pgm") && e.contains("not found"),
            "{e}"
        );
        let missing = load_map(dir.join("nope.yaml"))
            .expect_err("no yaml")
            .to_string();
        assert!(missing.contains("nope.yaml"), "{missing}");
    }

    #[test]
    fn bad_pgm_inputs_name_file_and_line() {
        let dir = scratch("bad_pgm");
        let cases: &[(&[u8], &str)] = &[
            (b"P6\n2 2\n255\n", "bad magic"),
            (b"", "bad magic"),
            (b"P5\n2\n", "truncated before height"),
            (b"P5\n2 x\n255\n", "height `x` is not a number"),
            (b"P5\n2 2\n65535\n", "maxval 65535"),
            (b"P5\n0 2\n255\n", "empty image"),
            (b"P5\n2 2\n255\n\x00\x00\x00", "truncated raster: 3 bytes"),
            (b"P5\n2 1\n15\n\x00\x10", "exceeds maxval"),
            (b"P2\n2 2\n255\n0 0\n0\n", "3 of 4"),
            (b"P2\n2 2\n255\n0 0\n0 zz\n", "m.pgm:5"),
            (b"P2\n2 1\n255\n0 300\n", "exceeds maxval"),
        ];
        for (pgm, want) in cases {
            let e = load_err(&dir, YAML_OK, pgm);
            assert!(e.contains("m.pgm") && e.contains(want), "{want}: {e}");
        }
        // Huge declared dimensions with a tiny file fail cleanly instead of allocating.
        let e = load_err(&dir, YAML_OK, b"P2 4000000000 4000000000 255 0");
        assert!(e.contains("truncated"), "{e}");
    }

    #[test]
    fn save_rejects_inconsistent_maps() {
        let dir = scratch("save_bad");
        let mut m = sample_map();
        m.cells.pop();
        let e = save_map(dir.join("x.yaml"), &m)
            .expect_err("short")
            .to_string();
        assert!(e.contains("x.yaml") && e.contains("14 cells"), "{e}");
        let mut m = sample_map();
        m.resolution = 0.0;
        assert!(save_map(dir.join("x.yaml"), &m).is_err());
        assert!(!dir.join("x.yaml").exists() && !dir.join("x.pgm").exists());
        // A folder that does not exist names the temporary file.
        let e = save_map(dir.join("no/such/x.yaml"), &sample_map())
            .expect_err("no folder")
            .to_string();
        assert!(e.contains("x.pgm"), "{e}");
    }

    #[test]
    fn benchmark_maps_load() {
        let dir = Path::new(crate::planning::bench::MAPS_DIR);
        let mut n = 0;
        for e in fs::read_dir(dir).expect("readable folder") {
            let p = e.expect("dir entry").path();
            if p.extension().and_then(|x| x.to_str()) != Some("yaml") {
                continue;
            }
            let m = load_map(&p).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!((m.width, m.height, m.resolution), (1000, 1000, 0.1));
            // Start and goal corner cells are kept free (maps README).
            assert_eq!(m.get(5, 5), Some(Cell::Free), "{}", p.display());
            assert_eq!(m.get(994, 994), Some(Cell::Free), "{}", p.display());
            assert!(m.cells.contains(&Cell::Occupied));
            n += 1;
        }
        assert!(n >= 3, "expected the three benchmark maps, found {n}");
    }
}
