//! RRT* (Karaman and Frazzoli 2011): RRT whose new nodes pick the cheapest free parent among
//! their neighbours and then rewire the neighbours through themselves. Returns at the first
//! solution, or keeps refining for `Budget::refine_iterations` more iterations and returns the
//! cheapest solution found.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::rrt::{RrtParams, Tree, dist, finish, same_point, sample_uniform, steer};
use super::validate::check_endpoints;
use super::{Budget, Plan, PlanError, Planner, Problem};

/// RRT* parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct RrtStarParams {
    /// Step, test range and goal bias.
    pub rrt: RrtParams,
    /// Multiplier on the theoretical rewiring radius gamma* (OMPL's rewire factor), > 0; 1.1.
    pub rewire_factor: f64,
}

impl Default for RrtStarParams {
    fn default() -> Self {
        RrtStarParams {
            rrt: RrtParams::default(),
            rewire_factor: 1.1,
        }
    }
}

/// RRT*.
#[derive(Debug, Clone, Default)]
pub struct RrtStar {
    /// Parameters.
    pub params: RrtStarParams,
}

impl RrtStar {
    /// RRT* with `params`.
    pub fn new(params: RrtStarParams) -> Self {
        RrtStar { params }
    }
}

impl Planner for RrtStar {
    fn name(&self) -> &str {
        "rrt-star"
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
        let (step, test) = self.params.rrt.resolve(problem)?;
        let g = problem.grid;
        let start = g.to_cellf(problem.start);
        let goal = g.to_cellf(problem.goal);
        let mut tree = Tree::new(problem, start);
        let mut cost = vec![0.0f64];
        let mut children: Vec<Vec<u32>> = vec![Vec::new()];
        let mut checks = 0u64;
        // gamma* = 2 (1 + 1/d)^(1/d) (mu(X) / zeta_d)^(1/d) with d = 2, mu = the grid area.
        let area = (g.width() * g.height()) as f64;
        let gamma =
            self.params.rewire_factor * 2.0 * 1.5f64.sqrt() * (area / std::f64::consts::PI).sqrt();
        // (node next to the goal, its distance to the goal)
        let mut goal_links: Vec<(u32, f64)> = Vec::new();
        let mut first_at: Option<u64> = None;
        let mut near = Vec::new();
        let mut cand: Vec<(f64, u32)> = Vec::new();
        let mut stack = Vec::new();
        let mut it = 0u64;
        while it < budget.max_iterations {
            it += 1;
            if let Some(f) = first_at
                && it > f + budget.refine_iterations
            {
                break;
            }
            let sample = if rng.random::<f64>() < self.params.rrt.goal_bias {
                goal
            } else {
                sample_uniform(problem, rng)
            };
            let Some((nearest, _)) = tree.index.nearest(sample) else {
                break;
            };
            let near_p = tree.index.point(nearest);
            let new = steer(near_p, sample, step);
            if new == near_p || !g.segment_free_c(near_p, new, &mut checks) {
                continue;
            }
            let n = tree.index.len() as f64 + 1.0;
            let r = (gamma * (n.ln() / n).sqrt()).min(step);
            near.clear();
            tree.index.within(new, r, &mut near);
            // Choose the parent: cheapest total cost first, the first free one wins.
            cand.clear();
            cand.extend(
                near.iter()
                    .map(|&i| (cost[i as usize] + dist(tree.index.point(i), new), i)),
            );
            // Ids are unique, so the order is total and an unstable sort gives the same result.
            cand.sort_unstable_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
            let mut parent = (cost[nearest as usize] + dist(near_p, new), nearest);
            for &(c, i) in &cand {
                if c >= parent.0 {
                    break;
                }
                if i == nearest || g.segment_free_c(tree.index.point(i), new, &mut checks) {
                    parent = (c, i);
                    break;
                }
            }
            let id = tree.add(new, parent.1);
            cost.push(parent.0);
            children.push(Vec::new());
            children[parent.1 as usize].push(id);
            // Rewire the neighbours through the new node.
            for &i in &near {
                if i == parent.1 {
                    continue;
                }
                let pi = tree.index.point(i);
                let c = parent.0 + dist(new, pi);
                if c + 1e-12 < cost[i as usize] && g.segment_free_c(new, pi, &mut checks) {
                    let old = tree.parent[i as usize];
                    children[old as usize].retain(|&x| x != i);
                    tree.parent[i as usize] = id;
                    children[id as usize].push(i);
                    let delta = cost[i as usize] - c;
                    stack.clear();
                    stack.push(i);
                    while let Some(k) = stack.pop() {
                        cost[k as usize] -= delta;
                        stack.extend_from_slice(&children[k as usize]);
                    }
                }
            }
            let dg = dist(new, goal);
            if dg <= test && g.segment_free_c(new, goal, &mut checks) {
                goal_links.push((id, dg));
                if first_at.is_none() {
                    first_at = Some(it);
                    if budget.refine_iterations == 0 {
                        break;
                    }
                }
            }
        }
        let best = goal_links
            .iter()
            .min_by(|x, y| (cost[x.0 as usize] + x.1).total_cmp(&(cost[y.0 as usize] + y.1)));
        match best {
            Some(&(id, _)) => {
                let mut path = tree.path_to(id);
                if *path.last().unwrap_or(&start) != goal {
                    path.push(goal);
                }
                Ok(finish(problem, &path, checks, it))
            }
            None => Err(PlanError::NoPath {
                disconnected: false,
            }),
        }
    }
}
