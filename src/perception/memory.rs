//! Obstacle memory: what the lidar has seen during the flight, in PX4's local frame.
//!
//! The survey map knows the site as it was; the bars and vehicles that arrived since are only in
//! the scans. The re-planner's sectors forget a bar as soon as it leaves them, so a policy can
//! fly into the same trap twice; the mission re-plans its route on the survey map plus this
//! memory instead ([`crate::replan`]).
//!
//! A sparse grid of hit counts: a cell is *confirmed* once returns fell in it in
//! `confirm_scans` different revolutions, so a one-scan spurious return (the A1's speckle
//! outdoors) never blocks a route. Only returns within `range_m` are recorded: far returns are
//! sparse on thin bars and their bearing error grows with range. Cells are never cleared: the
//! obstacles the product must avoid do not move while it flies past them, and a false
//! obstacle only costs a detour.

use super::LevelSample;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// Obstacle-memory settings (`[mission.replan]` in the daemon's TOML).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MemoryOptions {
    /// Cell side, metres, `(0, 1]`. Default 0.1 (the survey map's resolution).
    pub cell_m: f64,
    /// Returns farther than this are not recorded, metres, `> 0`. Default 6.0.
    pub range_m: f64,
    /// A cell counts as an obstacle once hit in this many revolutions, `>= 1`. Default 2.
    pub confirm_scans: u16,
    /// At most this many cells are kept; past it, unconfirmed cells are forgotten, `>= 1000`.
    /// Default 500 000 (about 12 MB: a farm of 100 x 50 m at 0.1 m is 500 000 cells).
    pub max_cells: usize,
}

impl Default for MemoryOptions {
    fn default() -> Self {
        MemoryOptions {
            cell_m: 0.1,
            range_m: 6.0,
            confirm_scans: 2,
            max_cells: 500_000,
        }
    }
}

impl MemoryOptions {
    /// Problems with the values, each naming its key under `prefix`.
    pub fn problems(&self, prefix: &str) -> Vec<String> {
        let mut p = Vec::new();
        if !(self.cell_m > 0.0 && self.cell_m <= 1.0) {
            p.push(format!(
                "{prefix}.cell_m must be in (0, 1] m, got {}",
                self.cell_m
            ));
        }
        if !(self.range_m.is_finite() && self.range_m > 0.0) {
            p.push(format!(
                "{prefix}.range_m must be > 0 m, got {}",
                self.range_m
            ));
        }
        if self.confirm_scans == 0 {
            p.push(format!("{prefix}.confirm_scans must be >= 1"));
        }
        if self.max_cells < 1000 {
            p.push(format!(
                "{prefix}.max_cells must be >= 1000, got {}",
                self.max_cells
            ));
        }
        p
    }
}

#[derive(Copy, Clone, Debug)]
struct Cell {
    /// Revolutions that hit this cell (saturating).
    scans: u16,
    /// The last revolution that counted, so one scan's many returns count once.
    last_scan: u32,
}

/// The flight's obstacle memory. Build it with valid [`MemoryOptions`] (see
/// [`MemoryOptions::problems`]).
#[derive(Clone, Debug)]
pub struct ObstacleMemory {
    opts: MemoryOptions,
    cells: HashMap<(i32, i32), Cell>,
    scan: u32,
    confirmed: Vec<[f64; 2]>,
}

impl ObstacleMemory {
    /// An empty memory.
    pub fn new(opts: MemoryOptions) -> ObstacleMemory {
        ObstacleMemory {
            opts,
            cells: HashMap::new(),
            scan: 0,
            confirmed: Vec::new(),
        }
    }

    /// Records one revolution's levelled returns (heading-frame bearings) seen from `position`
    /// (local frame, metres) at heading `yaw`; returns closer than `min_range_m` are the
    /// airframe. Returns how many cells this scan confirmed; they are the tail of
    /// [`ObstacleMemory::confirmed`].
    pub fn add_scan(
        &mut self,
        position: [f64; 2],
        yaw: f64,
        returns: &[LevelSample],
        min_range_m: f64,
    ) -> usize {
        self.scan = self.scan.wrapping_add(1);
        let before = self.confirmed.len();
        let inv = 1.0 / self.opts.cell_m;
        for s in returns {
            let r = f64::from(s.range_m);
            if !(r >= min_range_m && r <= self.opts.range_m) {
                continue;
            }
            let a = yaw + f64::from(s.bearing_rad);
            let (x, y) = (position[0] + r * a.cos(), position[1] + r * a.sin());
            let key = ((x * inv).floor() as i32, (y * inv).floor() as i32);
            let cell = self.cells.entry(key).or_insert(Cell {
                scans: 0,
                last_scan: 0,
            });
            if cell.last_scan == self.scan {
                continue;
            }
            cell.last_scan = self.scan;
            cell.scans = cell.scans.saturating_add(1);
            if cell.scans == self.opts.confirm_scans {
                self.confirmed.push([
                    (f64::from(key.0) + 0.5) * self.opts.cell_m,
                    (f64::from(key.1) + 0.5) * self.opts.cell_m,
                ]);
            }
        }
        if self.cells.len() > self.opts.max_cells {
            let need = self.opts.confirm_scans;
            self.cells.retain(|_, c| c.scans >= need);
        }
        self.confirmed.len() - before
    }

    /// Centres of the confirmed cells (local frame, metres), in the order they were confirmed.
    pub fn confirmed(&self) -> &[[f64; 2]] {
        &self.confirmed
    }

    /// The cell side, metres.
    pub fn cell_m(&self) -> f64 {
        self.opts.cell_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ret(bearing_deg: f32, range: f32) -> LevelSample {
        LevelSample {
            bearing_rad: bearing_deg.to_radians(),
            range_m: range,
        }
    }

    #[test]
    fn a_cell_is_confirmed_by_two_scans_not_by_one_scan_twice() {
        let mut m = ObstacleMemory::new(MemoryOptions::default());
        // GIVEN a vehicle at (10, 5) facing north, a return 2 m dead ahead, twice in one scan
        let scan = [ret(0.0, 2.0), ret(0.0, 2.0), ret(90.0, 9.0), ret(0.0, 0.05)];
        // WHEN the scan is recorded once
        assert_eq!(
            m.add_scan([10.0, 5.0], std::f64::consts::FRAC_PI_2, &scan, 0.15),
            0
        );
        // THEN nothing is confirmed yet; the second revolution confirms the cell at (10, 7)
        assert_eq!(
            m.add_scan([10.0, 5.0], std::f64::consts::FRAC_PI_2, &scan, 0.15),
            1
        );
        let c = m.confirmed()[0];
        assert!(
            (c[0] - 10.05).abs() < 1e-9 && (c[1] - 7.05).abs() < 1e-9,
            "{c:?}"
        );
        // AND the far return (9 m > range_m) and the airframe's own return never count
        m.add_scan([10.0, 5.0], std::f64::consts::FRAC_PI_2, &scan, 0.15);
        assert_eq!(m.confirmed().len(), 1);
    }

    #[test]
    fn bad_options_name_their_key() {
        let o = MemoryOptions {
            cell_m: 0.0,
            confirm_scans: 0,
            ..MemoryOptions::default()
        };
        let p = o.problems("mission.replan.memory");
        assert_eq!(p.len(), 2, "{p:?}");
        assert!(p[0].contains("mission.replan.memory.cell_m"), "{p:?}");
    }
}
