//! Scenario files (`sitl/*.toml`, schema in `sitl/SCENARIOS.md`): a world, a start pose, a
//! target, the vehicle and lidar parameters, and the seeded random bars that are missing from
//! the survey map.
//!
//! [`Scenario::load`] reads and checks a file; every error names the file, the key and the line.
//! [`Scenario::builtin`] gives the scenarios shipped in `sitl/` (compiled in). [`Scenario::world`]
//! builds the world for one seed (deterministic random bars, each placement checked so a path
//! from start to target always remains); [`Scenario::survey_world`] is what the map maker knew.
//!
//! File I/O happens only in [`Scenario::load`]; everything else is pure.

use crate::msg::Pose2;
use crate::sim::lidar_model::LidarNoise;
use crate::sim::world::{
    DEFAULT_TOP_M, Obstacle, ObstacleKind, Shape, World, point_segment_distance as point_segment,
    segment_segment_distance as segment_segment,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::f64::consts::SQRT_2;
use std::path::Path;

/// The scenarios compiled into the binary: (name, file name, text).
const BUILTINS: [(&str, &str, &str); 7] = [
    (
        "empty",
        "sitl/empty.toml",
        include_str!("../../sitl/empty.toml"),
    ),
    (
        "arena",
        "sitl/arena.toml",
        include_str!("../../sitl/arena.toml"),
    ),
    (
        "farm",
        "sitl/farm.toml",
        include_str!("../../sitl/farm.toml"),
    ),
    (
        "train",
        "sitl/train.toml",
        include_str!("../../sitl/train.toml"),
    ),
    (
        "finetune",
        "sitl/finetune.toml",
        include_str!("../../sitl/finetune.toml"),
    ),
    // Held out: no training stage and no setting was chosen on these two.
    (
        "forest",
        "sitl/forest.toml",
        include_str!("../../sitl/forest.toml"),
    ),
    (
        "warehouse",
        "sitl/warehouse.toml",
        include_str!("../../sitl/warehouse.toml"),
    ),
];

/// Extra margin beyond the vehicle radius that the path-existence check keeps free, metres.
pub const PATH_MARGIN_M: f64 = 0.3;
/// Cell size of the flood fill that checks a path exists, metres.
pub const PATH_CELL_M: f64 = 0.25;

/// Errors from reading a scenario.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("{file}: cannot read: {source}")]
    Read {
        /// The path.
        file: String,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The TOML did not parse or did not match the schema (unknown key, wrong type, ...).
    #[error("{file}:{line}:{column}: key `{key}`: {message}")]
    Parse {
        /// The path.
        file: String,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// The dotted key the error is about (best effort: the key on that line).
        key: String,
        /// What is wrong.
        message: String,
    },
    /// A value parsed but is out of range or inconsistent.
    #[error("{file}:{line}: key `{key}`: {message}")]
    Invalid {
        /// The path.
        file: String,
        /// 1-based line.
        line: usize,
        /// The dotted key.
        key: String,
        /// What is wrong.
        message: String,
    },
    /// [`Scenario::builtin`] got a name it does not know.
    #[error("unknown builtin scenario `{name}`; known: {known}")]
    UnknownBuiltin {
        /// The name asked for.
        name: String,
        /// The known names, comma-separated.
        known: String,
    },
}

/// The area of interest, metres (ENU).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bounds {
    /// South-west corner `[x, y]`, metres.
    pub min: [f64; 2],
    /// North-east corner `[x, y]`, metres.
    pub max: [f64; 2],
}

/// Where the vehicle starts (on the ground).
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Start {
    /// East, metres.
    pub x: f64,
    /// North, metres.
    pub y: f64,
    /// Heading, radians counter-clockwise from east (default 0).
    #[serde(default)]
    pub yaw: f64,
}

impl Start {
    /// As a [`Pose2`].
    pub fn pose2(&self) -> Pose2 {
        Pose2 {
            x: self.x,
            y: self.y,
            yaw: self.yaw,
        }
    }
}

/// The mission target.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Target {
    /// East, metres.
    pub x: f64,
    /// North, metres.
    pub y: f64,
}

/// Vehicle parameters that the world needs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VehicleSpec {
    /// Collision radius, metres (> 0). Default 0.25.
    pub radius: f64,
    /// Horizontal speed limit, m/s (> 0). Default 2.0.
    pub max_speed: f64,
}

impl Default for VehicleSpec {
    fn default() -> Self {
        VehicleSpec {
            radius: 0.25,
            max_speed: 2.0,
        }
    }
}

/// How random bars are oriented.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BarOrientation {
    /// Uniform in [0, π).
    Any,
    /// East-west or north-south, at random.
    Axis,
}

/// Random bars: obstacles placed per seed, absent from the survey map.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RandomBars {
    /// How many bars (>= 0). Default 0.
    pub count: usize,
    /// South-west corner of the region the bar centres are drawn from, metres.
    pub region_min: [f64; 2],
    /// North-east corner of that region, metres.
    pub region_max: [f64; 2],
    /// Bar length range `[min, max]`, metres (0 < min <= max). Default [1.5, 4.0].
    pub length: [f64; 2],
    /// Bar radius, metres (> 0). Default 0.03.
    pub radius: f64,
    /// Orientation rule. Default `any`.
    pub orientation: BarOrientation,
    /// Smallest gap between two random bars, metres (>= 0). Default 1.0.
    pub min_gap: f64,
    /// No bar comes nearer than this to the start or the target, metres (>= 0). Default 3.0.
    pub keep_clear_radius: f64,
    /// Share of bars whose centre is drawn near the straight start-target line, [0, 1].
    /// Default 0.
    pub on_path_fraction: f64,
    /// Half-width of that corridor around the line, metres (>= 0). Default 3.0.
    pub path_corridor: f64,
    /// Height of a bar's top, metres (> 0). Default 50 (taller than any flight).
    pub top: f64,
    /// Kind given to the bars. Default `bar`.
    pub kind: ObstacleKind,
    /// Placement attempts per bar before it is skipped (>= 1). Default 200.
    pub max_attempts: usize,
}

impl Default for RandomBars {
    fn default() -> Self {
        RandomBars {
            count: 0,
            region_min: [0.0, 0.0],
            region_max: [0.0, 0.0],
            length: [1.5, 4.0],
            radius: 0.03,
            orientation: BarOrientation::Any,
            min_gap: 1.0,
            keep_clear_radius: 3.0,
            on_path_fraction: 0.0,
            path_corridor: 3.0,
            top: DEFAULT_TOP_M,
            kind: ObstacleKind::Bar,
            max_attempts: 200,
        }
    }
}

/// A scenario: world, mission and parameters. Fields are public so a trainer can vary them
/// (the arena's target, say) after loading.
#[derive(Clone, Debug, PartialEq)]
pub struct Scenario {
    /// Short name.
    pub name: String,
    /// One or two sentences for people.
    pub description: String,
    /// Area of interest.
    pub bounds: Bounds,
    /// Start pose on the ground.
    pub start: Start,
    /// Target position.
    pub target: Target,
    /// Cruise altitude above the ground, metres (> 0). Default 2.5 (the paper flies at 4.4).
    pub altitude: f64,
    /// The mission succeeds within this horizontal distance of the target, metres (> 0).
    pub reach_radius: f64,
    /// The mission fails after this long, seconds (> 0).
    pub time_limit_s: f64,
    /// Vehicle parameters.
    pub vehicle: VehicleSpec,
    /// Lidar noise parameters.
    pub lidar: LidarNoise,
    /// The fixed obstacles, surveyed or not.
    pub obstacles: Vec<Obstacle>,
    /// Random bars per seed, if any.
    pub random_bars: Option<RandomBars>,
}

// ---------------------------------------------------------------------------------------------
// The file format.

fn default_altitude() -> f64 {
    2.5
}
fn default_reach() -> f64 {
    1.0
}
fn default_time_limit() -> f64 {
    120.0
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawScenario {
    name: String,
    #[serde(default)]
    description: String,
    bounds: Bounds,
    start: Start,
    target: Target,
    #[serde(default = "default_altitude")]
    altitude: f64,
    #[serde(default = "default_reach")]
    reach_radius: f64,
    #[serde(default = "default_time_limit")]
    time_limit_s: f64,
    #[serde(default)]
    vehicle: VehicleSpec,
    #[serde(default)]
    lidar: LidarNoise,
    #[serde(default)]
    obstacle: Vec<toml::Spanned<RawObstacle>>,
    random_bars: Option<RandomBars>,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
enum ShapeName {
    Wall,
    Box,
    Pole,
    Bar,
}

/// One `[[obstacle]]` table: the shape's fields side by side, checked per shape.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawObstacle {
    name: Option<String>,
    kind: ObstacleKind,
    shape: ShapeName,
    a: Option<[f64; 2]>,
    b: Option<[f64; 2]>,
    thickness: Option<f64>,
    center: Option<[f64; 2]>,
    half_extents: Option<[f64; 2]>,
    yaw: Option<f64>,
    radius: Option<f64>,
    top: Option<f64>,
    surveyed: Option<bool>,
}

/// Line and column (1-based) of a byte offset.
fn line_col(src: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(src.len());
    let before = &src[..offset];
    let line = before.matches('\n').count() + 1;
    let col = before.rfind('\n').map_or(offset, |nl| offset - nl - 1) + 1;
    (line, col)
}

/// The table header (`[x]` or `[[x]]`) in force at a line, if any.
fn header_before(src: &str, line: usize) -> Option<String> {
    src.lines()
        .take(line)
        .filter_map(|l| {
            let t = l.trim();
            t.starts_with('[')
                .then(|| t.trim_matches(|c| c == '[' || c == ']').trim().to_string())
        })
        .last()
}

/// Best-effort dotted key for an error at `line`: the table in force plus the key on the line.
fn key_at(src: &str, line: usize) -> String {
    let text = src.lines().nth(line.saturating_sub(1)).unwrap_or("").trim();
    let header = header_before(src, line);
    if text.starts_with('[') {
        return header.unwrap_or_default();
    }
    let key = text.split('=').next().unwrap_or("").trim().to_string();
    match header {
        Some(h) if !key.is_empty() => format!("{h}.{key}"),
        Some(h) => h,
        None => key,
    }
}

/// The line where `key` is set inside `[table]` (or at top level for `table = None`), or the
/// table's header line, or 1.
fn line_of(src: &str, table: Option<&str>, key: &str) -> usize {
    let mut current: Option<String> = None;
    let mut header_line = None;
    for (i, l) in src.lines().enumerate() {
        let t = l.trim();
        if t.starts_with('[') {
            current = Some(t.trim_matches(|c| c == '[' || c == ']').trim().to_string());
            if current.as_deref() == table {
                header_line.get_or_insert(i + 1);
            }
            continue;
        }
        if current.as_deref() == table
            && let Some(rest) = t.strip_prefix(key)
            && rest.trim_start().starts_with('=')
        {
            return i + 1;
        }
    }
    header_line.unwrap_or(1)
}

struct Checker<'a> {
    file: &'a str,
    src: &'a str,
}

impl Checker<'_> {
    fn invalid(
        &self,
        line: usize,
        key: impl Into<String>,
        message: impl Into<String>,
    ) -> ScenarioError {
        ScenarioError::Invalid {
            file: self.file.to_string(),
            line,
            key: key.into(),
            message: message.into(),
        }
    }

    /// Fails unless `ok`, naming `table.key` and its line.
    fn require(
        &self,
        ok: bool,
        table: Option<&str>,
        key: &str,
        message: String,
    ) -> Result<(), ScenarioError> {
        if ok {
            return Ok(());
        }
        let dotted = table.map_or(key.to_string(), |t| format!("{t}.{key}"));
        Err(self.invalid(line_of(self.src, table, key), dotted, message))
    }
}

fn positive(v: f64) -> bool {
    v > 0.0 && v.is_finite()
}

impl Scenario {
    /// Reads and checks a scenario file.
    pub fn load(path: &Path) -> Result<Scenario, ScenarioError> {
        let file = path.display().to_string();
        let src = std::fs::read_to_string(path).map_err(|source| ScenarioError::Read {
            file: file.clone(),
            source,
        })?;
        Scenario::parse(&src, &file)
    }

    /// Parses scenario text; `file` names it in errors.
    pub fn parse(src: &str, file: &str) -> Result<Scenario, ScenarioError> {
        let raw: RawScenario = toml::from_str(src).map_err(|e| {
            let (line, column) = e.span().map_or((1, 1), |s| line_col(src, s.start));
            ScenarioError::Parse {
                file: file.to_string(),
                line,
                column,
                key: key_at(src, line),
                message: e.message().trim().to_string(),
            }
        })?;
        let ck = Checker { file, src };
        let b = &raw.bounds;
        ck.require(
            b.min[0] < b.max[0] && b.min[1] < b.max[1],
            Some("bounds"),
            "max",
            format!(
                "must exceed min in x and y, got min {:?} max {:?}",
                b.min, b.max
            ),
        )?;
        let inside =
            |x: f64, y: f64| x >= b.min[0] && x <= b.max[0] && y >= b.min[1] && y <= b.max[1];
        ck.require(
            inside(raw.start.x, raw.start.y),
            Some("start"),
            "x",
            "start lies outside the bounds".into(),
        )?;
        ck.require(
            inside(raw.target.x, raw.target.y),
            Some("target"),
            "x",
            "target lies outside the bounds".into(),
        )?;
        ck.require(
            positive(raw.altitude),
            None,
            "altitude",
            format!("must be > 0 m, got {}", raw.altitude),
        )?;
        ck.require(
            positive(raw.reach_radius),
            None,
            "reach_radius",
            format!("must be > 0 m, got {}", raw.reach_radius),
        )?;
        ck.require(
            positive(raw.time_limit_s),
            None,
            "time_limit_s",
            format!("must be > 0 s, got {}", raw.time_limit_s),
        )?;
        ck.require(
            positive(raw.vehicle.radius),
            Some("vehicle"),
            "radius",
            format!("must be > 0 m, got {}", raw.vehicle.radius),
        )?;
        ck.require(
            positive(raw.vehicle.max_speed),
            Some("vehicle"),
            "max_speed",
            format!("must be > 0 m/s, got {}", raw.vehicle.max_speed),
        )?;
        if let Some((key, message)) = raw.lidar.problems().into_iter().next() {
            return Err(ck.invalid(
                line_of(src, Some("lidar"), key),
                format!("lidar.{key}"),
                message,
            ));
        }
        if let Some((field, message)) = raw.lidar.mount.violations().into_iter().next() {
            // `[lidar.mount]` as a table of its own, or `mount = { ... }` inline in `[lidar]`.
            let line = if src.lines().any(|l| l.trim() == "[lidar.mount]") {
                line_of(src, Some("lidar.mount"), field)
            } else {
                line_of(src, Some("lidar"), "mount")
            };
            return Err(ck.invalid(line, format!("lidar.mount.{field}"), message));
        }
        let mut obstacles = Vec::with_capacity(raw.obstacle.len());
        for (i, spanned) in raw.obstacle.iter().enumerate() {
            let (line, _) = line_col(src, spanned.span().start);
            obstacles.push(convert_obstacle(&ck, i, line, spanned.get_ref())?);
        }
        if let Some(rb) = &raw.random_bars {
            let t = Some("random_bars");
            ck.require(
                rb.region_min[0] <= rb.region_max[0] && rb.region_min[1] <= rb.region_max[1],
                t,
                "region_max",
                format!(
                    "must not be below region_min, got {:?} .. {:?}",
                    rb.region_min, rb.region_max
                ),
            )?;
            let within = |q: [f64; 2]| {
                q[0] >= b.min[0] && q[0] <= b.max[0] && q[1] >= b.min[1] && q[1] <= b.max[1]
            };
            ck.require(
                rb.count == 0 || (within(rb.region_min) && within(rb.region_max)),
                t,
                "region_min",
                format!(
                    "the region {:?} .. {:?} must lie inside the bounds",
                    rb.region_min, rb.region_max
                ),
            )?;
            ck.require(
                positive(rb.length[0]) && rb.length[1] >= rb.length[0] && rb.length[1].is_finite(),
                t,
                "length",
                format!("need 0 < min <= max metres, got {:?}", rb.length),
            )?;
            ck.require(
                positive(rb.radius),
                t,
                "radius",
                format!("must be > 0 m, got {}", rb.radius),
            )?;
            ck.require(
                rb.min_gap >= 0.0,
                t,
                "min_gap",
                format!("must be >= 0 m, got {}", rb.min_gap),
            )?;
            ck.require(
                rb.keep_clear_radius >= 0.0,
                t,
                "keep_clear_radius",
                format!("must be >= 0 m, got {}", rb.keep_clear_radius),
            )?;
            ck.require(
                (0.0..=1.0).contains(&rb.on_path_fraction),
                t,
                "on_path_fraction",
                format!("must be in [0, 1], got {}", rb.on_path_fraction),
            )?;
            ck.require(
                rb.path_corridor >= 0.0,
                t,
                "path_corridor",
                format!("must be >= 0 m, got {}", rb.path_corridor),
            )?;
            ck.require(
                positive(rb.top),
                t,
                "top",
                format!("must be > 0 m, got {}", rb.top),
            )?;
            ck.require(
                rb.max_attempts >= 1,
                t,
                "max_attempts",
                "must be >= 1".into(),
            )?;
        }
        Ok(Scenario {
            name: raw.name,
            description: raw.description,
            bounds: raw.bounds,
            start: raw.start,
            target: raw.target,
            altitude: raw.altitude,
            reach_radius: raw.reach_radius,
            time_limit_s: raw.time_limit_s,
            vehicle: raw.vehicle,
            lidar: raw.lidar,
            obstacles,
            random_bars: raw.random_bars,
        })
    }

    /// A scenario shipped in `sitl/`: `empty`, `arena`, `farm`, `train` or `finetune`.
    pub fn builtin(name: &str) -> Result<Scenario, ScenarioError> {
        let Some((_, file, text)) = BUILTINS.iter().find(|(n, _, _)| *n == name) else {
            return Err(ScenarioError::UnknownBuiltin {
                name: name.to_string(),
                known: Scenario::builtin_names().join(", "),
            });
        };
        Scenario::parse(text, file)
    }

    /// Names accepted by [`Scenario::builtin`].
    pub fn builtin_names() -> Vec<&'static str> {
        BUILTINS.iter().map(|(n, _, _)| *n).collect()
    }

    /// The world for one seed: the fixed obstacles plus the random bars (`surveyed = false`),
    /// placed deterministically from `ChaCha8Rng::seed_from_u64(seed)`. A bar never enters the
    /// clear zones around start and target, never comes within `min_gap` of another bar, never
    /// touches a fixed obstacle, and is redrawn if it would cut the last path from start to
    /// target (flood fill at the vehicle radius plus [`PATH_MARGIN_M`]). A bar that finds no
    /// place in `max_attempts` draws is skipped, so a crowded region may get fewer bars.
    pub fn world(&self, seed: u64) -> World {
        let mut obstacles = self.obstacles.clone();
        if let Some(rb) = &self.random_bars {
            obstacles.extend(self.place_bars(rb, seed));
        }
        World::new(self.bounds.min, self.bounds.max, obstacles)
    }

    /// Only what the survey map knows: the fixed obstacles marked `surveyed`.
    pub fn survey_world(&self) -> World {
        let obstacles = self
            .obstacles
            .iter()
            .filter(|o| o.surveyed)
            .cloned()
            .collect();
        World::new(self.bounds.min, self.bounds.max, obstacles)
    }

    /// The start position `[x, y]`.
    pub fn start_xy(&self) -> [f64; 2] {
        [self.start.x, self.start.y]
    }

    /// The target position `[x, y]`.
    pub fn target_xy(&self) -> [f64; 2] {
        [self.target.x, self.target.y]
    }

    fn place_bars(&self, rb: &RandomBars, seed: u64) -> Vec<Obstacle> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let fixed = World::new(self.bounds.min, self.bounds.max, self.obstacles.clone());
        let start = self.start_xy();
        let target = self.target_xy();
        let inflate = self.vehicle.radius + PATH_MARGIN_M;
        let mut flood = FloodGrid::new(&fixed, self.bounds.min, self.bounds.max, inflate);
        // If the fixed world already has no path there is nothing to protect.
        let protect = flood.connected(start, target);
        let mut bars: Vec<([f64; 2], [f64; 2])> = Vec::new();
        let mut out = Vec::new();
        let line = sub(target, start);
        let line_len = (line[0] * line[0] + line[1] * line[1]).sqrt();
        for k in 0..rb.count {
            let on_path = rng.random::<f64>() < rb.on_path_fraction && line_len > 0.0;
            for _ in 0..rb.max_attempts {
                let c = if on_path {
                    let s: f64 = rng.random();
                    let off = (rng.random::<f64>() * 2.0 - 1.0) * rb.path_corridor;
                    let n = [-line[1] / line_len, line[0] / line_len];
                    [
                        start[0] + line[0] * s + n[0] * off,
                        start[1] + line[1] * s + n[1] * off,
                    ]
                } else {
                    [
                        lerp(rb.region_min[0], rb.region_max[0], rng.random()),
                        lerp(rb.region_min[1], rb.region_max[1], rng.random()),
                    ]
                };
                let len = lerp(rb.length[0], rb.length[1], rng.random());
                let ang = match rb.orientation {
                    BarOrientation::Any => rng.random::<f64>() * std::f64::consts::PI,
                    BarOrientation::Axis => {
                        if rng.random::<bool>() {
                            0.0
                        } else {
                            std::f64::consts::FRAC_PI_2
                        }
                    }
                };
                let h = [ang.cos() * len * 0.5, ang.sin() * len * 0.5];
                let a = [c[0] - h[0], c[1] - h[1]];
                let b = [c[0] + h[0], c[1] + h[1]];
                let r = rb.radius;
                let inside = |p: [f64; 2]| {
                    p[0] >= self.bounds.min[0]
                        && p[0] <= self.bounds.max[0]
                        && p[1] >= self.bounds.min[1]
                        && p[1] <= self.bounds.max[1]
                };
                if !inside(a) || !inside(b) {
                    continue;
                }
                if point_segment(start, a, b) - r < rb.keep_clear_radius
                    || point_segment(target, a, b) - r < rb.keep_clear_radius
                {
                    continue;
                }
                if bars
                    .iter()
                    .any(|&(p, q)| segment_segment(a, b, p, q) - 2.0 * r < rb.min_gap)
                {
                    continue;
                }
                if !fixed.segment_clear(a, b, r) {
                    continue;
                }
                let shape = Shape::Bar { a, b, radius: r };
                if protect {
                    let saved = flood.mark(&shape, inflate);
                    // Only a bar across the last known path can cut it.
                    let touches = saved.iter().any(|&k| flood.on_path[k]);
                    if touches && !flood.connected(start, target) {
                        flood.restore(saved);
                        continue;
                    }
                }
                bars.push((a, b));
                out.push(Obstacle {
                    name: format!("bar-{k:02}"),
                    kind: rb.kind,
                    shape,
                    top: rb.top,
                    surveyed: false,
                });
                break;
            }
        }
        out
    }
}

fn convert_obstacle(
    ck: &Checker<'_>,
    i: usize,
    line: usize,
    o: &RawObstacle,
) -> Result<Obstacle, ScenarioError> {
    let label = format!(
        "obstacle[{i}]{}",
        o.name
            .as_ref()
            .map(|n| format!(" ({n})"))
            .unwrap_or_default()
    );
    let need = |v: Option<[f64; 2]>, key: &str| {
        v.ok_or_else(|| {
            ck.invalid(
                line,
                format!("{label}.{key}"),
                format!("missing: shape {:?} needs it", o.shape),
            )
        })
    };
    let need_pos = |v: Option<f64>, key: &str| match v {
        Some(x) if positive(x) => Ok(x),
        Some(x) => Err(ck.invalid(
            line,
            format!("{label}.{key}"),
            format!("must be > 0 m, got {x}"),
        )),
        None => Err(ck.invalid(
            line,
            format!("{label}.{key}"),
            format!("missing: shape {:?} needs it", o.shape),
        )),
    };
    // Keys that make no sense for the shape are errors, not silently ignored.
    let given: [(&str, bool); 7] = [
        ("a", o.a.is_some()),
        ("b", o.b.is_some()),
        ("thickness", o.thickness.is_some()),
        ("center", o.center.is_some()),
        ("half_extents", o.half_extents.is_some()),
        ("yaw", o.yaw.is_some()),
        ("radius", o.radius.is_some()),
    ];
    let allowed: &[&str] = match o.shape {
        ShapeName::Wall => &["a", "b", "thickness"],
        ShapeName::Box => &["center", "half_extents", "yaw"],
        ShapeName::Pole => &["center", "radius"],
        ShapeName::Bar => &["a", "b", "radius"],
    };
    if let Some((key, _)) = given.iter().find(|(k, g)| *g && !allowed.contains(k)) {
        return Err(ck.invalid(
            line,
            format!("{label}.{key}"),
            format!(
                "does not apply to shape {:?} (it takes {})",
                o.shape,
                allowed.join(", ")
            ),
        ));
    }
    let shape = match o.shape {
        ShapeName::Wall | ShapeName::Bar => {
            let a = need(o.a, "a")?;
            let b = need(o.b, "b")?;
            if a == b {
                return Err(ck.invalid(line, format!("{label}.b"), "must differ from a"));
            }
            if o.shape == ShapeName::Wall {
                Shape::Wall {
                    a,
                    b,
                    thickness: need_pos(o.thickness, "thickness")?,
                }
            } else {
                Shape::Bar {
                    a,
                    b,
                    radius: need_pos(o.radius, "radius")?,
                }
            }
        }
        ShapeName::Box => {
            let half_extents = need(o.half_extents, "half_extents")?;
            if !(positive(half_extents[0]) && positive(half_extents[1])) {
                return Err(ck.invalid(
                    line,
                    format!("{label}.half_extents"),
                    format!("must be > 0 m, got {half_extents:?}"),
                ));
            }
            Shape::Box {
                center: need(o.center, "center")?,
                half_extents,
                yaw: o.yaw.unwrap_or(0.0),
            }
        }
        ShapeName::Pole => Shape::Pole {
            center: need(o.center, "center")?,
            radius: need_pos(o.radius, "radius")?,
        },
    };
    let top = match o.top {
        None => DEFAULT_TOP_M,
        Some(t) if positive(t) => t,
        Some(t) => {
            return Err(ck.invalid(
                line,
                format!("{label}.top"),
                format!("must be > 0 m, got {t}"),
            ));
        }
    };
    Ok(Obstacle {
        name: o.name.clone().unwrap_or_else(|| format!("obstacle-{i}")),
        kind: o.kind,
        shape,
        top,
        surveyed: o.surveyed.unwrap_or(true),
    })
}

fn lerp(a: f64, b: f64, u: f64) -> f64 {
    a + (b - a) * u
}
fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}
/// Whether a disc of `radius` metres can get from `from` to `to` inside `world`'s bounds,
/// by a 4-connected flood fill on cells of [`PATH_CELL_M`] (a cell is free when the disc at its
/// centre touches nothing).
pub fn path_exists(world: &World, from: [f64; 2], to: [f64; 2], radius: f64) -> bool {
    FloodGrid::new(world, world.bounds_min(), world.bounds_max(), radius).connected(from, to)
}

/// Length of a near-shortest collision-free path from `from` to `to` for a disc of `radius`
/// (metres), or `None` when there is none: 8-connected Dijkstra on the 0.25 m flood raster,
/// then greedy line-of-sight shortcutting checked against the world itself. The evaluation's
/// "optimal" path (within a few percent of the true shortest path; never shorter than it).
pub fn shortest_path_m(world: &World, from: [f64; 2], to: [f64; 2], radius: f64) -> Option<f64> {
    let g = FloodGrid::new(world, world.bounds_min(), world.bounds_max(), radius);
    let (s, t) = (g.cell_of(from)?, g.cell_of(to)?);
    if g.blocked[s] || g.blocked[t] {
        return None;
    }
    let n = g.nx * g.ny;
    let mut dist = vec![f64::INFINITY; n];
    let mut parent = vec![u32::MAX; n];
    let mut heap = std::collections::BinaryHeap::new();
    dist[s] = 0.0;
    heap.push((std::cmp::Reverse(0u64), s));
    let (nx, ny) = (g.nx as i64, g.ny as i64);
    while let Some((std::cmp::Reverse(dk), k)) = heap.pop() {
        let d = dk as f64 * 1e-6;
        if d > dist[k] + 1e-9 {
            continue;
        }
        if k == t {
            break;
        }
        let (x, y) = ((k % g.nx) as i64, (k / g.nx) as i64);
        for (dx, dy) in [
            (1, 0),
            (-1, 0),
            (0, 1),
            (0, -1),
            (1, 1),
            (1, -1),
            (-1, 1),
            (-1, -1),
        ] {
            let (x2, y2) = (x + dx, y + dy);
            if x2 < 0 || y2 < 0 || x2 >= nx || y2 >= ny {
                continue;
            }
            let k2 = (y2 * nx + x2) as usize;
            if g.blocked[k2] {
                continue;
            }
            let nd = d + PATH_CELL_M * if dx != 0 && dy != 0 { SQRT_2 } else { 1.0 };
            if nd < dist[k2] - 1e-9 {
                dist[k2] = nd;
                parent[k2] = k as u32;
                heap.push((std::cmp::Reverse((nd * 1e6) as u64), k2));
            }
        }
    }
    if !dist[t].is_finite() {
        return None;
    }
    let centre = |k: usize| {
        [
            g.origin[0] + ((k % g.nx) as f64 + 0.5) * PATH_CELL_M,
            g.origin[1] + ((k / g.nx) as f64 + 0.5) * PATH_CELL_M,
        ]
    };
    let mut pts = vec![to];
    let mut k = t;
    while k != s {
        k = parent[k] as usize;
        pts.push(centre(k));
    }
    pts.pop();
    pts.push(from);
    pts.reverse();
    // Greedy shortcut: from each anchor, the farthest consecutive point still in sight.
    let mut len = 0.0;
    let mut a = 0;
    while a + 1 < pts.len() {
        let mut b = a + 1;
        while b + 1 < pts.len() && world.segment_clear(pts[a], pts[b + 1], radius) {
            b += 1;
        }
        len += (pts[b][0] - pts[a][0]).hypot(pts[b][1] - pts[a][1]);
        a = b;
    }
    Some(len)
}

/// A coarse free/blocked raster of the bounds for the path-existence check.
struct FloodGrid {
    origin: [f64; 2],
    nx: usize,
    ny: usize,
    blocked: Vec<bool>,
    seen: Vec<u32>,
    stamp: u32,
    queue: VecDeque<usize>,
    /// BFS parent of each cell seen in the last flood.
    parent: Vec<u32>,
    /// Cells of the last path found; a new bar that misses them cannot cut the path.
    on_path: Vec<bool>,
    path_cells: Vec<usize>,
}

impl FloodGrid {
    fn new(world: &World, bmin: [f64; 2], bmax: [f64; 2], inflate: f64) -> FloodGrid {
        let nx = (((bmax[0] - bmin[0]) / PATH_CELL_M).ceil() as usize).max(1);
        let ny = (((bmax[1] - bmin[1]) / PATH_CELL_M).ceil() as usize).max(1);
        let mut grid = FloodGrid {
            origin: bmin,
            nx,
            ny,
            blocked: vec![false; nx * ny],
            seen: vec![0; nx * ny],
            stamp: 0,
            queue: VecDeque::new(),
            parent: vec![0; nx * ny],
            on_path: vec![false; nx * ny],
            path_cells: Vec::new(),
        };
        // Rasterise each obstacle over its own box: far fewer distance checks than asking
        // every cell.
        for o in world.obstacles() {
            grid.mark(&o.shape, inflate);
        }
        grid
    }

    fn cell_of(&self, p: [f64; 2]) -> Option<usize> {
        let fx = ((p[0] - self.origin[0]) / PATH_CELL_M).floor();
        let fy = ((p[1] - self.origin[1]) / PATH_CELL_M).floor();
        (fx >= 0.0 && fy >= 0.0 && (fx as usize) < self.nx && (fy as usize) < self.ny)
            .then(|| fy as usize * self.nx + fx as usize)
    }

    /// Blocks the cells within `inflate` of `shape`; returns the cells it changed.
    fn mark(&mut self, shape: &Shape, inflate: f64) -> Vec<usize> {
        let bb = shape.aabb();
        let mut changed = Vec::new();
        let x0 = ((bb[0] - inflate - self.origin[0]) / PATH_CELL_M)
            .floor()
            .max(0.0) as usize;
        let y0 = ((bb[1] - inflate - self.origin[1]) / PATH_CELL_M)
            .floor()
            .max(0.0) as usize;
        let x1 = (((bb[2] + inflate - self.origin[0]) / PATH_CELL_M)
            .floor()
            .max(0.0) as usize)
            .min(self.nx - 1);
        let y1 = (((bb[3] + inflate - self.origin[1]) / PATH_CELL_M)
            .floor()
            .max(0.0) as usize)
            .min(self.ny - 1);
        for iy in y0..=y1 {
            for ix in x0..=x1 {
                let k = iy * self.nx + ix;
                let c = [
                    self.origin[0] + (ix as f64 + 0.5) * PATH_CELL_M,
                    self.origin[1] + (iy as f64 + 0.5) * PATH_CELL_M,
                ];
                if !self.blocked[k] && shape.signed_distance(c) <= inflate {
                    self.blocked[k] = true;
                    changed.push(k);
                }
            }
        }
        changed
    }

    fn restore(&mut self, changed: Vec<usize>) {
        for k in changed {
            self.blocked[k] = false;
        }
    }

    fn connected(&mut self, from: [f64; 2], to: [f64; 2]) -> bool {
        let (Some(s), Some(t)) = (self.cell_of(from), self.cell_of(to)) else {
            return false;
        };
        if self.blocked[s] || self.blocked[t] {
            return false;
        }
        self.stamp += 1;
        let stamp = self.stamp;
        self.queue.clear();
        self.queue.push_back(s);
        self.seen[s] = stamp;
        while let Some(k) = self.queue.pop_front() {
            if k == t {
                for &c in &self.path_cells {
                    self.on_path[c] = false;
                }
                self.path_cells.clear();
                let mut c = t;
                loop {
                    self.on_path[c] = true;
                    self.path_cells.push(c);
                    if c == s {
                        break;
                    }
                    c = self.parent[c] as usize;
                }
                return true;
            }
            let (ix, iy) = (k % self.nx, k / self.nx);
            let mut push = |n: usize| {
                if !self.blocked[n] && self.seen[n] != stamp {
                    self.seen[n] = stamp;
                    self.parent[n] = k as u32;
                    self.queue.push_back(n);
                }
            };
            if ix > 0 {
                push(k - 1);
            }
            if ix + 1 < self.nx {
                push(k + 1);
            }
            if iy > 0 {
                push(k - self.nx);
            }
            if iy + 1 < self.ny {
                push(k + self.nx);
            }
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = "name = \"t\"\n[bounds]\nmin = [-10.0, -10.0]\nmax = [10.0, 10.0]\n\
        [start]\nx = 0.0\ny = 0.0\n[target]\nx = 5.0\ny = 0.0\n";

    #[test]
    fn builtins_load() {
        for name in Scenario::builtin_names() {
            let s = Scenario::builtin(name).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(s.name, name);
            let w = s.world(0);
            assert!(
                w.collision(s.start_xy(), s.vehicle.radius).is_none(),
                "{name} start blocked"
            );
            assert!(
                w.collision(s.target_xy(), s.vehicle.radius).is_none(),
                "{name} target blocked"
            );
        }
        let e = Scenario::builtin("moon").unwrap_err().to_string();
        assert!(
            e.contains("moon") && e.contains("empty, arena, farm"),
            "{e}"
        );
        let empty = Scenario::builtin("empty").unwrap();
        assert!(empty.obstacles.is_empty() && empty.random_bars.is_none());
        let d = ((empty.target.x - empty.start.x).powi(2)
            + (empty.target.y - empty.start.y).powi(2))
        .sqrt();
        assert!((20.0..=30.0).contains(&d));
    }

    #[test]
    fn defaults_apply() {
        let s = Scenario::parse(MINIMAL, "min.toml").unwrap();
        assert_eq!(s.altitude, 2.5);
        assert_eq!(s.vehicle, VehicleSpec::default());
        assert_eq!(s.lidar, LidarNoise::default());
    }

    #[test]
    fn unknown_key_names_file_line_and_key() {
        let src = format!("{MINIMAL}[vehicle]\nradius = 0.3\nwingspan = 2.0\n");
        let e = Scenario::parse(&src, "bad.toml").unwrap_err();
        let msg = e.to_string();
        assert!(msg.starts_with("bad.toml:13:"), "{msg}");
        assert!(msg.contains("wingspan"), "{msg}");
        match e {
            ScenarioError::Parse { line, key, .. } => {
                assert_eq!(line, 13);
                assert_eq!(key, "vehicle.wingspan");
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn wrong_type_names_file_line_and_key() {
        let src = format!("{MINIMAL}[lidar]\nmax_range_m = \"far\"\n");
        let msg = Scenario::parse(&src, "bad.toml").unwrap_err().to_string();
        assert!(msg.starts_with("bad.toml:12:"), "{msg}");
        assert!(msg.contains("lidar.max_range_m"), "{msg}");
    }

    #[test]
    fn bad_values_name_the_key() {
        let src = format!("{MINIMAL}[vehicle]\nmax_speed = -1.0\n");
        let msg = Scenario::parse(&src, "v.toml").unwrap_err().to_string();
        assert!(
            msg.starts_with("v.toml:12:") && msg.contains("vehicle.max_speed"),
            "{msg}"
        );
        let src = format!(
            "{MINIMAL}\n[[obstacle]]\nkind = \"pole\"\nshape = \"pole\"\ncenter = [1.0, 1.0]\nthickness = 0.2\n"
        );
        let msg = Scenario::parse(&src, "o.toml").unwrap_err().to_string();
        assert!(
            msg.contains("o.toml:") && msg.contains("obstacle[0].thickness"),
            "{msg}"
        );
        let src = format!(
            "{MINIMAL}\n[[obstacle]]\nkind = \"pole\"\nshape = \"pole\"\ncenter = [1.0, 1.0]\n"
        );
        let msg = Scenario::parse(&src, "o.toml").unwrap_err().to_string();
        assert!(
            msg.contains("obstacle[0].radius") && msg.contains("missing"),
            "{msg}"
        );
        let src = format!("{MINIMAL}[lidar]\ndropout_prob = 2.0\n");
        let msg = Scenario::parse(&src, "l.toml").unwrap_err().to_string();
        assert!(
            msg.starts_with("l.toml:12:") && msg.contains("lidar.dropout_prob"),
            "{msg}"
        );
        let e = Scenario::load(Path::new("/nonexistent/x.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/x.toml"), "{e}");
    }

    #[test]
    fn the_lidar_mount_parses_and_bad_values_name_the_key() {
        // GIVEN a rotated, mirrored and offset A1, as its own table and inline
        let table = format!(
            "{MINIMAL}[lidar]\ndropout_prob = 0.0\n\n[lidar.mount]\nyaw_deg = 135.0\nupside_down = true\nx_m = 0.1\ny_m = 0.05\n"
        );
        let inline = format!(
            "{MINIMAL}[lidar]\nmount = {{ yaw_deg = 135.0, upside_down = true, x_m = 0.1, y_m = 0.05 }}\n"
        );
        let want = crate::frames::LidarMount {
            yaw_deg: 135.0,
            upside_down: true,
            x_m: 0.1,
            y_m: 0.05,
        };
        for src in [&table, &inline] {
            assert_eq!(Scenario::parse(src, "m.toml").unwrap().lidar.mount, want);
        }
        // AND without one the A1 is upright at the centre
        let s = Scenario::parse(MINIMAL, "m.toml").unwrap();
        assert!(s.lidar.mount.is_identity());
        // THEN an offset off the airframe names its key and line
        let msg = Scenario::parse(&table.replace("x_m = 0.1", "x_m = 10.0"), "m.toml")
            .unwrap_err()
            .to_string();
        assert!(
            msg.starts_with("m.toml:17:") && msg.contains("lidar.mount.x_m"),
            "{msg}"
        );
        let msg = Scenario::parse(&inline.replace("135.0", "400.0"), "m.toml")
            .unwrap_err()
            .to_string();
        assert!(
            msg.starts_with("m.toml:12:") && msg.contains("lidar.mount.yaw_deg"),
            "{msg}"
        );
        // AND an unknown mount key is refused
        let msg = Scenario::parse(&table.replace("y_m", "z_m"), "m.toml")
            .unwrap_err()
            .to_string();
        assert!(msg.contains("z_m"), "{msg}");
    }

    fn bar_shapes(w: &World) -> Vec<Shape> {
        w.obstacles()
            .iter()
            .filter(|o| !o.surveyed)
            .map(|o| o.shape.clone())
            .collect()
    }

    #[test]
    fn random_bars_are_deterministic_and_vary_with_the_seed() {
        let farm = Scenario::builtin("farm").unwrap();
        let a = bar_shapes(&farm.world(7));
        assert_eq!(a, bar_shapes(&farm.world(7)));
        assert_ne!(a, bar_shapes(&farm.world(8)));
        assert_eq!(a.len(), 20);
        assert_eq!(
            farm.survey_world().obstacles().len(),
            farm.obstacles.iter().filter(|o| o.surveyed).count()
        );
        assert!(farm.survey_world().obstacles().iter().all(|o| o.surveyed));
    }

    #[test]
    fn farm_keeps_a_path_and_bars_block_the_direct_line_often() {
        let farm = Scenario::builtin("farm").unwrap();
        let rb = farm.random_bars.clone().unwrap();
        let survey = farm.survey_world();
        let start = farm.start_xy();
        let target = farm.target_xy();
        let inflate = farm.vehicle.radius + PATH_MARGIN_M;
        let mut blocked_direct = 0;
        for seed in 0..50 {
            let w = farm.world(seed);
            let bars: Vec<&Obstacle> = w.obstacles().iter().filter(|o| !o.surveyed).collect();
            assert!(bars.len() >= 18, "seed {seed}: only {} bars", bars.len());
            assert!(
                path_exists(&w, start, target, inflate),
                "seed {seed}: no path"
            );
            for (i, o) in bars.iter().enumerate() {
                let Shape::Bar { a, b, radius } = o.shape else {
                    panic!("not a bar")
                };
                assert!(point_segment(start, a, b) - radius >= rb.keep_clear_radius - 1e-9);
                assert!(point_segment(target, a, b) - radius >= rb.keep_clear_radius - 1e-9);
                for p in &bars[i + 1..] {
                    let Shape::Bar { a: c, b: d, .. } = p.shape else {
                        panic!("not a bar")
                    };
                    assert!(segment_segment(a, b, c, d) - 2.0 * radius >= rb.min_gap - 1e-9);
                }
                assert!(
                    survey.segment_clear(a, b, radius),
                    "seed {seed}: bar on a fixed obstacle"
                );
            }
            let only_bars = w.filtered(|o| !o.surveyed);
            if !only_bars.segment_clear(start, target, farm.vehicle.radius) {
                blocked_direct += 1;
            }
        }
        assert!(
            blocked_direct >= 35,
            "bars block the direct line in only {blocked_direct}/50"
        );
    }

    #[test]
    fn shortest_path_goes_round_a_wall_and_is_near_the_true_length() {
        // GIVEN an empty 20 m square, the straight line is the answer
        let w = World::new([-10.0, -10.0], [10.0, 10.0], vec![]);
        let d = shortest_path_m(&w, [-5.0, 0.0], [5.0, 0.0], 0.3).unwrap();
        assert!((d - 10.0).abs() < 0.3, "{d}");
        // GIVEN a wall from y=-3 to y=10 at x=0: around its end at (0, -3)
        let wall = Obstacle {
            name: "w".into(),
            kind: ObstacleKind::Wall,
            shape: Shape::Wall {
                a: [0.0, -3.0],
                b: [0.0, 10.0],
                thickness: 0.1,
            },
            top: 5.0,
            surveyed: true,
        };
        let w = World::new([-10.0, -10.0], [10.0, 10.0], vec![wall]);
        let d = shortest_path_m(&w, [-5.0, 0.0], [5.0, 0.0], 0.3).unwrap();
        let ideal = 2.0 * (5.0f64.powi(2) + 3.35f64.powi(2)).sqrt();
        assert!(d >= ideal - 0.05 && d < ideal * 1.05, "{d} vs {ideal}");
        // AND a point inside the wall has no path
        assert!(shortest_path_m(&w, [0.0, 5.0], [5.0, 0.0], 0.3).is_none());
    }

    #[test]
    fn flood_raster_matches_collision_queries() {
        let farm = Scenario::builtin("farm").unwrap();
        let w = farm.world(4);
        let inflate = farm.vehicle.radius + PATH_MARGIN_M;
        let g = FloodGrid::new(&w, farm.bounds.min, farm.bounds.max, inflate);
        let mut blocked = 0;
        for iy in 0..g.ny {
            for ix in 0..g.nx {
                let c = [
                    farm.bounds.min[0] + (ix as f64 + 0.5) * PATH_CELL_M,
                    farm.bounds.min[1] + (iy as f64 + 0.5) * PATH_CELL_M,
                ];
                let k = iy * g.nx + ix;
                assert_eq!(
                    g.blocked[k],
                    w.collision(c, inflate).is_some(),
                    "cell {ix},{iy}"
                );
                blocked += g.blocked[k] as usize;
            }
        }
        assert!(blocked > 1000);
    }

    #[test]
    fn a_bar_that_would_cut_the_path_is_redrawn() {
        // A corridor 1.5 m wide: any bar across it would cut the path; bars must avoid that.
        let src = format!(
            "{}\n{}",
            MINIMAL.replace("x = 5.0", "x = 8.0"),
            "[[obstacle]]\nkind = \"wall\"\nshape = \"wall\"\na = [-10.0, 0.9]\nb = [10.0, 0.9]\nthickness = 0.2\n\
             [[obstacle]]\nkind = \"wall\"\nshape = \"wall\"\na = [-10.0, -0.9]\nb = [10.0, -0.9]\nthickness = 0.2\n\
             [random_bars]\ncount = 10\nregion_min = [-6.0, -0.5]\nregion_max = [6.0, 0.5]\nlength = [0.5, 0.6]\n\
             keep_clear_radius = 1.0\nmin_gap = 0.2\n"
        );
        let s = Scenario::parse(&src, "corridor.toml").unwrap();
        for seed in 0..10 {
            let w = s.world(seed);
            assert!(path_exists(
                &w,
                s.start_xy(),
                s.target_xy(),
                s.vehicle.radius + PATH_MARGIN_M
            ));
        }
        // Without the check the same region is easy to block: sanity of the check itself.
        let blocked = World::new(
            s.bounds.min,
            s.bounds.max,
            s.obstacles
                .iter()
                .cloned()
                .chain([Obstacle {
                    name: "cut".into(),
                    kind: ObstacleKind::Bar,
                    shape: Shape::Bar {
                        a: [3.0, -1.0],
                        b: [3.0, 1.0],
                        radius: 0.03,
                    },
                    top: 5.0,
                    surveyed: false,
                }])
                .collect(),
        );
        assert!(!path_exists(
            &blocked,
            s.start_xy(),
            s.target_xy(),
            s.vehicle.radius + PATH_MARGIN_M
        ));
    }
}
