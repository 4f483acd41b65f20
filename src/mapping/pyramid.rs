//! A multi-resolution map (Hector's map pyramid): level 0 is the finest grid, each further level
//! has cells twice as large over the same square of the world. All levels take every scan.

use super::grid::{OccupancyGrid, UpdateOptions};
use super::map_file::MapImage;
use nalgebra::Vector2;

/// Grids of one world square at resolutions `r`, `2r`, `4r`, ...: live grids that take every
/// scan (the mapper's), or the static levels of a saved map (the localizer's,
/// [`StaticGrid`](super::static_grid::StaticGrid)).
#[derive(Clone, Debug)]
pub struct MapPyramid<G = OccupancyGrid> {
    levels: Vec<G>,
}

impl<G> MapPyramid<G> {
    /// A pyramid from prebuilt levels, finest first (a static map); `None` if `levels` is empty.
    pub fn from_levels(levels: Vec<G>) -> Option<Self> {
        if levels.is_empty() {
            None
        } else {
            Some(MapPyramid { levels })
        }
    }

    /// The levels, finest first.
    pub fn levels(&self) -> &[G] {
        &self.levels
    }

    /// The finest grid.
    pub fn finest(&self) -> &G {
        &self.levels[0] // Invariant: every constructor makes at least one level.
    }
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

    /// Integrates one scan (sensor position and beam end points, world metres) into every level.
    pub fn insert_scan(&mut self, origin: Vector2<f64>, endpoints: &[Vector2<f64>]) {
        for g in &mut self.levels {
            g.insert_scan(origin, endpoints);
        }
    }

    /// Re-renders the world box `lo..=hi` on every level: clears its cells, then integrates
    /// `scans` (sensor position and beam end points, in order) changing only those cells. With
    /// every scan whose beams reach the box, the box ends up as if the map had been rebuilt from
    /// these scans.
    pub fn rerender_box<'a>(
        &mut self,
        lo: Vector2<f64>,
        hi: Vector2<f64>,
        scans: impl Iterator<Item = (Vector2<f64>, &'a [Vector2<f64>])> + Clone,
    ) {
        for g in &mut self.levels {
            let rect = g.cells_covering(lo, hi);
            g.clear(rect);
            for (origin, ends) in scans.clone() {
                g.insert_scan_within(origin, ends, rect);
            }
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
    use crate::mapping::grid::LogOddsGrid;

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
        assert!(MapPyramid::<OccupancyGrid>::from_levels(Vec::new()).is_none());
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

    /// Moving one scan and re-rendering the box it covers (old and new place) gives the map a
    /// rebuild from scratch gives, cell for cell, on every level.
    #[test]
    fn rerendering_a_box_equals_a_rebuild() {
        let opts = UpdateOptions::default();
        let fan = |o: Vector2<f64>, r: f64| -> Vec<Vector2<f64>> {
            (0..90)
                .map(|k| {
                    let a = k as f64 * 0.07;
                    o + Vector2::new(a.cos(), a.sin()) * (r + 0.3 * (k as f64 * 0.4).sin())
                })
                .collect()
        };
        let origins = [
            Vector2::new(0.0, 0.0),
            Vector2::new(1.2, 0.4),
            Vector2::new(-0.8, 1.0),
        ];
        let scans: Vec<(Vector2<f64>, Vec<Vector2<f64>>)> = origins
            .iter()
            .enumerate()
            .map(|(i, o)| (*o, fan(*o, 1.5 + i as f64 * 0.5)))
            .collect();
        let mut map = MapPyramid::new(128, 0.05, Vector2::zeros(), 3, opts);
        for (o, e) in &scans {
            map.insert_scan(*o, e);
        }
        // Scan 1 moves by 0.3 m: the box covering it before and after is re-rendered.
        let mut moved = scans.clone();
        let d = Vector2::new(0.3, -0.2);
        moved[1] = (scans[1].0 + d, scans[1].1.iter().map(|p| p + d).collect());
        let boxed = |(o, e): &(Vector2<f64>, Vec<Vector2<f64>>)| {
            e.iter().fold((*o, *o), |(a, b), p| (a.inf(p), b.sup(p)))
        };
        let (a0, b0) = boxed(&scans[1]);
        let (a1, b1) = boxed(&moved[1]);
        map.rerender_box(
            a0.inf(&a1),
            b0.sup(&b1),
            moved.iter().map(|(o, e)| (*o, e.as_slice())),
        );
        let mut fresh = MapPyramid::new(128, 0.05, Vector2::zeros(), 3, opts);
        for (o, e) in &moved {
            fresh.insert_scan(*o, e);
        }
        let mut changed = 0;
        for (g, f) in map.levels().iter().zip(fresh.levels()) {
            for y in 0..g.height() as i64 {
                for x in 0..g.width() as i64 {
                    assert_eq!(g.log_odds_at(x, y), f.log_odds_at(x, y), "({x}, {y})");
                    changed += usize::from(g.log_odds_at(x, y) != Some(0.0));
                }
            }
        }
        assert!(changed > 1000, "{changed}");
    }
}
