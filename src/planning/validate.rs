//! Start/goal checks and the "why no path" classification: a 4-connected flood fill of the
//! inflated free space (4-connectivity is exactly what the supercover segment check allows: a
//! segment through a corner between two blocked cells touches them). The fill visits each cell
//! at most once, so it is bounded by the grid size.

use std::collections::VecDeque;

use super::inflate::{Blocked, CostGrid};
use super::{Endpoint, PlanError, Point, Problem};

/// Checks that `p` is a valid start or goal on `grid`, naming the point and why not.
pub fn check_point(grid: &CostGrid, p: Point, which: Endpoint) -> Result<(), PlanError> {
    let (x, y) = (p[0], p[1]);
    if !(x.is_finite() && y.is_finite()) {
        return Err(PlanError::OutsideMap { which, x, y });
    }
    match grid.blocked_reason(p) {
        Blocked::No => Ok(()),
        Blocked::Outside => Err(PlanError::OutsideMap { which, x, y }),
        Blocked::Obstacle => Err(PlanError::InObstacle { which, x, y }),
        Blocked::Inflation => Err(PlanError::InInflation {
            which,
            x,
            y,
            clearance_m: grid.obstacle_distance_m(p).unwrap_or(0.0),
            radius_m: grid.radius_m(),
        }),
        Blocked::Unknown => Err(PlanError::InUnknown { which, x, y }),
    }
}

/// Checks both endpoints of `problem`.
pub fn check_endpoints(problem: &Problem) -> Result<(), PlanError> {
    check_point(problem.grid, problem.start, Endpoint::Start)?;
    check_point(problem.grid, problem.goal, Endpoint::Goal)
}

/// True iff `a` and `b` are free and in the same 4-connected component of free cells.
pub fn connected(grid: &CostGrid, a: Point, b: Point) -> bool {
    let (Some(ca), Some(cb)) = (grid.cell_of(a), grid.cell_of(b)) else {
        return false;
    };
    let w = grid.width();
    let (ia, ib) = (ca.1 * w + ca.0, cb.1 * w + cb.0);
    let free = grid.free_mask();
    if !free[ia] || !free[ib] {
        return false;
    }
    let mut seen = vec![false; free.len()];
    let mut queue = VecDeque::from([ia]);
    seen[ia] = true;
    while let Some(i) = queue.pop_front() {
        if i == ib {
            return true;
        }
        let (c, r) = (i % w, i / w);
        let mut push = |j: usize| {
            if free[j] && !seen[j] {
                seen[j] = true;
                queue.push_back(j);
            }
        };
        if c > 0 {
            push(i - 1);
        }
        if c + 1 < w {
            push(i + 1);
        }
        if r > 0 {
            push(i - w);
        }
        if r + 1 < grid.height() {
            push(i + w);
        }
    }
    false
}

/// The `NoPath` error for `problem`: `disconnected` is true iff the flood fill proves that start
/// and goal are in different components.
pub fn no_path(problem: &Problem) -> PlanError {
    PlanError::NoPath {
        disconnected: !connected(problem.grid, problem.start, problem.goal),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::grid::{CellClass, OccGrid};
    use crate::planning::inflate::{InflateOptions, UnknownPolicy};

    fn grid() -> CostGrid {
        // 10 x 10 at 1 m; a full wall at column 5 except a gap we may open; unknown at (0, 9).
        let mut cells = vec![CellClass::Free; 100];
        for row in 0..10 {
            cells[row * 10 + 5] = CellClass::Occupied;
        }
        cells[90] = CellClass::Unknown;
        let g = OccGrid::new(10, 10, 1.0, [0.0; 3], cells).unwrap();
        let opts = InflateOptions {
            vehicle_radius_m: 1.0,
            margin_m: 0.0,
            unknown: UnknownPolicy::Occupied,
        };
        CostGrid::new(&g, &opts, None).unwrap()
    }

    #[test]
    fn endpoint_errors_name_the_reason() {
        let g = grid();
        assert!(matches!(
            check_point(&g, [-1.0, 0.5], Endpoint::Start),
            Err(PlanError::OutsideMap {
                which: Endpoint::Start,
                ..
            })
        ));
        assert!(matches!(
            check_point(&g, [5.5, 0.5], Endpoint::Goal),
            Err(PlanError::InObstacle {
                which: Endpoint::Goal,
                ..
            })
        ));
        match check_point(&g, [4.5, 0.5], Endpoint::Goal) {
            Err(PlanError::InInflation {
                clearance_m,
                radius_m,
                ..
            }) => {
                assert_eq!((clearance_m, radius_m), (1.0, 1.0));
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            check_point(&g, [0.5, 9.5], Endpoint::Start),
            Err(PlanError::InUnknown { .. })
        ));
        assert!(matches!(
            check_point(&g, [f64::NAN, 1.0], Endpoint::Start),
            Err(PlanError::OutsideMap { .. })
        ));
        assert!(check_point(&g, [1.5, 1.5], Endpoint::Start).is_ok());
    }

    #[test]
    fn flood_fill_sees_the_wall() {
        let g = grid();
        assert!(!connected(&g, [1.5, 1.5], [8.5, 8.5]));
        assert!(connected(&g, [1.5, 1.5], [3.5, 8.5]));
        let p = Problem {
            grid: &g,
            start: [1.5, 1.5],
            goal: [8.5, 8.5],
        };
        assert_eq!(no_path(&p), PlanError::NoPath { disconnected: true });
    }
}
