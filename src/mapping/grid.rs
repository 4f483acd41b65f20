//! Log-odds occupancy grid with Hector's update rules and its bilinear map access.
//!
//! Cell values are `f32` log-odds, 0 for never seen (probability 0.5). A scan update walks each
//! beam with Bresenham's line, lowering the cells it crosses by the free increment and raising
//! the end cell by the occupied increment; a cell is updated at most once per scan, and an
//! occupied hit overrides a free pass of the same scan (Hector's update-index trick).
//!
//! Continuous map coordinates put each cell's value at its centre: world point `p` has map
//! coordinates `(p - origin) / resolution - 0.5`, so bilinear interpolation between the four
//! nearest cell centres gives Hector's smooth map function `M(P)` and its gradient.

use super::map_file::{Cell, MapImage};
use nalgebra::Vector2;

/// Log-odds of a probability.
pub fn log_odds(p: f64) -> f32 {
    (p / (1.0 - p)).ln() as f32
}

/// Probability of a log-odds value.
pub fn probability(l: f32) -> f32 {
    1.0 - 1.0 / (1.0 + l.exp())
}

/// How scans change the grid.
#[derive(Copy, Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct UpdateOptions {
    /// Probability a beam crossing a cell implies (Hector `update_factor_free`), in (0, 0.5).
    pub update_factor_free: f64,
    /// Probability a beam ending in a cell implies (Hector `update_factor_occupied`), in (0.5, 1).
    pub update_factor_occupied: f64,
    /// Lowest log-odds a cell can reach (negative; clamping keeps cells able to change back).
    pub log_odds_min: f32,
    /// Highest log-odds a cell can reach (positive).
    pub log_odds_max: f32,
    /// A beam's free pass stops this far short of its end point, metres, >= 0 (0: Hector, the
    /// pass runs up to the end cell). With range noise a beam that overshoots a wall clears the
    /// wall's own cells, which pushes the mapped wall away from the sensor; repeated map updates
    /// then walk the pose towards the walls it sees.
    pub free_stop_m: f64,
    /// The same margin in proportion to the range, >= 0 (a lidar's range noise grows with the
    /// range: the RPLiDAR A1 is specified at 1-2.5 % of the range).
    pub free_stop_per_m: f64,
}

impl Default for UpdateOptions {
    fn default() -> Self {
        UpdateOptions {
            update_factor_free: 0.4,
            update_factor_occupied: 0.9,
            log_odds_min: -20.0,
            log_odds_max: 20.0,
            free_stop_m: 0.0,
            free_stop_per_m: 0.0,
        }
    }
}

impl UpdateOptions {
    /// Problems with the values, each naming its key under `key` (e.g. `mapping.slam.update`).
    pub fn problems(&self, key: &str) -> Vec<String> {
        let mut p = Vec::new();
        let f = self.update_factor_free;
        if !(f > 0.0 && f < 0.5) {
            p.push(format!(
                "{key}.update_factor_free must be in (0, 0.5), got {f}"
            ));
        }
        let o = self.update_factor_occupied;
        if !(o > 0.5 && o < 1.0) {
            p.push(format!(
                "{key}.update_factor_occupied must be in (0.5, 1), got {o}"
            ));
        }
        let (lo, hi) = (self.log_odds_min, self.log_odds_max);
        if !(lo.is_finite() && lo < 0.0) {
            p.push(format!(
                "{key}.log_odds_min must be a finite number < 0, got {lo}"
            ));
        }
        if !(hi.is_finite() && hi > 0.0) {
            p.push(format!(
                "{key}.log_odds_max must be a finite number > 0, got {hi}"
            ));
        }
        for (name, v) in [
            ("free_stop_m", self.free_stop_m),
            ("free_stop_per_m", self.free_stop_per_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                p.push(format!(
                    "{key}.{name} must be a finite number >= 0, got {v}"
                ));
            }
        }
        p
    }
}

/// A fixed-size log-odds occupancy grid.
#[derive(Clone, Debug)]
pub struct OccupancyGrid {
    width: u32,
    height: u32,
    resolution: f64,
    origin: Vector2<f64>,
    /// Per cell: its log-odds and the update index it was last touched with (Hector's trick),
    /// side by side so a beam's walk touches one cache line per cell.
    cells: Vec<(f32, u32)>,
    update_index: u32,
    free_inc: f32,
    occ_inc: f32,
    opts: UpdateOptions,
}

/// A rectangle of cells: columns `x0..x1`, rows `y0..y1` (half-open).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct CellRect {
    /// First column.
    pub x0: i64,
    /// First row.
    pub y0: i64,
    /// One past the last column.
    pub x1: i64,
    /// One past the last row.
    pub y1: i64,
}

impl CellRect {
    /// Whether cell `(x, y)` is inside.
    pub fn contains(&self, x: i64, y: i64) -> bool {
        x >= self.x0 && y >= self.y0 && x < self.x1 && y < self.y1
    }
}

/// Occupancy probability and its gradient (per metre, world axes) at a point.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct MapSample {
    /// Interpolated occupancy probability, 0..1.
    pub value: f64,
    /// d value / d x and d value / d y, per metre.
    pub gradient: Vector2<f64>,
}

/// Asks Linux to back a large grid with transparent huge pages. A beam that steps in y moves
/// a whole row (16 KiB at 2048 cells) per cell, so on 4 KiB pages the ray tracing that inserts
/// scans misses the TLB at nearly every step. Only advice: the memory means the same either way,
/// and a kernel that declines (or another OS) changes nothing.
fn advise_huge_pages<T>(cells: &mut [T]) {
    const PAGE: usize = 4096;
    let bytes = std::mem::size_of_val(cells);
    if bytes < 8 << 20 {
        return;
    }
    #[cfg(target_os = "linux")]
    {
        let start = cells.as_mut_ptr() as usize;
        let aligned = start.next_multiple_of(PAGE);
        let len = (start + bytes - aligned) / PAGE * PAGE;
        if let Some(p) = std::ptr::NonNull::new(aligned as *mut std::ffi::c_void) {
            // SAFETY: the range is page-aligned and inside `cells`, which is alive; MADV_HUGEPAGE
            // changes how the kernel backs the pages, never their contents.
            let _ = unsafe {
                nix::sys::mman::madvise(p, len, nix::sys::mman::MmapAdvise::MADV_HUGEPAGE)
            };
        }
    }
}

/// One step of Zingl's Bresenham line (`dx >= 0`, `dy <= 0` its lengths): whether x and y
/// move, with the error term updated.
#[inline]
fn bresenham_step(err: &mut i64, dx: i64, dy: i64) -> (bool, bool) {
    let e2 = 2 * *err;
    let (mx, my) = (e2 >= dy, e2 <= dx);
    if mx {
        *err += dy;
    }
    if my {
        *err += dx;
    }
    (mx, my)
}

/// Where a line that starts outside `rect` (`x0, y0, x1, y1`, half-open) may first be inside
/// it: the (x, y) steps already taken there, or `None` if it never enters before its end cell.
/// `d` is the line's length along each axis (both >= 0), `s` its step signs.
///
/// This is [`OccupancyGrid::trace_free`]'s line (Zingl's Bresenham): the major axis steps every
/// cell and after `n` major steps the minor coordinate has moved
/// `floor((2 n d_minor + d_major) / (2 d_major))` (checked against the plain walk in a test),
/// so the cells before the rectangle need not be walked one by one.
fn skip_to_rect(
    p: (i64, i64),
    d: (i64, i64),
    s: (i64, i64),
    (x0, y0, x1, y1): (i64, i64, i64, i64),
) -> Option<(i64, i64)> {
    // Steps along one axis until that coordinate is in [lo, hi); None if it never is.
    let need = |p: i64, d: i64, s: i64, lo: i64, hi: i64| -> Option<i64> {
        if (lo..hi).contains(&p) {
            Some(0)
        } else if d > 0 && s > 0 && p < lo {
            Some(lo - p)
        } else if d > 0 && s < 0 && p >= hi {
            Some(p - (hi - 1))
        } else {
            None
        }
    };
    let (qx, qy) = (need(p.0, d.0, s.0, x0, x1)?, need(p.1, d.1, s.1, y0, y1)?);
    // (major length, minor length, major steps needed, minor steps needed)
    let (dm, dn, qm, qn) = if d.0 >= d.1 {
        (d.0, d.1, qx, qy)
    } else {
        (d.1, d.0, qy, qx)
    };
    // The first major step whose minor coordinate has moved qn: the formula above, inverted.
    let km = if qn > 0 {
        (2 * qn * dm - dm + 2 * dn - 1) / (2 * dn)
    } else {
        0
    };
    let k = qm.max(km);
    if k >= dm {
        return None;
    }
    let minor = (2 * k * dn + dm) / (2 * dm);
    Some(if d.0 >= d.1 { (k, minor) } else { (minor, k) })
}

/// A grid of log-odds cells as the scan matcher reads it: the live grid scans update and the
/// static grid a saved map becomes share the interpolation below.
pub trait LogOddsGrid {
    /// Cell edge length, metres.
    fn resolution(&self) -> f64;

    /// World position of the lower-left corner of cell (0, 0).
    fn origin(&self) -> Vector2<f64>;

    /// Log-odds of cell `(ix, iy)`; `None` outside the grid.
    fn log_odds_at(&self, ix: i64, iy: i64) -> Option<f32>;

    /// The cell containing world point `p` (may be outside the grid).
    fn world_to_cell(&self, p: Vector2<f64>) -> (i64, i64) {
        let m = (p - self.origin()) / self.resolution();
        (m.x.floor() as i64, m.y.floor() as i64)
    }

    /// Bilinearly interpolated occupancy probability and gradient at world point `p`
    /// (Kohlbrecher et al. 2011, Eq. 4-6) of the map with every cell's log-odds multiplied by
    /// `gain` (1: the map itself). A gain below 1 keeps a cell hit ten times above one hit
    /// twice, where the probability itself is 1 for both. Outside the grid a cell is unknown
    /// (0.5).
    #[inline]
    fn sample_scaled(&self, p: Vector2<f64>, gain: f32) -> MapSample {
        let prob = |ix: i64, iy: i64| {
            self.log_odds_at(ix, iy)
                .map_or(0.5, |l| probability(gain * l) as f64)
        };
        let resolution = self.resolution();
        let m = (p - self.origin()) / resolution - Vector2::new(0.5, 0.5);
        let x0 = m.x.floor();
        let y0 = m.y.floor();
        let fx = m.x - x0;
        let fy = m.y - y0;
        let (ix, iy) = (x0 as i64, y0 as i64);
        let m00 = prob(ix, iy);
        let m10 = prob(ix + 1, iy);
        let m01 = prob(ix, iy + 1);
        let m11 = prob(ix + 1, iy + 1);
        let value = (1.0 - fy) * ((1.0 - fx) * m00 + fx * m10) + fy * ((1.0 - fx) * m01 + fx * m11);
        let dx = (1.0 - fy) * (m10 - m00) + fy * (m11 - m01);
        let dy = (1.0 - fx) * (m01 - m00) + fx * (m11 - m10);
        MapSample {
            value,
            gradient: Vector2::new(dx, dy) / resolution,
        }
    }
}

impl LogOddsGrid for OccupancyGrid {
    fn resolution(&self) -> f64 {
        self.resolution
    }

    fn origin(&self) -> Vector2<f64> {
        self.origin
    }

    #[inline]
    fn log_odds_at(&self, ix: i64, iy: i64) -> Option<f32> {
        self.index(ix, iy).map(|i| self.cells[i].0)
    }
}

impl OccupancyGrid {
    /// A grid of `width` x `height` cells of `resolution` m; `origin` is the world position of
    /// the lower-left corner of cell (0, 0).
    pub fn new(
        width: u32,
        height: u32,
        resolution: f64,
        origin: Vector2<f64>,
        opts: UpdateOptions,
    ) -> Self {
        let n = width as usize * height as usize;
        let mut cells = vec![(0.0, 0); n];
        advise_huge_pages(&mut cells);
        OccupancyGrid {
            width,
            height,
            resolution,
            origin,
            cells,
            update_index: 0,
            free_inc: log_odds(opts.update_factor_free),
            occ_inc: log_odds(opts.update_factor_occupied),
            opts,
        }
    }

    /// Cells per row.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Rows.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Metres per cell.
    pub fn resolution(&self) -> f64 {
        self.resolution
    }

    /// World position of the lower-left corner of cell (0, 0).
    pub fn origin(&self) -> Vector2<f64> {
        self.origin
    }

    /// Log-odds of cell `(ix, iy)`; `None` outside the grid.
    pub fn log_odds_at(&self, ix: i64, iy: i64) -> Option<f32> {
        self.index(ix, iy).map(|i| self.cells[i].0)
    }

    /// Sets the log-odds of cell `(ix, iy)` directly (static maps loaded from a file, which are
    /// never updated by scans); returns false, and does nothing, outside the grid.
    pub fn set_log_odds(&mut self, ix: i64, iy: i64, l: f32) -> bool {
        match self.index(ix, iy) {
            Some(i) => {
                self.cells[i].0 = l;
                true
            }
            None => false,
        }
    }

    fn index(&self, ix: i64, iy: i64) -> Option<usize> {
        if ix < 0 || iy < 0 || ix >= self.width as i64 || iy >= self.height as i64 {
            None
        } else {
            Some(iy as usize * self.width as usize + ix as usize)
        }
    }

    /// Bilinearly interpolated occupancy probability and gradient at world point `p`
    /// (Kohlbrecher et al. 2011, Eq. 4-6).
    pub fn sample(&self, p: Vector2<f64>) -> MapSample {
        self.sample_scaled(p, 1.0)
    }

    /// Integrates one scan: `origin` is the sensor position and `endpoints` the beam end points,
    /// both in world metres. Beams whose ends leave the grid are clipped (free cells only).
    pub fn insert_scan(&mut self, origin: Vector2<f64>, endpoints: &[Vector2<f64>]) {
        let all = CellRect {
            x0: 0,
            y0: 0,
            x1: self.width as i64,
            y1: self.height as i64,
        };
        self.insert_scan_within(origin, endpoints, all);
    }

    /// The cells of the grid that cover the world box `lo..=hi` (clamped to the grid).
    pub fn cells_covering(&self, lo: Vector2<f64>, hi: Vector2<f64>) -> CellRect {
        let (ax, ay) = self.world_to_cell(lo);
        let (bx, by) = self.world_to_cell(hi);
        CellRect {
            x0: ax.clamp(0, self.width as i64),
            y0: ay.clamp(0, self.height as i64),
            x1: (bx + 1).clamp(0, self.width as i64),
            y1: (by + 1).clamp(0, self.height as i64),
        }
    }

    /// Resets the cells of `rect` to never seen (log-odds 0).
    ///
    /// The per-cell update marks are left as they are: a mark only stops one scan from updating
    /// a cell twice, and every earlier mark is below the next scan's, so a cleared cell takes
    /// the next update as a fresh one.
    pub fn clear(&mut self, rect: CellRect) {
        let w = self.width as usize;
        for y in rect.y0.max(0)..rect.y1.min(self.height as i64) {
            let row = y as usize * w;
            let (a, b) = (rect.x0.max(0) as usize, rect.x1.min(self.width as i64));
            if (a as i64) < b {
                self.cells[row + a..row + b as usize]
                    .iter_mut()
                    .for_each(|c| c.0 = 0.0);
            }
        }
    }

    /// [`OccupancyGrid::insert_scan`] that changes only the cells inside `rect`: the cells it
    /// changes get exactly the values the whole-grid update gives them (re-rendering part of a
    /// map after some keyframes moved).
    pub fn insert_scan_within(
        &mut self,
        origin: Vector2<f64>,
        endpoints: &[Vector2<f64>],
        rect: CellRect,
    ) {
        // Fresh marks for this scan: free = base + 1, occupied = base + 2.
        if self.update_index > u32::MAX - 4 {
            self.cells.iter_mut().for_each(|c| c.1 = 0);
            self.update_index = 0;
        }
        let mark_free = self.update_index + 1;
        let mark_occ = self.update_index + 2;
        self.update_index += 3;
        let start = self.world_to_cell(origin);
        let (stop_m, stop_per_m) = (self.opts.free_stop_m, self.opts.free_stop_per_m);
        for &e in endpoints {
            let end = self.world_to_cell(e);
            if stop_m > 0.0 || stop_per_m > 0.0 {
                let d = e - origin;
                let r = d.norm();
                let keep = r - (stop_m + stop_per_m * r);
                if keep > 0.0 {
                    let free_end = self.world_to_cell(origin + d * (keep / r));
                    self.trace_free(start, free_end, mark_free, rect);
                }
            } else {
                self.trace_free(start, end, mark_free, rect);
            }
            if rect.contains(end.0, end.1)
                && let Some(i) = self.index(end.0, end.1)
            {
                let (l, mk) = self.cells[i];
                if mk < mark_occ {
                    // Undo this scan's free pass, if any: the hit wins.
                    let l = if mk == mark_free {
                        l - self.free_inc
                    } else {
                        l
                    };
                    self.cells[i] = ((l + self.occ_inc).min(self.opts.log_odds_max), mark_occ);
                }
            }
        }
    }

    /// Marks the cells from `a` up to (not including) `b` free, inside `rect` (which lies in
    /// the grid).
    fn trace_free(&mut self, a: (i64, i64), b: (i64, i64), mark_free: u32, rect: CellRect) {
        let (mut x, mut y) = a;
        let dx = (b.0 - a.0).abs();
        let dy = -(b.1 - a.1).abs();
        let sx = if a.0 < b.0 { 1 } else { -1 };
        let sy = if a.1 < b.1 { 1 } else { -1 };
        let mut err = dx + dy;
        let (x0, y0) = (rect.x0.max(0), rect.y0.max(0));
        let (x1, y1) = (
            rect.x1.min(self.width as i64),
            rect.y1.min(self.height as i64),
        );
        // The line stays in the box of its end cells: skip it when that misses the rectangle.
        if a.0.max(b.0) < x0 || a.0.min(b.0) >= x1 || a.1.max(b.1) < y0 || a.1.min(b.1) >= y1 {
            return;
        }
        if a.0.min(b.0) >= x0 && a.0.max(b.0) < x1 && a.1.min(b.1) >= y0 && a.1.max(b.1) < y1 {
            // The whole line is inside: the same steps on the flat index, with no bounds test
            // per cell (most updates; this loop is most of the mapper's time).
            let w = self.width as i64;
            let (mut i, end) = (y * w + x, b.1 * w + b.0);
            let (si, sj) = (sx, sy * w);
            while i != end {
                self.mark_free(i as usize, mark_free);
                let (mx, my) = bresenham_step(&mut err, dx, dy);
                i += if mx { si } else { 0 } + if my { sj } else { 0 };
            }
            return;
        }
        if !(x >= x0 && y >= y0 && x < x1 && y < y1) {
            match skip_to_rect((x, y), (dx, -dy), (sx, sy), (x0, y0, x1, y1)) {
                Some((nx, ny)) => {
                    (x, y) = (x + sx * nx, y + sy * ny);
                    // Along this line the error term is a function of the steps taken.
                    err = dx + dy + nx * dy + ny * dx;
                }
                None => return,
            }
        }
        while (x, y) != b {
            if x >= x0 && y >= y0 && x < x1 && y < y1 {
                self.mark_free(y as usize * self.width as usize + x as usize, mark_free);
            } else if (sx > 0 && x >= x1)
                || (sx < 0 && x < x0)
                || (sy > 0 && y >= y1)
                || (sy < 0 && y < y0)
            {
                // Past the rectangle on a side the line moves away from (or along, when that
                // coordinate stays put): it cannot come back. A re-render's rectangle is often a
                // small part of a long beam.
                return;
            }
            let (mx, my) = bresenham_step(&mut err, dx, dy);
            x += if mx { sx } else { 0 };
            y += if my { sy } else { 0 };
        }
    }

    /// Cell `i` takes this scan's free update, unless this scan already updated it (marks of
    /// earlier scans are all below this scan's free mark).
    #[inline]
    fn mark_free(&mut self, i: usize, mark_free: u32) {
        let c = &mut self.cells[i];
        if c.1 < mark_free {
            *c = ((c.0 + self.free_inc).max(self.opts.log_odds_min), mark_free);
        }
    }

    /// The grid as a three-state map: probability above 0.65 occupied, below 0.196 free (the
    /// `map_server` thresholds), otherwise unknown.
    pub fn to_map_image(&self) -> MapImage {
        let occ = log_odds(0.65);
        let free = log_odds(0.196);
        MapImage {
            width: self.width,
            height: self.height,
            resolution: self.resolution,
            origin: [self.origin.x, self.origin.y, 0.0],
            cells: self
                .cells
                .iter()
                .map(|&(l, _)| {
                    if l > occ {
                        Cell::Occupied
                    } else if l < free {
                        Cell::Free
                    } else {
                        Cell::Unknown
                    }
                })
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The plain walk: every cell of the line from `a` up to `b`, for comparison.
    fn plain_walk(a: (i64, i64), b: (i64, i64)) -> Vec<(i64, i64)> {
        let (dx, dy) = ((b.0 - a.0).abs(), -(b.1 - a.1).abs());
        let (sx, sy) = (
            if a.0 < b.0 { 1 } else { -1 },
            if a.1 < b.1 { 1 } else { -1 },
        );
        let (mut p, mut err, mut out) = (a, dx + dy, Vec::new());
        while p != b {
            out.push(p);
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                p.0 += sx;
            }
            if e2 <= dx {
                err += dx;
                p.1 += sy;
            }
        }
        out
    }

    proptest! {
        /// The fast paths (whole line inside, skip to the rectangle, stop past it) free exactly
        /// the cells of the plain walk that lie in the rectangle.
        #[test]
        fn trace_free_marks_the_plain_walk_inside_the_rectangle(
            a in (-10i64..50, -10i64..50),
            b in (-10i64..50, -10i64..50),
            r in (-5i64..45, -5i64..45, 0i64..40, 0i64..40),
        ) {
            let mut g = OccupancyGrid::new(40, 40, 0.1, Vector2::zeros(), UpdateOptions::default());
            let rect = CellRect { x0: r.0, y0: r.1, x1: r.0 + r.2, y1: r.1 + r.3 };
            g.trace_free(a, b, 1, rect);
            let want: std::collections::HashSet<(i64, i64)> = plain_walk(a, b)
                .into_iter()
                .filter(|&(x, y)| rect.contains(x, y) && g.index(x, y).is_some())
                .collect();
            for y in 0..40 {
                for x in 0..40 {
                    let marked = g.cells[g.index(x, y).unwrap()].1 == 1;
                    prop_assert_eq!(marked, want.contains(&(x, y)), "cell ({}, {})", x, y);
                }
            }
        }
    }

    fn grid() -> OccupancyGrid {
        OccupancyGrid::new(
            100,
            100,
            0.1,
            Vector2::new(-5.0, -5.0),
            UpdateOptions::default(),
        )
    }

    #[test]
    fn log_odds_increments_match_hector_factors() {
        assert!((log_odds(0.4) - (0.4f32 / 0.6).ln()).abs() < 1e-6);
        assert!((log_odds(0.9) - 9f32.ln()).abs() < 1e-6);
        assert!((probability(log_odds(0.9)) - 0.9).abs() < 1e-6);
        assert_eq!(probability(0.0), 0.5);
    }

    #[test]
    fn free_stop_keeps_an_overshooting_beam_off_the_wall() {
        // GIVEN a wall cell hit once from 1 m, then a beam whose range overshoots it by 7 cm
        let wall = Vector2::new(1.05, 0.05);
        let long = Vector2::new(1.12, 0.05);
        let origin = Vector2::new(0.05, 0.05);
        let (wx, wy) = grid().world_to_cell(wall);
        let mut hector = grid();
        let mut stop = OccupancyGrid::new(
            100,
            100,
            0.1,
            Vector2::new(-5.0, -5.0),
            UpdateOptions {
                free_stop_m: 0.05,
                free_stop_per_m: 0.05,
                ..UpdateOptions::default()
            },
        );
        for g in [&mut hector, &mut stop] {
            g.insert_scan(origin, &[wall]);
            g.insert_scan(origin, &[long]);
        }
        // THEN Hector's pass clears the wall cell by a free step, the stopped pass leaves it
        let hit = log_odds(0.9);
        let free = log_odds(0.4);
        assert!((hector.log_odds_at(wx, wy).unwrap() - (hit + free)).abs() < 1e-6);
        assert!((stop.log_odds_at(wx, wy).unwrap() - hit).abs() < 1e-6);
        // AND the passes still clear the cells short of the wall: both beams the far ones, only
        // the longer beam the cell just in front (the margin is 5 cm + 5 % of the range)
        assert!((stop.log_odds_at(53, 50).unwrap() - 2.0 * free).abs() < 1e-6);
        assert!((stop.log_odds_at(59, 50).unwrap() - free).abs() < 1e-6);
    }

    #[test]
    fn beam_clears_and_hits() {
        let mut g = grid();
        g.insert_scan(Vector2::new(0.05, 0.05), &[Vector2::new(1.05, 0.05)]);
        let (ex, ey) = g.world_to_cell(Vector2::new(1.05, 0.05));
        assert_eq!((ex, ey), (60, 50));
        assert!((g.log_odds_at(60, 50).unwrap() - log_odds(0.9)).abs() < 1e-6);
        for x in 50..60 {
            assert!(
                (g.log_odds_at(x, 50).unwrap() - log_odds(0.4)).abs() < 1e-6,
                "{x}"
            );
        }
        assert_eq!(g.log_odds_at(61, 50), Some(0.0));
        assert_eq!(g.log_odds_at(55, 51), Some(0.0));
    }

    #[test]
    fn once_per_scan_and_hit_wins() {
        let mut g = grid();
        // Two beams: one passes through (55, 50), another ends there.
        g.insert_scan(
            Vector2::new(0.05, 0.05),
            &[
                Vector2::new(1.05, 0.05),
                Vector2::new(0.55, 0.05),
                Vector2::new(1.05, 0.05),
            ],
        );
        assert!((g.log_odds_at(55, 50).unwrap() - log_odds(0.9)).abs() < 1e-6);
        assert!((g.log_odds_at(60, 50).unwrap() - log_odds(0.9)).abs() < 1e-6);
        assert!((g.log_odds_at(52, 50).unwrap() - log_odds(0.4)).abs() < 1e-6);
        // A later scan that passes through the wall lowers it again.
        g.insert_scan(Vector2::new(0.05, 0.05), &[Vector2::new(2.05, 0.05)]);
        let l = g.log_odds_at(55, 50).unwrap();
        assert!((l - log_odds(0.9) - log_odds(0.4)).abs() < 1e-6);
    }

    #[test]
    fn clamping() {
        let mut g = grid();
        for _ in 0..100 {
            g.insert_scan(Vector2::new(0.05, 0.05), &[Vector2::new(1.05, 0.05)]);
        }
        assert_eq!(g.log_odds_at(60, 50), Some(20.0));
        assert_eq!(g.log_odds_at(55, 50), Some(-20.0));
    }

    #[test]
    fn bilinear_value_and_gradient() {
        let mut g = grid();
        // A wall column at ix = 60 hit many times: probability ~1 there, 0.5 elsewhere.
        for _ in 0..20 {
            let ends: Vec<_> = (40..60)
                .map(|iy| Vector2::new(1.05, iy as f64 * 0.1 - 5.0 + 0.05))
                .collect();
            g.insert_scan(Vector2::new(1.05 + 2.0, 0.05), &ends);
        }
        let centre = g.sample(Vector2::new(1.05, 0.05));
        assert!(centre.value > 0.99, "{centre:?}");
        // Halfway between the wall centre and its free neighbour to the left.
        let half = g.sample(Vector2::new(1.0, 0.05));
        let left = probability(g.log_odds_at(59, 50).unwrap()) as f64;
        let wall = probability(g.log_odds_at(60, 50).unwrap()) as f64;
        assert!((half.value - 0.5 * (left + wall)).abs() < 1e-9);
        assert!((half.gradient.x - (wall - left) / 0.1).abs() < 1e-9);
        assert!(half.gradient.y.abs() < 1e-9);
        // Finite differences agree with the analytic gradient inside a cell.
        let p = Vector2::new(0.97, 0.02);
        let s = g.sample(p);
        let h = 1e-6;
        let gx = (g.sample(p + Vector2::new(h, 0.0)).value
            - g.sample(p - Vector2::new(h, 0.0)).value)
            / (2.0 * h);
        let gy = (g.sample(p + Vector2::new(0.0, h)).value
            - g.sample(p - Vector2::new(0.0, h)).value)
            / (2.0 * h);
        assert!((gx - s.gradient.x).abs() < 1e-5 && (gy - s.gradient.y).abs() < 1e-5);
        // Outside the grid: unknown, flat.
        let out = g.sample(Vector2::new(50.0, 50.0));
        assert_eq!(out.value, 0.5);
        assert_eq!(out.gradient, Vector2::zeros());
    }

    #[test]
    fn set_log_odds_in_and_out() {
        let mut g = grid();
        assert!(g.set_log_odds(3, 4, 2.5));
        assert_eq!(g.log_odds_at(3, 4), Some(2.5));
        assert!(!g.set_log_odds(-1, 0, 1.0));
        assert!(!g.set_log_odds(0, g.height() as i64, 1.0));
    }

    #[test]
    fn converts_to_map_image() {
        let mut g = grid();
        // Four free passes: log-odds -1.62, p = 0.165 < 0.196 (three leave p = 0.23: unknown).
        for _ in 0..4 {
            g.insert_scan(Vector2::new(0.05, 0.05), &[Vector2::new(1.05, 0.05)]);
        }
        let m = g.to_map_image();
        assert_eq!((m.width, m.height, m.resolution), (100, 100, 0.1));
        assert_eq!(m.origin, [-5.0, -5.0, 0.0]);
        assert_eq!(m.get(60, 50), Some(Cell::Occupied));
        assert_eq!(m.get(55, 50), Some(Cell::Free));
        assert_eq!(m.get(55, 51), Some(Cell::Unknown));
        // The same cell through world coordinates.
        assert_eq!(m.world_to_cell(1.05, 0.05), Some((60, 50)));
    }
}
