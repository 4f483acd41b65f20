//! A multi-resolution map (Hector's map pyramid): level 0 is the finest grid, each further level
//! has cells twice as large over the same square of the world. All levels take every scan.

use super::grid::{OccupancyGrid, UpdateOptions};
use super::map_file::MapImage;
use nalgebra::Vector2;

/// Grids of one world square at resolutions `r`, `2r`, `4r`, ...
#[derive(Clone, Debug)]
pub struct MapPyramid {
    levels: Vec<OccupancyGrid>,
}

impl MapPyramid {
    /// `cells` x `cells` finest cells of `resolution` m centred on `center`, with `levels`
    /// levels (at least 1; each level halves the cell count per side, at least 1 cell).
    pub fn new(
        cells: u32,
        resolution: f64,
        center: Vector2<f64>,
        levels: usize,
        opts: UpdateOptions,
    ) -> Self {
        let side = cells as f64 * resolution;
        let origin = center - Vector2::new(side / 2.0, side / 2.0);
        let levels = (0..levels.max(1))
            .map(|i| {
                let n = (cells >> i).max(1);
                let res = side / n as f64;
                OccupancyGrid::new(n, n, res, origin, opts)
            })
            .collect();
        MapPyramid { levels }
    }

    /// A pyramid from prebuilt levels, finest first (a static map); `None` if `levels` is empty.
    pub fn from_levels(levels: Vec<OccupancyGrid>) -> Option<Self> {
        if levels.is_empty() {
            None
        } else {
            Some(MapPyramid { levels })
        }
    }

    /// The levels, finest first.
    pub fn levels(&self) -> &[OccupancyGrid] {
        &self.levels
    }

    /// The finest grid.
    pub fn finest(&self) -> &OccupancyGrid {
        &self.levels[0] // Invariant: `new` builds at least one level.
    }

    /// Integrates one scan (sensor position and beam end points, world metres) into every level.
    pub fn insert_scan(&mut self, origin: Vector2<f64>, endpoints: &[Vector2<f64>]) {
        for g in &mut self.levels {
            g.insert_scan(origin, endpoints);
        }
    }

    /// The finest level as a three-state map.
    pub fn to_map_image(&self) -> MapImage {
        self.finest().to_map_image()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_halve_and_share_extent() {
        let p = MapPyramid::new(
            256,
            0.05,
            Vector2::new(1.0, 2.0),
            3,
            UpdateOptions::default(),
        );
        let l = p.levels();
        assert_eq!(l.len(), 3);
        assert_eq!((l[0].width(), l[1].width(), l[2].width()), (256, 128, 64));
        assert!((l[1].resolution() - 0.1).abs() < 1e-12);
        assert!((l[2].resolution() - 0.2).abs() < 1e-12);
        for g in l {
            assert_eq!(g.origin(), Vector2::new(1.0 - 6.4, 2.0 - 6.4));
        }
    }

    #[test]
    fn from_levels_needs_one() {
        assert!(MapPyramid::from_levels(Vec::new()).is_none());
        let g = OccupancyGrid::new(8, 4, 0.1, Vector2::zeros(), UpdateOptions::default());
        let p = MapPyramid::from_levels(vec![g]).unwrap();
        assert_eq!((p.finest().width(), p.finest().height()), (8, 4));
    }

    #[test]
    fn all_levels_updated_together() {
        let mut p = MapPyramid::new(128, 0.05, Vector2::zeros(), 3, UpdateOptions::default());
        let hit = Vector2::new(1.01, 0.01);
        p.insert_scan(Vector2::new(0.01, 0.01), &[hit]);
        for g in p.levels() {
            let (ix, iy) = g.world_to_cell(hit);
            assert!(g.log_odds_at(ix, iy).unwrap() > 2.0);
            let (fx, fy) = g.world_to_cell(Vector2::new(0.5, 0.01));
            assert!(g.log_odds_at(fx, fy).unwrap() < 0.0);
        }
    }
}
