//! A saved map as the scan matcher reads it: one byte per cell (its three-state class) and the
//! log-odds each class stands for. The localizer matches against these levels for a whole
//! flight and never updates them, so they need neither the live grid's four-byte log-odds nor
//! its update index: an eighth of [`OccupancyGrid`](super::grid::OccupancyGrid)'s memory, the
//! same samples.

use super::grid::LogOddsGrid;
use super::map_file::Cell;
use nalgebra::Vector2;

/// A fixed three-state grid with a log-odds value per state.
#[derive(Clone, Debug)]
pub struct StaticGrid {
    width: u32,
    height: u32,
    resolution: f64,
    origin: Vector2<f64>,
    cells: Vec<Cell>,
    /// Log-odds of a free, an occupied and an unknown cell.
    log_odds: [f32; 3],
}

/// Index of a class in [`StaticGrid`]'s table.
fn slot(c: Cell) -> usize {
    match c {
        Cell::Free => 0,
        Cell::Occupied => 1,
        Cell::Unknown => 2,
    }
}

impl StaticGrid {
    /// A `width` x `height` grid of `resolution` m cells, the lower-left corner of cell (0, 0)
    /// at `origin`, row-major `cells` (row 0 at the bottom); a free cell reads as `free` log-odds,
    /// an occupied one as `occupied`, an unknown one as 0. `None` unless `cells` has
    /// `width * height` entries.
    pub fn new(
        width: u32,
        height: u32,
        resolution: f64,
        origin: Vector2<f64>,
        cells: Vec<Cell>,
        free: f32,
        occupied: f32,
    ) -> Option<Self> {
        (cells.len() == width as usize * height as usize).then_some(StaticGrid {
            width,
            height,
            resolution,
            origin,
            cells,
            log_odds: [free, occupied, 0.0],
        })
    }

    /// Cells per row.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Rows.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The class of cell `(ix, iy)`; `None` outside the grid.
    pub fn cell(&self, ix: i64, iy: i64) -> Option<Cell> {
        self.index(ix, iy).map(|i| self.cells[i])
    }

    fn index(&self, ix: i64, iy: i64) -> Option<usize> {
        if ix < 0 || iy < 0 || ix >= self.width as i64 || iy >= self.height as i64 {
            None
        } else {
            Some(iy as usize * self.width as usize + ix as usize)
        }
    }
}

impl LogOddsGrid for StaticGrid {
    fn resolution(&self) -> f64 {
        self.resolution
    }

    fn origin(&self) -> Vector2<f64> {
        self.origin
    }

    #[inline]
    fn log_odds_at(&self, ix: i64, iy: i64) -> Option<f32> {
        self.index(ix, iy)
            .map(|i| self.log_odds[slot(self.cells[i])])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::grid::{OccupancyGrid, UpdateOptions};

    #[test]
    fn samples_as_the_live_grid_with_the_same_log_odds() {
        let (w, h) = (23u32, 17u32);
        let origin = Vector2::new(-1.3, 0.7);
        let cells: Vec<Cell> = (0..w * h)
            .map(|i| match (i * 7 + i / 5) % 3 {
                0 => Cell::Free,
                1 => Cell::Occupied,
                _ => Cell::Unknown,
            })
            .collect();
        let (free, occ) = (-0.4f32, 2.1f32);
        let s = StaticGrid::new(w, h, 0.1, origin, cells.clone(), free, occ).unwrap();
        let mut live = OccupancyGrid::new(w, h, 0.1, origin, UpdateOptions::default());
        for iy in 0..h {
            for ix in 0..w {
                let l = match cells[(iy * w + ix) as usize] {
                    Cell::Free => free,
                    Cell::Occupied => occ,
                    Cell::Unknown => 0.0,
                };
                live.set_log_odds(ix as i64, iy as i64, l);
            }
        }
        for k in 0..500 {
            let p = origin + Vector2::new((k % 31) as f64 * 0.083 - 0.2, (k / 31) as f64 * 0.13);
            for gain in [1.0f32, 0.25] {
                let (a, b) = (s.sample_scaled(p, gain), live.sample_scaled(p, gain));
                assert_eq!(a, b, "at {p:?}, gain {gain}");
            }
            let (ix, iy) = s.world_to_cell(p);
            assert_eq!((ix, iy), live.world_to_cell(p));
            assert_eq!(s.log_odds_at(ix, iy), live.log_odds_at(ix, iy));
        }
        assert_eq!(s.cell(0, 0), Some(cells[0]));
        assert_eq!(s.cell(-1, 0), None);
        assert_eq!(s.cell(0, h as i64), None);
    }

    #[test]
    fn needs_a_cell_per_place() {
        assert!(
            StaticGrid::new(3, 2, 0.1, Vector2::zeros(), vec![Cell::Free; 5], 0.0, 1.0).is_none()
        );
    }
}
