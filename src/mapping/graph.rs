//! A 2D pose graph over the mapper's keyframes and its Gauss-Newton optimiser on SE(2)
//! (Grisetti et al. 2010, "A tutorial on graph-based SLAM", Sec. IV and the 2D Jacobians of
//! its appendix).
//!
//! Nodes are keyframe poses; an [`Edge`] says where node `to` is seen from node `from` (a
//! sequential scan-match or a loop closure), with an information matrix; a heading prior pulls
//! one node's yaw toward an absolute heading (the autopilot's). Node 0 is held fixed: it anchors
//! the frame. The normal equations are block-sparse (one 3 x 3 block per node and per edge), so
//! each Gauss-Newton step is solved with block-Jacobi preconditioned conjugate gradients, which
//! touches only those blocks: a few hundred to a few thousand nodes take milliseconds.

use super::slam::{compose, inverse, wrap};
use crate::msg::Pose2;
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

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
            for _ in 0..iterations {
                done += 1;
                let step = self.gauss_newton_step();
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

    /// Builds the normal equations at the current poses and solves `H dx = -b` for all nodes
    /// but node 0 (whose entries stay zero).
    fn gauss_newton_step(&self) -> Vec<f64> {
        let n = self.nodes.len();
        let mut diag = vec![Matrix3::<f64>::zeros(); n];
        let mut off = Vec::with_capacity(self.edges.len());
        let mut b = vec![0.0; 3 * n];
        for e in &self.edges {
            let (r, a, bj) = linearise_edge(self.nodes[e.from], self.nodes[e.to], e.measurement);
            let o = e.information;
            diag[e.from] += a.transpose() * o * a;
            diag[e.to] += bj.transpose() * o * bj;
            off.push((e.from, e.to, a.transpose() * o * bj));
            let gi = a.transpose() * o * r;
            let gj = bj.transpose() * o * r;
            for k in 0..3 {
                b[3 * e.from + k] += gi[k];
                b[3 * e.to + k] += gj[k];
            }
        }
        for h in &self.headings {
            let r = wrap(self.nodes[h.node].yaw - h.yaw);
            diag[h.node][(2, 2)] += h.information;
            b[3 * h.node + 2] += h.information * r;
        }
        // Node 0 is fixed: its row and column drop out of the system.
        let rhs: Vec<f64> = b
            .iter()
            .enumerate()
            .map(|(i, v)| if i < 3 { 0.0 } else { -v })
            .collect();
        let precond: Vec<Matrix3<f64>> = diag
            .iter()
            .enumerate()
            .map(|(k, d)| {
                if k == 0 {
                    Matrix3::zeros()
                } else {
                    // A node with no constraint on some axis keeps a zero step there.
                    (d + Matrix3::identity() * 1e-9)
                        .try_inverse()
                        .unwrap_or_else(Matrix3::zeros)
                }
            })
            .collect();
        let matvec = |x: &[f64], y: &mut [f64]| {
            for (k, d) in diag.iter().enumerate() {
                let v = d * Vector3::new(x[3 * k], x[3 * k + 1], x[3 * k + 2]);
                y[3 * k..3 * k + 3].copy_from_slice(v.as_slice());
            }
            for &(i, j, hij) in &off {
                let xi = Vector3::new(x[3 * i], x[3 * i + 1], x[3 * i + 2]);
                let xj = Vector3::new(x[3 * j], x[3 * j + 1], x[3 * j + 2]);
                let yi = hij * xj;
                let yj = hij.transpose() * xi;
                for k in 0..3 {
                    y[3 * i + k] += yi[k];
                    y[3 * j + k] += yj[k];
                }
            }
            y[..3].fill(0.0);
        };
        let apply_precond = |r: &[f64], z: &mut [f64]| {
            for (k, m) in precond.iter().enumerate() {
                let v = m * Vector3::new(r[3 * k], r[3 * k + 1], r[3 * k + 2]);
                z[3 * k..3 * k + 3].copy_from_slice(v.as_slice());
            }
        };
        conjugate_gradients(&matvec, &apply_precond, &rhs, 10 * n + 50, 1e-12)
    }
}

/// Preconditioned conjugate gradients for a symmetric positive (semi)definite operator; stops
/// when the residual norm falls below `tol` times the right-hand side's, or after `max_iter`.
fn conjugate_gradients(
    a: &dyn Fn(&[f64], &mut [f64]),
    m_inv: &dyn Fn(&[f64], &mut [f64]),
    rhs: &[f64],
    max_iter: usize,
    tol: f64,
) -> Vec<f64> {
    let len = rhs.len();
    let dot = |u: &[f64], v: &[f64]| u.iter().zip(v).map(|(a, b)| a * b).sum::<f64>();
    let mut x = vec![0.0; len];
    let mut r = rhs.to_vec();
    let mut z = vec![0.0; len];
    m_inv(&r, &mut z);
    let mut p = z.clone();
    let mut ap = vec![0.0; len];
    let mut rz = dot(&r, &z);
    let stop = tol * dot(rhs, rhs).max(1e-300);
    for _ in 0..max_iter {
        if dot(&r, &r) <= stop {
            break;
        }
        a(&p, &mut ap);
        let pap = dot(&p, &ap);
        if pap.is_nan() || pap <= 0.0 {
            break;
        }
        let alpha = rz / pap;
        for i in 0..len {
            x[i] += alpha * p[i];
            r[i] -= alpha * ap[i];
        }
        m_inv(&r, &mut z);
        let rz_new = dot(&r, &z);
        let beta = rz_new / rz.max(1e-300);
        rz = rz_new;
        for i in 0..len {
            p[i] = z[i] + beta * p[i];
        }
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
}
