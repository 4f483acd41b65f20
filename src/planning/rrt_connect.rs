//! RRT-Connect (Kuffner and LaValle 2000): two trees, one from the start and one from the goal;
//! each iteration extends one tree a step towards a sample and greedily connects the other tree
//! to the new node, then the trees swap roles.

use rand_chacha::ChaCha8Rng;

use super::rrt::{RrtParams, Tree, dist, finish, same_point, sample_uniform, steer};
use super::validate::check_endpoints;
use super::{Budget, Plan, PlanError, Planner, Problem};

/// RRT-Connect. Uses `step_m` of [`RrtParams`]; goal bias and test range are not used.
#[derive(Debug, Clone, Default)]
pub struct RrtConnect {
    /// Parameters.
    pub params: RrtParams,
}

impl RrtConnect {
    /// RRT-Connect with `params`.
    pub fn new(params: RrtParams) -> Self {
        RrtConnect { params }
    }
}

enum Extend {
    Trapped,
    Advanced(u32),
    Reached(u32),
}

fn extend(
    problem: &Problem,
    tree: &mut Tree,
    target: [f64; 2],
    step: f64,
    checks: &mut u64,
) -> Extend {
    let Some((near, _)) = tree.index.nearest(target) else {
        return Extend::Trapped;
    };
    extend_from(problem, tree, near, target, step, checks)
}

/// [`extend`] from a known nearest node `near`.
fn extend_from(
    problem: &Problem,
    tree: &mut Tree,
    near: u32,
    target: [f64; 2],
    step: f64,
    checks: &mut u64,
) -> Extend {
    let near_p = tree.index.point(near);
    if near_p == target {
        return Extend::Reached(near);
    }
    let new = steer(near_p, target, step);
    if !problem.grid.segment_free_c(near_p, new, checks) {
        return Extend::Trapped;
    }
    let id = tree.add(new, near);
    if new == target {
        Extend::Reached(id)
    } else {
        Extend::Advanced(id)
    }
}

impl Planner for RrtConnect {
    fn name(&self) -> &str {
        "rrt-connect"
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
        let (step, _) = self.params.resolve(problem)?;
        let g = problem.grid;
        let start = g.to_cellf(problem.start);
        let goal = g.to_cellf(problem.goal);
        let mut trees = [Tree::new(problem, start), Tree::new(problem, goal)];
        let mut checks = 0u64;
        // trees[a] is extended towards the sample, trees[1 - a] connects.
        let mut a = 0usize;
        for it in 1..=budget.max_iterations {
            let sample = sample_uniform(problem, rng);
            let (ta, tb) = if a == 0 {
                let (x, y) = trees.split_at_mut(1);
                (&mut x[0], &mut y[0])
            } else {
                let (x, y) = trees.split_at_mut(1);
                (&mut y[0], &mut x[0])
            };
            let new_id = match extend(problem, ta, sample, step, &mut checks) {
                Extend::Trapped => {
                    a = 1 - a;
                    continue;
                }
                Extend::Advanced(id) | Extend::Reached(id) => id,
            };
            let new_p = ta.index.point(new_id);
            // After an advance the node just added is the nearest to new_p: it is one step
            // closer than the previous nearest, which was no farther than any other node. So the
            // connect loop needs one nearest-neighbour query, not one per step.
            let mut grown = extend(problem, tb, new_p, step, &mut checks);
            let joined = loop {
                match grown {
                    Extend::Trapped => break None,
                    Extend::Advanced(id) => {
                        grown = extend_from(problem, tb, id, new_p, step, &mut checks);
                    }
                    Extend::Reached(id) => break Some(id),
                }
            };
            if let Some(b_id) = joined {
                let mut pa = ta.path_to(new_id);
                let mut pb = tb.path_to(b_id);
                // Both paths end at new_p; drop the duplicate and put the start tree first.
                pb.pop();
                pb.reverse();
                pa.extend(pb);
                if a == 1 {
                    pa.reverse();
                }
                debug_assert!(dist(pa[0], start) == 0.0);
                return Ok(finish(problem, &pa, checks, it));
            }
            a = 1 - a;
        }
        Err(PlanError::NoPath {
            disconnected: false,
        })
    }
}
