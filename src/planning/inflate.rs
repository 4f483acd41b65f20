//! The inflated cost grid: occupancy, the distance field, and exact point and segment checks.
//!
//! Validity rule (the same as bench/ompl/run.py): a point is free iff its cell lies inside the
//! map, is not blocked by the unknown policy, and the distance between its centre and the
//! nearest occupied cell's centre is greater than the inflation radius (vehicle radius + margin).
//! With radius 0 only occupied cells themselves are blocked.
//!
//! A segment is free iff every cell it touches is free (a supercover walk: a segment through a
//! cell corner touches all four cells), so no thin obstacle or corner is ever skipped. To keep long
//! segments cheap the walk jumps ahead by the clearance: a second distance transform gives, for
//! each cell, the distance to the nearest blocked cell, and no point within
//! `clearance - sqrt(2)/2` cells of the current cell's centre can lie in a blocked cell, so the
//! walk jumps to where the segment leaves that disk (sphere tracing on the distance field).

use std::collections::HashMap;
use std::sync::Arc;

use super::distance::{CodedDistances, squared_edt};
use super::grid::{self, CellClass, OccGrid};
use super::{PlanError, Point};

/// What to do with unknown cells.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum UnknownPolicy {
    /// Unknown cells are obstacles (and inflated like them).
    #[default]
    Occupied,
    /// Unknown cells are free.
    Free,
    /// Unknown cells are obstacles, except within `2 * radius + 1 cell` of the start, so a vehicle
    /// that starts in unmapped space can leave it.
    OccupiedFreeStart,
}

/// How to inflate the map.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct InflateOptions {
    /// Vehicle radius, m (>= 0).
    pub vehicle_radius_m: f64,
    /// Extra safety margin added to the radius, m (>= 0).
    pub margin_m: f64,
    /// Unknown-cell policy.
    pub unknown: UnknownPolicy,
}

impl Default for InflateOptions {
    fn default() -> Self {
        InflateOptions {
            vehicle_radius_m: 0.3,
            margin_m: 0.0,
            unknown: UnknownPolicy::Occupied,
        }
    }
}

impl InflateOptions {
    /// Inflation radius = vehicle radius + margin, m.
    pub fn radius_m(&self) -> f64 {
        self.vehicle_radius_m + self.margin_m
    }
}

/// Why a cell is blocked, for error messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Blocked {
    /// Not blocked.
    No,
    /// Outside the grid.
    Outside,
    /// An occupied cell.
    Obstacle,
    /// Free, but within the inflation radius of an occupied cell.
    Inflation,
    /// Unknown (or within the radius of unknown) and the policy blocks it.
    Unknown,
}

/// Occupancy inflated by the vehicle radius plus a distance field.
#[derive(Debug, Clone)]
pub struct CostGrid {
    width: usize,
    height: usize,
    resolution: f64,
    origin: [f64; 3],
    radius_m: f64,
    /// Shared by the copies of one map's grid: none changes it.
    classes: Arc<[CellClass]>,
    /// Distance from each cell centre to the nearest obstacle, m (inf if none).
    obstacle_m: ObstacleDistances,
    /// A bit a cell (64 to a word; no words when there are none): blocked by the unknown
    /// policy when the grid was made. With the classes and the clearance it tells why any cell
    /// is blocked ([`CostGrid::why`]), a copy's added obstacles too, so the copies share it.
    unknown_blocked: Arc<[u64]>,
    /// Distance from each cell centre to the nearest blocked cell centre as a code into
    /// [`CLEARANCE_CELLS`] (rounded down; 0 = blocked). One byte per cell keeps the array the
    /// segment walk reads (1 MB for 1000 x 1000) in cache.
    clearance: Vec<u8>,
}

/// Distance from each cell centre to the nearest obstacle, m: the map's occupied cells'
/// distances, shared by every copy of one map's grid (the in-flight re-planner keeps several),
/// and the nearer distances that [`CostGrid::add_obstacles`] gave this copy's cells, kept
/// apart. Those are a few thousand cells in a flight, where a copy of the whole array would be
/// 4 bytes a cell (2 MB on a farm at 0.1 m) for each grid.
/// The map's distances take two bytes a cell: the distinct distances between cell centres on
/// a map that fits in memory are far fewer than 65535.
#[derive(Clone, Debug)]
struct ObstacleDistances {
    map: Arc<CodedDistances<u16>>,
    nearer: HashMap<u32, f32>,
}

impl ObstacleDistances {
    fn new(map: CodedDistances<u16>) -> Self {
        ObstacleDistances {
            map: Arc::new(map),
            nearer: HashMap::new(),
        }
    }

    #[inline]
    fn get(&self, i: usize) -> f32 {
        // Empty on the survey grid and until the first unsurveyed obstacle: no lookup then.
        if self.nearer.is_empty() {
            return self.map.get(i);
        }
        self.nearer
            .get(&(i as u32))
            .copied()
            .unwrap_or_else(|| self.map.get(i))
    }

    /// Lowers cell `i`'s distance to `d` if that is nearer.
    fn lower(&mut self, i: usize, d: f32) {
        if d < self.get(i) {
            self.nearer.insert(i as u32, d);
        }
    }

    /// Whether this and `other` are the same map's distances with nothing added.
    fn same_map(&self, other: &ObstacleDistances) -> bool {
        self.nearer.is_empty() && other.nearer.is_empty() && self.map == other.map
    }
}

impl CostGrid {
    /// Inflates `map`. `start` (world m) is only used by [`UnknownPolicy::OccupiedFreeStart`].
    pub fn new(
        map: &OccGrid,
        opts: &InflateOptions,
        start: Option<Point>,
    ) -> Result<Self, PlanError> {
        let r = opts.radius_m();
        if !(r.is_finite() && r >= 0.0 && opts.margin_m >= 0.0 && opts.vehicle_radius_m >= 0.0) {
            return Err(PlanError::BadParameter {
                name: "inflation radius",
                why: format!(
                    "vehicle radius {} m + margin {} m must be finite and >= 0",
                    opts.vehicle_radius_m, opts.margin_m
                ),
            });
        }
        let (w, h) = (map.width, map.height);
        let mut classes = map.cells.clone();
        if let (UnknownPolicy::OccupiedFreeStart, Some(s)) = (opts.unknown, start) {
            let mut own = classes.to_vec();
            let c = map.world_to_cellf(s);
            let rc = (2.0 * r / map.resolution) + 1.0;
            let (c0, c1) = (
                (c[0] - rc).floor().max(0.0) as usize,
                (c[0] + rc).ceil().max(0.0) as usize,
            );
            let (r0, r1) = (
                (c[1] - rc).floor().max(0.0) as usize,
                (c[1] + rc).ceil().max(0.0) as usize,
            );
            for row in r0..r1.min(h) {
                for col in c0..c1.min(w) {
                    let dx = col as f64 + 0.5 - c[0];
                    let dy = row as f64 + 0.5 - c[1];
                    let i = row * w + col;
                    if dx * dx + dy * dy <= rc * rc && own[i] == CellClass::Unknown {
                        own[i] = CellClass::Free;
                    }
                }
            }
            classes = own.into();
        }
        // Each distance transform is 8 bytes a cell (4 MB on a farm at 0.1 m): what is needed of
        // one is taken from it, and it is dropped, before the next is made, so that the
        // start-up peak holds one of them, not three.
        let rc = r / map.resolution;
        // A small tolerance so a radius that is an exact multiple of the cell size inflates the
        // same on every machine (and in numpy).
        let rc2 = rc * rc + 1e-9;
        let (obstacle_m, near_occ) = {
            let occ: Vec<bool> = classes.iter().map(|&c| c == CellClass::Occupied).collect();
            let d_occ = squared_edt(&occ, w, h);
            let near: Vec<bool> = d_occ.iter().map(|&d2| d2 <= rc2).collect();
            let metres =
                CodedDistances::from_fn(d_occ.len(), |i| (d_occ[i].sqrt() * map.resolution) as f32);
            (metres, near)
        };
        let blocks_unknown = opts.unknown != UnknownPolicy::Free;
        let near_unk: Option<Vec<bool>> = (blocks_unknown && classes.contains(&CellClass::Unknown))
            .then(|| {
                let unk: Vec<bool> = classes.iter().map(|&c| c == CellClass::Unknown).collect();
                squared_edt(&unk, w, h)
                    .into_iter()
                    .map(|d2| d2 <= rc2)
                    .collect()
            });
        let why: Vec<Blocked> = (0..w * h)
            .map(|i| {
                if classes[i] == CellClass::Occupied {
                    Blocked::Obstacle
                } else if near_occ[i] {
                    Blocked::Inflation
                } else if near_unk.as_ref().is_some_and(|n| n[i]) {
                    Blocked::Unknown
                } else {
                    Blocked::No
                }
            })
            .collect();
        drop((near_occ, near_unk));
        let blocked: Vec<bool> = why.iter().map(|&b| b != Blocked::No).collect();
        let unknown_blocked: Arc<[u64]> = if why.contains(&Blocked::Unknown) {
            why.chunks(64)
                .map(|word| {
                    word.iter()
                        .enumerate()
                        .fold(0, |m, (k, &b)| m | (u64::from(b == Blocked::Unknown) << k))
                })
                .collect()
        } else {
            Arc::new([])
        };
        drop(why);
        let clearance = squared_edt(&blocked, w, h)
            .into_iter()
            .zip(&blocked)
            .map(|(d2, &b)| if b { 0 } else { clearance_code(d2.sqrt()) })
            .collect();
        Ok(CostGrid {
            width: w,
            height: h,
            resolution: map.resolution,
            origin: map.origin,
            radius_m: r,
            classes,
            obstacle_m: ObstacleDistances::new(obstacle_m),
            unknown_blocked,
            clearance,
        })
    }

    /// Shares `other`'s map classes and obstacle distances when they are the same as this
    /// grid's (two inflations of one map: they differ only in what is blocked), freeing this
    /// grid's copies; returns whether it did. What the grid answers does not change.
    pub fn share_map_layers(&mut self, other: &CostGrid) -> bool {
        let same = (self.width, self.height, self.resolution, self.origin)
            == (other.width, other.height, other.resolution, other.origin)
            && self.classes == other.classes
            && self.obstacle_m.same_map(&other.obstacle_m);
        if same {
            self.classes = other.classes.clone();
            self.obstacle_m.map = other.obstacle_m.map.clone();
        }
        same
    }

    /// Caps every clearance at [`FLIGHT_CLEARANCE_CELLS`], so obstacles can be added later
    /// with [`CostGrid::add_obstacles`] without redoing the distance transforms. Segment checks
    /// stay exact; long free segments only take shorter jumps.
    pub fn cap_clearance(&mut self) {
        let cap = clearance_code(FLIGHT_CLEARANCE_CELLS);
        for c in &mut self.clearance {
            *c = (*c).min(cap);
        }
    }

    /// Adds discs of radius `disc_m` around `centres` (world m) as obstacles, inflated by the
    /// grid's radius: every cell whose centre lies within `disc_m + radius_m` of a centre is
    /// blocked, and the clearances around the newly blocked cells are lowered (never above the
    /// true distance to a blocked cell). The grid must have been capped with
    /// [`CostGrid::cap_clearance`] first. A centre within two cells of a map obstacle (a
    /// surveyed wall seen again) is skipped: its disc would add at most a cell's width to that
    /// obstacle's inflation.
    pub fn add_obstacles(&mut self, centres: &[Point], disc_m: f64) {
        let res = self.resolution;
        let block = (disc_m.max(0.0) + self.radius_m) / res;
        let (w, h) = (self.width as i64, self.height as i64);
        // The newly blocked cells' bounding box: (col0, row0, col1, row1).
        let mut bbox: Option<(i64, i64, i64, i64)> = None;
        for &p in centres {
            let cf = self.to_cellf(p);
            if self.near_map_obstacle(floor_i64(cf[0]), floor_i64(cf[1]), 2) {
                continue;
            }
            let (c0, c1) = (
                floor_i64(cf[0] - block).max(0),
                floor_i64(cf[0] + block).min(w - 1),
            );
            let (r0, r1) = (
                floor_i64(cf[1] - block).max(0),
                floor_i64(cf[1] + block).min(h - 1),
            );
            for row in r0..=r1 {
                let dy = row as f64 + 0.5 - cf[1];
                for col in c0..=c1 {
                    let dx = col as f64 + 0.5 - cf[0];
                    let d = (dx * dx + dy * dy).sqrt();
                    if d > block {
                        continue;
                    }
                    let i = row as usize * self.width + col as usize;
                    // Also where an earlier disc already blocked the cell: the obstacle
                    // distance is the nearest disc's.
                    let om = (d * res - disc_m).max(0.0) as f32;
                    self.obstacle_m.lower(i, om);
                    if self.clearance[i] != 0 {
                        // Blocked by inflation from now on, as `why` reads a zero clearance.
                        self.clearance[i] = 0;
                        let b = bbox.get_or_insert((col, row, col, row));
                        *b = (b.0.min(col), b.1.min(row), b.2.max(col), b.3.max(row));
                    }
                }
            }
        }
        if let Some(b) = bbox {
            self.lower_clearance_near(b);
        }
    }

    /// Lowers the clearances near the cells blocked in the box `(col0, row0, col1, row1)`:
    /// the box and a margin of the cap (farther cells hold no more than the cap, which is less
    /// than their distance to the box) get at most their distance to the nearest of its blocked
    /// cells. That distance is the octile one of a two-pass chamfer transform, scaled down by
    /// its largest excess over the Euclidean one (8.24%), so it never exceeds the true distance.
    fn lower_clearance_near(&mut self, (col0, row0, col1, row1): (i64, i64, i64, i64)) {
        const OCTILE_EXCESS: f32 = 1.082_5;
        let m = FLIGHT_CLEARANCE_CELLS as i64 + 1;
        let (w, h) = (self.width as i64, self.height as i64);
        let (c0, c1) = ((col0 - m).max(0), (col1 + m).min(w - 1));
        let (r0, r1) = ((row0 - m).max(0), (row1 + m).min(h - 1));
        let (ww, wh) = ((c1 - c0 + 1) as usize, (r1 - r0 + 1) as usize);
        let grid_i = |x: usize, y: usize| (r0 as usize + y) * self.width + c0 as usize + x;
        // Sources: every blocked cell in the box (the new ones and those already blocked).
        let mut d = vec![f32::INFINITY; ww * wh];
        for y in (row0 - r0) as usize..=(row1 - r0) as usize {
            for x in (col0 - c0) as usize..=(col1 - c0) as usize {
                if self.clearance[grid_i(x, y)] == 0 {
                    d[y * ww + x] = 0.0;
                }
            }
        }
        let diag = std::f32::consts::SQRT_2;
        for y in 0..wh {
            for x in 0..ww {
                let mut v = d[y * ww + x];
                if x > 0 {
                    v = v.min(d[y * ww + x - 1] + 1.0);
                }
                if y > 0 {
                    let up = (y - 1) * ww + x;
                    v = v.min(d[up] + 1.0);
                    if x > 0 {
                        v = v.min(d[up - 1] + diag);
                    }
                    if x + 1 < ww {
                        v = v.min(d[up + 1] + diag);
                    }
                }
                d[y * ww + x] = v;
            }
        }
        for y in (0..wh).rev() {
            for x in (0..ww).rev() {
                let mut v = d[y * ww + x];
                if x + 1 < ww {
                    v = v.min(d[y * ww + x + 1] + 1.0);
                }
                if y + 1 < wh {
                    let down = (y + 1) * ww + x;
                    v = v.min(d[down] + 1.0);
                    if x + 1 < ww {
                        v = v.min(d[down + 1] + diag);
                    }
                    if x > 0 {
                        v = v.min(d[down - 1] + diag);
                    }
                }
                d[y * ww + x] = v;
                let i = grid_i(x, y);
                let c = f64::from(v / OCTILE_EXCESS);
                if self.clearance[i] != 0 && c < FLIGHT_CLEARANCE_CELLS {
                    self.clearance[i] = self.clearance[i].min(clearance_code(c));
                }
            }
        }
    }

    /// Whether the survey map has an occupied cell within `cells` (Chebyshev) of (col, row).
    /// The map's classes, not the distance field, which seen obstacles lower too.
    fn near_map_obstacle(&self, col: i64, row: i64, cells: i64) -> bool {
        let (w, h) = (self.width as i64, self.height as i64);
        ((row - cells).max(0)..=(row + cells).min(h - 1)).any(|r| {
            ((col - cells).max(0)..=(col + cells).min(w - 1))
                .any(|c| self.classes[(r * w + c) as usize] == CellClass::Occupied)
        })
    }

    /// The free cell centre nearest to `p` within `within_m` (world m), `p` itself when it is
    /// free, `None` when there is none: where a vehicle inside the inflation (after a gust, or
    /// passing a gate) re-plans from.
    pub fn nearest_free(&self, p: Point, within_m: f64) -> Option<Point> {
        if self.is_free(p) {
            return Some(p);
        }
        let cf = self.to_cellf(p);
        let n = (within_m / self.resolution).ceil() as i64;
        let (col, row) = (floor_i64(cf[0]), floor_i64(cf[1]));
        let mut best: Option<(f64, [f64; 2])> = None;
        for r in (row - n)..=(row + n) {
            for c in (col - n)..=(col + n) {
                if self.cell_blocked(c, r) {
                    continue;
                }
                let centre = [c as f64 + 0.5, r as f64 + 0.5];
                let (ex, ey) = (centre[0] - cf[0], centre[1] - cf[1]);
                let d = (ex * ex + ey * ey).sqrt() * self.resolution;
                if d <= within_m && best.is_none_or(|(bd, _)| d < bd) {
                    best = Some((d, centre));
                }
            }
        }
        best.map(|(_, c)| self.to_world(c))
    }

    /// Columns.
    pub fn width(&self) -> usize {
        self.width
    }
    /// Rows.
    pub fn height(&self) -> usize {
        self.height
    }
    /// Cell side, m.
    pub fn resolution(&self) -> f64 {
        self.resolution
    }
    /// World pose (x, y, yaw) of the lower-left corner of cell (0, 0).
    pub fn origin(&self) -> [f64; 3] {
        self.origin
    }
    /// Inflation radius, m.
    pub fn radius_m(&self) -> f64 {
        self.radius_m
    }

    /// World m -> continuous cell coordinates.
    pub fn to_cellf(&self, p: Point) -> [f64; 2] {
        grid::to_cellf(self.resolution, self.origin, p)
    }
    /// Continuous cell coordinates -> world m.
    pub fn to_world(&self, c: [f64; 2]) -> Point {
        grid::to_world(self.resolution, self.origin, c)
    }
    /// The (col, row) holding world point `p`, or None outside.
    pub fn cell_of(&self, p: Point) -> Option<(usize, usize)> {
        grid::cell_of_f(self.width, self.height, self.to_cellf(p))
    }

    /// The map class of the cell holding `p` (None outside).
    pub fn class_at(&self, p: Point) -> Option<CellClass> {
        self.cell_of(p)
            .map(|(c, r)| self.classes[r * self.width + c])
    }

    /// Distance from the centre of the cell holding `p` to the nearest occupied cell centre, m
    /// (None outside; infinite if the map has no obstacle).
    pub fn obstacle_distance_m(&self, p: Point) -> Option<f64> {
        self.cell_of(p)
            .map(|(c, r)| self.obstacle_m.get(r * self.width + c) as f64)
    }

    /// Why the cell holding `p` is blocked ([`Blocked::No`] if free).
    pub fn blocked_reason(&self, p: Point) -> Blocked {
        match self.cell_of(p) {
            None => Blocked::Outside,
            Some((c, r)) => self.why(r * self.width + c),
        }
    }

    /// Why cell `i` (row-major) is blocked. A blocked cell (clearance 0) is an obstacle where
    /// the map is occupied (that comes first when the grid is made, and such a cell never
    /// changes), unknown where the unknown policy blocked it then, and otherwise within the
    /// inflation of an obstacle: the map's, or one added since.
    #[inline]
    fn why(&self, i: usize) -> Blocked {
        if self.clearance[i] != 0 {
            Blocked::No
        } else if self.classes[i] == CellClass::Occupied {
            Blocked::Obstacle
        } else if self
            .unknown_blocked
            .get(i / 64)
            .is_some_and(|w| w >> (i % 64) & 1 == 1)
        {
            Blocked::Unknown
        } else {
            Blocked::Inflation
        }
    }

    /// True iff world point `p` is free under the validity rule.
    pub fn is_free(&self, p: Point) -> bool {
        self.blocked_reason(p) == Blocked::No
    }

    /// True iff the world segment `a`-`b` touches only free cells.
    pub fn segment_free(&self, a: Point, b: Point) -> bool {
        let mut n = 0;
        self.segment_free_c(self.to_cellf(a), self.to_cellf(b), &mut n)
    }

    /// Is cell (col, row) blocked? Out-of-range cells are blocked.
    #[inline]
    pub fn cell_blocked(&self, col: i64, row: i64) -> bool {
        if col < 0 || row < 0 || col >= self.width as i64 || row >= self.height as i64 {
            return true;
        }
        self.clearance[row as usize * self.width + col as usize] == 0
    }

    /// Which of the 3 x 3 cells round (col, row) are blocked: bit `3 * (dy + 1) + dx + 1` for
    /// the cell (col + dx, row + dy), as [`CostGrid::cell_blocked`] says (one read of three
    /// rows where the cells are all on the grid).
    #[inline]
    pub fn blocked_3x3(&self, col: i64, row: i64) -> u16 {
        let mut m = 0u16;
        if col >= 1 && row >= 1 && col + 1 < self.width as i64 && row + 1 < self.height as i64 {
            let w = self.width;
            let base = (row as usize - 1) * w + col as usize - 1;
            for dy in 0..3 {
                let cells = &self.clearance[base + dy * w..base + dy * w + 3];
                for (dx, &c) in cells.iter().enumerate() {
                    m |= u16::from(c == 0) << (3 * dy + dx);
                }
            }
        } else {
            for dy in 0..3 {
                for dx in 0..3 {
                    let blocked = self.cell_blocked(col + dx - 1, row + dy - 1);
                    m |= u16::from(blocked) << (3 * dy + dx);
                }
            }
        }
        m
    }

    /// Each cell's clearance code, row-major: 0 for a blocked cell (what the fills read).
    pub(crate) fn clearance_codes(&self) -> &[u8] {
        &self.clearance
    }

    /// Free-space mask (true = free), row-major.
    pub fn free_mask(&self) -> Vec<bool> {
        self.clearance.iter().map(|&c| c != 0).collect()
    }

    /// Point check in continuous cell coordinates, counting one check.
    #[inline]
    pub fn free_c(&self, c: [f64; 2], checks: &mut u64) -> bool {
        *checks += 1;
        !self.cell_blocked(floor_i64(c[0]), floor_i64(c[1]))
    }

    /// Clearance of cell (col, row) in cells: distance between its centre and the nearest blocked
    /// cell centre, rounded down to a value of [`CLEARANCE_CELLS`] (0 if blocked or outside).
    #[inline]
    pub fn clearance_cells(&self, col: i64, row: i64) -> f64 {
        if self.cell_blocked(col, row) {
            return 0.0;
        }
        CLEARANCE_CELLS[self.clearance[row as usize * self.width + col as usize] as usize] as f64
    }

    /// Segment check in continuous cell coordinates; adds the number of cell look-ups to
    /// `checks`. Exact for the supercover of the segment (see the module doc).
    pub fn segment_free_c(&self, a: [f64; 2], b: [f64; 2], checks: &mut u64) -> bool {
        // The far end first: a blocked end fails the segment at once. The walk's first look-up
        // is the cell holding `a`, so `a` needs no separate check.
        if !self.free_c(b, checks) {
            return false;
        }
        let dx = b[0] - a[0];
        let dy = b[1] - a[1];
        let len = (dx * dx + dy * dy).sqrt();
        if len == 0.0 {
            // (Also when a and b differ by less than the square root of the smallest double.)
            return self.free_c(a, checks);
        }
        let sx: i64 = if dx > 0.0 {
            1
        } else if dx < 0.0 {
            -1
        } else {
            0
        };
        let sy: i64 = if dy > 0.0 {
            1
        } else if dy < 0.0 {
            -1
        } else {
            0
        };
        // Reciprocals once, for the crossings: the walk divides by nothing.
        let (inv_dx, inv_dy, inv_len) = (1.0 / dx, 1.0 / dy, 1.0 / len);
        let tdx = inv_dx.abs();
        let tdy = inv_dy.abs();
        // Corner crossings within this parameter distance are treated as exact corners
        // (conservative: the two side cells are checked too).
        const CORNER_EPS: f64 = 1e-9;
        let w = self.width;
        let mut t = 0.0f64;
        loop {
            let px = a[0] + dx * t;
            let py = a[1] + dy * t;
            let mut cx = floor_i64(px);
            let mut cy = floor_i64(py);
            let mut tmx = match sx {
                1 => t + ((cx + 1) as f64 - px) * inv_dx,
                -1 => t + (cx as f64 - px) * inv_dx,
                _ => f64::INFINITY,
            };
            let mut tmy = match sy {
                1 => t + ((cy + 1) as f64 - py) * inv_dy,
                -1 => t + (cy as f64 - py) * inv_dy,
                _ => f64::INFINITY,
            };
            // Parameter at which the walk entered the current cell.
            let mut t_cur = t;
            let jumped = loop {
                *checks += 1;
                // The segment lies inside the map (both ends do and the map is convex), so
                // the cell is in range; a blocked cell has clearance 0, so one look-up answers
                // both questions.
                let code = if (cx as u64) < w as u64 && (cy as u64) < self.height as u64 {
                    self.clearance[cy as usize * w + cx as usize]
                } else {
                    0
                };
                if code == 0 {
                    return false;
                }
                let skip = SKIP_CELLS[code as usize];
                if skip > 1.5 {
                    t = t_cur + skip * inv_len;
                    break true;
                }
                if tmx >= 1.0 && tmy >= 1.0 {
                    break false;
                }
                if (tmx - tmy).abs() <= CORNER_EPS {
                    *checks += 2;
                    if self.cell_blocked(cx + sx, cy) || self.cell_blocked(cx, cy + sy) {
                        return false;
                    }
                    t_cur = tmx.min(tmy);
                    cx += sx;
                    cy += sy;
                    tmx += tdx;
                    tmy += tdy;
                } else if tmx < tmy {
                    t_cur = tmx;
                    cx += sx;
                    tmx += tdx;
                } else {
                    t_cur = tmy;
                    cy += sy;
                    tmy += tdy;
                }
            };
            if !jumped || t >= 1.0 {
                return true;
            }
        }
    }
}

/// The clearance cap of a grid that takes obstacles in flight ([`CostGrid::cap_clearance`]),
/// cells.
pub const FLIGHT_CLEARANCE_CELLS: f64 = 16.0;

/// Clearance, cells, of each one-byte code: 1/8 cell steps up to 16 cells, then 4 cell steps up
/// to 524 (farther clearance only shortens a jump). Code 0 is a blocked cell.
pub const CLEARANCE_CELLS: [f32; 256] = {
    let mut t = [0.0f32; 256];
    let mut k = 0;
    while k < 256 {
        t[k] = if k < 128 {
            k as f32 / 8.0
        } else {
            16.0 + (k - 128) as f32 * 4.0
        };
        k += 1;
    }
    t
};

/// How far a segment through a cell of each clearance code is free from where it enters the
/// cell, cells. Every point of a blocked cell is within sqrt(2)/2 of its centre, so the open
/// disk of radius clear - sqrt(2)/2 round this cell's centre holds no point of a blocked cell;
/// the entry point lies within sqrt(2)/2 of that centre too, so the segment is free for
/// clear - sqrt(2) from it (less a margin for rounding).
const SKIP_CELLS: [f64; 256] = {
    let mut t = [0.0f64; 256];
    let mut k = 0;
    while k < 256 {
        t[k] = CLEARANCE_CELLS[k] as f64 - std::f64::consts::SQRT_2 - 2e-6;
        k += 1;
    }
    t
};

/// The largest code whose [`CLEARANCE_CELLS`] value is <= `c` (c >= 1 for a free cell, so the
/// code is >= 8 and never 0).
fn clearance_code(c: f64) -> u8 {
    let k = if c < 16.0 {
        (c * 8.0).floor()
    } else {
        (128.0 + ((c - 16.0) / 4.0).floor()).min(255.0)
    };
    let mut k = k.clamp(1.0, 255.0) as usize;
    // Guard against rounding: the value must never exceed the true clearance.
    while k > 1 && CLEARANCE_CELLS[k] as f64 > c {
        k -= 1;
    }
    k as u8
}

/// `x.floor() as i64` without a libm call (baseline x86-64 has no rounding instruction).
#[inline]
fn floor_i64(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x { i - 1 } else { i }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn grid_from(rows: &[&str], res: f64) -> OccGrid {
        // rows[0] is the top row, as drawn.
        let h = rows.len();
        let w = rows[0].len();
        let mut cells = vec![CellClass::Free; w * h];
        for (i, line) in rows.iter().enumerate() {
            let row = h - 1 - i;
            for (col, ch) in line.chars().enumerate() {
                cells[row * w + col] = match ch {
                    '#' => CellClass::Occupied,
                    '?' => CellClass::Unknown,
                    _ => CellClass::Free,
                };
            }
        }
        OccGrid::new(w, h, res, [0.0; 3], cells).unwrap()
    }

    fn no_inflation() -> InflateOptions {
        InflateOptions {
            vehicle_radius_m: 0.0,
            margin_m: 0.0,
            unknown: UnknownPolicy::Occupied,
        }
    }

    #[test]
    fn inflation_blocks_cells_within_radius() {
        let g = grid_from(&[".....", ".....", "..#..", ".....", "....."], 1.0);
        let opts = InflateOptions {
            vehicle_radius_m: 1.0,
            ..no_inflation()
        };
        let c = CostGrid::new(&g, &opts, None).unwrap();
        assert_eq!(c.blocked_reason([2.5, 2.5]), Blocked::Obstacle);
        assert_eq!(c.blocked_reason([3.5, 2.5]), Blocked::Inflation);
        assert_eq!(c.blocked_reason([3.5, 3.5]), Blocked::No); // sqrt(2) > 1
        assert_eq!(c.blocked_reason([-0.5, 2.5]), Blocked::Outside);
        assert!((c.obstacle_distance_m([4.5, 4.5]).unwrap() - 8f64.sqrt()).abs() < 1e-6);
    }

    #[test]
    fn two_inflations_of_one_map_share_its_layers() {
        let g = grid_from(&["......", "..#...", "......", "....#."], 0.5);
        let wide = InflateOptions {
            vehicle_radius_m: 0.5,
            margin_m: 0.25,
            ..no_inflation()
        };
        let base = CostGrid::new(&g, &wide, None).unwrap();
        let narrow_opts = InflateOptions {
            margin_m: 0.0,
            ..wide
        };
        let mut narrow = CostGrid::new(&g, &narrow_opts, None).unwrap();
        let alone = narrow.clone();
        assert!(narrow.share_map_layers(&base));
        assert!(Arc::ptr_eq(&narrow.obstacle_m.map, &base.obstacle_m.map));
        assert!(Arc::ptr_eq(&narrow.classes, &base.classes));
        // It answers as before: its own inflation, the map's distances.
        for y in 0..8 {
            for x in 0..12 {
                let p = [x as f64 * 0.25 + 0.1, y as f64 * 0.25 + 0.1];
                assert_eq!(narrow.blocked_reason(p), alone.blocked_reason(p), "{p:?}");
                assert_eq!(narrow.obstacle_distance_m(p), alone.obstacle_distance_m(p));
            }
        }
        // A grid of another map keeps its own.
        let other = CostGrid::new(
            &grid_from(&["......", "......", "......", "....#."], 0.5),
            &wide,
            None,
        )
        .unwrap();
        let mut mine = other.clone();
        assert!(!mine.share_map_layers(&base));
        assert!(Arc::ptr_eq(&mine.obstacle_m.map, &other.obstacle_m.map));
    }

    #[test]
    fn a_big_maps_layers_are_shared_coded_and_exact() {
        // GIVEN a 300 x 200 map at 0.1 m, 2% occupied and 5% unknown at random
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (w, h) = (300, 200);
        let cells: Vec<CellClass> = (0..w * h)
            .map(|_| match rng.random_range(0..100) {
                0..2 => CellClass::Occupied,
                2..7 => CellClass::Unknown,
                _ => CellClass::Free,
            })
            .collect();
        let map = OccGrid::new(w, h, 0.1, [0.0; 3], cells).unwrap();
        let opts = InflateOptions {
            vehicle_radius_m: 0.3,
            margin_m: 0.15,
            unknown: UnknownPolicy::Occupied,
        };
        // WHEN it is inflated, and a copy capped for flight
        let g = CostGrid::new(&map, &opts, None).unwrap();
        let mut flight = g.clone();
        flight.cap_clearance();
        // THEN the grid holds the map's own classes, its distances two bytes a cell, and every
        // distance is the float of the exact transform's
        assert!(Arc::ptr_eq(&g.classes, &map.cells));
        assert!(g.obstacle_m.map.is_coded());
        let occ: Vec<bool> = map
            .cells
            .iter()
            .map(|&c| c == CellClass::Occupied)
            .collect();
        let d2 = squared_edt(&occ, w, h);
        for (i, &d) in d2.iter().enumerate() {
            let want = (d.sqrt() * 0.1) as f32;
            assert_eq!(g.obstacle_m.get(i).to_bits(), want.to_bits(), "cell {i}");
        }
        // AND each cell says why it is blocked as the rules say, and the copy shares that
        let unk: Vec<bool> = map.cells.iter().map(|&c| c == CellClass::Unknown).collect();
        let d2_unk = squared_edt(&unk, w, h);
        let rc2 = (0.45f64 / 0.1).powi(2) + 1e-9;
        let mut counts = [0; 4];
        assert!(Arc::ptr_eq(&g.unknown_blocked, &flight.unknown_blocked));
        for i in 0..w * h {
            let want = if map.cells[i] == CellClass::Occupied {
                Blocked::Obstacle
            } else if d2[i] <= rc2 {
                Blocked::Inflation
            } else if d2_unk[i] <= rc2 {
                Blocked::Unknown
            } else {
                Blocked::No
            };
            counts[match want {
                Blocked::No => 0,
                Blocked::Obstacle => 1,
                Blocked::Inflation => 2,
                _ => 3,
            }] += 1;
            assert_eq!(g.why(i), want, "cell {i}");
            assert_eq!(flight.why(i), want, "cell {i}");
            assert_eq!(g.clearance[i] != 0, want == Blocked::No, "cell {i}");
        }
        assert!(
            counts.iter().all(|&n| n > 100),
            "every reason occurs: {counts:?}"
        );
    }

    #[test]
    fn unknown_policies() {
        let g = grid_from(&["??...", "??...", "....."], 1.0);
        let occ = CostGrid::new(&g, &no_inflation(), None).unwrap();
        assert_eq!(occ.blocked_reason([0.5, 2.5]), Blocked::Unknown);
        let free = CostGrid::new(
            &g,
            &InflateOptions {
                unknown: UnknownPolicy::Free,
                ..no_inflation()
            },
            None,
        )
        .unwrap();
        assert!(free.is_free([0.5, 2.5]));
        let fs = CostGrid::new(
            &g,
            &InflateOptions {
                unknown: UnknownPolicy::OccupiedFreeStart,
                ..no_inflation()
            },
            Some([0.5, 2.5]),
        )
        .unwrap();
        assert!(fs.is_free([0.5, 2.5]));
        assert_eq!(fs.class_at([0.5, 2.5]), Some(CellClass::Free));
    }

    #[test]
    fn segment_never_misses_a_corner_or_thin_wall() {
        // A single occupied cell: a diagonal through its corner touches it.
        let g = grid_from(&["...", ".#.", "..."], 1.0);
        let c = CostGrid::new(&g, &no_inflation(), None).unwrap();
        assert!(!c.segment_free([0.5, 0.5], [2.5, 2.5]));
        // Passing exactly through the lattice point (1, 1) touches cell (1, 1).
        assert!(!c.segment_free([0.5, 1.5], [1.5, 0.5]));
        assert!(!c.segment_free([0.2, 0.5], [2.8, 2.2]));
        assert!(c.segment_free([0.5, 0.5], [2.5, 0.5]));
        assert!(c.segment_free([0.5, 0.5], [0.5, 2.5]));
        // Endpoints in blocked cells are rejected.
        assert!(!c.segment_free([1.5, 1.5], [1.5, 1.5]));
    }

    #[test]
    fn segment_check_agrees_with_dense_sampling() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (w, h) = (60, 50);
        let occ: Vec<bool> = (0..w * h).map(|_| rng.random_bool(0.04)).collect();
        let g = OccGrid::from_occupied(w, h, 0.1, [0.0; 3], &occ).unwrap();
        let opts = InflateOptions {
            vehicle_radius_m: 0.1,
            ..no_inflation()
        };
        let c = CostGrid::new(&g, &opts, None).unwrap();
        let mut disagreements = 0;
        for _ in 0..3000 {
            let a = [rng.random_range(0.0..6.0), rng.random_range(0.0..5.0)];
            let b = [rng.random_range(0.0..6.0), rng.random_range(0.0..5.0)];
            let exact = c.segment_free(a, b);
            let n = 4000;
            let dense = (0..=n).all(|i| {
                let t = i as f64 / n as f64;
                c.is_free([a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t])
            });
            // Exact never says free when a sample is blocked.
            assert!(!exact || dense, "{a:?} {b:?}");
            if exact != dense {
                disagreements += 1;
            }
        }
        // Dense sampling can only miss tiny corner clips, rarely.
        assert!(disagreements < 30, "{disagreements}");
    }

    #[test]
    fn long_free_segment_uses_few_checks() {
        let g = OccGrid::from_occupied(1000, 1000, 0.1, [0.0; 3], &vec![false; 1_000_000]).unwrap();
        let c = CostGrid::new(&g, &InflateOptions::default(), None).unwrap();
        let mut n = 0;
        assert!(c.segment_free_c([0.5, 0.5], [999.5, 999.5], &mut n));
        assert!(n < 100, "{n}");
    }

    #[test]
    fn clearance_codes_round_down() {
        assert_eq!(CLEARANCE_CELLS[0], 0.0);
        assert!(CLEARANCE_CELLS.windows(2).all(|w| w[0] < w[1]));
        for c in [
            1.0,
            2f64.sqrt(),
            2.0,
            5f64.sqrt(),
            15.99,
            16.0,
            17.5,
            100.3,
            523.9,
            1e9,
        ] {
            let k = clearance_code(c) as usize;
            assert!(k >= 8 && CLEARANCE_CELLS[k] as f64 <= c, "{c} {k}");
            assert!(k == 255 || CLEARANCE_CELLS[k + 1] as f64 > c, "{c} {k}");
        }
        let g = grid_from(&["#....", ".....", "....."], 1.0);
        let c = CostGrid::new(&g, &no_inflation(), None).unwrap();
        assert_eq!(c.clearance_cells(0, 2), 0.0);
        assert_eq!(c.clearance_cells(-1, 0), 0.0);
        // Cell (3, 0) is sqrt(9 + 4) = 3.606 cells from the obstacle: rounded down to 3.5.
        assert_eq!(c.clearance_cells(3, 0), 3.5);
    }

    #[test]
    fn rejects_negative_radius() {
        let g = grid_from(&["."], 1.0);
        let opts = InflateOptions {
            vehicle_radius_m: -1.0,
            ..no_inflation()
        };
        assert!(CostGrid::new(&g, &opts, None).is_err());
    }

    #[test]
    fn added_obstacles_block_their_disc_and_keep_clearances_conservative() {
        // GIVEN an empty 10 x 10 m grid at 0.1 m, inflated by 0.3 m and capped for flight
        let map = OccGrid::new(100, 100, 0.1, [0.0; 3], vec![CellClass::Free; 10_000]).unwrap();
        let opts = InflateOptions {
            vehicle_radius_m: 0.3,
            margin_m: 0.0,
            unknown: UnknownPolicy::Occupied,
        };
        let mut g = CostGrid::new(&map, &opts, None).unwrap();
        g.cap_clearance();
        // WHEN two discs of 0.07 m are added
        g.add_obstacles(&[[5.0, 5.0], [7.33, 2.71]], 0.07);
        // THEN everything within 0.37 m of a centre is blocked, and just beyond is free
        assert!(!g.is_free([5.0, 5.0]) && !g.is_free([5.3, 5.05]));
        assert!(g.is_free([5.5, 5.0]) && g.is_free([7.33, 3.2]));
        assert!(!g.segment_free([4.0, 5.0], [6.0, 5.0]));
        assert!(g.segment_free([4.0, 6.0], [6.0, 6.0]));
        // AND no free cell claims more clearance than its true distance to a blocked cell
        let blocked: Vec<(i64, i64)> = (0..100)
            .flat_map(|r| (0..100).map(move |c| (c, r)))
            .filter(|&(c, r)| g.cell_blocked(c, r))
            .collect();
        assert!(!blocked.is_empty());
        for r in 0..100i64 {
            for c in 0..100i64 {
                if g.cell_blocked(c, r) {
                    continue;
                }
                let truth = blocked
                    .iter()
                    .map(|&(bc, br)| (((bc - c).pow(2) + (br - r).pow(2)) as f64).sqrt())
                    .fold(f64::INFINITY, f64::min);
                assert!(g.clearance_cells(c, r) <= truth + 1e-9, "cell {c},{r}");
            }
        }
    }

    #[test]
    fn nearest_free_leaves_the_inflation_by_the_shortest_way() {
        let mut cells = vec![CellClass::Free; 10_000];
        cells[50 * 100 + 50] = CellClass::Occupied;
        let map = OccGrid::new(100, 100, 0.1, [0.0; 3], cells).unwrap();
        let g = CostGrid::new(&map, &InflateOptions::default(), None).unwrap();
        // 0.2 m east of the occupied cell's centre, inside the 0.3 m inflation
        let p = g.nearest_free([5.25, 5.05], 0.5).unwrap();
        assert!(g.is_free(p));
        assert!(
            (p[1] - 5.05).abs() < 0.11 && p[0] > 5.25 && p[0] < 5.5,
            "{p:?}"
        );
        assert_eq!(g.nearest_free([5.6, 5.6], 0.5), Some([5.6, 5.6]));
        assert_eq!(g.nearest_free([5.05, 5.05], 0.05), None);
    }

    /// The supercover walk with no jumps: every cell the segment touches, one by one (with the
    /// walk's rule for corners).
    fn walked_free(g: &CostGrid, a: Point, b: Point) -> bool {
        let (a, b) = (g.to_cellf(a), g.to_cellf(b));
        let blocked = |c: [f64; 2]| g.cell_blocked(c[0].floor() as i64, c[1].floor() as i64);
        if blocked(a) || blocked(b) {
            return false;
        }
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let (sx, sy) = (dx.signum() as i64, dy.signum() as i64);
        let (mut cx, mut cy) = (a[0].floor() as i64, a[1].floor() as i64);
        let next = |c: i64, s: i64, p: f64, d: f64| match s {
            _ if d == 0.0 => f64::INFINITY,
            1 => ((c + 1) as f64 - p) / d,
            _ => (c as f64 - p) / d,
        };
        let (mut tmx, mut tmy) = (next(cx, sx, a[0], dx), next(cy, sy, a[1], dy));
        let (tdx, tdy) = (1.0 / dx.abs(), 1.0 / dy.abs());
        loop {
            if g.cell_blocked(cx, cy) {
                return false;
            }
            if tmx >= 1.0 && tmy >= 1.0 {
                return true;
            }
            if (tmx - tmy).abs() <= 1e-9 {
                if g.cell_blocked(cx + sx, cy) || g.cell_blocked(cx, cy + sy) {
                    return false;
                }
                (cx, cy, tmx, tmy) = (cx + sx, cy + sy, tmx + tdx, tmy + tdy);
            } else if tmx < tmy {
                (cx, tmx) = (cx + sx, tmx + tdx);
            } else {
                (cy, tmy) = (cy + sy, tmy + tdy);
            }
        }
    }

    #[test]
    fn obstacles_added_in_flight_match_the_grid_recomputed_from_scratch() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        // GIVEN a 12 x 9 m survey at 0.1 m with a wall and scattered posts, inflated at the
        // full clearance and at the vehicle radius, capped for flight
        let (w, h, res) = (120usize, 90usize, 0.1);
        let mut occ = vec![false; w * h];
        for row in 10..70 {
            occ[row * w + 80] = true;
        }
        for _ in 0..12 {
            occ[rng.random_range(0..w * h)] = true;
        }
        let map = OccGrid::from_occupied(w, h, res, [-1.0, 2.0, 0.0], &occ).unwrap();
        let disc_m = 0.1 * std::f64::consts::FRAC_1_SQRT_2;
        for radius in [0.6, 0.3] {
            let opts = InflateOptions {
                vehicle_radius_m: radius,
                margin_m: 0.0,
                unknown: UnknownPolicy::Occupied,
            };
            let survey = CostGrid::new(&map, &opts, None).unwrap();
            let mut g = survey.clone();
            g.cap_clearance();
            let block = (disc_m + radius) / res;
            let mut kept: Vec<[f64; 2]> = Vec::new();
            for batch in 0..6 {
                // WHEN a batch of seen cells is added: a bar (cells 0.1 m apart along a random
                // line, as the obstacle memory confirms them) and a few strays
                let (x0, y0) = (rng.random_range(-1.0..11.0), rng.random_range(2.0..11.0));
                let heading: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                let n = rng.random_range(5..40);
                let mut centres: Vec<[f64; 2]> = (0..n)
                    .map(|k| {
                        let t = f64::from(k) * 0.1;
                        [x0 + t * heading.cos(), y0 + t * heading.sin()]
                    })
                    .collect();
                centres.extend(
                    (0..3).map(|_| [rng.random_range(-1.0..11.0), rng.random_range(2.0..11.0)]),
                );
                g.add_obstacles(&centres, disc_m);
                kept.extend(centres.iter().filter(|&&p| {
                    let c = g.to_cellf(p);
                    !g.near_map_obstacle(c[0].floor() as i64, c[1].floor() as i64, 2)
                }));
                // THEN each cell is blocked, and says why, and keeps its obstacle distance,
                // exactly as if every disc were stamped on the survey afresh
                let mut blocked = vec![false; w * h];
                for row in 0..h {
                    for col in 0..w {
                        let i = row * w + col;
                        let near: Vec<f64> = kept
                            .iter()
                            .map(|&p| {
                                let c = g.to_cellf(p);
                                let (dx, dy) = (col as f64 + 0.5 - c[0], row as f64 + 0.5 - c[1]);
                                (dx * dx + dy * dy).sqrt()
                            })
                            .filter(|&d| d <= block)
                            .collect();
                        let om = near
                            .iter()
                            .map(|&d| (d * res - disc_m).max(0.0) as f32)
                            .fold(survey.obstacle_m.get(i), f32::min);
                        let why = match survey.why(i) {
                            Blocked::No if !near.is_empty() => Blocked::Inflation,
                            why => why,
                        };
                        let at = format!("radius {radius}, batch {batch}, cell {col},{row}");
                        assert_eq!(g.obstacle_m.get(i), om, "{at}");
                        assert_eq!(g.why(i), why, "{at}");
                        assert_eq!(g.clearance[i] == 0, why != Blocked::No, "{at}");
                        blocked[i] = why != Blocked::No;
                    }
                }
                // AND every clearance is at most the true distance to a blocked cell, and at
                // least that distance (up to the cap) less the transform's 8.25 % and an
                // eighth of a cell
                let truth = crate::planning::distance::squared_edt(&blocked, w, h);
                for row in 0..h as i64 {
                    for col in 0..w as i64 {
                        let d = truth[row as usize * w + col as usize].sqrt();
                        let c = g.clearance_cells(col, row);
                        let at = format!("radius {radius}, batch {batch}, cell {col},{row}");
                        assert!(c <= d + 1e-9, "{at}: {c} > {d}");
                        let floor = d.min(FLIGHT_CLEARANCE_CELLS) / 1.0825 - 0.125;
                        assert!(c >= floor - 1e-9, "{at}: {c} < {floor}");
                    }
                }
                // AND segments are free exactly where a walk through every touched cell is
                for _ in 0..400 {
                    let p = |rng: &mut ChaCha8Rng| {
                        [rng.random_range(-1.0..11.0), rng.random_range(2.0..11.0)]
                    };
                    let (a, b) = (p(&mut rng), p(&mut rng));
                    assert_eq!(g.segment_free(a, b), walked_free(&g, a, b), "{a:?} {b:?}");
                }
            }
        }
    }
}
