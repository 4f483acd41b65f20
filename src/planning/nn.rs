//! Nearest-neighbour and radius queries over tree nodes (cell coordinates): a forest of static
//! 2-d trees with sizes decreasing along the list (the Bentley-Saxe logarithmic method), so an
//! insertion costs amortised O(log^2 n) and a query O(log^2 n) whatever the points' layout
//! (a bucket grid degrades when a small tree is queried from far away, the usual RRT case).
//! Ties go to the lowest id, so results do not depend on the forest's shape.

/// Points with ids in insertion order.
#[derive(Debug, Clone)]
pub(crate) struct PointIndex {
    pts: Vec<[f64; 2]>,
    /// Each tree is a slice of ids in implicit k-d order: the middle element splits on axis
    /// `depth % 2`.
    trees: Vec<Vec<u32>>,
    /// Recent ids not yet in a tree (scanned linearly).
    buf: Vec<u32>,
}

/// Buffer size before the buffer becomes a tree.
const BUF: usize = 24;

impl PointIndex {
    /// An index over `[0, width) x [0, height)` (cell units; the bounds are only a hint).
    pub(crate) fn new(_width: f64, _height: f64) -> Self {
        PointIndex {
            pts: Vec::new(),
            trees: Vec::new(),
            buf: Vec::with_capacity(BUF),
        }
    }

    /// Adds a point; its id is the insertion order.
    pub(crate) fn insert(&mut self, p: [f64; 2]) -> u32 {
        let id = self.pts.len() as u32;
        self.pts.push(p);
        self.buf.push(id);
        if self.buf.len() >= BUF {
            let mut t = std::mem::take(&mut self.buf);
            while self.trees.last().is_some_and(|l| l.len() <= t.len()) {
                if let Some(l) = self.trees.pop() {
                    t.extend(l);
                }
            }
            build(&self.pts, &mut t, 0);
            self.trees.push(t);
            self.buf = Vec::with_capacity(BUF);
        }
        id
    }

    pub(crate) fn len(&self) -> usize {
        self.pts.len()
    }

    pub(crate) fn point(&self, id: u32) -> [f64; 2] {
        self.pts[id as usize]
    }

    /// The nearest stored point to `q` (lowest id on ties) and its squared distance.
    pub(crate) fn nearest(&self, q: [f64; 2]) -> Option<(u32, f64)> {
        if self.pts.is_empty() {
            return None;
        }
        let mut best = (u32::MAX, f64::INFINITY);
        for &id in &self.buf {
            consider(&self.pts, id, q, &mut best);
        }
        for t in &self.trees {
            nn(&self.pts, t, 0, q, &mut best);
        }
        Some(best)
    }

    /// Ids of all points within `r` of `q` (appended to `out`).
    pub(crate) fn within(&self, q: [f64; 2], r: f64, out: &mut Vec<u32>) {
        let r2 = r * r;
        for &id in &self.buf {
            if d2(self.pts[id as usize], q) <= r2 {
                out.push(id);
            }
        }
        for t in &self.trees {
            range(&self.pts, t, 0, q, r, r2, out);
        }
    }
}

#[inline]
fn d2(p: [f64; 2], q: [f64; 2]) -> f64 {
    (p[0] - q[0]) * (p[0] - q[0]) + (p[1] - q[1]) * (p[1] - q[1])
}

#[inline]
fn consider(pts: &[[f64; 2]], id: u32, q: [f64; 2], best: &mut (u32, f64)) {
    let d = d2(pts[id as usize], q);
    if d < best.1 || (d == best.1 && id < best.0) {
        *best = (id, d);
    }
}

fn build(pts: &[[f64; 2]], ids: &mut [u32], depth: usize) {
    if ids.len() <= 1 {
        return;
    }
    let mid = ids.len() / 2;
    let axis = depth & 1;
    ids.select_nth_unstable_by(mid, |&a, &b| {
        pts[a as usize][axis]
            .total_cmp(&pts[b as usize][axis])
            .then(a.cmp(&b))
    });
    let (lo, hi) = ids.split_at_mut(mid);
    build(pts, lo, depth + 1);
    build(pts, &mut hi[1..], depth + 1);
}

fn nn(pts: &[[f64; 2]], ids: &[u32], depth: usize, q: [f64; 2], best: &mut (u32, f64)) {
    if ids.is_empty() {
        return;
    }
    let mid = ids.len() / 2;
    let id = ids[mid];
    consider(pts, id, q, best);
    let axis = depth & 1;
    let diff = q[axis] - pts[id as usize][axis];
    let (near, far) = if diff < 0.0 {
        (&ids[..mid], &ids[mid + 1..])
    } else {
        (&ids[mid + 1..], &ids[..mid])
    };
    nn(pts, near, depth + 1, q, best);
    // `<=` keeps equal-distance candidates reachable for the lowest-id tie rule.
    if diff * diff <= best.1 {
        nn(pts, far, depth + 1, q, best);
    }
}

fn range(
    pts: &[[f64; 2]],
    ids: &[u32],
    depth: usize,
    q: [f64; 2],
    r: f64,
    r2: f64,
    out: &mut Vec<u32>,
) {
    if ids.is_empty() {
        return;
    }
    let mid = ids.len() / 2;
    let id = ids[mid];
    let p = pts[id as usize];
    if d2(p, q) <= r2 {
        out.push(id);
    }
    let axis = depth & 1;
    let diff = q[axis] - p[axis];
    if diff <= r {
        range(pts, &ids[..mid], depth + 1, q, r, r2, out);
    }
    if diff >= -r {
        range(pts, &ids[mid + 1..], depth + 1, q, r, r2, out);
    }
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
            // Clustered points stress the ring search.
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
            let want = pts
                .iter()
                .filter(|p| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) <= 900.0)
                .count();
            assert_eq!(got.len(), want);
        }
        assert_eq!(idx.len(), 600);
    }
}
