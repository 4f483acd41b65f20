//! Correlative scan matching by branch and bound (Olson 2009; Hess et al. 2016, "Real-time loop
//! closure in 2D LIDAR SLAM", Sec. V): the exhaustive search over a grid of poses, x and y in
//! steps of one lattice cell and yaw in fixed steps, without visiting most of the poses.
//!
//! The score of a pose is the sum, over the scan points, of a lattice of occupancy
//! probabilities at the cell each point lands in. The lattice samples a map grid bilinearly at
//! its cell centres. For every height `h` a max-pooled copy holds, per cell, the largest value of
//! the `2^h x 2^h` cells above and to the right of it; summing it over the points bounds the
//! score of every translation in a `2^h x 2^h` block at once. The search descends the blocks
//! best bound first and drops every block whose bound is below the best score found, so it
//! returns exactly the pose the exhaustive search over the same score returns (ties go to the
//! first pose in yaw, y, x order, as in the exhaustive loop).

use super::grid::{OccupancyGrid, probability};
use crate::msg::Pose2;
use nalgebra::Vector2;

/// The poses searched around a guess.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct SearchWindow {
    /// Half-width in x and y, metres, >= 0.
    pub linear_m: f64,
    /// Half-width in yaw, radians, >= 0.
    pub angular_rad: f64,
    /// Yaw step, radians, > 0 (clamped to at least 1e-4).
    pub angular_step_rad: f64,
    /// Lattice cell size (and so the translation step), metres, > 0.
    pub lattice_m: f64,
}

/// The best pose of a search and its score.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct SearchResult {
    /// The best pose.
    pub pose: Pose2,
    /// Its score: the sum of the lattice values at the scan points.
    pub score: f64,
    /// Translation blocks (of any size) scored, a measure of the work done.
    pub nodes: u64,
}

/// Rotated scans in lattice cells (relative to the guess), one per yaw, and the search sizes.
struct Discretised {
    /// Per yaw: its offset from the guess in steps, and the points' lattice cells.
    scans: Vec<(i64, Vec<(i64, i64)>)>,
    /// Translation half-width in lattice cells.
    nt: i64,
    /// Tree height: blocks at the root are `2^depth` cells wide.
    depth: u32,
}

fn discretise(points: &[Vector2<f64>], around: Pose2, w: &SearchWindow) -> Discretised {
    let res = w.lattice_m;
    let nt = (w.linear_m / res + 1e-9).floor().max(0.0) as i64;
    let step = w.angular_step_rad.max(1e-4);
    let nr = (w.angular_rad / step + 1e-9).floor().max(0.0) as i64;
    let scans = (-nr..=nr)
        .map(|ir| {
            let (s, c) = (around.yaw + ir as f64 * step).sin_cos();
            let cells = points
                .iter()
                .map(|p| {
                    let x = (c * p.x - s * p.y) / res;
                    let y = (s * p.x + c * p.y) / res;
                    (x.floor() as i64, y.floor() as i64)
                })
                .collect();
            (ir, cells)
        })
        .collect();
    let width = (2 * nt + 1) as u64;
    let depth = 64 - (width - 1).leading_zeros();
    Discretised { scans, nt, depth }
}

/// The score lattice and its max-pooled copies over a rectangle of cells.
struct Lattice {
    /// Lattice cell of index (0, 0), relative to the guess.
    lo: (i64, i64),
    width: usize,
    height: usize,
    /// `pooled[h]`: per cell the max of the `2^h x 2^h` block starting there.
    pooled: Vec<Vec<f32>>,
}

impl Lattice {
    fn build(grid: &OccupancyGrid, around: Pose2, res: f64, d: &Discretised) -> Lattice {
        let (mut x0, mut y0, mut x1, mut y1) = (i64::MAX, i64::MAX, i64::MIN, i64::MIN);
        for (_, cells) in &d.scans {
            for &(x, y) in cells {
                x0 = x0.min(x);
                y0 = y0.min(y);
                x1 = x1.max(x);
                y1 = y1.max(y);
            }
        }
        if x0 > x1 {
            (x0, y0, x1, y1) = (0, 0, 0, 0);
        }
        // Every translation of the window, plus the blocks' overhang past its far edge.
        let reach = d.nt + (1i64 << d.depth);
        let lo = (x0 - d.nt, y0 - d.nt);
        let width = (x1 + reach - lo.0 + 1) as usize;
        let height = (y1 + reach - lo.1 + 1) as usize;
        let base = Self::sample(grid, around, res, lo, width, height);
        let mut pooled = vec![base];
        for h in 1..=d.depth {
            let s = 1usize << (h - 1);
            let prev = &pooled[h as usize - 1];
            let mut next = prev.clone();
            // Max over [i, i + 2s) = max of the two halves [i, i + s) and [i + s, i + 2s).
            for y in 0..height {
                let row = y * width;
                for x in 0..width.saturating_sub(s) {
                    next[row + x] = next[row + x].max(prev[row + x + s]);
                }
            }
            let across = next.clone();
            for y in 0..height.saturating_sub(s) {
                let (row, up) = (y * width, (y + s) * width);
                for x in 0..width {
                    next[row + x] = next[row + x].max(across[up + x]);
                }
            }
            pooled.push(next);
        }
        Lattice {
            lo,
            width,
            height,
            pooled,
        }
    }

    /// Bilinear occupancy of `grid` (as [`OccupancyGrid::sample`]) at each lattice cell centre;
    /// the grid's probabilities are computed once per grid cell.
    fn sample(
        grid: &OccupancyGrid,
        around: Pose2,
        res: f64,
        lo: (i64, i64),
        width: usize,
        height: usize,
    ) -> Vec<f32> {
        let g_res = grid.resolution();
        let to_map = |q: i64, o: f64, go: f64| (o + (q as f64 + 0.5) * res - go) / g_res - 0.5;
        let go = grid.origin();
        let mx0 = to_map(lo.0, around.x, go.x).floor() as i64;
        let my0 = to_map(lo.1, around.y, go.y).floor() as i64;
        let mx1 = to_map(lo.0 + width as i64 - 1, around.x, go.x).floor() as i64 + 1;
        let my1 = to_map(lo.1 + height as i64 - 1, around.y, go.y).floor() as i64 + 1;
        let (pw, ph) = ((mx1 - mx0 + 1) as usize, (my1 - my0 + 1) as usize);
        let mut probs = vec![0.5f64; pw * ph];
        for j in 0..ph {
            for i in 0..pw {
                if let Some(l) = grid.log_odds_at(mx0 + i as i64, my0 + j as i64) {
                    probs[j * pw + i] = probability(l) as f64;
                }
            }
        }
        let xs: Vec<(usize, f64)> = (0..width)
            .map(|i| {
                let m = to_map(lo.0 + i as i64, around.x, go.x);
                let f = m.floor();
                ((f as i64 - mx0) as usize, m - f)
            })
            .collect();
        let mut out = vec![0.5f32; width * height];
        for j in 0..height {
            let m = to_map(lo.1 + j as i64, around.y, go.y);
            let f = m.floor();
            let (r0, fy) = ((f as i64 - my0) as usize, m - f);
            for (i, &(c0, fx)) in xs.iter().enumerate() {
                let p = |a: usize, b: usize| probs[(r0 + b) * pw + c0 + a];
                let v = (1.0 - fy) * ((1.0 - fx) * p(0, 0) + fx * p(1, 0))
                    + fy * ((1.0 - fx) * p(0, 1) + fx * p(1, 1));
                out[j * width + i] = v as f32;
            }
        }
        out
    }

    /// Sum of the height-`h` values at `cells` moved by `(tx, ty)`.
    fn score(&self, h: u32, cells: &[(i64, i64)], tx: i64, ty: i64) -> f64 {
        let g = &self.pooled[h as usize];
        let (ox, oy) = (tx - self.lo.0, ty - self.lo.1);
        cells
            .iter()
            .map(|&(x, y)| {
                let (i, j) = ((x + ox) as usize, (y + oy) as usize);
                debug_assert!(i < self.width && j < self.height);
                g[j * self.width + i] as f64
            })
            .sum()
    }
}

/// A block of translations: `2^h x 2^h` starting at `(tx, ty)` for yaw `scan`.
#[derive(Copy, Clone)]
struct Node {
    scan: usize,
    tx: i64,
    ty: i64,
    h: u32,
    bound: f64,
}

/// The rotated, discretised scans and the score lattice both searches start from.
fn prepare(
    grid: &OccupancyGrid,
    points: &[Vector2<f64>],
    around: Pose2,
    window: &SearchWindow,
) -> (Discretised, Lattice) {
    let d = discretise(points, around, window);
    let lat = Lattice::build(grid, around, window.lattice_m, &d);
    (d, lat)
}

/// The best pose around `around` in `window` for `points` (robot frame, metres) on `grid`: the
/// same pose as [`exhaustive`] on the same score, found by branch and bound.
pub fn branch_and_bound(
    grid: &OccupancyGrid,
    points: &[Vector2<f64>],
    around: Pose2,
    window: &SearchWindow,
) -> SearchResult {
    let (d, lat) = prepare(grid, points, around, window);
    let mut nodes = 0u64;
    let mut roots: Vec<Node> = d
        .scans
        .iter()
        .enumerate()
        .map(|(scan, (_, cells))| {
            nodes += 1;
            Node {
                scan,
                tx: -d.nt,
                ty: -d.nt,
                h: d.depth,
                bound: lat.score(d.depth, cells, -d.nt, -d.nt),
            }
        })
        .collect();
    // Best bound first; ties in search order so the walk is deterministic.
    roots.sort_by(|a, b| b.bound.total_cmp(&a.bound).then(a.scan.cmp(&b.scan)));
    // (score, key in exhaustive order, node)
    let mut best: Option<(f64, (usize, i64, i64))> = None;
    let mut stack: Vec<Node> = roots.into_iter().rev().collect();
    while let Some(n) = stack.pop() {
        if best.is_some_and(|(s, _)| n.bound < s) {
            continue;
        }
        if n.h == 0 {
            let key = (n.scan, n.ty, n.tx);
            let better = match best {
                None => true,
                Some((s, k)) => n.bound > s || (n.bound == s && key < k),
            };
            if better {
                best = Some((n.bound, key));
            }
            continue;
        }
        let s = 1i64 << (n.h - 1);
        let cells = &d.scans[n.scan].1;
        let mut children: Vec<Node> = [(0, 0), (s, 0), (0, s), (s, s)]
            .into_iter()
            .map(|(dx, dy)| (n.tx + dx, n.ty + dy))
            .filter(|&(tx, ty)| tx <= d.nt && ty <= d.nt)
            .map(|(tx, ty)| {
                nodes += 1;
                Node {
                    scan: n.scan,
                    tx,
                    ty,
                    h: n.h - 1,
                    bound: lat.score(n.h - 1, cells, tx, ty),
                }
            })
            .collect();
        children.sort_by(|a, b| {
            b.bound
                .total_cmp(&a.bound)
                .then((a.ty, a.tx).cmp(&(b.ty, b.tx)))
        });
        // Pushed worst first, so the best child is explored next.
        stack.extend(children.into_iter().rev());
    }
    let (score, (scan, ty, tx)) = best.unwrap_or((f64::NEG_INFINITY, (d.scans.len() / 2, 0, 0)));
    SearchResult {
        pose: pose_of(around, window, d.scans[scan].0, tx, ty),
        score,
        nodes,
    }
}

fn pose_of(around: Pose2, w: &SearchWindow, ir: i64, tx: i64, ty: i64) -> Pose2 {
    Pose2 {
        x: around.x + tx as f64 * w.lattice_m,
        y: around.y + ty as f64 * w.lattice_m,
        yaw: super::pose::wrap(around.yaw + ir as f64 * w.angular_step_rad.max(1e-4)),
    }
}

/// The exhaustive search over the same poses and score as [`branch_and_bound`] (the reference it
/// must agree with; every pose is scored).
pub fn exhaustive(
    grid: &OccupancyGrid,
    points: &[Vector2<f64>],
    around: Pose2,
    window: &SearchWindow,
) -> SearchResult {
    let (d, lat) = prepare(grid, points, around, window);
    let mut best = (f64::NEG_INFINITY, around);
    let mut nodes = 0;
    for (ir, cells) in &d.scans {
        for ty in -d.nt..=d.nt {
            for tx in -d.nt..=d.nt {
                nodes += 1;
                let s = lat.score(0, cells, tx, ty);
                if s > best.0 {
                    best = (s, pose_of(around, window, *ir, tx, ty));
                }
            }
        }
    }
    SearchResult {
        pose: best.1,
        score: best.0,
        nodes,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::grid::UpdateOptions;
    use crate::mapping::matcher::tests::{ROOM_POSES, cast, room, room_map_from};
    use crate::mapping::pyramid::MapPyramid;

    fn room_map() -> MapPyramid {
        room_map_from(&ROOM_POSES[..3], 1)
    }

    const WINDOW: SearchWindow = SearchWindow {
        linear_m: 1.0,
        angular_rad: 0.2,
        angular_step_rad: 0.01,
        lattice_m: 0.1,
    };

    #[test]
    fn agrees_with_exhaustive_search_and_finds_the_true_pose() {
        let pyr = room_map();
        let world = room();
        let coarse = pyr.levels().last().unwrap();
        let truth = Pose2 {
            x: 0.3,
            y: 0.6,
            yaw: 0.1,
        };
        let pts = cast(&world, truth, 180, 20.0);
        for guess in [
            Pose2 {
                x: 0.0,
                y: 0.0,
                yaw: 0.0,
            },
            Pose2 {
                x: 1.0,
                y: 0.1,
                yaw: 0.25,
            },
            Pose2 {
                x: -0.4,
                y: 1.3,
                yaw: -0.05,
            },
        ] {
            let bb = branch_and_bound(coarse, &pts, guess, &WINDOW);
            let ex = exhaustive(coarse, &pts, guess, &WINDOW);
            assert_eq!(bb.pose, ex.pose, "guess {guess:?}");
            assert_eq!(bb.score, ex.score);
            // The pruning is what makes it fast: far fewer blocks than poses.
            assert!(bb.nodes * 5 < ex.nodes, "{} vs {}", bb.nodes, ex.nodes);
            // Within a lattice cell and a yaw step of the truth whenever it is in the window.
            let inside = (truth.x - guess.x).abs() <= 1.0
                && (truth.y - guess.y).abs() <= 1.0
                && (truth.yaw - guess.yaw).abs() <= 0.2;
            if inside {
                assert!(
                    (bb.pose.x - truth.x).abs() <= 0.11
                        && (bb.pose.y - truth.y).abs() <= 0.11
                        && (bb.pose.yaw - truth.yaw).abs() <= 0.021,
                    "{:?} vs {truth:?}",
                    bb.pose
                );
            }
        }
    }

    #[test]
    fn empty_map_and_empty_scan() {
        let pyr = MapPyramid::new(64, 0.05, Vector2::zeros(), 1, UpdateOptions::default());
        let pts = cast(&room(), Pose2::default(), 90, 20.0);
        let guess = Pose2 {
            x: 0.1,
            y: -0.2,
            yaw: 0.0,
        };
        // All poses tie on an unknown map: the first in search order wins, as exhaustively.
        let bb = branch_and_bound(pyr.finest(), &pts, guess, &WINDOW);
        let ex = exhaustive(pyr.finest(), &pts, guess, &WINDOW);
        assert_eq!(bb.pose, ex.pose);
        assert!((bb.score - 0.5 * pts.len() as f64).abs() < 1e-6);
        let none = branch_and_bound(pyr.finest(), &[], guess, &WINDOW);
        assert_eq!(none.score, 0.0);
    }
}
