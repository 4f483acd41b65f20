//! Path post-processing against the inflated grid: shortcutting (drop waypoints whose neighbours
//! see each other) and resampling into evenly spaced waypoints for the navigator.

use super::inflate::CostGrid;
use super::{PlanError, Point};

/// Shortcuts `path` (world m) against `grid`: a forward string-pulling pass (from each anchor,
/// advance while the anchor still sees the next point), then a pass that links each anchor to the
/// farthest later point it sees. Every output segment was checked free; the first and last points
/// are kept. Adds the cell look-ups spent to `checks`.
pub fn shortcut(grid: &CostGrid, path: &[Point], checks: &mut u64) -> Vec<Point> {
    if path.len() <= 2 {
        return path.to_vec();
    }
    let cells: Vec<[f64; 2]> = path.iter().map(|&p| grid.to_cellf(p)).collect();
    // Forward pass: O(n) segment checks.
    let mut keep = vec![0usize];
    let mut anchor = 0usize;
    let mut i = 1usize;
    while i < cells.len() - 1 {
        if grid.segment_free_c(cells[anchor], cells[i + 1], checks) {
            i += 1;
        } else {
            keep.push(i);
            anchor = i;
            i += 1;
        }
    }
    keep.push(cells.len() - 1);
    // Farthest-visible pass on the reduced path.
    let mut out = vec![keep[0]];
    let mut a = 0usize;
    while a < keep.len() - 1 {
        let mut next = a + 1;
        for j in (a + 2..keep.len()).rev() {
            if grid.segment_free_c(cells[keep[a]], cells[keep[j]], checks) {
                next = j;
                break;
            }
        }
        out.push(keep[next]);
        a = next;
    }
    out.into_iter().map(|k| path[k]).collect()
}

/// Resamples a polyline into waypoints at most `step_m` apart, keeping every vertex (so flying
/// straight between consecutive waypoints stays on the checked polyline). Each segment is split
/// into `ceil(len / step_m)` equal pieces. The first point is included.
pub fn resample(path: &[Point], step_m: f64) -> Result<Vec<Point>, PlanError> {
    if !(step_m.is_finite() && step_m > 0.0) {
        return Err(PlanError::BadParameter {
            name: "waypoint_step_m",
            why: format!("{step_m} must be > 0"),
        });
    }
    let mut out = Vec::new();
    let Some(&first) = path.first() else {
        return Ok(out);
    };
    out.push(first);
    for w in path.windows(2) {
        let (a, b) = (w[0], w[1]);
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        if len == 0.0 {
            continue;
        }
        let n = (len / step_m).ceil().max(1.0) as usize;
        for k in 1..=n {
            let t = k as f64 / n as f64;
            out.push([a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::grid::OccGrid;
    use crate::planning::inflate::{InflateOptions, UnknownPolicy};
    use crate::planning::polyline_length;

    fn open_grid() -> CostGrid {
        let mut occ = vec![false; 100];
        // A wall at column 5, rows 0..7.
        for row in 0..7 {
            occ[row * 10 + 5] = true;
        }
        let g = OccGrid::from_occupied(10, 10, 1.0, [0.0; 3], &occ).unwrap();
        let opts = InflateOptions {
            vehicle_radius_m: 0.0,
            margin_m: 0.0,
            unknown: UnknownPolicy::Occupied,
        };
        CostGrid::new(&g, &opts, None).unwrap()
    }

    #[test]
    fn shortcut_removes_detours_but_not_walls() {
        let g = open_grid();
        let path = vec![
            [0.5, 0.5],
            [1.5, 3.5],
            [2.5, 8.5],
            [4.5, 8.5],
            [6.5, 8.5],
            [8.5, 5.5],
            [9.5, 0.5],
        ];
        let mut n = 0;
        let s = shortcut(&g, &path, &mut n);
        assert!(s.len() < path.len());
        assert_eq!(s[0], path[0]);
        assert_eq!(*s.last().unwrap(), *path.last().unwrap());
        assert!(polyline_length(&s) < polyline_length(&path));
        for w in s.windows(2) {
            assert!(g.segment_free(w[0], w[1]), "{w:?}");
        }
        assert!(n > 0);
    }

    #[test]
    fn resample_keeps_vertices_and_spacing() {
        let path = [[0.0, 0.0], [2.5, 0.0], [2.5, 1.0]];
        let r = resample(&path, 1.0).unwrap();
        assert_eq!(r.len(), 1 + 3 + 1);
        assert!(r.contains(&[2.5, 0.0]));
        assert_eq!(*r.last().unwrap(), [2.5, 1.0]);
        for w in r.windows(2) {
            assert!((w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]) <= 1.0 + 1e-12);
        }
        assert!(resample(&path, 0.0).is_err());
        assert!(resample(&[], 1.0).unwrap().is_empty());
    }
}
