//! A 2D pose graph over the mapper's keyframes and its Gauss-Newton optimiser on SE(2)
//! (Grisetti et al. 2010, "A tutorial on graph-based SLAM", Sec. IV and the 2D Jacobians of
//! its appendix).
//!
//! Nodes are keyframe poses; an [`Edge`] says where node `to` is seen from node `from` (a
//! sequential scan-match or a loop closure), with an information matrix; a heading prior pulls
//! one node's yaw toward an absolute heading (the autopilot's). Node 0 is held fixed: it anchors
//! the frame. The normal equations are block-sparse (one 3 x 3 block per node and per edge), so
//! each Gauss-Newton step is solved by sparse block elimination (a block LDL^T factorisation)
//! in a minimum-degree order, computed once per optimisation: a trajectory's graph is a chain
//! with a few loop edges, whose elimination creates little fill, so a few thousand nodes take
//! milliseconds (conjugate gradients, used before, needed thousands of iterations on long loops).

use super::pose::{compose, inverse, wrap};
use crate::msg::Pose2;
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use std::collections::{BTreeMap, BTreeSet};

/// A relative-pose constraint between two nodes.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Edge {
    /// The node the measurement is expressed in.
    pub from: usize,
    /// The node that is measured.
    pub to: usize,
    /// Pose of `to` in the frame of `from`.
    pub measurement: Pose2,
    /// Information (inverse covariance) of the measurement, in (x, y, yaw) of `from`'s frame.
    pub information: Matrix3<f64>,
}

/// An absolute heading prior on one node.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct HeadingPrior {
    /// The node.
    pub node: usize,
    /// The heading, radians (CCW from east).
    pub yaw: f64,
    /// Information, 1/rad^2 (1 / sigma^2).
    pub information: f64,
}

/// What an optimisation did.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct OptimiseReport {
    /// Weighted squared error before.
    pub chi2_before: f64,
    /// Weighted squared error after.
    pub chi2_after: f64,
    /// Gauss-Newton iterations run.
    pub iterations: u32,
}

/// Diagonal information for standard deviations in metres (x, y) and radians (yaw).
pub fn information(sigma_xy_m: f64, sigma_yaw_rad: f64) -> Matrix3<f64> {
    let a = 1.0 / (sigma_xy_m * sigma_xy_m).max(1e-12);
    let b = 1.0 / (sigma_yaw_rad * sigma_yaw_rad).max(1e-12);
    Matrix3::from_diagonal(&Vector3::new(a, a, b))
}

/// The pose graph. See the module doc.
#[derive(Clone, Debug, Default)]
pub struct PoseGraph {
    nodes: Vec<Pose2>,
    edges: Vec<Edge>,
    headings: Vec<HeadingPrior>,
}

fn rot(yaw: f64) -> Matrix2<f64> {
    let (s, c) = yaw.sin_cos();
    Matrix2::new(c, -s, s, c)
}

/// Error of an edge and its Jacobians with respect to the `from` and `to` poses.
fn linearise_edge(xi: Pose2, xj: Pose2, z: Pose2) -> (Vector3<f64>, Matrix3<f64>, Matrix3<f64>) {
    let ri_t = rot(xi.yaw).transpose();
    let rz_t = rot(z.yaw).transpose();
    let dt = Vector2::new(xj.x - xi.x, xj.y - xi.y);
    let et = rz_t * (ri_t * dt - Vector2::new(z.x, z.y));
    let e = Vector3::new(et.x, et.y, wrap(xj.yaw - xi.yaw - z.yaw));
    let (s, c) = xi.yaw.sin_cos();
    let dri_t = Matrix2::new(-s, c, -c, -s);
    let a_t = -rz_t * ri_t;
    let a_th = rz_t * dri_t * dt;
    let b_t = rz_t * ri_t;
    let a = Matrix3::new(
        a_t[(0, 0)],
        a_t[(0, 1)],
        a_th.x,
        a_t[(1, 0)],
        a_t[(1, 1)],
        a_th.y,
        0.0,
        0.0,
        -1.0,
    );
    let b = Matrix3::new(
        b_t[(0, 0)],
        b_t[(0, 1)],
        0.0,
        b_t[(1, 0)],
        b_t[(1, 1)],
        0.0,
        0.0,
        0.0,
        1.0,
    );
    (e, a, b)
}

impl PoseGraph {
    /// An empty graph.
    pub fn new() -> Self {
        PoseGraph::default()
    }

    /// Adds a node; returns its index.
    pub fn add_node(&mut self, pose: Pose2) -> usize {
        self.nodes.push(pose);
        self.nodes.len() - 1
    }

    /// Adds an edge; false (and nothing added) if a node index is out of range or the two are
    /// the same node.
    pub fn add_edge(&mut self, edge: Edge) -> bool {
        let n = self.nodes.len();
        if edge.from >= n || edge.to >= n || edge.from == edge.to {
            return false;
        }
        self.edges.push(edge);
        true
    }

    /// Adds a heading prior; false if the node is out of range or the information is not a
    /// positive finite number.
    pub fn add_heading(&mut self, prior: HeadingPrior) -> bool {
        if prior.node >= self.nodes.len()
            || !(prior.information.is_finite() && prior.information > 0.0)
        {
            return false;
        }
        self.headings.push(prior);
        true
    }

    /// Node poses.
    pub fn nodes(&self) -> &[Pose2] {
        &self.nodes
    }

    /// Edges.
    pub fn edges(&self) -> &[Edge] {
        &self.edges
    }

    /// The weighted squared error of all constraints.
    pub fn chi2(&self) -> f64 {
        let mut sum = 0.0;
        for e in &self.edges {
            let (r, _, _) = linearise_edge(self.nodes[e.from], self.nodes[e.to], e.measurement);
            sum += (r.transpose() * e.information * r)[(0, 0)];
        }
        for h in &self.headings {
            let r = wrap(self.nodes[h.node].yaw - h.yaw);
            sum += r * r * h.information;
        }
        sum
    }

    /// Runs up to `iterations` Gauss-Newton steps (node 0 fixed); stops early when the largest
    /// pose change of a step is below 1e-6 (m or rad).
    pub fn optimise(&mut self, iterations: u32) -> OptimiseReport {
        let chi2_before = self.chi2();
        let mut done = 0;
        let n = self.nodes.len();
        if n >= 2 {
            let order = self.elimination_order();
            for _ in 0..iterations {
                done += 1;
                let step = self.gauss_newton_step(&order);
                let mut largest: f64 = 0.0;
                for (k, p) in self.nodes.iter_mut().enumerate().skip(1) {
                    let d = Vector3::new(step[3 * k], step[3 * k + 1], step[3 * k + 2]);
                    if !d.iter().all(|v| v.is_finite()) {
                        continue;
                    }
                    p.x += d.x;
                    p.y += d.y;
                    p.yaw = wrap(p.yaw + d.z);
                    largest = largest.max(d.amax());
                }
                if largest < 1e-6 {
                    break;
                }
            }
        }
        OptimiseReport {
            chi2_before,
            chi2_after: self.chi2(),
            iterations: done,
        }
    }

    /// The nodes but node 0 in a minimum-degree elimination order of the graph's structure
    /// (ties to the lowest index, so the order is deterministic).
    fn elimination_order(&self) -> Vec<usize> {
        let n = self.nodes.len();
        let mut adj: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); n];
        for e in &self.edges {
            if e.from != 0 && e.to != 0 {
                adj[e.from].insert(e.to);
                adj[e.to].insert(e.from);
            }
        }
        let mut queue: BTreeSet<(usize, usize)> = (1..n).map(|k| (adj[k].len(), k)).collect();
        let mut order = Vec::with_capacity(n.saturating_sub(1));
        while let Some((_, v)) = queue.pop_first() {
            order.push(v);
            let nb: Vec<usize> = std::mem::take(&mut adj[v]).into_iter().collect();
            for &a in &nb {
                queue.remove(&(adj[a].len(), a));
                adj[a].remove(&v);
                for &b in &nb {
                    if b != a {
                        adj[a].insert(b);
                    }
                }
                queue.insert((adj[a].len(), a));
            }
        }
        order
    }

    /// Builds the normal equations at the current poses and solves `H dx = -b` for all nodes
    /// but node 0 (whose entries stay zero), eliminating the nodes in `order`.
    fn gauss_newton_step(&self, order: &[usize]) -> Vec<f64> {
        let n = self.nodes.len();
        let mut diag = vec![Matrix3::<f64>::zeros(); n];
        let mut off: Blocks = BTreeMap::new();
        let mut b = vec![Vector3::<f64>::zeros(); n];
        for e in &self.edges {
            let (r, a, bj) = linearise_edge(self.nodes[e.from], self.nodes[e.to], e.measurement);
            let o = e.information;
            diag[e.from] += a.transpose() * o * a;
            diag[e.to] += bj.transpose() * o * bj;
            let hij = a.transpose() * o * bj;
            if e.from < e.to {
                *off.entry((e.from, e.to)).or_insert_with(Matrix3::zeros) += hij;
            } else {
                *off.entry((e.to, e.from)).or_insert_with(Matrix3::zeros) += hij.transpose();
            }
            b[e.from] += a.transpose() * o * r;
            b[e.to] += bj.transpose() * o * r;
        }
        for h in &self.headings {
            let r = wrap(self.nodes[h.node].yaw - h.yaw);
            diag[h.node][(2, 2)] += h.information;
            b[h.node].z += h.information * r;
        }
        // Node 0 is fixed: its row and column drop out of the system.
        off.retain(|&(i, _), _| i != 0);
        let rhs: Vec<Vector3<f64>> = b.iter().map(|v| -v).collect();
        let x = solve_block_sparse(diag, off, rhs, order);
        x.iter().flat_map(|v| [v.x, v.y, v.z]).collect()
    }
}

/// Upper off-diagonal blocks of a symmetric block matrix: `(i, j)` with `i < j` holds `H_ij`.
type Blocks = BTreeMap<(usize, usize), Matrix3<f64>>;

/// Solves the symmetric block system with diagonal blocks `diag`, off-diagonal blocks `off` and
/// right-hand side `rhs` for the unknowns in `order` (the others stay zero and must not be
/// coupled to them), by block Gaussian elimination in that order. A pivot block that cannot be
/// inverted (a node with no constraint on some axis) gets a zero step, as the block-Jacobi
/// preconditioner of the iterative solver this replaces did.
fn solve_block_sparse(
    mut diag: Vec<Matrix3<f64>>,
    mut off: Blocks,
    mut rhs: Vec<Vector3<f64>>,
    order: &[usize],
) -> Vec<Vector3<f64>> {
    let n = diag.len();
    let key = |i: usize, j: usize| if i < j { (i, j) } else { (j, i) };
    let mut nbrs: Vec<Vec<usize>> = vec![Vec::new(); n];
    for &(i, j) in off.keys() {
        nbrs[i].push(j);
        nbrs[j].push(i);
    }
    let mut done = vec![false; n];
    // Per eliminated node: its inverse pivot and (neighbour u, H_uv) at its elimination.
    type Factor = (usize, Matrix3<f64>, Vec<(usize, Matrix3<f64>)>);
    let mut factors: Vec<Factor> = Vec::with_capacity(order.len());
    for &v in order {
        done[v] = true;
        let dinv = (diag[v] + Matrix3::identity() * 1e-9)
            .try_inverse()
            .filter(|m| m.iter().all(|x| x.is_finite()))
            .unwrap_or_else(Matrix3::zeros);
        let mut adjacent = std::mem::take(&mut nbrs[v]);
        adjacent.sort_unstable();
        adjacent.dedup();
        let mut col: Vec<(usize, Matrix3<f64>)> = Vec::with_capacity(adjacent.len());
        for u in adjacent {
            if done[u] {
                continue;
            }
            if let Some(m) = off.remove(&key(u, v)) {
                col.push((u, if u < v { m } else { m.transpose() }));
            }
        }
        // The Schur complement onto the remaining neighbours: H_ac -= H_av D^-1 H_vc.
        let rv = rhs[v];
        for (ai, &(a, h_av)) in col.iter().enumerate() {
            let t = h_av * dinv;
            diag[a] -= t * h_av.transpose();
            rhs[a] -= t * rv;
            for &(c, h_cv) in &col[ai + 1..] {
                let fill = t * h_cv.transpose();
                let entry = off.entry(key(a, c)).or_insert_with(|| {
                    nbrs[a].push(c);
                    nbrs[c].push(a);
                    Matrix3::zeros()
                });
                if a < c {
                    *entry -= fill;
                } else {
                    *entry -= fill.transpose();
                }
            }
        }
        factors.push((v, dinv, col));
    }
    let mut x = vec![Vector3::zeros(); n];
    for (v, dinv, col) in factors.iter().rev() {
        let mut r = rhs[*v];
        for (u, h_uv) in col {
            r -= h_uv.transpose() * x[*u];
        }
        x[*v] = dinv * r;
    }
    x
}

/// The relative pose of `to` seen from `from` (the measurement an edge between them would have
/// if both poses were exact).
pub fn between(from: Pose2, to: Pose2) -> Pose2 {
    compose(inverse(from), to)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn p(x: f64, y: f64, yaw: f64) -> Pose2 {
        Pose2 { x, y, yaw }
    }

    /// A square loop driven with odometry whose yaw drifts; one loop closure pulls the graph
    /// back onto the truth.
    #[test]
    fn loop_closure_removes_drift_on_a_square() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        // Truth: 4 sides of 10 steps of 1 m, turning 90 degrees at each corner.
        let mut truth = vec![p(0.0, 0.0, 0.0)];
        for k in 0..40 {
            let turn = if k % 10 == 9 {
                std::f64::consts::FRAC_PI_2
            } else {
                0.0
            };
            let last = *truth.last().unwrap_or(&p(0.0, 0.0, 0.0));
            truth.push(compose(last, p(1.0, 0.0, turn)));
        }
        let mut g = PoseGraph::new();
        let mut est = truth[0];
        g.add_node(est);
        let info = information(0.02, 0.01);
        for k in 1..truth.len() {
            let mut z = between(truth[k - 1], truth[k]);
            z.x += rng.random_range(-0.01..0.01);
            z.yaw += 0.01; // a steady yaw drift
            est = compose(est, z);
            g.add_node(est);
            assert!(g.add_edge(Edge {
                from: k - 1,
                to: k,
                measurement: z,
                information: info,
            }));
        }
        let last = truth.len() - 1;
        let drift = |g: &PoseGraph| {
            (0..truth.len())
                .map(|k| {
                    let (a, b) = (g.nodes()[k], truth[k]);
                    ((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt()
                })
                .fold(0.0, f64::max)
        };
        let before = drift(&g);
        assert!(before > 1.0, "{before}");
        // The last pose is the first one again: a loop closure between them.
        assert!(g.add_edge(Edge {
            from: 0,
            to: last,
            measurement: between(truth[0], truth[last]),
            information: information(0.02, 0.005),
        }));
        let r = g.optimise(10);
        let after = drift(&g);
        assert!(r.chi2_after < 0.01 * r.chi2_before, "{r:?}");
        assert!(after < 0.15, "max error {after} (before {before})");
        assert_eq!(g.nodes()[0], truth[0], "node 0 is fixed");
        // Bad edges are refused.
        assert!(!g.add_edge(Edge {
            from: 3,
            to: 3,
            measurement: p(0.0, 0.0, 0.0),
            information: info,
        }));
        assert!(!g.add_heading(HeadingPrior {
            node: 999,
            yaw: 0.0,
            information: 1.0,
        }));
    }

    #[test]
    fn heading_priors_remove_yaw_drift_without_a_loop() {
        let mut g = PoseGraph::new();
        let mut est = p(0.0, 0.0, 0.0);
        g.add_node(est);
        for k in 1..50 {
            // Straight east in truth; the odometry turns left 0.005 rad per step.
            let z = p(0.5, 0.0, 0.005);
            est = compose(est, z);
            g.add_node(est);
            g.add_edge(Edge {
                from: k - 1,
                to: k,
                measurement: z,
                information: information(0.01, 0.01),
            });
            g.add_heading(HeadingPrior {
                node: k,
                yaw: 0.0,
                information: 1.0 / (0.005f64 * 0.005),
            });
        }
        let before = g.nodes()[49];
        assert!(before.y > 1.0, "{before:?}");
        g.optimise(10);
        let after = g.nodes()[49];
        assert!(after.yaw.abs() < 0.01 && after.y.abs() < 0.6, "{after:?}");
    }

    /// The sparse elimination solves a random coupled block system like a dense solve does.
    #[test]
    fn block_elimination_matches_a_dense_solve() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut g = PoseGraph::new();
        let n = 30;
        for k in 0..n {
            g.add_node(p(k as f64 * 0.5, rng.random_range(-0.1..0.1), 0.0));
        }
        let mut pairs: Vec<(usize, usize)> = (1..n).map(|k| (k - 1, k)).collect();
        pairs.extend([(0, 20), (5, 27), (12, 29), (3, 14), (17, 8)]);
        for (i, j) in pairs {
            let z = p(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.3..0.3),
            );
            g.add_edge(Edge {
                from: i,
                to: j,
                measurement: z,
                information: information(0.05, 0.02),
            });
        }
        g.add_heading(HeadingPrior {
            node: 9,
            yaw: 0.2,
            information: 100.0,
        });
        let order = g.elimination_order();
        assert_eq!(order.len(), n - 1);
        let step = g.gauss_newton_step(&order);
        // The same normal equations, dense, node 0 dropped.
        let m = 3 * n;
        let mut h = nalgebra::DMatrix::<f64>::zeros(m, m);
        let mut b = nalgebra::DVector::<f64>::zeros(m);
        for e in g.edges() {
            let (r, a, bj) = linearise_edge(g.nodes()[e.from], g.nodes()[e.to], e.measurement);
            let o = e.information;
            let (i, j) = (3 * e.from, 3 * e.to);
            let blocks = [
                (i, i, a.transpose() * o * a),
                (j, j, bj.transpose() * o * bj),
                (i, j, a.transpose() * o * bj),
                (j, i, bj.transpose() * o * a),
            ];
            for (r0, c0, blk) in blocks {
                let mut view = h.view_mut((r0, c0), (3, 3));
                view += blk;
            }
            let mut bi = b.rows_mut(i, 3);
            bi += a.transpose() * o * r;
            let mut bjv = b.rows_mut(j, 3);
            bjv += bj.transpose() * o * r;
        }
        h[(27 + 2, 27 + 2)] += 100.0;
        b[27 + 2] += 100.0 * wrap(g.nodes()[9].yaw - 0.2);
        let hr = h.view((3, 3), (m - 3, m - 3)).into_owned();
        let br = -b.rows(3, m - 3).into_owned();
        let x = hr.lu().solve(&br).expect("solvable");
        assert!(step[..3].iter().all(|v| *v == 0.0));
        for k in 0..m - 3 {
            assert!(
                (step[k + 3] - x[k]).abs() < 1e-6 * (1.0 + x[k].abs()),
                "{k}: {} vs {}",
                step[k + 3],
                x[k]
            );
        }
    }
}
