//! Nearest-neighbour and radius queries over tree nodes (cell coordinates): one bucket k-d tree
//! over the map (PR style: a full leaf splits at the midpoint of the longer side of its cell), so
//! an insertion walks one root-to-leaf path and never rebuilds, and a query descends nearest child
//! first and prunes every subtree whose cell is farther than the best point so far (the exact
//! box distance, Arya and Mount's incremental offsets). Midpoint splits adapt to the tree's
//! layout without rebalancing; a query far from every point (the usual RRT case in a maze) still
//! visits only the cells along the point set's near boundary. Ties go to the lowest id, so
//! results do not depend on the tree's shape.

/// Points per leaf before it splits.
const LEAF: u32 = 16;
/// Depth below which leaves stop splitting and grow instead (cells 2^-20 of the map wide; only
/// reached with many coincident points).
const MAX_DEPTH: u32 = 40;

#[derive(Debug, Clone, Copy)]
enum Node {
    /// Entries `start..start + len` of `PointIndex::slots`, room for `cap`.
    Leaf { start: u32, len: u32, cap: u32 },
    /// Points with `p[axis] < split` go to `kids[0]`, the rest to `kids[1]`.
    Inner {
        axis: u8,
        split: f64,
        kids: [u32; 2],
    },
}

/// Points with ids in insertion order.
#[derive(Debug, Clone)]
pub(crate) struct PointIndex {
    pts: Vec<[f64; 2]>,
    nodes: Vec<Node>,
    /// Leaf contents (point, id), each leaf a contiguous run.
    slots: Vec<([f64; 2], u32)>,
    /// The root cell: the hinted bounds grown to hold every point.
    lo: [f64; 2],
    hi: [f64; 2],
}

impl PointIndex {
    /// An index over `[0, width) x [0, height)` (cell units; points outside are fine, the bounds
    /// only place the first splits).
    pub(crate) fn new(width: f64, height: f64) -> Self {
        PointIndex {
            pts: Vec::new(),
            nodes: vec![Node::Leaf {
                start: 0,
                len: 0,
                cap: LEAF,
            }],
            slots: vec![([0.0; 2], 0); LEAF as usize],
            lo: [0.0; 2],
            hi: [width.max(1.0), height.max(1.0)],
        }
    }

    /// Adds a point; its id is the insertion order.
    pub(crate) fn insert(&mut self, p: [f64; 2]) -> u32 {
        let id = self.pts.len() as u32;
        self.pts.push(p);
        for (a, &v) in p.iter().enumerate() {
            self.lo[a] = self.lo[a].min(v);
            self.hi[a] = self.hi[a].max(v);
        }
        let (mut lo, mut hi) = (self.lo, self.hi);
        let mut n = 0usize;
        let mut depth = 0u32;
        loop {
            match self.nodes[n] {
                Node::Inner { axis, split, kids } => {
                    let a = axis as usize;
                    if p[a] < split {
                        hi[a] = split;
                        n = kids[0] as usize;
                    } else {
                        lo[a] = split;
                        n = kids[1] as usize;
                    }
                    depth += 1;
                }
                Node::Leaf { start, len, cap } if len < cap => {
                    self.slots[(start + len) as usize] = (p, id);
                    self.nodes[n] = Node::Leaf {
                        start,
                        len: len + 1,
                        cap,
                    };
                    return id;
                }
                Node::Leaf { start, len, cap } if depth >= MAX_DEPTH => {
                    // Coincident points: move the run to the end with twice the room.
                    let s = self.slots.len() as u32;
                    self.slots
                        .extend_from_within(start as usize..(start + len) as usize);
                    self.slots
                        .resize(self.slots.len() + cap as usize, ([0.0; 2], 0));
                    self.nodes[n] = Node::Leaf {
                        start: s,
                        len,
                        cap: 2 * cap,
                    };
                }
                Node::Leaf { start, len, cap } => {
                    // Split at the midpoint of the cell's longer side; the run stays with the
                    // low child and the high child gets a fresh one.
                    let a = usize::from(hi[1] - lo[1] > hi[0] - lo[0]);
                    let split = 0.5 * (lo[a] + hi[a]);
                    let s1 = self.slots.len() as u32;
                    self.slots
                        .resize(self.slots.len() + cap as usize, ([0.0; 2], 0));
                    let (mut l0, mut l1) = (0u32, 0u32);
                    for k in 0..len {
                        let e = self.slots[(start + k) as usize];
                        if e.0[a] < split {
                            self.slots[(start + l0) as usize] = e;
                            l0 += 1;
                        } else {
                            self.slots[(s1 + l1) as usize] = e;
                            l1 += 1;
                        }
                    }
                    let k0 = self.nodes.len() as u32;
                    self.nodes.push(Node::Leaf {
                        start,
                        len: l0,
                        cap,
                    });
                    self.nodes.push(Node::Leaf {
                        start: s1,
                        len: l1,
                        cap,
                    });
                    self.nodes[n] = Node::Inner {
                        axis: a as u8,
                        split,
                        kids: [k0, k0 + 1],
                    };
                }
            }
        }
    }

    pub(crate) fn len(&self) -> usize {
        self.pts.len()
    }

    pub(crate) fn point(&self, id: u32) -> [f64; 2] {
        self.pts[id as usize]
    }

    /// Offset of `q` from the root cell along each axis (0 inside).
    fn root_offset(&self, q: [f64; 2]) -> [f64; 2] {
        let mut off = [0.0; 2];
        for a in 0..2 {
            if q[a] < self.lo[a] {
                off[a] = q[a] - self.lo[a];
            } else if q[a] > self.hi[a] {
                off[a] = q[a] - self.hi[a];
            }
        }
        off
    }

    /// The nearest stored point to `q` (lowest id on ties) and its squared distance.
    pub(crate) fn nearest(&self, q: [f64; 2]) -> Option<(u32, f64)> {
        if self.pts.is_empty() {
            return None;
        }
        let mut best = (u32::MAX, f64::INFINITY);
        self.nn(0, q, self.root_offset(q), &mut best);
        Some(best)
    }

    /// Nearest-child-first descent. `off[a]` is the offset of `q` from node `n`'s cell along
    /// axis `a`; the squared box distance is summed from the offsets (not updated
    /// incrementally): rounding is monotone, so it never exceeds a point's computed distance,
    /// and `<=` keeps equal-distance candidates reachable for the lowest-id tie rule.
    fn nn(&self, n: usize, q: [f64; 2], mut off: [f64; 2], best: &mut (u32, f64)) {
        match self.nodes[n] {
            Node::Leaf { start, len, .. } => {
                for &(p, id) in &self.slots[start as usize..(start + len) as usize] {
                    let d = d2(p, q);
                    if d < best.1 || (d == best.1 && id < best.0) {
                        *best = (id, d);
                    }
                }
            }
            Node::Inner { axis, split, kids } => {
                let a = axis as usize;
                let diff = q[a] - split;
                let (near, far) = if diff < 0.0 {
                    (kids[0], kids[1])
                } else {
                    (kids[1], kids[0])
                };
                self.nn(near as usize, q, off, best);
                // The far cell begins at the split: at least |diff| away along `a` (when `q`
                // is already outside this cell along `a`, |diff| is the larger offset).
                off[a] = diff;
                if off[0] * off[0] + off[1] * off[1] <= best.1 {
                    self.nn(far as usize, q, off, best);
                }
            }
        }
    }

    /// Ids of all points within `r` of `q`, appended to `out` in increasing id order (so
    /// callers that act on them in turn do not depend on the tree's shape).
    pub(crate) fn within(&self, q: [f64; 2], r: f64, out: &mut Vec<u32>) {
        if self.pts.is_empty() {
            return;
        }
        let first = out.len();
        self.range(0, q, r * r, self.root_offset(q), out);
        out[first..].sort_unstable();
    }

    fn range(&self, n: usize, q: [f64; 2], r2: f64, mut off: [f64; 2], out: &mut Vec<u32>) {
        if off[0] * off[0] + off[1] * off[1] > r2 {
            return;
        }
        match self.nodes[n] {
            Node::Leaf { start, len, .. } => {
                for &(p, id) in &self.slots[start as usize..(start + len) as usize] {
                    if d2(p, q) <= r2 {
                        out.push(id);
                    }
                }
            }
            Node::Inner { axis, split, kids } => {
                let a = axis as usize;
                let diff = q[a] - split;
                let (near, far) = if diff < 0.0 {
                    (kids[0], kids[1])
                } else {
                    (kids[1], kids[0])
                };
                self.range(near as usize, q, r2, off, out);
                off[a] = diff;
                self.range(far as usize, q, r2, off, out);
            }
        }
    }
}

#[inline]
fn d2(p: [f64; 2], q: [f64; 2]) -> f64 {
    (p[0] - q[0]) * (p[0] - q[0]) + (p[1] - q[1]) * (p[1] - q[1])
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn nearest_and_within_match_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut idx = PointIndex::new(500.0, 300.0);
        let mut pts = Vec::new();
        for n in 0..600 {
            // Clustered points make deep leaves next to empty cells.
            let p = if n % 3 == 0 {
                [rng.random_range(0.0..500.0), rng.random_range(0.0..300.0)]
            } else {
                [rng.random_range(0.0..40.0), rng.random_range(0.0..40.0)]
            };
            idx.insert(p);
            pts.push(p);
            let q = [rng.random_range(0.0..500.0), rng.random_range(0.0..300.0)];
            let (id, d) = idx.nearest(q).unwrap();
            let bd = pts
                .iter()
                .map(|p: &[f64; 2]| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2))
                .fold(f64::INFINITY, f64::min);
            assert_eq!(d, bd);
            let want_id = pts
                .iter()
                .position(|p: &[f64; 2]| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) == bd)
                .unwrap() as u32;
            assert_eq!(id, want_id);
            assert_eq!(idx.point(id), pts[id as usize]);
            let mut got = Vec::new();
            idx.within(q, 30.0, &mut got);
            let want: Vec<u32> = (0..pts.len() as u32)
                .filter(|&i| {
                    let p = pts[i as usize];
                    (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) <= 900.0
                })
                .collect();
            assert_eq!(got, want);
        }
        assert_eq!(idx.len(), 600);
    }

    #[test]
    fn coincident_and_out_of_bounds_points() {
        let mut idx = PointIndex::new(10.0, 10.0);
        // 200 copies of one point force leaves past the depth limit to grow instead of split.
        for _ in 0..200 {
            idx.insert([3.25, 4.5]);
        }
        idx.insert([-5.0, 20.0]);
        idx.insert([3.25, 4.75]);
        // Lowest id among the coincident points.
        assert_eq!(idx.nearest([3.0, 4.0]), Some((0, 0.25f64.powi(2) + 0.25)));
        assert_eq!(idx.nearest([-6.0, 21.0]).map(|x| x.0), Some(200));
        assert_eq!(idx.nearest([3.25, 4.7]).map(|x| x.0), Some(201));
        let mut got = Vec::new();
        idx.within([3.25, 4.5], 0.3, &mut got);
        assert_eq!(got, (0..200).chain([201]).collect::<Vec<u32>>());
        got.clear();
        idx.within([-5.0, 19.0], 1.0, &mut got);
        assert_eq!(got, vec![200]);
    }
}
