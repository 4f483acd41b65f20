//! RRT as in the paper's Algorithm 1: sample a point, find the nearest tree node, steer one step
//! towards the sample, keep the new node if the motion is free, and stop as soon as a new node is
//! within the test range of the goal and the connection to the goal is free.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::nn::PointIndex;
use super::validate::check_endpoints;
use super::{Budget, Plan, PlanError, Planner, Point, Problem, polyline_length};

/// Parameters shared by the RRT family.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct RrtParams {
    /// Step size (the longest motion added per iteration), m; 0 = automatic, 20% of the map
    /// diagonal (OMPL's default range). Range >= 0.
    pub step_m: f64,
    /// Test range: a new node this close to the goal tries to connect to it, m; 0 = the step size.
    pub test_range_m: f64,
    /// Probability of sampling the goal instead of a uniform point, 0..1 (RRT and RRT* only).
    pub goal_bias: f64,
}

impl Default for RrtParams {
    fn default() -> Self {
        RrtParams {
            step_m: 0.0,
            test_range_m: 0.0,
            goal_bias: 0.05,
        }
    }
}

impl RrtParams {
    /// (step, test range) in cells for `problem`'s grid, with the automatic defaults applied.
    pub(crate) fn resolve(&self, problem: &Problem) -> Result<(f64, f64), PlanError> {
        let g = problem.grid;
        if !(self.step_m >= 0.0 && self.step_m.is_finite()) {
            return Err(PlanError::BadParameter {
                name: "step_m",
                why: format!("{} must be >= 0", self.step_m),
            });
        }
        if !(0.0..=1.0).contains(&self.goal_bias) {
            return Err(PlanError::BadParameter {
                name: "goal_bias",
                why: format!("{} must be in 0..1", self.goal_bias),
            });
        }
        let diag = (g.width() as f64).hypot(g.height() as f64);
        let step = if self.step_m > 0.0 {
            self.step_m / g.resolution()
        } else {
            0.2 * diag
        };
        let test = if self.test_range_m > 0.0 {
            self.test_range_m / g.resolution()
        } else {
            step
        };
        Ok((step, test))
    }
}

/// A tree of points (cell coordinates) with parent links and a nearest-neighbour index.
#[derive(Debug, Clone)]
pub(crate) struct Tree {
    pub(crate) index: PointIndex,
    pub(crate) parent: Vec<u32>,
}

impl Tree {
    pub(crate) fn new(problem: &Problem, root: [f64; 2]) -> Self {
        let mut index = PointIndex::new(problem.grid.width() as f64, problem.grid.height() as f64);
        index.insert(root);
        Tree {
            index,
            parent: vec![u32::MAX],
        }
    }

    pub(crate) fn add(&mut self, p: [f64; 2], parent: u32) -> u32 {
        self.parent.push(parent);
        self.index.insert(p)
    }

    /// Points from the root to `id`.
    pub(crate) fn path_to(&self, id: u32) -> Vec<[f64; 2]> {
        let mut out = Vec::new();
        let mut cur = id;
        while cur != u32::MAX {
            out.push(self.index.point(cur));
            cur = self.parent[cur as usize];
        }
        out.reverse();
        out
    }
}

/// Uniform sample in the grid's bounds (cell coordinates).
pub(crate) fn sample_uniform(problem: &Problem, rng: &mut ChaCha8Rng) -> [f64; 2] {
    [
        rng.random::<f64>() * problem.grid.width() as f64,
        rng.random::<f64>() * problem.grid.height() as f64,
    ]
}

/// Moves from `from` towards `to` by at most `step`.
pub(crate) fn steer(from: [f64; 2], to: [f64; 2], step: f64) -> [f64; 2] {
    let dx = to[0] - from[0];
    let dy = to[1] - from[1];
    // sqrt, not hypot: hypot is a libm call and the values here are small.
    let d = (dx * dx + dy * dy).sqrt();
    if d <= step {
        to
    } else {
        [from[0] + dx * step / d, from[1] + dy * step / d]
    }
}

pub(crate) fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]) * (a[0] - b[0]) + (a[1] - b[1]) * (a[1] - b[1])).sqrt()
}

/// Converts a cell-coordinate path to a [`Plan`], pinning the exact world start and goal.
pub(crate) fn finish(problem: &Problem, cells: &[[f64; 2]], checks: u64, iterations: u64) -> Plan {
    let mut waypoints: Vec<Point> = cells.iter().map(|&c| problem.grid.to_world(c)).collect();
    if let Some(first) = waypoints.first_mut() {
        *first = problem.start;
    }
    if let Some(last) = waypoints.last_mut() {
        *last = problem.goal;
    }
    Plan {
        length_m: polyline_length(&waypoints),
        waypoints,
        checks,
        iterations,
    }
}

/// The trivial plan for start == goal.
pub(crate) fn same_point(problem: &Problem) -> Option<Plan> {
    (problem.start == problem.goal).then(|| Plan {
        waypoints: vec![problem.start, problem.goal],
        length_m: 0.0,
        checks: 0,
        iterations: 0,
    })
}

/// RRT (Algorithm 1).
#[derive(Debug, Clone, Default)]
pub struct Rrt {
    /// Parameters.
    pub params: RrtParams,
}

impl Rrt {
    /// RRT with `params`.
    pub fn new(params: RrtParams) -> Self {
        Rrt { params }
    }
}

impl Planner for Rrt {
    fn name(&self) -> &str {
        "rrt"
    }

    fn plan(
        &mut self,
        problem: &Problem,
        rng: &mut ChaCha8Rng,
        budget: &Budget,
    ) -> Result<Plan, PlanError> {
        check_endpoints(problem)?;
        if let Some(p) = same_point(problem) {
            return Ok(p);
        }
        let (step, test) = self.params.resolve(problem)?;
        let g = problem.grid;
        let start = g.to_cellf(problem.start);
        let goal = g.to_cellf(problem.goal);
        let mut tree = Tree::new(problem, start);
        let mut checks = 0u64;
        for it in 1..=budget.max_iterations {
            let sample = if rng.random::<f64>() < self.params.goal_bias {
                goal
            } else {
                sample_uniform(problem, rng)
            };
            let Some((near, _)) = tree.index.nearest(sample) else {
                break;
            };
            let near_p = tree.index.point(near);
            let new = steer(near_p, sample, step);
            if !g.segment_free_c(near_p, new, &mut checks) {
                continue;
            }
            let id = tree.add(new, near);
            if dist(new, goal) <= test && g.segment_free_c(new, goal, &mut checks) {
                let mut path = tree.path_to(id);
                if new != goal {
                    path.push(goal);
                }
                return Ok(finish(problem, &path, checks, it));
            }
        }
        Err(PlanError::NoPath {
            disconnected: false,
        })
    }
}
