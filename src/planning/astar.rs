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
    /// Give up (`NoPathWithin`) rather than expand a node whose cell centre lies farther than
    /// this from start and goal together, m: no path through it can be this short. The search
    /// is otherwise the unbounded one, node for node, so a path it finds is the unbounded
    /// search's path.
    pub max_length_m: Option<f64>,
}

impl GridSearch {
    /// A grid search of `kind`.
    pub fn new(kind: GridSearchKind) -> Self {
        GridSearch {
            kind,
            max_length_m: None,
        }
    }
}

const SQRT2: f64 = std::f64::consts::SQRT_2;
const NONE: u32 = u32::MAX;

/// One cell's search state. `stamp` says which search wrote it: `2 * generation` while it is
/// open, `2 * generation + 1` once closed; an older stamp means untouched (no cost, no parent).
#[derive(Clone, Copy)]
struct Node {
    g: f64,
    parent: u32,
    stamp: u32,
}

/// The search state of every cell, kept between searches on a thread: a search then costs what
/// it touches, not a fresh 16 bytes for every cell of the map (8 MB on a farm at 0.1 m).
struct Scratch {
    nodes: Vec<Node>,
    generation: u32,
    open: MinHeap4,
}

impl Scratch {
    /// Ready for a search over `cells` cells: every node untouched. Returns the open stamp.
    fn begin(&mut self, cells: usize) -> u32 {
        if self.nodes.len() != cells || self.generation >= u32::MAX / 2 - 1 {
            self.nodes = zeroed_nodes(cells);
            self.generation = 0;
        }
        self.generation += 1;
        self.open.v.clear();
        2 * self.generation
    }
}

/// `cells` untouched nodes from zeroed memory. Stamp 0 means untouched, and an untouched node's
/// cost and parent are never read, so all-zero bytes are a valid start. A large zeroed
/// allocation is fresh pages from the kernel that become resident only where a search writes:
/// a search over a corner of the map does not cost the whole map's 16 bytes a cell (8 MB on a
/// farm at 0.1 m).
fn zeroed_nodes(cells: usize) -> Vec<Node> {
    if cells == 0 {
        return Vec::new();
    }
    let layout = std::alloc::Layout::array::<Node>(cells).expect("a grid's nodes fit in memory");
    // SAFETY: the layout is not zero-sized (cells > 0, Node is 16 bytes); all-zero bytes are a
    // valid Node (g 0.0, parent 0, stamp 0); the pointer comes from the global allocator with
    // this very layout, which is what Vec frees it with, and every element is initialised.
    unsafe {
        let p = std::alloc::alloc_zeroed(layout).cast::<Node>();
        if p.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        Vec::from_raw_parts(p, cells, cells)
    }
}

/// The open list: a 4-ary min-heap on (f, h, cell) (non-negative f64 order like their bit
/// patterns). Its keys are unique, so the cells come out in the one order any min-heap gives;
/// four children a level halve the levels of a binary heap, and sit in one cache line.
struct MinHeap4 {
    v: Vec<(u64, u64, u32)>,
}

impl MinHeap4 {
    fn push(&mut self, x: (u64, u64, u32)) {
        let mut i = self.v.len();
        self.v.push(x);
        while i > 0 {
            let p = (i - 1) / 4;
            if self.v[p] <= x {
                break;
            }
            self.v[i] = self.v[p];
            i = p;
        }
        self.v[i] = x;
    }

    fn pop(&mut self) -> Option<(u64, u64, u32)> {
        let last = self.v.pop()?;
        let n = self.v.len();
        if n == 0 {
            return Some(last);
        }
        let top = self.v[0];
        let mut i = 0;
        loop {
            let first = 4 * i + 1;
            if first >= n {
                break;
            }
            let mut m = first;
            for c in first + 1..(first + 4).min(n) {
                if self.v[c] < self.v[m] {
                    m = c;
                }
            }
            if self.v[m] >= last {
                break;
            }
            self.v[i] = self.v[m];
            i = m;
        }
        self.v[i] = last;
        Some(top)
    }
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = const {
        std::cell::RefCell::new(Scratch {
            nodes: Vec::new(),
            generation: 0,
            open: MinHeap4 { v: Vec::new() },
        })
    };
}

/// Frees this thread's search state (16 bytes a cell of the last grid searched, resident where
/// the searches went): for a thread that plans once and then flies.
pub(crate) fn release_scratch() {
    SCRATCH.with(|s| {
        let mut s = s.borrow_mut();
        s.nodes = Vec::new();
        s.open.v = Vec::new();
        s.generation = 0;
    });
}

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
        SCRATCH.with(|s| self.search(problem, budget, &mut s.borrow_mut()))
    }
}

impl GridSearch {
    fn search(
        &self,
        problem: &Problem,
        budget: &Budget,
        scratch: &mut Scratch,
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
        // The bound in cells: a node beyond it ends the search.
        let bound = self.max_length_m.map(|m| m / g.resolution());
        let outside = |i: usize| -> bool {
            bound.is_some_and(|b| {
                let p = pos(i);
                super::rrt::dist(p, sp) + super::rrt::dist(p, gp) > b
            })
        };
        let open_stamp = scratch.begin(w * h);
        let closed_stamp = open_stamp + 1;
        let Scratch { nodes, open, .. } = scratch;
        // Min-heap on (f, h, index); non-negative f64 order like their bit patterns.
        nodes[s_idx] = Node {
            g: 0.0,
            parent: NONE,
            stamp: open_stamp,
        };
        let h0 = heur(s_idx);
        open.push((h0.to_bits(), h0.to_bits(), s_idx as u32));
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
        // The cost and parent a node has in this search (untouched: none yet).
        let state = |nodes: &[Node], i: usize| -> (f64, u32) {
            let n = nodes[i];
            if n.stamp >= open_stamp {
                (n.g, n.parent)
            } else {
                (f64::INFINITY, NONE)
            }
        };
        while let Some((_, _, cur)) = open.pop() {
            let cur = cur as usize;
            if nodes[cur].stamp == closed_stamp {
                continue;
            }
            if outside(cur) {
                return Err(PlanError::NoPathWithin {
                    max_length_m: self.max_length_m.unwrap_or(f64::INFINITY),
                });
            }
            // Lazy Theta*: the parent was assumed in sight; check it now, and if it is not,
            // take the best expanded neighbour instead (the one that put `cur` on the open
            // list is among them, so there is always one).
            let cur_parent = nodes[cur].parent;
            if lazy
                && cur_parent != NONE
                && !g.segment_free_c(pos(cur_parent as usize), pos(cur), &mut checks)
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
                    if nodes[nb].stamp != closed_stamp || !legal(nx, ny, -dx, -dy, &mut checks) {
                        continue;
                    }
                    let c = nodes[nb].g + super::rrt::dist(pos(nb), pos(cur));
                    if c < best.0 {
                        best = (c, nb as u32);
                    }
                }
                if best.1 == NONE {
                    continue;
                }
                nodes[cur].g = best.0;
                nodes[cur].parent = best.1;
            }
            nodes[cur].stamp = closed_stamp;
            if cur == g_idx {
                let mut cells = Vec::new();
                let mut k = cur;
                while k != NONE as usize {
                    cells.push(pos(k));
                    k = nodes[k].parent as usize;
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
            let (cur_g, pp) = (nodes[cur].g, nodes[cur].parent);
            let cur_pos = pos(cur);
            // The parent's cost and place, read once for the eight neighbours.
            let pp_at = (pp != NONE).then(|| (nodes[pp as usize].g, pos(pp as usize)));
            // `legal` for the moves out of `cur`, from one read of its neighbours.
            let around = g.blocked_3x3(cx, cy);
            let blocked = |dx: i64, dy: i64| around >> (3 * (dy + 1) + dx + 1) & 1 != 0;
            for &(dx, dy) in &NEIGH {
                let (nx, ny) = (cx + dx, cy + dy);
                checks += 1;
                if blocked(dx, dy) {
                    continue;
                }
                if dx != 0 && dy != 0 {
                    checks += 2;
                    if blocked(dx, 0) || blocked(0, dy) {
                        continue;
                    }
                }
                let n = ny as usize * w + nx as usize;
                let node = nodes[n];
                if node.stamp == closed_stamp {
                    continue;
                }
                let n_g = if node.stamp == open_stamp {
                    node.g
                } else {
                    f64::INFINITY
                };
                let (ng, np) = if lazy {
                    // The parent's parent is assumed to see `n` (checked when `n` is expanded).
                    let from = match pp {
                        NONE => cur,
                        pp => pp as usize,
                    };
                    (
                        state(nodes, from).0 + super::rrt::dist(pos(from), pos(n)),
                        from as u32,
                    )
                } else if self.kind == GridSearchKind::ThetaStar {
                    let pn = pos(n);
                    let via_cur = cur_g + super::rrt::dist(cur_pos, pn);
                    let via_pp = pp_at.map(|(pp_g, pp_pos)| pp_g + super::rrt::dist(pp_pos, pn));
                    // The line-of-sight check only decides between the two costs: when neither
                    // beats what `n` has, `n` keeps it whatever the check says, so it is
                    // skipped (the same search, without most of its longest checks).
                    if via_cur >= n_g && via_pp.is_none_or(|c| c >= n_g) {
                        continue;
                    }
                    match (via_pp, pp_at) {
                        (Some(c), Some((_, pp_pos)))
                            if g.segment_free_c(pp_pos, pn, &mut checks) =>
                        {
                            (c, pp)
                        }
                        _ => (via_cur, cur as u32),
                    }
                } else {
                    let step = if dx != 0 && dy != 0 { SQRT2 } else { 1.0 };
                    (cur_g + step, cur as u32)
                };
                if ng < n_g {
                    nodes[n] = Node {
                        g: ng,
                        parent: np,
                        stamp: open_stamp,
                    };
                    let hn = heur(n);
                    open.push(((ng + hn).to_bits(), hn.to_bits(), n as u32));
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
    use crate::planning::bench::{BenchMap, MapKind, generate_map_with};
    use crate::planning::{CostGrid, InflateOptions, UnknownPolicy};
    use rand::SeedableRng;

    /// A generated map, its grid inflated by 0.1 m, and the problem of crossing it.
    fn generated(kind: MapKind, seed: u64, size: usize) -> (BenchMap, CostGrid) {
        let inflate = InflateOptions {
            vehicle_radius_m: 0.1,
            margin_m: 0.0,
            unknown: UnknownPolicy::Occupied,
        };
        let m = generate_map_with(kind, seed, size, 0.1);
        let grid = CostGrid::new(&m.grid, &inflate, Some(m.start)).unwrap();
        (m, grid)
    }

    fn problem<'a>((m, grid): &'a (BenchMap, CostGrid)) -> Problem<'a> {
        Problem {
            grid,
            start: m.start,
            goal: m.goal,
        }
    }

    #[test]
    fn lazy_theta_star_plans_as_short_as_theta_star_with_fewer_checks() {
        for (kind, seed) in [
            (MapKind::Rects24, 1),
            (MapKind::Rects41, 2),
            (MapKind::Maze, 3),
        ] {
            let g = generated(kind, seed, 200);
            let (m, grid) = &g;
            let problem = problem(&g);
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

    #[test]
    fn a_search_after_others_on_other_grids_is_the_same_search() {
        let maps = [
            generated(MapKind::Rects24, 4, 120),
            generated(MapKind::Maze, 5, 90),
        ];
        let plan = |k: usize, kind: GridSearchKind| {
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            GridSearch::new(kind)
                .plan(&problem(&maps[k]), &mut rng, &Budget::default())
                .unwrap()
        };
        for kind in [
            GridSearchKind::AStar,
            GridSearchKind::ThetaStar,
            GridSearchKind::LazyThetaStar,
        ] {
            // GIVEN a search on the first map
            let first = plan(0, kind);
            // WHEN searches on another map (another size) and of other kinds ran in between
            plan(1, kind);
            plan(1, GridSearchKind::Dijkstra);
            // THEN the same search again gives the same plan, look-up for look-up
            assert_eq!(plan(0, kind), first, "{kind:?}");
            // AND it is a way through free space from start to goal
            let grid = &maps[0].1;
            for w in first.waypoints.windows(2) {
                assert!(grid.segment_free(w[0], w[1]), "{kind:?}: {w:?}");
            }
        }
    }

    #[test]
    fn a_bounded_search_finds_the_unbounded_path_or_gives_up() {
        for (kind, seed) in [(MapKind::Rects41, 6), (MapKind::Maze, 7)] {
            let g = generated(kind, seed, 150);
            let (m, problem) = (&g.0, problem(&g));
            let search = |max_length_m: Option<f64>| {
                let mut rng = ChaCha8Rng::seed_from_u64(0);
                GridSearch {
                    max_length_m,
                    ..GridSearch::new(GridSearchKind::ThetaStar)
                }
                .plan(&problem, &mut rng, &Budget::default())
            };
            // GIVEN the unbounded plan
            let free = search(None).unwrap();
            let straight = (m.goal[0] - m.start[0]).hypot(m.goal[1] - m.start[1]);
            // WHEN bounded with room to spare: THEN it is that plan
            assert_eq!(
                search(Some(free.length_m * 1.5)).unwrap(),
                free,
                "{}",
                m.name
            );
            // WHEN bounded below the straight line: THEN it gives up, saying so
            match search(Some(straight * 0.9)) {
                Err(PlanError::NoPathWithin { max_length_m }) => {
                    assert_eq!(max_length_m, straight * 0.9)
                }
                other => panic!("{}: {other:?}", m.name),
            }
            // AND every bound gives either that plan or no plan
            for f in [0.95, 1.0, 1.05, 1.2] {
                match search(Some(free.length_m * f)) {
                    Ok(p) => assert_eq!(p, free, "{}: {f}", m.name),
                    Err(e) => assert!(matches!(e, PlanError::NoPathWithin { .. }), "{e}"),
                }
            }
        }
    }
}
