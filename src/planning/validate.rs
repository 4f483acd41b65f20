//! Start/goal checks and the "why no path" classification: a 4-connected flood fill of the
//! inflated free space (4-connectivity is exactly what the supercover segment check allows: a
//! segment through a corner between two blocked cells touches them). The fill visits each cell
//! at most once, so it is bounded by the grid size.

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
    fill(grid, a, b, None)
}

/// Whether a free polyline from `a` to `b` (world m) at most `max_length_m` long may exist on
/// `grid`: false proves that none does. Every point of such a polyline lies within
/// `max_length_m` of `a` and `b` together (an ellipse), so every cell it touches has its centre
/// within that plus `sqrt(2)` cells, and those cells are free and 4-connected (a supercover
/// walk). The fill is confined to them.
pub fn connected_within(grid: &CostGrid, a: Point, b: Point, max_length_m: f64) -> bool {
    fill(grid, a, b, Some(max_length_m))
}

/// The 4-connected fill of [`connected`], from both ends at once, each side taking first the
/// cell nearest the other end (so that connected ends meet after a few cells more than the way
/// between them), one cell per side in turn (so that a side cut off in a small pocket is used
/// up after twice its cells at most); confined to cells whose centres lie within
/// `max_length_m` (plus two cells) of `a` and `b` together when that is set.
fn fill(grid: &CostGrid, a: Point, b: Point, max_length_m: Option<f64>) -> bool {
    let (Some(ca), Some(cb)) = (grid.cell_of(a), grid.cell_of(b)) else {
        return false;
    };
    let (w, h) = (grid.width(), grid.height());
    let blocked = |c: usize, r: usize| grid.cell_blocked(c as i64, r as i64);
    if blocked(ca.0, ca.1) || blocked(cb.0, cb.1) {
        return false;
    }
    if ca == cb {
        return true;
    }
    // The confining ellipse, in cells, as a range of columns per row; sqrt(2) cells beyond
    // `max_length_m` would do, two are a margin for rounding.
    let rows = max_length_m.map(|m| {
        ellipse_rows(
            grid.to_cellf(a),
            grid.to_cellf(b),
            m / grid.resolution() + 2.0,
            w,
            h,
        )
    });
    let inside = |c: usize, r: usize| {
        rows.as_ref()
            .is_none_or(|rows| (rows[r].0..=rows[r].1).contains(&(c as i64)))
    };
    if !inside(ca.0, ca.1) || !inside(cb.0, cb.1) {
        return false;
    }
    // Each side's goal: the other end's cell.
    let goals = [cb, ca];
    let key = |side: usize, c: usize, r: usize| {
        let g = goals[side];
        c.abs_diff(g.0) + r.abs_diff(g.1)
    };
    let codes = grid.clearance_codes();
    FILL.with(|f| {
        let f = &mut *f.borrow_mut();
        let stamp = f.begin(w, h);
        // Side 0 grows from `a` (mark `stamp`), side 1 from `b` (mark `stamp + 1`).
        f.seen[ca.1 * w + ca.0] = stamp;
        f.seen[cb.1 * w + cb.0] = stamp + 1;
        f.open[0].push(key(0, ca.0, ca.1), (ca.1 * w + ca.0) as u32);
        f.open[1].push(key(1, cb.0, cb.1), (cb.1 * w + cb.0) as u32);
        let Fill { seen, open, .. } = f;
        loop {
            for (side, open) in open.iter_mut().enumerate() {
                let Some(i) = open.pop() else {
                    return false;
                };
                let i = i as usize;
                let (mine, theirs) = (stamp + side as u8, stamp + 1 - side as u8);
                let (c, r) = (i % w, i / w);
                // Left, right, down, up (off the grid: none).
                let near = [
                    (c > 0, i.wrapping_sub(1), c.wrapping_sub(1), r),
                    (c + 1 < w, i + 1, c + 1, r),
                    (r > 0, i.wrapping_sub(w), c, r.wrapping_sub(1)),
                    (r + 1 < h, i + w, c, r + 1),
                ];
                for (on, j, nc, nr) in near {
                    if !on {
                        continue;
                    }
                    let s = seen[j];
                    if s == theirs {
                        return true;
                    }
                    if s != mine && codes[j] != 0 && inside(nc, nr) {
                        seen[j] = mine;
                        open.push(key(side, nc, nr), j as u32);
                    }
                }
            }
        }
    })
}

/// For each of `h` rows, the columns (first, last; first > last when none) of the cells whose
/// centres (cell units) lie within `limit` of `fa` and `fb` together, and some more, never
/// fewer (the boundary is widened by a micro-cell for rounding).
fn ellipse_rows(fa: [f64; 2], fb: [f64; 2], limit: f64, w: usize, h: usize) -> Vec<(i64, i64)> {
    let none = (1, 0);
    let (half, focal) = (0.5 * limit, 0.5 * (fb[0] - fa[0]).hypot(fb[1] - fa[1]));
    if half.partial_cmp(&focal) != Some(std::cmp::Ordering::Greater) {
        // Degenerate: no ellipse with room inside (the ends farther apart than the limit).
        return vec![none; h];
    }
    let centre = [0.5 * (fa[0] + fb[0]), 0.5 * (fa[1] + fb[1])];
    // The major axis' direction (any, for coincident foci).
    let (ux, uy) = if focal > 0.0 {
        (
            (fb[0] - fa[0]) / (2.0 * focal),
            (fb[1] - fa[1]) / (2.0 * focal),
        )
    } else {
        (1.0, 0.0)
    };
    let (a2, b2) = (half * half, half * half - focal * focal);
    // For a row at height y, with x' = x - cx and y' = y - cy, the ellipse is
    // (ux x' + uy y')^2 / a2 + (-uy x' + ux y')^2 / b2 <= 1: a quadratic in x'.
    (0..h)
        .map(|r| {
            let yp = r as f64 + 0.5 - centre[1];
            let qa = ux * ux / a2 + uy * uy / b2;
            let qb = 2.0 * yp * (ux * uy / a2 - uy * ux / b2);
            let qc = yp * yp * (uy * uy / a2 + ux * ux / b2) - 1.0;
            let disc = qb * qb - 4.0 * qa * qc;
            if disc < 0.0 {
                return none;
            }
            let root = disc.sqrt();
            let x0 = centre[0] + (-qb - root) / (2.0 * qa) - 1e-6;
            let x1 = centre[0] + (-qb + root) / (2.0 * qa) + 1e-6;
            // Cell c's centre is at c + 0.5.
            let first = (x0 - 0.5).ceil().max(0.0) as i64;
            let last = ((x1 - 0.5).floor() as i64).min(w as i64 - 1);
            (first, last)
        })
        .collect()
}

/// A fill side's open cells, by key (the distance to the other end, in cells), last in first
/// out within a key: constant time per cell.
#[derive(Default)]
struct Buckets {
    buckets: Vec<Vec<u32>>,
    min: usize,
    len: usize,
}

impl Buckets {
    fn reset(&mut self, keys: usize) {
        self.buckets.iter_mut().for_each(Vec::clear);
        self.buckets.resize_with(keys, Vec::new);
        (self.min, self.len) = (keys, 0);
    }

    fn push(&mut self, key: usize, i: u32) {
        self.buckets[key].push(i);
        self.min = self.min.min(key);
        self.len += 1;
    }

    fn pop(&mut self) -> Option<u32> {
        if self.len == 0 {
            return None;
        }
        while self.buckets[self.min].is_empty() {
            self.min += 1;
        }
        self.len -= 1;
        self.buckets[self.min].pop()
    }
}

/// The fill's marks and open cells, kept between fills on a thread (a fill then costs the cells
/// it reaches, not the map's size). A cell is marked by this fill when its stamp is this fill's.
/// A byte a cell: the marks start afresh every 126 fills, which costs the pages those fills
/// touched again, instead of four bytes a cell resident for good (2 MB a thread on the farm).
struct Fill {
    seen: Vec<u8>,
    generation: u8,
    open: [Buckets; 2],
}

impl Fill {
    /// Ready for a fill over a `w` x `h` grid; returns side 0's stamp (side 1's is one more).
    fn begin(&mut self, w: usize, h: usize) -> u8 {
        if self.seen.len() != w * h || self.generation >= u8::MAX / 2 - 1 {
            // A fresh zeroed allocation (not a resize, which writes every zero): its pages
            // become resident only where fills go.
            self.seen = Vec::new();
            self.seen = vec![0; w * h];
            self.generation = 0;
        }
        self.generation += 1;
        self.open.iter_mut().for_each(|o| o.reset(w + h));
        2 * self.generation
    }
}

thread_local! {
    static FILL: std::cell::RefCell<Fill> = std::cell::RefCell::new(Fill {
        seen: Vec::new(),
        generation: 0,
        open: Default::default(),
    });
}

/// Frees this thread's flood-fill marks (a byte a cell of the last grid filled).
pub(crate) fn release_fill() {
    FILL.with(|f| {
        let mut f = f.borrow_mut();
        f.seen = Vec::new();
        f.generation = 0;
    });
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

    /// A plain breadth-first fill from `a`, confined to cells whose centre's distances to
    /// `a` and `b` (cell units) add up to at most `limit`.
    fn plain_fill(g: &CostGrid, a: Point, b: Point, limit: Option<f64>) -> bool {
        let (Some(ca), Some(cb)) = (g.cell_of(a), g.cell_of(b)) else {
            return false;
        };
        let (fa, fb) = (g.to_cellf(a), g.to_cellf(b));
        let inside = |c: i64, r: i64| {
            let p = [c as f64 + 0.5, r as f64 + 0.5];
            limit.is_none_or(|l| {
                (p[0] - fa[0]).hypot(p[1] - fa[1]) + (p[0] - fb[0]).hypot(p[1] - fb[1]) <= l
            })
        };
        let ok = |c: i64, r: i64| !g.cell_blocked(c, r) && inside(c, r);
        let start = (ca.0 as i64, ca.1 as i64);
        if !ok(start.0, start.1) || !ok(cb.0 as i64, cb.1 as i64) {
            return false;
        }
        let mut seen = std::collections::HashSet::from([start]);
        let mut queue = std::collections::VecDeque::from([start]);
        while let Some((c, r)) = queue.pop_front() {
            if (c, r) == (cb.0 as i64, cb.1 as i64) {
                return true;
            }
            for (nc, nr) in [(c - 1, r), (c + 1, r), (c, r - 1), (c, r + 1)] {
                if ok(nc, nr) && seen.insert((nc, nr)) {
                    queue.push_back((nc, nr));
                }
            }
        }
        false
    }

    #[test]
    fn the_two_sided_fill_agrees_with_a_plain_one_with_and_without_an_ellipse() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let (mut joined, mut apart) = (0, 0);
        for trial in 0..400 {
            // GIVEN a random grid (obstacles of 1 cell, inflated by 0 to 2 cells)
            let (w, h) = (rng.random_range(3..40), rng.random_range(3..40));
            let p = [0.1, 0.25, 0.4][trial % 3];
            let occ: Vec<bool> = (0..w * h).map(|_| rng.random_bool(p * 0.5)).collect();
            let map = OccGrid::from_occupied(w, h, 0.5, [0.0; 3], &occ).unwrap();
            let opts = InflateOptions {
                vehicle_radius_m: [0.0, 0.5, 1.0][trial % 3],
                margin_m: 0.0,
                unknown: UnknownPolicy::Occupied,
            };
            let g = CostGrid::new(&map, &opts, None).unwrap();
            let pick = |rng: &mut rand_chacha::ChaCha8Rng| {
                [
                    rng.random_range(0.0..w as f64 * 0.5),
                    rng.random_range(0.0..h as f64 * 0.5),
                ]
            };
            let (a, b) = (pick(&mut rng), pick(&mut rng));
            // WHEN the two fills answer, unconfined and within a random length
            let plain = plain_fill(&g, a, b, None);
            assert_eq!(connected(&g, a, b), plain, "trial {trial}: {a:?} {b:?}");
            let max_m = rng.random_range(0.0..1.5) * (w + h) as f64 * 0.5;
            let within = connected_within(&g, a, b, max_m);
            // THEN they agree, up to a micro-cell at the ellipse's rim
            let limit = max_m / 0.5 + 2.0;
            assert!(
                !plain_fill(&g, a, b, Some(limit - 1e-6)) || within,
                "trial {trial}: {a:?} {b:?} within {max_m}"
            );
            assert!(
                !within || plain_fill(&g, a, b, Some(limit + 1e-6)),
                "trial {trial}: {a:?} {b:?} within {max_m}"
            );
            if within {
                joined += 1;
            } else if plain {
                apart += 1;
            }
        }
        // Both answers came up, also for ends joined only by a way longer than allowed.
        assert!(joined > 40 && apart > 20, "{joined} {apart}");
    }

    #[test]
    fn fills_on_one_grid_past_the_marks_restart_answer_as_a_plain_fill() {
        use rand::{Rng, SeedableRng};
        // GIVEN one grid (the marks are kept between its fills and start afresh every 126)
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (w, h) = (30, 24);
        // A wall down column 15 and a scatter of posts: ends on one side join, across do not.
        let occ: Vec<bool> = (0..w * h)
            .map(|i| i % w == 15 || rng.random_bool(0.03))
            .collect();
        let map = OccGrid::from_occupied(w, h, 0.5, [0.0; 3], &occ).unwrap();
        let opts = InflateOptions {
            vehicle_radius_m: 0.25,
            margin_m: 0.0,
            unknown: UnknownPolicy::Occupied,
        };
        let g = CostGrid::new(&map, &opts, None).unwrap();
        let mut answers = [0; 2];
        // WHEN it is filled 400 times between random ends
        for k in 0..400 {
            let a = [rng.random_range(0.0..15.0), rng.random_range(0.0..12.0)];
            let b = [rng.random_range(0.0..15.0), rng.random_range(0.0..12.0)];
            // THEN every fill answers as one from scratch
            let plain = plain_fill(&g, a, b, None);
            assert_eq!(connected(&g, a, b), plain, "fill {k}: {a:?} {b:?}");
            answers[usize::from(plain)] += 1;
        }
        assert!(answers.iter().all(|&n| n > 40), "{answers:?}");
    }

    #[test]
    fn a_path_a_planner_found_is_never_refused_by_the_confined_fill() {
        use crate::planning::api::{PlanOptions, plan_on_grid};
        use crate::planning::bench::{MapKind, generate_map_with};
        for (kind, seed) in [(MapKind::Rects41, 8), (MapKind::Maze, 9)] {
            // GIVEN a path planned on a generated map, and its length
            let m = generate_map_with(kind, seed, 150, 0.1);
            let inflate = InflateOptions {
                vehicle_radius_m: 0.1,
                ..InflateOptions::default()
            };
            let g = CostGrid::new(&m.grid, &inflate, Some(m.start)).unwrap();
            let opts = PlanOptions {
                inflate,
                ..PlanOptions::default()
            };
            for name in ["theta-star", "astar", "rrt-connect"] {
                let p = plan_on_grid(&g, m.start, m.goal, name, &opts).unwrap();
                // THEN a fill confined to that length joins the ends, for every path it made
                for path in [&p.raw, &p.shortcut] {
                    let len = crate::planning::polyline_length(path);
                    assert!(connected_within(&g, m.start, m.goal, len), "{name}: {len}");
                }
                // AND one confined to less than the straight line does not
                let straight = (m.goal[0] - m.start[0]).hypot(m.goal[1] - m.start[1]);
                assert!(!connected_within(&g, m.start, m.goal, straight - 0.5));
            }
        }
    }
}
