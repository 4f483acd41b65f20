//! A bucket grid for nearest-neighbour and radius queries over tree nodes (cell coordinates).

/// Points stored in square buckets; queries search rings of buckets outward.
#[derive(Debug, Clone)]
pub(crate) struct PointIndex {
    bucket: f64,
    bw: usize,
    bh: usize,
    buckets: Vec<Vec<u32>>,
    pts: Vec<[f64; 2]>,
}

/// Below this many points a linear scan beats walking empty buckets.
const BRUTE_FORCE_BELOW: usize = 48;

impl PointIndex {
    /// An index over `[0, width) x [0, height)` (cell units).
    pub(crate) fn new(width: f64, height: f64) -> Self {
        // About 64 buckets along the longer side.
        let bucket = (width.max(height) / 64.0).max(1.0);
        let bw = (width / bucket).ceil().max(1.0) as usize;
        let bh = (height / bucket).ceil().max(1.0) as usize;
        PointIndex {
            bucket,
            bw,
            bh,
            buckets: vec![Vec::new(); bw * bh],
            pts: Vec::new(),
        }
    }

    fn bucket_of(&self, p: [f64; 2]) -> (usize, usize) {
        let bx = ((p[0] / self.bucket).max(0.0) as usize).min(self.bw - 1);
        let by = ((p[1] / self.bucket).max(0.0) as usize).min(self.bh - 1);
        (bx, by)
    }

    /// Adds a point; its id is the insertion order.
    pub(crate) fn insert(&mut self, p: [f64; 2]) -> u32 {
        let id = self.pts.len() as u32;
        self.pts.push(p);
        let (bx, by) = self.bucket_of(p);
        self.buckets[by * self.bw + bx].push(id);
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
        let consider = |id: u32, best: &mut (u32, f64)| {
            let p = self.pts[id as usize];
            let d = (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
            if d < best.1 || (d == best.1 && id < best.0) {
                *best = (id, d);
            }
        };
        if self.pts.len() < BRUTE_FORCE_BELOW {
            for id in 0..self.pts.len() as u32 {
                consider(id, &mut best);
            }
            return Some(best);
        }
        let (bx, by) = self.bucket_of(q);
        let max_ring = self.bw.max(self.bh);
        for k in 0..=max_ring {
            if k > 0 {
                // Lower bound on the distance from q to anything outside the (2k-1)^2 block.
                let x0 = (bx as f64 - (k - 1) as f64) * self.bucket;
                let x1 = (bx as f64 + k as f64) * self.bucket;
                let y0 = (by as f64 - (k - 1) as f64) * self.bucket;
                let y1 = (by as f64 + k as f64) * self.bucket;
                let m = (q[0] - x0).min(x1 - q[0]).min(q[1] - y0).min(y1 - q[1]).max(0.0);
                if m * m > best.1 {
                    break;
                }
            }
            self.for_ring(bx, by, k, |id| consider(id, &mut best));
        }
        Some(best)
    }

    /// Ids of all points within `r` of `q` (appended to `out`, ascending bucket order).
    pub(crate) fn within(&self, q: [f64; 2], r: f64, out: &mut Vec<u32>) {
        let r2 = r * r;
        let x0 = ((q[0] - r) / self.bucket).floor().max(0.0) as usize;
        let y0 = ((q[1] - r) / self.bucket).floor().max(0.0) as usize;
        let x1 = (((q[0] + r) / self.bucket).floor().max(0.0) as usize).min(self.bw - 1);
        let y1 = (((q[1] + r) / self.bucket).floor().max(0.0) as usize).min(self.bh - 1);
        for by in y0..=y1 {
            for bx in x0..=x1 {
                for &id in &self.buckets[by * self.bw + bx] {
                    let p = self.pts[id as usize];
                    if (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) <= r2 {
                        out.push(id);
                    }
                }
            }
        }
    }

    fn for_ring(&self, bx: usize, by: usize, k: usize, mut f: impl FnMut(u32)) {
        let (bx, by, k) = (bx as i64, by as i64, k as i64);
        let mut visit = |x: i64, y: i64| {
            if x >= 0 && y >= 0 && (x as usize) < self.bw && (y as usize) < self.bh {
                for &id in &self.buckets[y as usize * self.bw + x as usize] {
                    f(id);
                }
            }
        };
        if k == 0 {
            visit(bx, by);
            return;
        }
        for x in (bx - k)..=(bx + k) {
            visit(x, by - k);
            visit(x, by + k);
        }
        for y in (by - k + 1)..=(by + k - 1) {
            visit(bx - k, y);
            visit(bx + k, y);
        }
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
