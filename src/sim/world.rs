//! The simulator's world: 2D geometry at flight altitude, in the ENU map frame (metres, radians
//! counter-clockwise from east, see [`crate::frames`]).
//!
//! Every obstacle is a vertical extrusion of a 2D [`Shape`] from the ground up to its
//! [`Obstacle::top`]. The 2D queries ([`World::ray_cast`], [`World::clearance`],
//! [`World::collision`], [`World::segment_clear`]) treat every obstacle as spanning the flight
//! altitude; only the lidar model ([`crate::sim::lidar_model`]) looks at heights, through
//! [`World::ray_cast_with`].
//!
//! # Why no parry
//! The design card lists parry2d, but parry2d 0.26 and later is built on glam while relax uses
//! nalgebra, and our four shapes (a thick wall, an oriented box, a round pole, a capsule for bars
//! and wires) have short exact analytic ray casts and distance functions. So they live here.
//!
//! # Speed
//! Ray casts run on the hot path of the lockstep simulator (hundreds of rays per lidar
//! revolution). [`World::new`] bins every obstacle into a uniform grid (cells of
//! [`GRID_CELL_M`]); a ray walks the cells it crosses (Amanatides-Woo) and stops at the first cell
//! whose exit lies beyond the nearest hit found so far. Binning is conservative (a shape goes into
//! every cell that it may touch, plus a small margin), so a 1 cm wire is never skipped.
//! Many rays from about the same place (a lidar revolution) can skip the grid:
//! [`World::obstacles_near`] collects the candidates once and [`World::ray_cast_among`] tests
//! only those, behind a bounding-circle reject; [`crate::sim::lidar_model::LidarModel`] does
//! this, refreshing its list whenever the sensor has moved more than a metre.
//! `benches/raycast.rs` measures ns per ray on the farm.
//!
//! Pure geometry: no I/O, no clock.

use serde::{Deserialize, Serialize};

/// Side of the square cells of the ray-casting grid, metres (4 m measured ~10% faster than 2 m on the farm).
pub const GRID_CELL_M: f64 = 4.0;
/// Upper bound on grid cells; huge worlds get coarser cells instead of a huge grid.
const MAX_GRID_CELLS: usize = 1 << 20;
/// Conservative margin when binning shapes into cells, metres (covers rounding in the traversal).
const BIN_MARGIN_M: f64 = 1e-4;

/// A 2D shape in the map frame; the obstacle is its vertical extrusion.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "shape", rename_all = "lowercase", deny_unknown_fields)]
pub enum Shape {
    /// A thick segment with square ends (a rectangle from `a` to `b`, `thickness` wide).
    Wall {
        /// One end of the centre line, metres.
        a: [f64; 2],
        /// The other end of the centre line, metres.
        b: [f64; 2],
        /// Full thickness, metres (> 0).
        thickness: f64,
    },
    /// An oriented rectangle.
    Box {
        /// Centre, metres.
        center: [f64; 2],
        /// Half the size along the box's own x and y axes, metres (> 0).
        half_extents: [f64; 2],
        /// Rotation of the box's x axis from east, radians counter-clockwise.
        yaw: f64,
    },
    /// A round pole, trunk or tower.
    Pole {
        /// Centre, metres.
        center: [f64; 2],
        /// Radius, metres (> 0).
        radius: f64,
    },
    /// A capsule (segment with round ends): thin iron bars and wires, a few centimetres thick.
    Bar {
        /// One end of the centre line, metres.
        a: [f64; 2],
        /// The other end of the centre line, metres.
        b: [f64; 2],
        /// Radius, metres (> 0).
        radius: f64,
    },
}

impl Shape {
    /// Signed distance from `p` to the shape's boundary: negative inside (penetration depth).
    pub fn signed_distance(&self, p: [f64; 2]) -> f64 {
        Prim::from_shape(self).signed_distance(p)
    }

    /// Axis-aligned bounding box `[min_x, min_y, max_x, max_y]`.
    pub fn aabb(&self) -> [f64; 4] {
        Prim::from_shape(self).aabb()
    }
}

/// What an obstacle is; it changes nothing in the geometry, only names and pictures.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ObstacleKind {
    /// A house, barn or shed.
    Building,
    /// A solid wall (arena walls).
    Wall,
    /// A tree trunk or canopy.
    Tree,
    /// A post or pole.
    Pole,
    /// An iron bar (the farm's movable bars).
    Bar,
    /// A wire or cable.
    Wire,
    /// A fence.
    Fence,
    /// A tower or mast.
    Tower,
    /// A box, crate or container.
    Box,
    /// Anything else.
    Other,
}

/// Default obstacle height, metres: tall enough for any lidar beam at flight altitude.
pub const DEFAULT_TOP_M: f64 = 50.0;

/// One obstacle of the world.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Obstacle {
    /// A name for logs and pictures.
    pub name: String,
    /// What it is.
    pub kind: ObstacleKind,
    /// Its footprint.
    pub shape: Shape,
    /// Height of its top above the ground, metres (it stands on the ground, z = 0).
    pub top: f64,
    /// Whether it is on the survey map; the farm's random bars are not.
    pub surveyed: bool,
}

/// How an obstacle looks from a point, conservatively ([`World::view_from`]): what a fan of
/// rays from there needs to skip it.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct ObstacleView {
    /// A lower bound on the distance from the point to the footprint, metres (negative or 0
    /// when the point is inside or within 0.1 mm of it): no ray from the point meets the
    /// obstacle nearer than this.
    pub bound: f64,
    /// Two directions (not unit) such that every ray from the point that meets the obstacle
    /// points between them, counter-clockwise from the first to the second, less than π
    /// apart; `None` when rays in every direction may meet it (the point is inside or within
    /// 0.1 mm). The footprint is grown by 0.1 mm for this, so rounding cannot lose a ray.
    pub span: Option<([f64; 2], [f64; 2])>,
}

/// A ray hit: distance along the ray and the index into [`World::obstacles`].
pub type Hit = (f64, usize);

/// The world: bounds and obstacles, with a grid for fast queries.
#[derive(Clone, Debug)]
pub struct World {
    bounds_min: [f64; 2],
    bounds_max: [f64; 2],
    obstacles: Vec<Obstacle>,
    prims: Vec<Prim>,
    aabbs: Vec<[f64; 4]>,
    /// Bounding circles `[cx, cy, r]`, the cheap reject in [`World::ray_cast_among`].
    circles: Vec<[f64; 3]>,
    grid: Grid,
    id: u64,
}

/// Source of [`World::id`]s.
static NEXT_WORLD_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);

impl World {
    /// Builds a world and its query grid. `bounds_min`/`bounds_max` are the extent of the area
    /// of interest (pictures, random placement); obstacles may reach outside them.
    pub fn new(bounds_min: [f64; 2], bounds_max: [f64; 2], obstacles: Vec<Obstacle>) -> World {
        let prims: Vec<Prim> = obstacles
            .iter()
            .map(|o| Prim::from_shape(&o.shape))
            .collect();
        let aabbs: Vec<[f64; 4]> = prims.iter().map(Prim::aabb).collect();
        let grid = Grid::build(bounds_min, bounds_max, &prims, &aabbs);
        let circles = prims.iter().map(Prim::bounding_circle).collect();
        World {
            bounds_min,
            bounds_max,
            obstacles,
            prims,
            aabbs,
            circles,
            grid,
            id: NEXT_WORLD_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
        }
    }

    /// An identifier unique to this world's contents (clones share it): lets a caller cache
    /// per-world data such as [`World::obstacles_near`] safely.
    pub fn id(&self) -> u64 {
        self.id
    }

    /// Appends to `out` the obstacles whose bounding box lies within `range` metres of `p`:
    /// every obstacle a ray from anywhere within `slack` of `p` can hit within `range - slack`.
    pub fn obstacles_near(&self, p: [f64; 2], range: f64, out: &mut Vec<u32>) {
        for (i, bb) in self.aabbs.iter().enumerate() {
            if aabb_distance(bb, p) <= range {
                out.push(i as u32);
            }
        }
    }

    /// [`World::ray_cast_with`] restricted to `candidates` (indices into
    /// [`World::obstacles`], e.g. from [`World::obstacles_near`]): faster when many rays leave
    /// from about the same place, as in one lidar revolution. Same result as the grid version
    /// whenever `candidates` holds every obstacle within `max_range` of `origin`.
    pub fn ray_cast_among(
        &self,
        candidates: &[u32],
        origin: [f64; 2],
        dir: [f64; 2],
        max_range: f64,
        mut accept: impl FnMut(usize, f64, f64) -> Option<f64>,
    ) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut best_t = max_range;
        for &i in candidates {
            self.consider(i as usize, origin, dir, &mut best, &mut best_t, &mut accept);
        }
        best
    }

    /// [`World::ray_cast_among`] over `candidates` sorted by a lower bound on the distance along
    /// any ray from `origin` at which each can be hit (`(bound, index)`, bound ascending): the
    /// walk stops at the first bound beyond the nearest hit so far. Same result as the grid
    /// version whenever `candidates` holds every obstacle this ray can hit within `max_range`
    /// and every bound is at most the obstacle's `t_in.max(0)` (the hit `accept` returns is
    /// never nearer than that).
    pub fn ray_cast_sorted(
        &self,
        candidates: &[(f64, u32)],
        origin: [f64; 2],
        dir: [f64; 2],
        max_range: f64,
        mut accept: impl FnMut(usize, f64, f64) -> Option<f64>,
    ) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut best_t = max_range;
        for &(bound, i) in candidates {
            // `>`, not `>=`: an obstacle at exactly best_t may still win the tie on index.
            if bound > best_t {
                break;
            }
            self.consider(i as usize, origin, dir, &mut best, &mut best_t, &mut accept);
        }
        best
    }

    /// One candidate of a ray cast: `best` and `best_t` become obstacle `i`'s hit when it is
    /// nearer (ties: the lower index). The bounding circle rejects most candidates first.
    #[inline]
    fn consider(
        &self,
        i: usize,
        origin: [f64; 2],
        dir: [f64; 2],
        best: &mut Option<Hit>,
        best_t: &mut f64,
        accept: &mut impl FnMut(usize, f64, f64) -> Option<f64>,
    ) {
        let Some(&[cx, cy, r]) = self.circles.get(i) else {
            return;
        };
        let oc = [cx - origin[0], cy - origin[1]];
        let along = dot(oc, dir);
        if along < -r || along - r > *best_t || cross(dir, oc).abs() > r {
            return;
        }
        if let Some((t_in, t_out)) = self.prims[i].ray_interval(origin, dir)
            && t_in.max(0.0) <= *best_t
            && let Some(t) = accept(i, t_in, t_out)
            && t <= *best_t
            && best.is_none_or(|(bt, bi)| t < bt || (t == bt && i < bi))
        {
            *best = Some((t, i));
            *best_t = t;
        }
    }

    /// How obstacle `i` looks from `p` (see [`ObstacleView`]); `None` for an unknown index.
    pub fn view_from(&self, i: usize, p: [f64; 2]) -> Option<ObstacleView> {
        self.prims.get(i).map(|prim| prim.view_from(p))
    }

    /// The reference ray cast: every obstacle tested, no grid, no reject (tests only).
    #[cfg(test)]
    pub(crate) fn ray_cast_brute(
        &self,
        origin: [f64; 2],
        dir: [f64; 2],
        max_range: f64,
        mut accept: impl FnMut(usize, f64, f64) -> Option<f64>,
    ) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        for (i, prim) in self.prims.iter().enumerate() {
            if let Some((t_in, t_out)) = prim.ray_interval(origin, dir)
                && let Some(t) = accept(i, t_in, t_out)
                && t <= max_range
                && best.is_none_or(|(bt, bi)| t < bt || (t == bt && i < bi))
            {
                best = Some((t, i));
            }
        }
        best
    }

    /// South-west corner of the area of interest, metres.
    pub fn bounds_min(&self) -> [f64; 2] {
        self.bounds_min
    }

    /// North-east corner of the area of interest, metres.
    pub fn bounds_max(&self) -> [f64; 2] {
        self.bounds_max
    }

    /// The obstacles; indices into this slice are what the queries return.
    pub fn obstacles(&self) -> &[Obstacle] {
        &self.obstacles
    }

    /// Whether `p` lies inside the bounds (inclusive).
    pub fn in_bounds(&self, p: [f64; 2]) -> bool {
        p[0] >= self.bounds_min[0]
            && p[0] <= self.bounds_max[0]
            && p[1] >= self.bounds_min[1]
            && p[1] <= self.bounds_max[1]
    }

    /// A copy with only the obstacles `keep` accepts (same bounds).
    pub fn filtered(&self, mut keep: impl FnMut(&Obstacle) -> bool) -> World {
        let obstacles = self.obstacles.iter().filter(|o| keep(o)).cloned().collect();
        World::new(self.bounds_min, self.bounds_max, obstacles)
    }

    /// The first obstacle along a ray from `origin` at `angle_rad` (CCW from east) within
    /// `max_range` metres: `(distance, obstacle index)`. Exact per shape. A ray that starts inside
    /// an obstacle hits it at distance 0.
    pub fn ray_cast(&self, origin: [f64; 2], angle_rad: f64, max_range: f64) -> Option<Hit> {
        let (s, c) = angle_rad.sin_cos();
        self.ray_cast_with(origin, [c, s], max_range, |_, t_in, _| Some(t_in.max(0.0)))
    }

    /// The general ray cast behind [`World::ray_cast`]: `dir` must be a unit vector. For every
    /// obstacle the ray's line crosses, `accept(index, t_in, t_out)` gets the interval where the
    /// ray is inside the footprint (`t_out >= 0`, `t_in` may be negative when the origin is
    /// inside) and returns the distance at which the ray really hits it (>= `t_in.max(0)`,
    /// <= `t_out`), or `None` if it passes (over the top, say). The nearest accepted hit within
    /// `max_range` wins.
    pub fn ray_cast_with(
        &self,
        origin: [f64; 2],
        dir: [f64; 2],
        max_range: f64,
        mut accept: impl FnMut(usize, f64, f64) -> Option<f64>,
    ) -> Option<Hit> {
        if self.prims.is_empty() || max_range.is_nan() || max_range <= 0.0 {
            return None;
        }
        let mut best: Option<Hit> = None;
        let mut best_t = max_range;
        // Obstacles already tested by this ray (long walls span many cells); indices >= 128
        // are simply tested again, which is only slower.
        let mut tested: u128 = 0;
        self.grid
            .traverse(origin, dir, max_range, |cell_items, t_exit| {
                for &i in cell_items {
                    let i = i as usize;
                    if i < 128 {
                        let bit = 1u128 << i;
                        if tested & bit != 0 {
                            continue;
                        }
                        tested |= bit;
                    }
                    if let Some((t_in, t_out)) = self.prims[i].ray_interval(origin, dir)
                        && t_in.max(0.0) <= best_t
                        && let Some(t) = accept(i, t_in, t_out)
                        && t <= best_t
                        && best.is_none_or(|(bt, bi)| t < bt || (t == bt && i < bi))
                    {
                        best = Some((t, i));
                        best_t = t;
                    }
                }
                // Any hit nearer than t_exit lies in a cell already visited.
                best.is_some_and(|(t, _)| t <= t_exit)
            });
        best
    }

    /// Outward unit normal of obstacle `obstacle`'s boundary nearest to `p` (map frame).
    pub fn surface_normal(&self, obstacle: usize, p: [f64; 2]) -> [f64; 2] {
        self.prims
            .get(obstacle)
            .map_or([1.0, 0.0], |prim| prim.normal(p))
    }

    /// Signed distance from `p` to the nearest obstacle surface (negative inside an obstacle)
    /// and which obstacle; `(f64::INFINITY, None)` in a world without obstacles.
    pub fn clearance(&self, p: [f64; 2]) -> (f64, Option<usize>) {
        let mut best = (f64::INFINITY, None);
        for (i, (prim, bb)) in self.prims.iter().zip(&self.aabbs).enumerate() {
            let lower = aabb_distance(bb, p);
            // Inside the box the signed distance may be negative: no bound there.
            if lower > 0.0 && lower >= best.0 {
                continue;
            }
            let d = prim.signed_distance(p);
            if d < best.0 {
                best = (d, Some(i));
            }
        }
        best
    }

    /// The obstacle (the deepest one, if several) that a disc of `radius` metres at `p` touches
    /// or overlaps, if any.
    pub fn collision(&self, p: [f64; 2], radius: f64) -> Option<usize> {
        let mut best: Option<(f64, usize)> = None;
        self.grid.for_cells_in(
            [p[0] - radius, p[1] - radius, p[0] + radius, p[1] + radius],
            |items| {
                for &i in items {
                    let i = i as usize;
                    let d = self.prims[i].signed_distance(p);
                    if d <= radius && best.is_none_or(|(bd, bi)| d < bd || (d == bd && i < bi)) {
                        best = Some((d, i));
                    }
                }
            },
        );
        best.map(|(_, i)| i)
    }

    /// Whether a disc of `radius` metres can slide from `a` to `b` in a straight line without
    /// touching any obstacle.
    pub fn segment_clear(&self, a: [f64; 2], b: [f64; 2], radius: f64) -> bool {
        let sb = [
            a[0].min(b[0]) - radius,
            a[1].min(b[1]) - radius,
            a[0].max(b[0]) + radius,
            a[1].max(b[1]) + radius,
        ];
        self.prims
            .iter()
            .zip(&self.aabbs)
            .all(|(prim, bb)| !aabb_overlap(&sb, bb) || prim.segment_distance(a, b) > radius)
    }
}

// ---------------------------------------------------------------------------------------------
// Primitives: shapes compiled for queries.

/// A shape with its trigonometry done once.
#[derive(Clone, Debug)]
enum Prim {
    /// Oriented box: centre, unit x axis (cos, sin), half extents.
    Obb {
        c: [f64; 2],
        ax: [f64; 2],
        h: [f64; 2],
    },
    Circle {
        c: [f64; 2],
        r: f64,
    },
    /// Capsule: ends, unit direction a->b, length, radius.
    Capsule {
        a: [f64; 2],
        u: [f64; 2],
        len: f64,
        r: f64,
    },
}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}
fn dot(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}
/// Euclidean length. Plain sqrt, not `hypot`: glibc's costs ~30 ns, and the simulator calls
/// this per obstacle per physics step and per lidar return; its guard against overflow and
/// its last-ulp rounding buy nothing at metre scale.
fn norm(a: [f64; 2]) -> f64 {
    (a[0] * a[0] + a[1] * a[1]).sqrt()
}

/// Distance from `p` to segment `a`-`b`, and the nearest point.
fn point_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> (f64, [f64; 2]) {
    let ab = sub(b, a);
    let l2 = dot(ab, ab);
    let t = if l2 > 0.0 {
        (dot(sub(p, a), ab) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let q = [a[0] + ab[0] * t, a[1] + ab[1] * t];
    (norm(sub(p, q)), q)
}

fn cross(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

/// Whether segments `p1`-`p2` and `q1`-`q2` intersect (touching counts).
fn segments_intersect(p1: [f64; 2], p2: [f64; 2], q1: [f64; 2], q2: [f64; 2]) -> bool {
    let d1 = cross(sub(p2, p1), sub(q1, p1));
    let d2 = cross(sub(p2, p1), sub(q2, p1));
    let d3 = cross(sub(q2, q1), sub(p1, q1));
    let d4 = cross(sub(q2, q1), sub(p2, q1));
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    // Collinear or touching cases fall to the endpoint distances, which are then 0.
    false
}

/// Distance from point `p` to the segment `a`-`b`, metres.
pub fn point_segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    point_segment(p, a, b).0
}

/// Distance between the segments `p1`-`p2` and `q1`-`q2` (0 if they cross), metres.
pub fn segment_segment_distance(p1: [f64; 2], p2: [f64; 2], q1: [f64; 2], q2: [f64; 2]) -> f64 {
    segment_segment(p1, p2, q1, q2)
}

/// Distance between two segments.
fn segment_segment(p1: [f64; 2], p2: [f64; 2], q1: [f64; 2], q2: [f64; 2]) -> f64 {
    if segments_intersect(p1, p2, q1, q2) {
        return 0.0;
    }
    point_segment(p1, q1, q2)
        .0
        .min(point_segment(p2, q1, q2).0)
        .min(point_segment(q1, p1, p2).0)
        .min(point_segment(q2, p1, p2).0)
}

/// Slab test of a ray (origin `o`, direction `d`, both in the box frame) against the box
/// `|x| <= h[0], |y| <= h[1]`: the parameter interval inside, if any.
fn slab(o: [f64; 2], d: [f64; 2], h: [f64; 2]) -> Option<(f64, f64)> {
    let (x0, x1) = axis_interval(o[0], d[0], h[0])?;
    let (y0, y1) = axis_interval(o[1], d[1], h[1])?;
    let (t_in, t_out) = (x0.max(y0), x1.min(y1));
    (t_in <= t_out).then_some((t_in, t_out))
}

/// Where a ray's coordinate `o + t d` lies within `[-h, h]`: the parameter interval (all of it
/// when `d` is 0 and `o` is inside, none when it is outside).
#[inline]
fn axis_interval(o: f64, d: f64, h: f64) -> Option<(f64, f64)> {
    if d == 0.0 {
        return (o.abs() <= h).then_some((f64::NEG_INFINITY, f64::INFINITY));
    }
    let inv = 1.0 / d;
    let (t1, t2) = ((-h - o) * inv, (h - o) * inv);
    Some(if t1 <= t2 { (t1, t2) } else { (t2, t1) })
}

fn circle_interval(o: [f64; 2], d: [f64; 2], c: [f64; 2], r: f64) -> Option<(f64, f64)> {
    let oc = sub(o, c);
    let b = dot(oc, d);
    let cc = dot(oc, oc) - r * r;
    let disc = b * b - cc;
    if disc < 0.0 {
        return None;
    }
    let sq = disc.sqrt();
    Some((-b - sq, -b + sq))
}

fn merge(acc: Option<(f64, f64)>, x: Option<(f64, f64)>) -> Option<(f64, f64)> {
    match (acc, x) {
        (Some((a0, a1)), Some((b0, b1))) => Some((a0.min(b0), a1.max(b1))),
        (a, None) => a,
        (None, b) => b,
    }
}

impl Prim {
    fn from_shape(s: &Shape) -> Prim {
        match *s {
            Shape::Wall { a, b, thickness } => {
                let ab = sub(b, a);
                let len = norm(ab);
                let ax = if len > 0.0 {
                    [ab[0] / len, ab[1] / len]
                } else {
                    [1.0, 0.0]
                };
                Prim::Obb {
                    c: [(a[0] + b[0]) * 0.5, (a[1] + b[1]) * 0.5],
                    ax,
                    h: [len * 0.5, thickness * 0.5],
                }
            }
            Shape::Box {
                center,
                half_extents,
                yaw,
            } => {
                let (s, c) = yaw.sin_cos();
                Prim::Obb {
                    c: center,
                    ax: [c, s],
                    h: half_extents,
                }
            }
            Shape::Pole { center, radius } => Prim::Circle {
                c: center,
                r: radius,
            },
            Shape::Bar { a, b, radius } => {
                let ab = sub(b, a);
                let len = norm(ab);
                let u = if len > 0.0 {
                    [ab[0] / len, ab[1] / len]
                } else {
                    [1.0, 0.0]
                };
                Prim::Capsule {
                    a,
                    u,
                    len,
                    r: radius,
                }
            }
        }
    }

    /// A point in the box frame of an OBB.
    fn to_local(c: [f64; 2], ax: [f64; 2], p: [f64; 2]) -> [f64; 2] {
        let q = sub(p, c);
        [q[0] * ax[0] + q[1] * ax[1], -q[0] * ax[1] + q[1] * ax[0]]
    }

    fn bounding_circle(&self) -> [f64; 3] {
        match *self {
            Prim::Obb { c, h, .. } => [c[0], c[1], norm(h) + BIN_MARGIN_M],
            Prim::Circle { c, r } => [c[0], c[1], r + BIN_MARGIN_M],
            Prim::Capsule { a, u, len, r } => [
                a[0] + u[0] * len * 0.5,
                a[1] + u[1] * len * 0.5,
                len * 0.5 + r + BIN_MARGIN_M,
            ],
        }
    }

    fn aabb(&self) -> [f64; 4] {
        match *self {
            Prim::Obb { c, ax, h } => {
                let ex = (ax[0] * h[0]).abs() + (ax[1] * h[1]).abs();
                let ey = (ax[1] * h[0]).abs() + (ax[0] * h[1]).abs();
                [c[0] - ex, c[1] - ey, c[0] + ex, c[1] + ey]
            }
            Prim::Circle { c, r } => [c[0] - r, c[1] - r, c[0] + r, c[1] + r],
            Prim::Capsule { a, u, len, r } => {
                let b = [a[0] + u[0] * len, a[1] + u[1] * len];
                [
                    a[0].min(b[0]) - r,
                    a[1].min(b[1]) - r,
                    a[0].max(b[0]) + r,
                    a[1].max(b[1]) + r,
                ]
            }
        }
    }

    fn signed_distance(&self, p: [f64; 2]) -> f64 {
        match *self {
            Prim::Obb { c, ax, h } => {
                let l = Prim::to_local(c, ax, p);
                let qx = l[0].abs() - h[0];
                let qy = l[1].abs() - h[1];
                let outside = norm([qx.max(0.0), qy.max(0.0)]);
                outside + qx.max(qy).min(0.0)
            }
            Prim::Circle { c, r } => norm(sub(p, c)) - r,
            Prim::Capsule { a, u, len, r } => {
                let b = [a[0] + u[0] * len, a[1] + u[1] * len];
                point_segment(p, a, b).0 - r
            }
        }
    }

    fn normal(&self, p: [f64; 2]) -> [f64; 2] {
        let unit = |v: [f64; 2]| {
            let n = norm(v);
            if n > 0.0 {
                [v[0] / n, v[1] / n]
            } else {
                [1.0, 0.0]
            }
        };
        match *self {
            Prim::Obb { c, ax, h } => {
                let l = Prim::to_local(c, ax, p);
                let qx = l[0].abs() - h[0];
                let qy = l[1].abs() - h[1];
                let local = if qx > 0.0 || qy > 0.0 {
                    [qx.max(0.0) * l[0].signum(), qy.max(0.0) * l[1].signum()]
                } else if qx > qy {
                    [l[0].signum(), 0.0]
                } else {
                    [0.0, l[1].signum()]
                };
                let n = [
                    local[0] * ax[0] - local[1] * ax[1],
                    local[0] * ax[1] + local[1] * ax[0],
                ];
                unit(n)
            }
            Prim::Circle { c, .. } => unit(sub(p, c)),
            Prim::Capsule { a, u, len, .. } => {
                let b = [a[0] + u[0] * len, a[1] + u[1] * len];
                let (_, q) = point_segment(p, a, b);
                let v = sub(p, q);
                if norm(v) > 0.0 {
                    unit(v)
                } else {
                    [-u[1], u[0]]
                }
            }
        }
    }

    /// See [`World::view_from`].
    fn view_from(&self, p: [f64; 2]) -> ObstacleView {
        const M: f64 = BIN_MARGIN_M;
        let inside = ObstacleView {
            bound: self.signed_distance(p).min(0.0) - M,
            span: None,
        };
        match *self {
            Prim::Obb { c, ax, h } => {
                let d = self.signed_distance(p);
                // Beyond 2M the point is outside the grown box too (its corners are square).
                if d <= 2.0 * M {
                    return inside;
                }
                // The four corners of the box grown by M; a convex polygon seen from outside
                // spans the directions of its vertices.
                let (hx, hy) = (h[0] + M, h[1] + M);
                let corner = |sx: f64, sy: f64| {
                    let (lx, ly) = (sx * hx, sy * hy);
                    [
                        c[0] + lx * ax[0] - ly * ax[1] - p[0],
                        c[1] + lx * ax[1] + ly * ax[0] - p[1],
                    ]
                };
                let vs = [
                    corner(1.0, 1.0),
                    corner(-1.0, 1.0),
                    corner(-1.0, -1.0),
                    corner(1.0, -1.0),
                ];
                ObstacleView {
                    bound: d - M,
                    span: Some(extreme_directions(&vs)),
                }
            }
            Prim::Circle { c, r } => {
                let d = self.signed_distance(p);
                if d <= M {
                    return inside;
                }
                ObstacleView {
                    bound: d - M,
                    span: disc_tangents(sub(c, p), r + M),
                }
                .or_inside(inside)
            }
            Prim::Capsule { a, u, len, r } => {
                let d = self.signed_distance(p);
                if d <= M {
                    return inside;
                }
                let b = [a[0] + u[0] * len, a[1] + u[1] * len];
                // A capsule is the hull of its two end discs: its span is theirs together.
                match (
                    disc_tangents(sub(a, p), r + M),
                    disc_tangents(sub(b, p), r + M),
                ) {
                    (Some((l1, h1)), Some((l2, h2))) => ObstacleView {
                        bound: d - M,
                        span: Some(extreme_directions(&[l1, h1, l2, h2])),
                    },
                    _ => inside,
                }
            }
        }
    }

    /// The interval of ray parameters inside the footprint, if the ray (t >= 0) enters it.
    fn ray_interval(&self, o: [f64; 2], d: [f64; 2]) -> Option<(f64, f64)> {
        let iv = match *self {
            Prim::Obb { c, ax, h } => {
                let lo = Prim::to_local(c, ax, o);
                let ld = [d[0] * ax[0] + d[1] * ax[1], -d[0] * ax[1] + d[1] * ax[0]];
                slab(lo, ld, h)
            }
            Prim::Circle { c, r } => circle_interval(o, d, c, r),
            Prim::Capsule { a, u, len, r } => {
                // A capsule is the union of a rectangle and two discs; it is convex, so the
                // union of the pieces' intervals is one interval.
                let q = sub(o, a);
                let lo = [dot(q, u) - len * 0.5, -q[0] * u[1] + q[1] * u[0]];
                let ld = [dot(d, u), -d[0] * u[1] + d[1] * u[0]];
                // Where the ray crosses the strip |y| <= r around the axis: outside it, it is
                // outside the capsule.
                let (t1, t2) = axis_interval(lo[1], ld[1], r)?;
                let half = len * 0.5;
                if t1.is_finite() && t2.is_finite() {
                    let (x1, x2) = (lo[0] + t1 * ld[0], lo[0] + t2 * ld[0]);
                    // Both crossings beyond the same end disc: a miss (most rays that pass
                    // the bounding circle of a thin bar).
                    if (x1 > half + r && x2 > half + r) || (x1 < -half - r && x2 < -half - r) {
                        return None;
                    }
                    // Both within the straight part: the strip is the capsule (the discs lie
                    // inside it there, so they add nothing).
                    if x1.abs() <= half && x2.abs() <= half {
                        return (t2 >= 0.0).then_some((t1, t2));
                    }
                }
                let b = [a[0] + u[0] * len, a[1] + u[1] * len];
                let mut acc = slab(lo, ld, [half, r]);
                acc = merge(acc, circle_interval(o, d, a, r));
                merge(acc, circle_interval(o, d, b, r))
            }
        }?;
        (iv.1 >= 0.0).then_some(iv)
    }

    /// Distance from segment `a`-`b` to the shape (0 if they overlap).
    fn segment_distance(&self, a: [f64; 2], b: [f64; 2]) -> f64 {
        match *self {
            Prim::Obb { c, ax, h } => {
                let ab = sub(b, a);
                let len = norm(ab);
                if len > 0.0 {
                    let d = [ab[0] / len, ab[1] / len];
                    let lo = Prim::to_local(c, ax, a);
                    let ld = [d[0] * ax[0] + d[1] * ax[1], -d[0] * ax[1] + d[1] * ax[0]];
                    if let Some((t0, t1)) = slab(lo, ld, h)
                        && t1 >= 0.0
                        && t0 <= len
                    {
                        return 0.0;
                    }
                }
                // Disjoint convex sets: the nearest pair involves a vertex of one of them.
                let mut best = self.signed_distance(a).min(self.signed_distance(b));
                for (sx, sy) in [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)] {
                    let lx = sx * h[0];
                    let ly = sy * h[1];
                    let corner = [
                        c[0] + lx * ax[0] - ly * ax[1],
                        c[1] + lx * ax[1] + ly * ax[0],
                    ];
                    best = best.min(point_segment(corner, a, b).0);
                }
                best.max(0.0)
            }
            Prim::Circle { c, r } => (point_segment(c, a, b).0 - r).max(0.0),
            Prim::Capsule { a: ca, u, len, r } => {
                let cb = [ca[0] + u[0] * len, ca[1] + u[1] * len];
                (segment_segment(a, b, ca, cb) - r).max(0.0)
            }
        }
    }
}

impl ObstacleView {
    /// `inside` instead when no span could be found (the point is within the disc).
    fn or_inside(self, inside: ObstacleView) -> ObstacleView {
        if self.span.is_some() { self } else { inside }
    }
}

/// The two tangent directions from the origin to the disc at `oc` of radius `r` (clockwise
/// one first), or `None` when the origin is inside it.
fn disc_tangents(oc: [f64; 2], r: f64) -> Option<([f64; 2], [f64; 2])> {
    let dist = norm(oc);
    if dist <= r || dist.is_nan() {
        return None;
    }
    let (s, c) = (r / dist, (1.0 - (r / dist) * (r / dist)).max(0.0).sqrt());
    let u = [oc[0] / dist, oc[1] / dist];
    // u rotated clockwise and counter-clockwise by asin(r / dist).
    Some((
        [u[0] * c + u[1] * s, u[1] * c - u[0] * s],
        [u[0] * c - u[1] * s, u[1] * c + u[0] * s],
    ))
}

/// The most clockwise and the most counter-clockwise of directions that all lie within less
/// than π of each other (then the sign of a cross product orders any two).
fn extreme_directions(vs: &[[f64; 2]]) -> ([f64; 2], [f64; 2]) {
    let (mut lo, mut hi) = (vs[0], vs[0]);
    for &v in &vs[1..] {
        if cross(v, lo) > 0.0 {
            lo = v;
        }
        if cross(hi, v) > 0.0 {
            hi = v;
        }
    }
    (lo, hi)
}

fn aabb_distance(bb: &[f64; 4], p: [f64; 2]) -> f64 {
    let dx = (bb[0] - p[0]).max(p[0] - bb[2]).max(0.0);
    let dy = (bb[1] - p[1]).max(p[1] - bb[3]).max(0.0);
    norm([dx, dy])
}

fn aabb_overlap(a: &[f64; 4], b: &[f64; 4]) -> bool {
    a[0] <= b[2] && b[0] <= a[2] && a[1] <= b[3] && b[1] <= a[3]
}

// ---------------------------------------------------------------------------------------------
// The uniform grid.

/// Obstacle indices binned into square cells, stored compressed (one slice per cell).
#[derive(Clone, Debug)]
struct Grid {
    origin: [f64; 2],
    cell: f64,
    inv_cell: f64,
    nx: usize,
    ny: usize,
    /// `starts[k]..starts[k + 1]` indexes `items` for cell `k = iy * nx + ix`.
    starts: Vec<u32>,
    items: Vec<u32>,
}

impl Grid {
    fn build(bmin: [f64; 2], bmax: [f64; 2], prims: &[Prim], aabbs: &[[f64; 4]]) -> Grid {
        let mut lo = [bmin[0].min(bmax[0]), bmin[1].min(bmax[1])];
        let mut hi = [bmin[0].max(bmax[0]), bmin[1].max(bmax[1])];
        for bb in aabbs {
            lo = [lo[0].min(bb[0]), lo[1].min(bb[1])];
            hi = [hi[0].max(bb[2]), hi[1].max(bb[3])];
        }
        // Keep the grid finite even with silly inputs.
        for k in 0..2 {
            if !lo[k].is_finite() || !hi[k].is_finite() {
                lo[k] = -1.0;
                hi[k] = 1.0;
            }
        }
        let origin = [lo[0] - 1.0, lo[1] - 1.0];
        let size = [hi[0] - lo[0] + 2.0, hi[1] - lo[1] + 2.0];
        let mut cell = GRID_CELL_M;
        while (size[0] / cell).ceil() * (size[1] / cell).ceil() > MAX_GRID_CELLS as f64 {
            cell *= 2.0;
        }
        let nx = ((size[0] / cell).ceil() as usize).max(1);
        let ny = ((size[1] / cell).ceil() as usize).max(1);
        let half_diag = cell * std::f64::consts::FRAC_1_SQRT_2 + BIN_MARGIN_M;
        let mut per_cell: Vec<Vec<u32>> = vec![Vec::new(); nx * ny];
        for (i, (prim, bb)) in prims.iter().zip(aabbs).enumerate() {
            let x0 =
                (((bb[0] - BIN_MARGIN_M - origin[0]) / cell).floor().max(0.0) as usize).min(nx - 1);
            let y0 =
                (((bb[1] - BIN_MARGIN_M - origin[1]) / cell).floor().max(0.0) as usize).min(ny - 1);
            let x1 =
                (((bb[2] + BIN_MARGIN_M - origin[0]) / cell).floor().max(0.0) as usize).min(nx - 1);
            let y1 =
                (((bb[3] + BIN_MARGIN_M - origin[1]) / cell).floor().max(0.0) as usize).min(ny - 1);
            for iy in y0..=y1 {
                for ix in x0..=x1 {
                    let centre = [
                        origin[0] + (ix as f64 + 0.5) * cell,
                        origin[1] + (iy as f64 + 0.5) * cell,
                    ];
                    if prim.signed_distance(centre) <= half_diag {
                        per_cell[iy * nx + ix].push(i as u32);
                    }
                }
            }
        }
        let mut starts = Vec::with_capacity(nx * ny + 1);
        let mut items = Vec::new();
        starts.push(0);
        for c in per_cell {
            items.extend_from_slice(&c);
            starts.push(items.len() as u32);
        }
        Grid {
            origin,
            cell,
            inv_cell: 1.0 / cell,
            nx,
            ny,
            starts,
            items,
        }
    }

    fn cell_items(&self, ix: usize, iy: usize) -> &[u32] {
        let k = iy * self.nx + ix;
        &self.items[self.starts[k] as usize..self.starts[k + 1] as usize]
    }

    /// Calls `f` for each non-empty cell overlapping the box `[min_x, min_y, max_x, max_y]`.
    fn for_cells_in(&self, bb: [f64; 4], mut f: impl FnMut(&[u32])) {
        let gx1 = self.origin[0] + self.nx as f64 * self.cell;
        let gy1 = self.origin[1] + self.ny as f64 * self.cell;
        if !(bb[2] >= self.origin[0] && bb[0] <= gx1 && bb[3] >= self.origin[1] && bb[1] <= gy1) {
            return;
        }
        let idx = |v: f64, o: f64, n: usize| {
            (((v - o) * self.inv_cell).floor().max(0.0) as usize).min(n - 1)
        };
        let (x0, x1) = (
            idx(bb[0], self.origin[0], self.nx),
            idx(bb[2], self.origin[0], self.nx),
        );
        let (y0, y1) = (
            idx(bb[1], self.origin[1], self.ny),
            idx(bb[3], self.origin[1], self.ny),
        );
        for iy in y0..=y1 {
            for ix in x0..=x1 {
                let items = self.cell_items(ix, iy);
                if !items.is_empty() {
                    f(items);
                }
            }
        }
    }

    /// Walks the cells a ray crosses in order; `visit(items, t_exit)` returns `true` to stop.
    fn traverse(
        &self,
        o: [f64; 2],
        d: [f64; 2],
        max_t: f64,
        mut visit: impl FnMut(&[u32], f64) -> bool,
    ) {
        let gmax = [
            self.origin[0] + self.nx as f64 * self.cell,
            self.origin[1] + self.ny as f64 * self.cell,
        ];
        // Clip [0, max_t] to the grid.
        let mut t0: f64 = 0.0;
        let mut t1 = max_t;
        for k in 0..2 {
            if d[k] == 0.0 {
                if o[k] < self.origin[k] || o[k] > gmax[k] {
                    return;
                }
            } else {
                let inv = 1.0 / d[k];
                let mut a = (self.origin[k] - o[k]) * inv;
                let mut b = (gmax[k] - o[k]) * inv;
                if a > b {
                    std::mem::swap(&mut a, &mut b);
                }
                t0 = t0.max(a);
                t1 = t1.min(b);
            }
        }
        if t0.is_nan() || t1.is_nan() || t0 > t1 {
            return;
        }
        let p = [o[0] + d[0] * t0, o[1] + d[1] * t0];
        let n = [self.nx, self.ny];
        let mut ic = [0usize; 2];
        let mut step = [0isize; 2];
        let mut t_max = [f64::INFINITY; 2];
        let mut t_delta = [f64::INFINITY; 2];
        for k in 0..2 {
            let f = (p[k] - self.origin[k]) * self.inv_cell;
            let c = (f.floor().max(0.0) as usize).min(n[k] - 1);
            ic[k] = c;
            if d[k] > 0.0 {
                step[k] = 1;
                let boundary = self.origin[k] + (c as f64 + 1.0) * self.cell;
                t_max[k] = (boundary - o[k]) / d[k];
                t_delta[k] = self.cell / d[k];
            } else if d[k] < 0.0 {
                step[k] = -1;
                let boundary = self.origin[k] + c as f64 * self.cell;
                t_max[k] = (boundary - o[k]) / d[k];
                t_delta[k] = -self.cell / d[k];
            }
        }
        // Scalars in the loop: the per-axis arrays above would be indexed dynamically.
        let (mut ix, mut iy) = (ic[0] as isize, ic[1] as isize);
        let (sx, sy) = (step[0], step[1]);
        let (mut tx, mut ty) = (t_max[0], t_max[1]);
        let (dtx, dty) = (t_delta[0], t_delta[1]);
        let (nx, ny) = (self.nx as isize, self.ny as isize);
        let starts = &self.starts[..];
        loop {
            let t_exit = tx.min(ty).min(t1);
            // In range: ix, iy stay within [0, nx) x [0, ny), checked before each step.
            let k = (iy * nx + ix) as usize;
            let (a, b) = (starts[k] as usize, starts[k + 1] as usize);
            if a != b && visit(&self.items[a..b], t_exit) {
                return;
            }
            if t_exit >= t1 {
                return;
            }
            if tx < ty {
                ix += sx;
                if ix < 0 || ix >= nx {
                    return;
                }
                tx += dtx;
            } else {
                iy += sy;
                if iy < 0 || iy >= ny {
                    return;
                }
                ty += dty;
            }
        }
    }
}

/// A random shape at `c` of kind `kind % 4` (pole, box, wall, bar), for the ray-cast tests here
/// and in the lidar model.
#[cfg(test)]
pub(crate) fn random_shape(rng: &mut rand_chacha::ChaCha8Rng, c: [f64; 2], kind: usize) -> Shape {
    use rand::Rng;
    match kind % 4 {
        0 => Shape::Pole {
            center: c,
            radius: rng.random_range(0.01..1.0),
        },
        1 => Shape::Box {
            center: c,
            half_extents: [rng.random_range(0.1..3.0), rng.random_range(0.1..3.0)],
            yaw: rng.random_range(-3.0..3.0),
        },
        2 => Shape::Wall {
            a: c,
            b: [
                c[0] + rng.random_range(-8.0..8.0),
                c[1] + rng.random_range(-8.0..8.0),
            ],
            thickness: rng.random_range(0.02..0.3),
        },
        _ => Shape::Bar {
            a: c,
            b: [
                c[0] + rng.random_range(-4.0..4.0),
                c[1] + rng.random_range(-4.0..4.0),
            ],
            radius: rng.random_range(0.005..0.05),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};

    fn obstacle(shape: Shape) -> Obstacle {
        Obstacle {
            name: "o".into(),
            kind: ObstacleKind::Other,
            shape,
            top: DEFAULT_TOP_M,
            surveyed: true,
        }
    }

    fn world(shapes: Vec<Shape>) -> World {
        World::new(
            [-20.0, -20.0],
            [20.0, 20.0],
            shapes.into_iter().map(obstacle).collect(),
        )
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn ray_hits_pole_exactly() {
        let w = world(vec![Shape::Pole {
            center: [5.0, 0.0],
            radius: 0.5,
        }]);
        let (d, i) = w.ray_cast([0.0, 0.0], 0.0, 12.0).unwrap();
        assert!(close(d, 4.5) && i == 0, "{d}");
        // Tangent-ish off-centre ray: distance to chord entry.
        let (d, _) = w.ray_cast([0.0, 0.3], 0.0, 12.0).unwrap();
        assert!(close(d, 5.0 - (0.25f64 - 0.09).sqrt()), "{d}");
        assert!(w.ray_cast([0.0, 0.6], 0.0, 12.0).is_none());
        assert!(
            w.ray_cast([0.0, 0.0], PI, 12.0).is_none(),
            "behind the origin"
        );
        assert!(
            w.ray_cast([0.0, 0.0], 0.0, 4.4).is_none(),
            "beyond max range"
        );
        let (d, _) = w.ray_cast([5.1, 0.0], 1.0, 12.0).unwrap();
        assert_eq!(d, 0.0, "starting inside hits at 0");
    }

    #[test]
    fn ray_hits_rotated_box_and_wall() {
        // A box rotated 45°, centred 10 m north: its corner faces the origin.
        let w = world(vec![Shape::Box {
            center: [0.0, 10.0],
            half_extents: [1.0, 1.0],
            yaw: FRAC_PI_4,
        }]);
        let (d, _) = w.ray_cast([0.0, 0.0], FRAC_PI_2, 20.0).unwrap();
        assert!(close(d, 10.0 - 2f64.sqrt()), "{d}");
        // Unrotated wall from (3,-5) to (3,5), 0.2 thick: hit at x = 2.9.
        let w = world(vec![Shape::Wall {
            a: [3.0, -5.0],
            b: [3.0, 5.0],
            thickness: 0.2,
        }]);
        let (d, _) = w.ray_cast([0.0, 0.0], 0.0, 12.0).unwrap();
        assert!(close(d, 2.9), "{d}");
        // At 45° the ray meets x = 2.9 at distance 2.9·√2.
        let (d, _) = w.ray_cast([0.0, 0.0], FRAC_PI_4, 12.0).unwrap();
        assert!(close(d, 2.9 * 2f64.sqrt()), "{d}");
        // Past the square end (y = 5) it misses.
        assert!(w.ray_cast([0.0, 5.5], 0.0, 12.0).is_none());
        assert_eq!(w.ray_cast([3.0, 0.0], 2.0, 12.0).unwrap().0, 0.0);
    }

    #[test]
    fn ray_hits_bar_sides_and_round_ends() {
        let w = world(vec![Shape::Bar {
            a: [4.0, -1.0],
            b: [4.0, 1.0],
            radius: 0.05,
        }]);
        let (d, _) = w.ray_cast([0.0, 0.0], 0.0, 12.0).unwrap();
        assert!(close(d, 3.95), "{d}");
        // Through the round end cap at y = 1.03: circle chord.
        let (d, _) = w.ray_cast([0.0, 1.03], 0.0, 12.0).unwrap();
        assert!(close(d, 4.0 - (0.0025f64 - 0.0009).sqrt()), "{d}");
        assert!(w.ray_cast([0.0, 1.06], 0.0, 12.0).is_none());
        // A diagonal bar hit from its side.
        let w = world(vec![Shape::Bar {
            a: [2.0, 0.0],
            b: [0.0, 2.0],
            radius: 0.1,
        }]);
        let (d, _) = w.ray_cast([0.0, 0.0], FRAC_PI_4, 12.0).unwrap();
        assert!(close(d, 2f64.sqrt() - 0.1), "{d}");
    }

    #[test]
    fn capsule_shortcuts_agree_with_the_pieces() {
        // The capsule's interval as the union of its rectangle and end discs, no shortcut.
        fn pieces(
            a: [f64; 2],
            u: [f64; 2],
            len: f64,
            r: f64,
            o: [f64; 2],
            d: [f64; 2],
        ) -> Option<(f64, f64)> {
            let q = sub(o, a);
            let lo = [dot(q, u) - len * 0.5, -q[0] * u[1] + q[1] * u[0]];
            let ld = [dot(d, u), -d[0] * u[1] + d[1] * u[0]];
            let b = [a[0] + u[0] * len, a[1] + u[1] * len];
            let acc = merge(slab(lo, ld, [len * 0.5, r]), circle_interval(o, d, a, r));
            let iv = merge(acc, circle_interval(o, d, b, r))?;
            (iv.1 >= 0.0).then_some(iv)
        }
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut hits, mut misses) = (0, 0);
        for _ in 0..200_000 {
            let a = [rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0)];
            let th: f64 = rng.random_range(-PI..PI);
            let u = [th.cos(), th.sin()];
            let len = rng.random_range(0.0..4.0);
            let r = if rng.random_bool(0.5) {
                0.03
            } else {
                rng.random_range(0.01..1.0)
            };
            let prim = Prim::Capsule { a, u, len, r };
            let o = [rng.random_range(-6.0..6.0), rng.random_range(-6.0..6.0)];
            // Axis-parallel rays too: the strip's degenerate case.
            let phi: f64 = if rng.random_bool(0.05) {
                th
            } else {
                rng.random_range(-PI..PI)
            };
            let d = [phi.cos(), phi.sin()];
            let got = prim.ray_interval(o, d);
            let want = pieces(a, u, len, r, o, d);
            match (got, want) {
                (None, None) => misses += 1,
                (Some(g), Some(w)) => {
                    assert!(
                        (g.0 - w.0).abs() < 1e-9 && (g.1 - w.1).abs() < 1e-9,
                        "{g:?} vs {w:?}"
                    );
                    hits += 1;
                }
                _ => {
                    panic!("{got:?} vs {want:?} (a {a:?} u {u:?} len {len} r {r} o {o:?} d {d:?})")
                }
            }
        }
        assert!(
            hits > 10_000 && misses > 10_000,
            "{hits} hits, {misses} misses"
        );
    }

    #[test]
    fn one_centimetre_wire_is_never_missed() {
        // A wire 1 cm thick, 11 m away, swept by many rays from many origins.
        let w = world(vec![Shape::Bar {
            a: [11.0, -3.0],
            b: [11.0, 3.0],
            radius: 0.005,
        }]);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..20_000 {
            let o: [f64; 2] = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            let target: [f64; 2] = [11.0, rng.random_range(-2.9..2.9)];
            let ang = (target[1] - o[1]).atan2(target[0] - o[0]);
            let hit = w.ray_cast(o, ang, 13.0);
            assert!(hit.is_some(), "missed from {o:?} at {ang}");
            let expect = (10.995 - o[0]) / ang.cos();
            assert!((hit.unwrap().0 - expect).abs() < 1e-9);
        }
    }

    #[test]
    fn grid_agrees_with_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut shapes = Vec::new();
        for _ in 0..60 {
            let c = [rng.random_range(-18.0..18.0), rng.random_range(-18.0..18.0)];
            let kind = rng.random_range(0..4);
            shapes.push(random_shape(&mut rng, c, kind));
        }
        let w = world(shapes);
        for _ in 0..20_000 {
            let o = [rng.random_range(-25.0..25.0), rng.random_range(-25.0..25.0)];
            let ang = rng.random_range(-PI..PI);
            let dir = [ang.cos(), ang.sin()];
            let mut brute: Option<(f64, usize)> = None;
            for (i, p) in w.prims.iter().enumerate() {
                if let Some((t_in, _)) = p.ray_interval(o, dir) {
                    let t = t_in.max(0.0);
                    if t <= 12.0 && brute.is_none_or(|(bt, _)| t < bt) {
                        brute = Some((t, i));
                    }
                }
            }
            let got = w.ray_cast(o, ang, 12.0);
            let mut near = Vec::new();
            w.obstacles_near(o, 12.0, &mut near);
            let among = w.ray_cast_among(&near, o, dir, 12.0, |_, t, _| Some(t.max(0.0)));
            match (got, among) {
                (Some((a, _)), Some((b, _))) => assert!(close(a, b), "{a} vs {b}"),
                (None, None) => {}
                other => panic!("candidates {other:?} from {o:?} at {ang}"),
            }
            match (got, brute) {
                (Some((a, _)), Some((b, _))) => assert!(close(a, b), "{a} vs {b}"),
                (None, None) => {}
                other => panic!("grid {other:?} from {o:?} at {ang}"),
            }
            // Clearance: the brute force minimum.
            let (c, _) = w.clearance(o);
            let cb = w
                .prims
                .iter()
                .map(|p| p.signed_distance(o))
                .fold(f64::INFINITY, f64::min);
            assert!(close(c, cb));
            // Collision agrees with clearance.
            assert_eq!(w.collision(o, 0.3).is_some(), c <= 0.3, "at {o:?}");
        }
    }

    #[test]
    fn views_hold_every_ray_that_hits() {
        // GIVEN random shapes and points, some inside or touching them
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let (mut hits, mut spans) = (0, 0);
        for _ in 0..3000 {
            let c = [rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0)];
            let shape = match rng.random_range(0..3) {
                0 => Shape::Pole {
                    center: c,
                    radius: rng.random_range(0.01..2.0),
                },
                1 => Shape::Box {
                    center: c,
                    half_extents: [rng.random_range(0.05..4.0), rng.random_range(0.05..4.0)],
                    yaw: rng.random_range(-3.0..3.0),
                },
                _ => Shape::Bar {
                    a: c,
                    b: [
                        c[0] + rng.random_range(-6.0..6.0),
                        c[1] + rng.random_range(-6.0..6.0),
                    ],
                    radius: rng.random_range(0.005..0.5),
                },
            };
            let w = world(vec![shape]);
            let p = [rng.random_range(-9.0..9.0), rng.random_range(-9.0..9.0)];
            let view = w.view_from(0, p).unwrap();
            assert!(view.bound <= w.prims[0].signed_distance(p).max(0.0));
            spans += view.span.is_some() as usize;
            // WHEN rays fan out from the point, THEN every hit lies within the view
            for k in 0..720 {
                let a = k as f64 * std::f64::consts::TAU / 720.0;
                let d = [a.cos(), a.sin()];
                let Some((t_in, _)) = w.prims[0].ray_interval(p, d) else {
                    continue;
                };
                hits += 1;
                assert!(t_in.max(0.0) >= view.bound, "{t_in} < {}", view.bound);
                if let Some((lo, hi)) = view.span {
                    assert!(cross(lo, hi) > 0.0, "span not under π");
                    assert!(cross(lo, d) >= 0.0 && cross(d, hi) >= 0.0, "{p:?} {a}");
                }
            }
        }
        assert!(hits > 50_000 && spans > 2000, "{hits} hits, {spans} spans");
    }

    #[test]
    fn clearance_and_collision() {
        let w = world(vec![
            Shape::Pole {
                center: [5.0, 0.0],
                radius: 0.5,
            },
            Shape::Box {
                center: [-5.0, 0.0],
                half_extents: [1.0, 2.0],
                yaw: 0.0,
            },
        ]);
        let (d, i) = w.clearance([0.0, 0.0]);
        assert!(close(d, 4.0) && i == Some(1), "{d} {i:?}");
        let (d, i) = w.clearance([5.0, 0.2]);
        assert!(close(d, -0.3) && i == Some(0), "inside is negative: {d}");
        // Outside a box corner: Euclidean distance to the corner.
        assert!(close(w.clearance([-3.0, 3.0]).0, 2f64.sqrt()));
        assert_eq!(w.collision([4.0, 0.0], 0.5), Some(0), "touching counts");
        assert_eq!(w.collision([3.9, 0.0], 0.5), None);
        assert_eq!(w.collision([-3.8, 0.0], 0.25), Some(1));
        assert_eq!(world(vec![]).clearance([0.0, 0.0]), (f64::INFINITY, None));
    }

    #[test]
    fn segment_clearance() {
        let w = world(vec![
            Shape::Pole {
                center: [5.0, 0.0],
                radius: 0.5,
            },
            Shape::Wall {
                a: [0.0, 5.0],
                b: [10.0, 5.0],
                thickness: 0.2,
            },
            Shape::Bar {
                a: [-5.0, -5.0],
                b: [-5.0, 5.0],
                radius: 0.02,
            },
        ]);
        assert!(
            !w.segment_clear([0.0, 0.0], [10.0, 0.0], 0.25),
            "through the pole"
        );
        assert!(
            w.segment_clear([0.0, 1.0], [10.0, 1.0], 0.25),
            "0.5 m from the pole"
        );
        assert!(
            !w.segment_clear([0.0, 1.0], [10.0, 1.0], 0.5),
            "exactly touching"
        );
        assert!(
            !w.segment_clear([2.0, 0.0], [2.0, 10.0], 0.1),
            "through the wall"
        );
        assert!(
            w.segment_clear([0.0, 4.6], [10.0, 4.6], 0.25),
            "along the wall, 0.3 m off"
        );
        assert!(
            !w.segment_clear([0.0, 4.0], [-10.0, 4.0], 0.0),
            "across the thin bar"
        );
        assert!(
            w.segment_clear([-4.0, -6.0], [-4.0, 6.0], 0.5),
            "parallel to the bar"
        );
        // Beyond the wall's square end: the corner (10.0, 5.1) is 0.4 m from (10.4, 5.1).
        assert!(w.segment_clear([10.4, 4.0], [10.4, 6.0], 0.39));
        assert!(!w.segment_clear([10.4, 4.0], [10.4, 6.0], 0.41));
    }

    #[test]
    fn normals_point_out() {
        let w = world(vec![
            Shape::Box {
                center: [0.0, 0.0],
                half_extents: [1.0, 1.0],
                yaw: 0.0,
            },
            Shape::Pole {
                center: [5.0, 0.0],
                radius: 1.0,
            },
        ]);
        let n = w.surface_normal(0, [1.0, 0.2]);
        assert!(close(n[0], 1.0) && close(n[1], 0.0));
        let n = w.surface_normal(1, [5.0, 1.0]);
        assert!(close(n[0], 0.0) && close(n[1], 1.0));
    }
}
