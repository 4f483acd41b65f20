//! Grid search on the inflated grid: A* and Dijkstra on the 8-connected grid (octile heuristic;
//! a diagonal move needs both orthogonal neighbours free, so no move clips a blocked corner), and
//! Theta* (Nash et al. 2007), which lets a node take its grandparent as parent when the two see
//! each other, giving any-angle paths; and Lazy Theta* (Nash, Koenig and Tovey 2010), which
//! assumes the grandparent is in sight when it updates a neighbour and checks once, when the
//! neighbour is expanded (falling back to its best expanded neighbour when it is not): one
//! line-of-sight check per expansion instead of one per neighbour update.
//!
//! Nodes sit at cell centres, except the start and goal nodes, which sit at the exact start and
//! goal points (so every returned segment is what was checked).

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use rand_chacha::ChaCha8Rng;

use super::rrt::{finish, same_point};
use super::validate::check_endpoints;
use super::{Budget, Plan, PlanError, Planner, Problem};

/// Which grid search.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GridSearchKind {
    /// A* with the octile heuristic (optimal on the 8-connected grid).
    AStar,
    /// Dijkstra (A* with a zero heuristic).
    Dijkstra,
    /// Theta* with the Euclidean heuristic.
    ThetaStar,
    /// Lazy Theta* with the Euclidean heuristic.
    LazyThetaStar,
}

/// A*, Dijkstra, Theta* or Lazy Theta*.
#[derive(Debug, Clone)]
pub struct GridSearch {
    /// Which search.
    pub kind: GridSearchKind,
}

impl GridSearch {
    /// A grid search of `kind`.
    pub fn new(kind: GridSearchKind) -> Self {
        GridSearch { kind }
    }
}

const SQRT2: f64 = std::f64::consts::SQRT_2;
const NONE: u32 = u32::MAX;

impl Planner for GridSearch {
    fn name(&self) -> &str {
        match self.kind {
            GridSearchKind::AStar => "astar",
            GridSearchKind::Dijkstra => "dijkstra",
            GridSearchKind::ThetaStar => "theta-star",
            GridSearchKind::LazyThetaStar => "lazy-theta-star",
        }
    }

    fn plan(
        &mut self,
        problem: &Problem,
        _rng: &mut ChaCha8Rng,
        budget: &Budget,
    ) -> Result<Plan, PlanError> {
        check_endpoints(problem)?;
        if let Some(p) = same_point(problem) {
            return Ok(p);
        }
        let g = problem.grid;
        let (w, h) = (g.width(), g.height());
        let sp = g.to_cellf(problem.start);
        let gp = g.to_cellf(problem.goal);
        let (Some(sc), Some(gc)) = (g.cell_of(problem.start), g.cell_of(problem.goal)) else {
            // check_endpoints rejects points outside the map.
            return Err(PlanError::NoPath {
                disconnected: false,
            });
        };
        let s_idx = sc.1 * w + sc.0;
        let g_idx = gc.1 * w + gc.0;
        let mut checks = 0u64;
        if s_idx == g_idx {
            // Same cell: the straight segment stays inside one free cell.
            let path = [sp, gp];
            return Ok(finish(problem, &path, 2, 0));
        }
        let pos = |i: usize| -> [f64; 2] {
            if i == s_idx {
                sp
            } else if i == g_idx {
                gp
            } else {
                [(i % w) as f64 + 0.5, (i / w) as f64 + 0.5]
            }
        };
        let heur = |i: usize| -> f64 {
            let p = pos(i);
            let dx = (p[0] - gp[0]).abs();
            let dy = (p[1] - gp[1]).abs();
            match self.kind {
                GridSearchKind::AStar => dx.max(dy) + (SQRT2 - 1.0) * dx.min(dy),
                GridSearchKind::Dijkstra => 0.0,
                GridSearchKind::ThetaStar | GridSearchKind::LazyThetaStar => {
                    (dx * dx + dy * dy).sqrt()
                }
            }
        };
        let mut gcost = vec![f64::INFINITY; w * h];
        let mut parent = vec![NONE; w * h];
        let mut closed = vec![false; w * h];
        // Min-heap on (f, h, index); non-negative f64 order like their bit patterns.
        let mut open: BinaryHeap<Reverse<(u64, u64, u32)>> = BinaryHeap::new();
        gcost[s_idx] = 0.0;
        let h0 = heur(s_idx);
        open.push(Reverse((h0.to_bits(), h0.to_bits(), s_idx as u32)));
        let mut expansions = 0u64;
        const NEIGH: [(i64, i64); 8] = [
            (1, 0),
            (-1, 0),
            (0, 1),
            (0, -1),
            (1, 1),
            (1, -1),
            (-1, 1),
            (-1, -1),
        ];
        let lazy = self.kind == GridSearchKind::LazyThetaStar;
        // A legal move from cell (x, y) by (dx, dy): the target free, and a diagonal's two
        // orthogonal neighbours too (no move clips a blocked corner).
        let legal = |x: i64, y: i64, dx: i64, dy: i64, checks: &mut u64| -> bool {
            *checks += 1;
            if g.cell_blocked(x + dx, y + dy) {
                return false;
            }
            if dx != 0 && dy != 0 {
                *checks += 2;
                if g.cell_blocked(x + dx, y) || g.cell_blocked(x, y + dy) {
                    return false;
                }
            }
            true
        };
        while let Some(Reverse((_, _, cur))) = open.pop() {
            let cur = cur as usize;
            if closed[cur] {
                continue;
            }
            // Lazy Theta*: the parent was assumed in sight; check it now, and if it is not,
            // take the best expanded neighbour instead (the one that put `cur` on the open
            // list is among them, so there is always one).
            if lazy
                && parent[cur] != NONE
                && !g.segment_free_c(pos(parent[cur] as usize), pos(cur), &mut checks)
            {
                let (cx, cy) = ((cur % w) as i64, (cur / w) as i64);
                let mut best = (f64::INFINITY, NONE);
                for &(dx, dy) in &NEIGH {
                    let (nx, ny) = (cx + dx, cy + dy);
                    // The move from the neighbour to `cur` is the reverse one.
                    if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    let nb = ny as usize * w + nx as usize;
                    if !closed[nb] || !legal(nx, ny, -dx, -dy, &mut checks) {
                        continue;
                    }
                    let c = gcost[nb] + super::rrt::dist(pos(nb), pos(cur));
                    if c < best.0 {
                        best = (c, nb as u32);
                    }
                }
                if best.1 == NONE {
                    continue;
                }
                gcost[cur] = best.0;
                parent[cur] = best.1;
            }
            closed[cur] = true;
            if cur == g_idx {
                let mut cells = Vec::new();
                let mut k = cur;
                while k != NONE as usize {
                    cells.push(pos(k));
                    k = parent[k] as usize;
                }
                cells.reverse();
                let cells = if matches!(
                    self.kind,
                    GridSearchKind::ThetaStar | GridSearchKind::LazyThetaStar
                ) {
                    cells
                } else {
                    collapse_collinear(&cells)
                };
                return Ok(finish(problem, &cells, checks, expansions));
            }
            expansions += 1;
            if expansions > budget.max_expansions {
                break;
            }
            let (cx, cy) = ((cur % w) as i64, (cur / w) as i64);
            for &(dx, dy) in &NEIGH {
                let (nx, ny) = (cx + dx, cy + dy);
                if !legal(cx, cy, dx, dy, &mut checks) {
                    continue;
                }
                let n = ny as usize * w + nx as usize;
                if closed[n] {
                    continue;
                }
                let (ng, np) = if lazy {
                    // The parent's parent is assumed to see `n` (checked when `n` is expanded).
                    let from = match parent[cur] {
                        NONE => cur,
                        pp => pp as usize,
                    };
                    (
                        gcost[from] + super::rrt::dist(pos(from), pos(n)),
                        from as u32,
                    )
                } else if self.kind == GridSearchKind::ThetaStar {
                    let pp = parent[cur];
                    let pn = pos(n);
                    let via_cur = gcost[cur] + super::rrt::dist(pos(cur), pn);
                    let via_pp = (pp != NONE)
                        .then(|| gcost[pp as usize] + super::rrt::dist(pos(pp as usize), pn));
                    // The line-of-sight check only decides between the two costs: when neither
                    // beats what `n` has, `n` keeps it whatever the check says, so it is
                    // skipped (the same search, without most of its longest checks).
                    if via_cur >= gcost[n] && via_pp.is_none_or(|c| c >= gcost[n]) {
                        continue;
                    }
                    match via_pp {
                        Some(c) if g.segment_free_c(pos(pp as usize), pn, &mut checks) => (c, pp),
                        _ => (via_cur, cur as u32),
                    }
                } else {
                    let step = if dx != 0 && dy != 0 { SQRT2 } else { 1.0 };
                    (gcost[cur] + step, cur as u32)
                };
                if ng < gcost[n] {
                    gcost[n] = ng;
                    parent[n] = np;
                    let hn = heur(n);
                    open.push(Reverse(((ng + hn).to_bits(), hn.to_bits(), n as u32)));
                }
            }
        }
        Err(PlanError::NoPath {
            disconnected: false,
        })
    }
}

/// Drops interior points that continue the previous segment's direction exactly (grid paths run in
/// the 8 lattice directions, so equal steps mean a straight run).
fn collapse_collinear(cells: &[[f64; 2]]) -> Vec<[f64; 2]> {
    if cells.len() <= 2 {
        return cells.to_vec();
    }
    let mut out = vec![cells[0]];
    for i in 1..cells.len() - 1 {
        let d0 = [cells[i][0] - cells[i - 1][0], cells[i][1] - cells[i - 1][1]];
        let d1 = [cells[i + 1][0] - cells[i][0], cells[i + 1][1] - cells[i][1]];
        if d0 != d1 {
            out.push(cells[i]);
        }
    }
    out.push(cells[cells.len() - 1]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planning::bench::{MapKind, generate_map_with};
    use crate::planning::{CostGrid, InflateOptions, UnknownPolicy};
    use rand::SeedableRng;

    #[test]
    fn lazy_theta_star_plans_as_short_as_theta_star_with_fewer_checks() {
        let inflate = InflateOptions {
            vehicle_radius_m: 0.1,
            margin_m: 0.0,
            unknown: UnknownPolicy::Occupied,
        };
        for (kind, seed) in [
            (MapKind::Rects24, 1),
            (MapKind::Rects41, 2),
            (MapKind::Maze, 3),
        ] {
            let m = generate_map_with(kind, seed, 200, 0.1);
            let grid = CostGrid::new(&m.grid, &inflate, Some(m.start)).unwrap();
            let problem = Problem {
                grid: &grid,
                start: m.start,
                goal: m.goal,
            };
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            let budget = Budget::default();
            let theta = GridSearch::new(GridSearchKind::ThetaStar)
                .plan(&problem, &mut rng, &budget)
                .unwrap();
            let lazy = GridSearch::new(GridSearchKind::LazyThetaStar)
                .plan(&problem, &mut rng, &budget)
                .unwrap();
            // Every segment of the lazy path is free (checked when its end was expanded).
            for w in lazy.waypoints.windows(2) {
                let mut c = 0;
                assert!(
                    grid.segment_free_c(grid.to_cellf(w[0]), grid.to_cellf(w[1]), &mut c),
                    "{}: {w:?}",
                    m.name
                );
            }
            assert_eq!(lazy.waypoints[0], m.start);
            assert_eq!(*lazy.waypoints.last().unwrap(), m.goal);
            // Nearly as short, for fewer cell look-ups.
            assert!(
                lazy.length_m <= theta.length_m * 1.02,
                "{}: lazy {:.2} m, theta {:.2} m",
                m.name,
                lazy.length_m,
                theta.length_m
            );
            assert!(
                lazy.checks < theta.checks,
                "{}: lazy {} checks, theta {}",
                m.name,
                lazy.checks,
                theta.checks
            );
        }
    }
}
