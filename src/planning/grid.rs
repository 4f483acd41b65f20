//! The occupancy grid the planners read: cell classes, resolution and origin, as in a ROS
//! map_server map (row 0 at the bottom, origin = world pose of the lower-left corner of cell (0, 0)).

use super::{PlanError, Point};

/// What a map cell holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum CellClass {
    /// Known free.
    Free,
    /// Known occupied.
    Occupied,
    /// Never observed.
    Unknown,
}

/// A classified occupancy grid.
#[derive(Debug, Clone, PartialEq)]
pub struct OccGrid {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Cell side, m (> 0).
    pub resolution: f64,
    /// World pose (x m, y m, yaw rad) of the lower-left corner of cell (0, 0).
    pub origin: [f64; 3],
    /// Row-major cells, row 0 = bottom: index `row * width + col`.
    /// Shared with the cost grids inflated from it, which need the same classes.
    pub cells: std::sync::Arc<[CellClass]>,
}

impl OccGrid {
    /// Builds a grid, checking that `cells.len() == width * height` and the resolution is positive.
    pub fn new(
        width: usize,
        height: usize,
        resolution: f64,
        origin: [f64; 3],
        cells: Vec<CellClass>,
    ) -> Result<Self, PlanError> {
        if width == 0 || height == 0 {
            return Err(PlanError::InvalidGrid(format!(
                "empty grid {width} x {height}"
            )));
        }
        if cells.len() != width * height {
            return Err(PlanError::InvalidGrid(format!(
                "{} cells for a {width} x {height} grid",
                cells.len()
            )));
        }
        if !(resolution.is_finite() && resolution > 0.0) {
            return Err(PlanError::InvalidGrid(format!(
                "resolution {resolution} m is not positive"
            )));
        }
        if !origin.iter().all(|v| v.is_finite()) {
            return Err(PlanError::InvalidGrid(format!(
                "origin {origin:?} is not finite"
            )));
        }
        Ok(OccGrid {
            width,
            height,
            resolution,
            origin,
            cells: cells.into(),
        })
    }

    /// Builds a grid from an occupied mask (true = occupied, false = free).
    pub fn from_occupied(
        width: usize,
        height: usize,
        resolution: f64,
        origin: [f64; 3],
        occupied: &[bool],
    ) -> Result<Self, PlanError> {
        let cells = occupied
            .iter()
            .map(|&o| {
                if o {
                    CellClass::Occupied
                } else {
                    CellClass::Free
                }
            })
            .collect();
        Self::new(width, height, resolution, origin, cells)
    }

    /// Cell index of (col, row).
    pub fn index(&self, col: usize, row: usize) -> usize {
        row * self.width + col
    }

    /// World metres -> continuous cell coordinates (cell (c, r) spans [c, c+1) x [r, r+1)).
    pub fn world_to_cellf(&self, p: Point) -> [f64; 2] {
        to_cellf(self.resolution, self.origin, p)
    }

    /// Continuous cell coordinates -> world metres.
    pub fn cellf_to_world(&self, c: [f64; 2]) -> Point {
        to_world(self.resolution, self.origin, c)
    }

    /// The (col, row) holding world point `p`, or None outside the grid.
    pub fn cell_of(&self, p: Point) -> Option<(usize, usize)> {
        let c = self.world_to_cellf(p);
        cell_of_f(self.width, self.height, c)
    }

    /// World position of the centre of cell (col, row).
    pub fn cell_center(&self, col: usize, row: usize) -> Point {
        self.cellf_to_world([col as f64 + 0.5, row as f64 + 0.5])
    }

    /// Fraction of cells that are occupied.
    pub fn occupied_fraction(&self) -> f64 {
        let n = self
            .cells
            .iter()
            .filter(|&&c| c == CellClass::Occupied)
            .count();
        n as f64 / self.cells.len() as f64
    }
}

impl From<crate::mapping::map_file::Cell> for CellClass {
    fn from(c: crate::mapping::map_file::Cell) -> Self {
        use crate::mapping::map_file::Cell;
        match c {
            Cell::Free => CellClass::Free,
            Cell::Occupied => CellClass::Occupied,
            Cell::Unknown => CellClass::Unknown,
        }
    }
}

/// A loaded map file (same layout: row 0 at the bottom, same origin convention).
impl From<&crate::mapping::map_file::MapImage> for OccGrid {
    fn from(m: &crate::mapping::map_file::MapImage) -> Self {
        OccGrid {
            width: m.width as usize,
            height: m.height as usize,
            resolution: m.resolution,
            origin: m.origin,
            cells: m.cells.iter().map(|&c| c.into()).collect(),
        }
    }
}

impl OccGrid {
    /// Like `From<&MapImage>`, but checks the cell count and resolution.
    pub fn try_from_map(m: &crate::mapping::map_file::MapImage) -> Result<Self, PlanError> {
        Self::new(
            m.width as usize,
            m.height as usize,
            m.resolution,
            m.origin,
            m.cells.iter().map(|&c| c.into()).collect(),
        )
    }
}

pub(crate) fn to_cellf(res: f64, origin: [f64; 3], p: Point) -> [f64; 2] {
    let dx = p[0] - origin[0];
    let dy = p[1] - origin[1];
    let (s, c) = origin[2].sin_cos();
    // Rotate by -yaw into the grid frame.
    [(c * dx + s * dy) / res, (-s * dx + c * dy) / res]
}

pub(crate) fn to_world(res: f64, origin: [f64; 3], q: [f64; 2]) -> Point {
    let (s, c) = origin[2].sin_cos();
    let gx = q[0] * res;
    let gy = q[1] * res;
    [origin[0] + c * gx - s * gy, origin[1] + s * gx + c * gy]
}

pub(crate) fn cell_of_f(width: usize, height: usize, c: [f64; 2]) -> Option<(usize, usize)> {
    if c[0] >= 0.0 && c[1] >= 0.0 && c[0] < width as f64 && c[1] < height as f64 {
        Some((c[0] as usize, c[1] as usize))
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_rejects_bad_shapes() {
        assert!(OccGrid::new(2, 2, 0.1, [0.0; 3], vec![CellClass::Free; 3]).is_err());
        assert!(OccGrid::new(0, 2, 0.1, [0.0; 3], vec![]).is_err());
        assert!(OccGrid::new(1, 1, 0.0, [0.0; 3], vec![CellClass::Free]).is_err());
        assert!(OccGrid::new(1, 1, 0.1, [0.0; 3], vec![CellClass::Free]).is_ok());
    }

    #[test]
    fn world_cell_round_trip_with_yaw() {
        let g = OccGrid::new(10, 5, 0.2, [1.0, -2.0, 0.7], vec![CellClass::Free; 50]).unwrap();
        let p = g.cell_center(3, 4);
        assert_eq!(g.cell_of(p), Some((3, 4)));
        let q = g.cellf_to_world(g.world_to_cellf([0.3, 0.9]));
        assert!((q[0] - 0.3).abs() < 1e-12 && (q[1] - 0.9).abs() < 1e-12);
        assert_eq!(g.cell_of([-100.0, 0.0]), None);
    }

    #[test]
    fn from_map_image_keeps_layout() {
        use crate::mapping::map_file::{Cell, MapImage};
        let mut m = MapImage::new(3, 2, 0.05, [1.0, 2.0, 0.0], Cell::Free);
        m.set(2, 1, Cell::Occupied);
        m.set(0, 0, Cell::Unknown);
        let g = OccGrid::try_from_map(&m).unwrap();
        assert_eq!(g, OccGrid::from(&m));
        assert_eq!(g.cells[g.index(2, 1)], CellClass::Occupied);
        assert_eq!(g.cells[0], CellClass::Unknown);
        let (x, y) = m.cell_center(2, 1);
        assert_eq!(g.cell_of([x, y]), Some((2, 1)));
    }

    #[test]
    fn row_zero_is_the_bottom() {
        let g = OccGrid::new(4, 4, 0.5, [0.0; 3], vec![CellClass::Free; 16]).unwrap();
        assert_eq!(g.cell_of([0.1, 0.1]), Some((0, 0)));
        assert_eq!(g.cell_of([0.1, 1.9]), Some((0, 3)));
        assert_eq!(g.index(1, 2), 9);
    }
}
