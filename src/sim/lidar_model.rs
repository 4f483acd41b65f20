//! The RPLiDAR A1 as a measurement model: a ray cast into the [`World`] plus the sensor's noise.
//!
//! The beam leaves the sensor horizontally in the body frame (FLU, see [`crate::frames`]), at a
//! bearing counter-clockwise from the body's forward axis. The vehicle's roll and pitch tilt it:
//! a beam that points down meets the ground plane `z = 0` at 3D distance `z / sin(depression)`,
//! which is how a tilting multicopter sees the ground. Obstacles are vertical extrusions from the
//! ground up to [`crate::sim::world::Obstacle::top`]; a beam hits one only where its height lies
//! between 0 and the top (it may pass over a low obstacle or come down onto its roof).
//!
//! Noise ([`LidarNoise`]): Gaussian range noise, random dropouts, dropouts beyond the maximum and
//! below the minimum range and at grazing incidence, and rare spurious short readings (dust,
//! cross-talk, reflections of the frame): the very thing the paper's noise filter removes.
//!
//! # Quality scale
//! [`LidarModel::measure`] returns the 6-bit quality of the A1's standard scan node (0-63, the
//! value of `msg::ScanSample::quality`; on the wire it is shifted left by 2). 0 means no return.
//! A real A1 reports 47 for nearly every valid return, and so do we, spurious readings included:
//! quality cannot tell them apart, which is why the filter exists.
//!
//! Pure: the randomness comes from a seeded `ChaCha8Rng`, a fixed number of draws per call.

use crate::sim::world::World;
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// The quality value of a valid return (6-bit scale, 0-63); see the module docs.
pub const QUALITY_VALID: u8 = 47;

/// Noise parameters of the simulated lidar; the defaults resemble an RPLiDAR A1.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LidarNoise {
    /// Maximum range, metres (> `min_range_m`); beyond it there is no return. A1: 12 m.
    pub max_range_m: f64,
    /// Minimum range, metres (>= 0); nearer returns read as no return. A1: 0.15 m.
    pub min_range_m: f64,
    /// Range noise standard deviation relative to the range (>= 0, 0.01 = 1 %).
    pub range_sigma_rel: f64,
    /// Floor of the range noise standard deviation, metres (>= 0).
    pub range_sigma_min_m: f64,
    /// Probability that a valid return is dropped (reads 0), in [0, 1].
    pub dropout_prob: f64,
    /// Incidence angle (between the beam and the surface normal) above which returns start to
    /// drop, degrees in [0, 90]; the drop probability rises linearly to 1 at 90°.
    pub grazing_start_deg: f64,
    /// Probability of a spurious short reading in place of the real one, in [0, 1].
    pub spurious_prob: f64,
    /// Shortest spurious reading, metres.
    pub spurious_min_m: f64,
    /// Longest spurious reading, metres (>= `spurious_min_m`).
    pub spurious_max_m: f64,
    /// Whether beams that point down see the ground plane z = 0.
    pub ground_hits: bool,
    /// `[lidar.mount]`: how the simulated A1 sits on the vehicle (yaw, upside down, offset),
    /// the same fields as relaxd's `[lidar.mount]`. The SITL measures from the mounted pose
    /// ([`crate::sim::sitl::Sitl::lidar_poll_output`]); the model itself measures in the frame
    /// of the pose it is given, and `relax train`'s environment, which builds its scans from
    /// the model directly, ignores the mount.
    pub mount: crate::frames::LidarMount,
}

impl Default for LidarNoise {
    fn default() -> Self {
        LidarNoise {
            max_range_m: 12.0,
            min_range_m: 0.15,
            range_sigma_rel: 0.01,
            range_sigma_min_m: 0.01,
            dropout_prob: 0.02,
            grazing_start_deg: 80.0,
            spurious_prob: 0.005,
            spurious_min_m: 0.2,
            spurious_max_m: 2.0,
            ground_hits: true,
            mount: crate::frames::LidarMount::default(),
        }
    }
}

impl LidarNoise {
    /// A noiseless sensor with the A1's range limits (for tests and ground truth).
    pub fn ideal() -> Self {
        LidarNoise {
            range_sigma_rel: 0.0,
            range_sigma_min_m: 0.0,
            dropout_prob: 0.0,
            grazing_start_deg: 90.0,
            spurious_prob: 0.0,
            ..LidarNoise::default()
        }
    }

    /// Problems with the parameters, one message per bad field (empty when all are valid).
    pub fn problems(&self) -> Vec<(&'static str, String)> {
        let mut out = Vec::new();
        let prob = |v: f64| (0.0..=1.0).contains(&v);
        // Written so that NaN fails every check.
        let nonneg = |v: f64| v >= 0.0;
        if !nonneg(self.min_range_m) {
            out.push((
                "min_range_m",
                format!("must be >= 0, got {}", self.min_range_m),
            ));
        }
        if !nonneg(self.max_range_m - self.min_range_m) || self.max_range_m == self.min_range_m {
            out.push((
                "max_range_m",
                format!("must exceed min_range_m, got {}", self.max_range_m),
            ));
        }
        if !nonneg(self.range_sigma_rel) {
            out.push((
                "range_sigma_rel",
                format!("must be >= 0, got {}", self.range_sigma_rel),
            ));
        }
        if !nonneg(self.range_sigma_min_m) {
            out.push((
                "range_sigma_min_m",
                format!("must be >= 0, got {}", self.range_sigma_min_m),
            ));
        }
        if !prob(self.dropout_prob) {
            out.push((
                "dropout_prob",
                format!("must be in [0, 1], got {}", self.dropout_prob),
            ));
        }
        if !prob(self.spurious_prob) {
            out.push((
                "spurious_prob",
                format!("must be in [0, 1], got {}", self.spurious_prob),
            ));
        }
        if !(0.0..=90.0).contains(&self.grazing_start_deg) {
            out.push((
                "grazing_start_deg",
                format!("must be in [0, 90], got {}", self.grazing_start_deg),
            ));
        }
        if !(self.spurious_min_m >= 0.0 && self.spurious_max_m >= self.spurious_min_m) {
            out.push((
                "spurious_max_m",
                format!(
                    "need 0 <= spurious_min_m <= spurious_max_m, got {}..{}",
                    self.spurious_min_m, self.spurious_max_m
                ),
            ));
        }
        out
    }
}

/// Where the lidar is and how it is tilted: map-frame position (ENU, metres) and FLU attitude
/// (radians): positive roll = right side down, positive pitch = nose down, yaw CCW from east.
#[derive(Copy, Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LidarPose {
    /// East, metres.
    pub x: f64,
    /// North, metres.
    pub y: f64,
    /// Height above the ground, metres.
    pub z: f64,
    /// Roll about the forward axis, radians (positive: right side down).
    pub roll: f64,
    /// Pitch about the left axis, radians (positive: nose down).
    pub pitch: f64,
    /// Heading, radians counter-clockwise from east.
    pub yaw: f64,
}

impl LidarPose {
    /// The pose of a sensor at `(x_m, y_m)` in this pose's body frame (FLU), with the same
    /// attitude: the offset turned by the whole attitude, so a tilted vehicle carries its
    /// sensor up or down with it.
    pub fn offset_in_body(&self, x_m: f64, y_m: f64) -> LidarPose {
        let f = BeamFrame::new(self);
        LidarPose {
            x: self.x + x_m * f.forward[0] + y_m * f.left[0],
            y: self.y + x_m * f.forward[1] + y_m * f.left[1],
            z: self.z + x_m * f.forward[2] + y_m * f.left[2],
            ..*self
        }
    }
}

/// What a beam met, without noise.
#[derive(Copy, Clone, Debug, PartialEq)]
pub enum BeamHit {
    /// An obstacle (index into [`World::obstacles`]).
    Obstacle {
        /// 3D distance along the beam, metres.
        range_m: f64,
        /// Which obstacle.
        index: usize,
        /// Cosine of the angle between the beam and the surface normal, in [0, 1].
        cos_incidence: f64,
    },
    /// The ground plane.
    Ground {
        /// 3D distance along the beam, metres.
        range_m: f64,
        /// Cosine of the angle between the beam and the vertical, in [0, 1].
        cos_incidence: f64,
    },
}

impl BeamHit {
    /// 3D distance along the beam, metres.
    pub fn range_m(&self) -> f64 {
        match *self {
            BeamHit::Obstacle { range_m, .. } | BeamHit::Ground { range_m, .. } => range_m,
        }
    }

    /// Cosine of the angle between the beam and the surface normal, in [0, 1].
    pub fn cos_incidence(&self) -> f64 {
        match *self {
            BeamHit::Obstacle { cos_incidence, .. } | BeamHit::Ground { cos_incidence, .. } => {
                cos_incidence
            }
        }
    }
}

/// The first two columns of the body-to-map rotation `R = Rz(yaw) · Ry(pitch) · Rx(roll)`: the
/// map-frame images of the body's forward and left axes. Rx(roll) turns the left axis up for
/// positive roll (right side down); Ry(pitch) turns forward down for positive pitch.
#[derive(Copy, Clone, Debug, PartialEq)]
struct BeamFrame {
    forward: [f64; 3],
    left: [f64; 3],
}

impl BeamFrame {
    fn new(pose: &LidarPose) -> BeamFrame {
        let (sr, cr) = pose.roll.sin_cos();
        let (sp, cp) = pose.pitch.sin_cos();
        let (sy, cy) = pose.yaw.sin_cos();
        let rotate = |v1: [f64; 3]| {
            let v2 = [cp * v1[0] + sp * v1[2], v1[1], -sp * v1[0] + cp * v1[2]];
            [cy * v2[0] - sy * v2[1], sy * v2[0] + cy * v2[1], v2[2]]
        };
        BeamFrame {
            forward: rotate([1.0, 0.0, 0.0]),
            left: rotate([0.0, cr, sr]),
        }
    }

    /// The beam's map-frame direction for a bearing CCW from the body's forward axis.
    fn direction(&self, angle_ccw_rad: f64) -> [f64; 3] {
        let (sa, ca) = angle_ccw_rad.sin_cos();
        self.direction_sc(sa, ca)
    }

    /// [`BeamFrame::direction`] from the bearing's sine and cosine.
    #[inline]
    fn direction_sc(&self, sa: f64, ca: f64) -> [f64; 3] {
        [
            ca * self.forward[0] + sa * self.left[0],
            ca * self.forward[1] + sa * self.left[1],
            ca * self.forward[2] + sa * self.left[2],
        ]
    }
}

/// The noiseless first hit of a beam within `max_range_m`, if any.
pub fn trace_beam(
    world: &World,
    pose: &LidarPose,
    angle_ccw_rad: f64,
    max_range_m: f64,
    ground_hits: bool,
) -> Option<BeamHit> {
    let frame = BeamFrame::new(pose);
    trace_dir(
        world,
        pose,
        &Beam::new(frame.direction(angle_ccw_rad)),
        max_range_m,
        ground_hits,
        Candidates::Grid,
    )
}

/// Which obstacles a beam tests; all give the same hit (see [`World::ray_cast_with`]).
#[derive(Copy, Clone, Debug)]
enum Candidates<'a> {
    /// The world's grid.
    Grid,
    /// Every obstacle within max range of the sensor (see [`NearCache`]).
    Near(&'a [u32]),
    /// The entries of the beam's bearing bin in one revolution at this pose, nearest bound
    /// first (see [`ScanBins`]).
    Sorted(&'a [(f64, u32)]),
    /// Every obstacle, no pruning: the reference the others are tested against.
    #[cfg(test)]
    Brute,
}

/// A beam's map-frame direction `d` (unit vector) with what a ray cast derives from it: its
/// horizontal length `h`, unit horizontal direction and slope (rise per horizontal metre).
/// `dir` and `slope` are meaningless when `h` is about 0 (a vertical beam).
#[derive(Copy, Clone, Debug)]
struct Beam {
    d: [f64; 3],
    h: f64,
    dir: [f64; 2],
    slope: f64,
}

impl Beam {
    #[inline]
    fn new(d: [f64; 3]) -> Beam {
        // Not `hypot`: glibc's costs ~30 ns, a tenth of a beam's whole budget, and its extra
        // care (overflow, last-ulp rounding) buys nothing for a unit vector's components.
        let h = (d[0] * d[0] + d[1] * d[1]).sqrt();
        Beam {
            d,
            h,
            dir: [d[0] / h, d[1] / h],
            slope: d[2] / h,
        }
    }
}

/// The first hit of `beam`. A revolution makes its beams in one tight loop first, where the
/// divisions of [`Beam::new`] overlap, then casts them.
fn trace_dir(
    world: &World,
    pose: &LidarPose,
    beam: &Beam,
    max_range_m: f64,
    ground_hits: bool,
    candidates: Candidates<'_>,
) -> Option<BeamHit> {
    let Beam { d, h, dir, slope } = *beam;
    let ground = ground_hit(pose, d, max_range_m, ground_hits);
    if h < 1e-9 {
        return ground;
    }
    // Horizontal distance t corresponds to 3D distance t / h and height z + t · slope.
    let t_max = ground.map_or(max_range_m * h, |g| g.range_m() * h);
    let z = pose.z;
    let obstacles = world.obstacles();
    let accept = |i: usize, t_in: f64, t_out: f64| {
        let top = obstacles[i].top;
        let t = t_in.max(0.0);
        let height = z + t * slope;
        if height <= top {
            // Below zero the ground is hit first; the cap on t_max makes that win.
            (height >= 0.0).then_some(t)
        } else if slope < 0.0 {
            // Coming down onto the roof.
            let t_top = (top - z) / slope;
            (t_top <= t_out).then_some(t_top.max(t))
        } else {
            None
        }
    };
    let origin = [pose.x, pose.y];
    let hit = match candidates {
        Candidates::Grid => world.ray_cast_with(origin, dir, t_max, accept),
        Candidates::Near(items) => world.ray_cast_among(items, origin, dir, t_max, accept),
        Candidates::Sorted(items) => world.ray_cast_sorted(items, origin, dir, t_max, accept),
        #[cfg(test)]
        Candidates::Brute => world.ray_cast_brute(origin, dir, t_max, accept),
    };
    match hit {
        Some((t, index)) => {
            let height = z + t.max(0.0) * slope;
            let p = [pose.x + dir[0] * t, pose.y + dir[1] * t];
            let cos_inc = if height >= obstacles[index].top - 1e-9 && slope < 0.0 && t > 0.0 {
                d[2].abs()
            } else {
                let n = world.surface_normal(index, p);
                (n[0] * d[0] + n[1] * d[1]).abs()
            };
            Some(BeamHit::Obstacle {
                range_m: t / h,
                index,
                cos_incidence: cos_inc.clamp(0.0, 1.0),
            })
        }
        None => ground,
    }
}

/// Where a beam with map-frame direction `d` meets the ground plane within range, if it does.
#[inline]
fn ground_hit(
    pose: &LidarPose,
    d: [f64; 3],
    max_range_m: f64,
    ground_hits: bool,
) -> Option<BeamHit> {
    if !(ground_hits && d[2] < 0.0) {
        return None;
    }
    let s = pose.z.max(0.0) / -d[2];
    (s <= max_range_m).then_some(BeamHit::Ground {
        range_m: s,
        cos_incidence: d[2].abs().min(1.0),
    })
}

/// A monotone stand-in for the bearing of `v` (not necessarily unit), in `[0, 4)` over
/// `[0, 2π)`: one division instead of an `atan2`. Opposite vectors differ by exactly 2.
#[inline]
fn pseudo_angle(v: [f64; 2]) -> f64 {
    let [x, y] = v;
    if y >= 0.0 {
        if x >= 0.0 {
            y / (x + y)
        } else {
            1.0 - x / (y - x)
        }
    } else if x < 0.0 {
        2.0 - y / (-x - y)
    } else {
        3.0 + x / (x - y)
    }
}

/// Bearing bins of one revolution (over [`pseudo_angle`]).
const SCAN_BINS: usize = 256;
/// Widening of each obstacle's bearing interval, pseudo-angle units (~1e-7 rad): rounding in
/// the interval and in a beam's direction cannot push a beam out of a bin it belongs in. The
/// bounding circles' own 0.1 mm margin is much wider still.
const BIN_WIDEN: f64 = 1e-7;

/// For one sensor position, the obstacles a horizontal ray in each bearing bin may hit, each
/// with a lower bound on its hit distance (its distance from the sensor, see
/// [`World::view_from`]), nearest first: a beam tests only its bin, and stops once the nearest
/// hit beats the next bound.
#[derive(Clone, Debug, Default)]
struct ScanBins {
    /// `starts[k]..starts[k + 1]` indexes `entries` for bin `k`.
    starts: Vec<u32>,
    entries: Vec<(f64, u32)>,
    /// Scratch: `(bound, index, first bin, last bin)` per obstacle in range.
    spans: Vec<(f64, u32, i64, i64)>,
}

impl ScanBins {
    /// Rebuilds the bins for a sensor at `p` from `items` (every obstacle within `max_range_m`
    /// of `p`, and maybe more); obstacles whose bound lies beyond `max_range_m` are left out
    /// (a beam's horizontal reach is at most its 3D range).
    fn rebuild(&mut self, world: &World, p: [f64; 2], items: &[u32], max_range_m: f64) {
        let scale = SCAN_BINS as f64 / 4.0;
        self.spans.clear();
        for &i in items {
            let Some(view) = world.view_from(i as usize, p) else {
                continue;
            };
            let bound = view.bound;
            // NaN geometry is left out too.
            if bound.is_nan() || bound > max_range_m {
                continue;
            }
            let (k0, k1) = match view.span {
                // At or inside the footprint: every bearing.
                None => (0, SCAN_BINS as i64 - 1),
                Some((lo, hi)) => {
                    let lo = pseudo_angle(lo) - BIN_WIDEN;
                    let mut hi = pseudo_angle(hi) + BIN_WIDEN;
                    if hi < lo {
                        // The interval wraps through bearing 0.
                        hi += 4.0;
                    }
                    let k0 = (lo * scale).floor() as i64;
                    let k1 = ((hi * scale).floor() as i64).min(k0 + SCAN_BINS as i64 - 1);
                    (k0, k1)
                }
            };
            self.spans.push((bound, i, k0, k1));
        }
        // Nearest bound first; filling the bins in this order keeps every bin sorted.
        self.spans
            .sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let bin = |k: i64| k.rem_euclid(SCAN_BINS as i64) as usize;
        self.starts.clear();
        self.starts.resize(SCAN_BINS + 1, 0);
        for &(_, _, k0, k1) in &self.spans {
            for k in k0..=k1 {
                self.starts[bin(k) + 1] += 1;
            }
        }
        for k in 0..SCAN_BINS {
            self.starts[k + 1] += self.starts[k];
        }
        let total = self.starts[SCAN_BINS] as usize;
        self.entries.clear();
        self.entries.resize(total, (0.0, 0));
        // `next[k]` = where bin k's next entry goes; reuse `starts` shifted by one bin.
        let mut next: [u32; SCAN_BINS] = [0; SCAN_BINS];
        next.copy_from_slice(&self.starts[..SCAN_BINS]);
        for &(bound, i, k0, k1) in &self.spans {
            for k in k0..=k1 {
                let b = bin(k);
                self.entries[next[b] as usize] = (bound, i);
                next[b] += 1;
            }
        }
    }

    /// The bin holding horizontal direction `dir`.
    #[inline]
    fn bin_of(dir: [f64; 2]) -> usize {
        let k = pseudo_angle(dir) * (SCAN_BINS as f64 / 4.0);
        // Range first: there the compiler drops the saturating cast's checks, and the two
        // ends keep what that cast gave (NaN and below 0 to 0).
        if (0.0..SCAN_BINS as f64).contains(&k) {
            k as u32 as usize
        } else if k >= SCAN_BINS as f64 {
            SCAN_BINS - 1
        } else {
            0
        }
    }

    /// Bin `k`'s candidates, nearest bound first.
    #[inline]
    fn bin(&self, k: usize) -> &[(f64, u32)] {
        &self.entries[self.starts[k] as usize..self.starts[k + 1] as usize]
    }

    /// The candidates of the bin holding horizontal direction `dir`, nearest bound first.
    #[cfg(test)]
    fn for_direction(&self, dir: [f64; 2]) -> &[(f64, u32)] {
        self.bin(ScanBins::bin_of(dir))
    }
}

/// A simulated lidar: noise parameters and its own random stream.
#[derive(Clone, Debug)]
pub struct LidarModel {
    noise: LidarNoise,
    /// `cos(grazing_start_deg)`: computed once, not per beam.
    grazing_cos: f64,
    rng: ChaCha8Rng,
    /// The rotation for the last attitude seen: a revolution usually shares one.
    frame: Option<((f64, f64, f64), BeamFrame)>,
    /// Obstacles near where the sensor was: reused while it stays within [`NEAR_SLACK_M`].
    near: Option<NearCache>,
    /// Bearing bins of the last [`LidarModel::measure_revolution`].
    bins: ScanBins,
    /// `(angle, sin, cos)` of the last revolution's bearings: they rarely change.
    trig: Vec<(f64, f64, f64)>,
    /// Scratch of a revolution: each beam's map-frame direction and bearing bin.
    beams: Vec<([f64; 3], u32)>,
    /// Scratch of a revolution: its words of the random stream, three per beam.
    words: Vec<u64>,
}

/// How far the sensor may move before [`LidarModel`] recollects the nearby obstacles, metres.
const NEAR_SLACK_M: f64 = 1.0;

#[derive(Clone, Debug)]
struct NearCache {
    world_id: u64,
    centre: [f64; 2],
    reach: f64,
    items: Vec<u32>,
}

/// The uniforms one measurement draws, always all of them, in this order.
#[derive(Copy, Clone, Debug)]
struct Draws {
    spurious: f64,
    spurious_range: f64,
    drop: f64,
    graze: f64,
    u1: f64,
    u2: f64,
}

impl Draws {
    /// The uniforms of one measurement from its three words of the stream.
    #[inline]
    fn from_words(a: u64, b: u64, c: u64) -> Draws {
        let split = |v: u64| {
            const SCALE: f64 = 1.0 / 4_294_967_296.0;
            ((v >> 32) as f64 * SCALE, (v & 0xffff_ffff) as f64 * SCALE)
        };
        let (spurious, spurious_range) = split(a);
        let (drop, graze) = split(b);
        let (u1, u2) = split(c);
        Draws {
            spurious,
            spurious_range,
            drop,
            graze,
            u1,
            u2,
        }
    }
}

impl LidarModel {
    /// A lidar with these noise parameters and a seeded random stream.
    pub fn new(noise: LidarNoise, seed: u64) -> LidarModel {
        LidarModel {
            grazing_cos: noise.grazing_start_deg.to_radians().cos(),
            noise,
            rng: ChaCha8Rng::seed_from_u64(seed),
            frame: None,
            near: None,
            bins: ScanBins::default(),
            trig: Vec::new(),
            beams: Vec::new(),
            words: Vec::new(),
        }
    }

    /// The noise parameters.
    pub fn noise(&self) -> &LidarNoise {
        &self.noise
    }

    /// A fixed number of draws per call keeps the stream aligned whatever the geometry.
    /// Six 32-bit uniforms in [0, 1) from three 64-bit draws: plenty for noise.
    #[inline]
    fn draw(&mut self) -> Draws {
        let a = self.rng.next_u64();
        let b = self.rng.next_u64();
        let c = self.rng.next_u64();
        Draws::from_words(a, b, c)
    }

    /// The spurious short reading these draws make, if they make one.
    #[inline]
    fn spurious(&self, u: &Draws) -> Option<(f32, u8)> {
        let n = &self.noise;
        (u.spurious < n.spurious_prob).then(|| {
            let r = n.spurious_min_m + (n.spurious_max_m - n.spurious_min_m) * u.spurious_range;
            (r as f32, QUALITY_VALID)
        })
    }

    /// [`LidarModel::spurious`] from a measurement's first word alone (its only two uniforms).
    #[inline]
    fn spurious_word(&self, a: u64) -> Option<(f32, u8)> {
        let u = Draws::from_words(a, 0, 0);
        self.spurious(&u)
    }

    /// The rotation for `pose`'s attitude, cached.
    fn frame_for(&mut self, pose: &LidarPose) -> BeamFrame {
        let attitude = (pose.roll, pose.pitch, pose.yaw);
        match self.frame {
            Some((a, f)) if a == attitude => f,
            _ => {
                let f = BeamFrame::new(pose);
                self.frame = Some((attitude, f));
                f
            }
        }
    }

    /// Makes the near-obstacle cache cover the sensor at `p` in `world`.
    fn refresh_near(&mut self, world: &World, p: [f64; 2]) {
        let reach = self.noise.max_range_m + NEAR_SLACK_M;
        let fresh = self.near.as_ref().is_some_and(|c| {
            c.world_id == world.id()
                && c.reach >= reach
                && (c.centre[0] - p[0]).hypot(c.centre[1] - p[1]) <= NEAR_SLACK_M
        });
        if !fresh {
            let mut items = self.near.take().map(|c| c.items).unwrap_or_default();
            items.clear();
            world.obstacles_near(p, reach, &mut items);
            self.near = Some(NearCache {
                world_id: world.id(),
                centre: p,
                reach,
                items,
            });
        }
    }

    /// One measurement at bearing `angle_ccw_rad` (sensor frame, CCW from forward): the range in
    /// metres (0 = no return) and the quality (0-63, see the module docs).
    pub fn measure(&mut self, world: &World, pose: &LidarPose, angle_ccw_rad: f64) -> (f32, u8) {
        let u = self.draw();
        if let Some(reading) = self.spurious(&u) {
            return reading;
        }
        let frame = self.frame_for(pose);
        self.refresh_near(world, [pose.x, pose.y]);
        let near = self.near.as_ref().map_or(&[][..], |c| c.items.as_slice());
        let hit = trace_dir(
            world,
            pose,
            &Beam::new(frame.direction(angle_ccw_rad)),
            self.noise.max_range_m,
            self.noise.ground_hits,
            Candidates::Near(near),
        );
        self.apply_noise(hit, &u)
    }

    /// A whole revolution at one pose: `out[k]` is what [`LidarModel::measure`] would return for
    /// `angles[k]`, called in order (the same readings and the same random stream), but the
    /// obstacles are sorted into bearing bins once for the pose, so each beam tests only the
    /// few in its bin. `out` is cleared first.
    pub fn measure_revolution(
        &mut self,
        world: &World,
        pose: &LidarPose,
        angles: &[f64],
        out: &mut Vec<(f32, u8)>,
    ) {
        out.clear();
        let frame = self.frame_for(pose);
        let p = [pose.x, pose.y];
        self.refresh_near(world, p);
        let near = self.near.as_ref().map_or(&[][..], |c| c.items.as_slice());
        self.bins.rebuild(world, p, near, self.noise.max_range_m);
        // Same bits as sin_cos per beam; bitwise so that a NaN angle cannot stick.
        let same = self.trig.len() == angles.len()
            && self
                .trig
                .iter()
                .zip(angles)
                .all(|(t, a)| t.0.to_bits() == a.to_bits());
        if !same {
            self.trig.clear();
            self.trig.extend(angles.iter().map(|&a| {
                let (s, c) = a.sin_cos();
                (a, s, c)
            }));
        }
        // Two passes: the beam directions and bearing bins first, in a loop without branches;
        // then per beam only what its case needs: most beams of an open field are settled by
        // one word of the stream and their bin, and never pay for the rest of their draws, the
        // horizontal direction's divisions or a cast.
        self.beams.clear();
        // The revolution's words in one call: the same words, in the same order, as
        // `next_u64` beam by beam (ChaCha's stream is its bytes, little-endian).
        self.words.resize(3 * angles.len(), 0);
        rand::Rng::fill(&mut self.rng, &mut self.words[..]);
        self.beams.extend(self.trig.iter().map(|&(_, sa, ca)| {
            let d = frame.direction_sc(sa, ca);
            // The bin from the unnormalised horizontal part: the pseudo-angle does not
            // depend on the length, and the bins' widening covers the rounding.
            (d, ScanBins::bin_of([d[0], d[1]]) as u32)
        }));
        out.reserve(self.beams.len());
        for (&(d, bin), w) in self.beams.iter().zip(self.words.chunks_exact(3)) {
            if let Some(reading) = self.spurious_word(w[0]) {
                out.push(reading);
                continue;
            }
            let candidates = self.bins.bin(bin as usize);
            // Nothing in this bearing and no ground within range: no return, without the cast
            // (most beams of an open field).
            if candidates.is_empty()
                && ground_hit(pose, d, self.noise.max_range_m, self.noise.ground_hits).is_none()
            {
                out.push((0.0, 0));
                continue;
            }
            let hit = trace_dir(
                world,
                pose,
                &Beam::new(d),
                self.noise.max_range_m,
                self.noise.ground_hits,
                Candidates::Sorted(candidates),
            );
            out.push(self.apply_noise(hit, &Draws::from_words(w[0], w[1], w[2])));
        }
    }

    /// Dropouts, grazing loss, range noise and range limits applied to a noiseless hit.
    #[inline]
    fn apply_noise(&self, hit: Option<BeamHit>, u: &Draws) -> (f32, u8) {
        let n = &self.noise;
        let Some(hit) = hit else {
            return (0.0, 0);
        };
        if u.drop < n.dropout_prob {
            return (0.0, 0);
        }
        let cos_inc = hit.cos_incidence();
        // acos only for the few beams near grazing.
        if n.grazing_start_deg < 90.0 && cos_inc < self.grazing_cos {
            let inc_deg = cos_inc.acos().to_degrees();
            let p = (inc_deg - n.grazing_start_deg) / (90.0 - n.grazing_start_deg);
            if u.graze < p {
                return (0.0, 0);
            }
        }
        let r = hit.range_m();
        let sigma = (n.range_sigma_rel * r).max(n.range_sigma_min_m);
        // Box-Muller; 1 - u1 lies in (0, 1], so the logarithm is finite.
        let gauss = (-2.0 * (1.0 - u.u1).ln()).sqrt() * (std::f64::consts::TAU * u.u2).cos();
        let noisy = r + sigma * gauss;
        if noisy < n.min_range_m || noisy > n.max_range_m {
            return (0.0, 0);
        }
        (noisy as f32, QUALITY_VALID)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::world::{Obstacle, ObstacleKind, Shape};
    use std::f64::consts::{FRAC_PI_2, PI};

    fn wall_world(top: f64) -> World {
        World::new(
            [-20.0, -20.0],
            [20.0, 20.0],
            vec![Obstacle {
                name: "w".into(),
                kind: ObstacleKind::Wall,
                shape: Shape::Wall {
                    a: [5.0, -10.0],
                    b: [5.0, 10.0],
                    thickness: 0.2,
                },
                top,
                surveyed: true,
            }],
        )
    }

    fn pose(z: f64, roll: f64, pitch: f64, yaw: f64) -> LidarPose {
        LidarPose {
            x: 0.0,
            y: 0.0,
            z,
            roll,
            pitch,
            yaw,
        }
    }

    #[test]
    fn level_beam_hits_the_wall() {
        let w = wall_world(10.0);
        let mut m = LidarModel::new(LidarNoise::ideal(), 1);
        let (r, q) = m.measure(&w, &pose(2.5, 0.0, 0.0, 0.0), 0.0);
        assert!((r - 4.9).abs() < 1e-5 && q == QUALITY_VALID, "{r}");
        // Facing north, the wall is on the right: bearing -90° = 270° CCW.
        let (r, _) = m.measure(&w, &pose(2.5, 0.0, 0.0, FRAC_PI_2), 1.5 * PI);
        assert!((r - 4.9).abs() < 1e-5, "{r}");
        // Behind: nothing within 12 m.
        assert_eq!(m.measure(&w, &pose(2.5, 0.0, 0.0, 0.0), PI), (0.0, 0));
    }

    #[test]
    fn a_sensor_offset_in_the_body_turns_and_tilts_with_the_vehicle() {
        // GIVEN a vehicle at (1, 2, 3) facing north, and a sensor 0.1 m ahead, 0.05 m left
        let p = LidarPose {
            x: 1.0,
            y: 2.0,
            z: 3.0,
            yaw: FRAC_PI_2,
            ..Default::default()
        };
        let s = p.offset_in_body(0.1, 0.05);
        // THEN it is 0.1 m north and 0.05 m west, at the same height and attitude
        assert!(
            (s.x - 0.95).abs() < 1e-12 && (s.y - 2.1).abs() < 1e-12,
            "{s:?}"
        );
        assert_eq!((s.z, s.roll, s.pitch, s.yaw), (3.0, 0.0, 0.0, FRAC_PI_2));
        // AND pitched nose down the forward offset goes down with the nose, rolled right
        // side down the left offset goes up
        let pitched = LidarPose { pitch: 0.2, ..p }.offset_in_body(0.1, 0.0);
        assert!((pitched.z - (3.0 - 0.1 * 0.2f64.sin())).abs() < 1e-12);
        let rolled = LidarPose { roll: 0.2, ..p }.offset_in_body(0.0, 0.05);
        assert!((rolled.z - (3.0 + 0.05 * 0.2f64.sin())).abs() < 1e-12);
        // AND a level wall 4.9 m ahead of the vehicle is 4.8 m from the sensor
        let w = wall_world(10.0);
        let mut m = LidarModel::new(LidarNoise::ideal(), 1);
        let east = LidarPose {
            yaw: 0.0,
            x: 0.0,
            y: 0.0,
            ..p
        }
        .offset_in_body(0.1, 0.05);
        let (r, _) = m.measure(&w, &east, 0.0);
        assert!((r - 4.8).abs() < 1e-5, "{r}");
    }

    #[test]
    fn nose_down_sees_the_ground_ahead() {
        let w = World::new([-20.0, -20.0], [20.0, 20.0], vec![]);
        let mut m = LidarModel::new(LidarNoise::ideal(), 1);
        let pitch = 15f64.to_radians();
        // Positive pitch = nose down: the forward beam falls and meets z = 0 at z / sin(15°).
        let (r, _) = m.measure(&w, &pose(2.5, 0.0, pitch, 0.3), 0.0);
        assert!((r as f64 - 2.5 / pitch.sin()).abs() < 1e-4, "{r}");
        // The backward beam rises: no return.
        assert_eq!(m.measure(&w, &pose(2.5, 0.0, pitch, 0.3), PI).0, 0.0);
        // Positive roll = right side down: the right beam (270°) sees the ground.
        let roll = 20f64.to_radians();
        let (r, _) = m.measure(&w, &pose(2.0, roll, 0.0, 0.0), 1.5 * PI);
        assert!((r as f64 - 2.0 / roll.sin()).abs() < 1e-4, "{r}");
        assert_eq!(m.measure(&w, &pose(2.0, roll, 0.0, 0.0), FRAC_PI_2).0, 0.0);
        // A small tilt puts the ground beyond 12 m: no return.
        assert_eq!(m.measure(&w, &pose(2.5, 0.0, 0.1, 0.0), 0.0).0, 0.0);
    }

    #[test]
    fn beams_pass_over_low_obstacles_and_land_on_roofs() {
        // Wall 2 m high, sensor at 2.5 m, level: passes over.
        let mut m = LidarModel::new(LidarNoise::ideal(), 1);
        assert_eq!(
            m.measure(&wall_world(2.0), &pose(2.5, 0.0, 0.0, 0.0), 0.0)
                .0,
            0.0
        );
        // Nose down 10°: at x = 4.9 the beam is at 2.5 - 4.9·tan(10°) = 1.636 m < 2 m: it hits
        // the face at horizontal distance 4.9.
        let pitch = 10f64.to_radians();
        let (r, _) = m.measure(&wall_world(2.0), &pose(2.5, 0.0, pitch, 0.0), 0.0);
        assert!((r as f64 - 4.9 / pitch.cos()).abs() < 1e-4, "{r}");
        // Nose down 5°: at the face it is at 2.071 m > 2 m, then descends onto the 0.2 m roof
        // at horizontal 0.5 / tan(5°) = 5.715 m > 5.1 m, so it flies over and meets the ground.
        let pitch = 5f64.to_radians();
        let hit = trace_beam(
            &wall_world(2.0),
            &pose(2.5, 0.0, pitch, 0.0),
            0.0,
            40.0,
            true,
        );
        assert!(matches!(hit, Some(BeamHit::Ground { .. })), "{hit:?}");
        // Nose down 5.5°: top reached at 0.5/tan(5.5°) = 5.194 > 5.1 still over; at 6°
        // 4.757 < 4.9 means it hits the face (height at 4.9: 1.985 m).
        let pitch = 6f64.to_radians();
        let hit = trace_beam(
            &wall_world(2.0),
            &pose(2.5, 0.0, pitch, 0.0),
            0.0,
            40.0,
            true,
        );
        match hit {
            Some(BeamHit::Obstacle { range_m, .. }) => {
                assert!((range_m - 4.9 / pitch.cos()).abs() < 1e-9)
            }
            other => panic!("{other:?}"),
        }
        // A thick block 2 m high from x = 5 to 15: nose down 5° lands on its roof.
        let block = World::new(
            [-20.0, -20.0],
            [20.0, 20.0],
            vec![Obstacle {
                name: "b".into(),
                kind: ObstacleKind::Building,
                shape: Shape::Box {
                    center: [10.0, 0.0],
                    half_extents: [5.0, 5.0],
                    yaw: 0.0,
                },
                top: 2.0,
                surveyed: true,
            }],
        );
        let pitch = 5f64.to_radians();
        match trace_beam(&block, &pose(2.5, 0.0, pitch, 0.0), 0.0, 40.0, true) {
            Some(BeamHit::Obstacle {
                range_m,
                cos_incidence,
                ..
            }) => {
                assert!((range_m - 0.5 / pitch.sin()).abs() < 1e-9, "{range_m}");
                assert!((cos_incidence - pitch.sin()).abs() < 1e-9);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn cached_neighbourhood_matches_the_grid_cast() {
        use crate::sim::scenario::Scenario;
        use rand::Rng;
        let farm = Scenario::builtin("farm").unwrap();
        let worlds = [farm.world(1), farm.world(2)];
        let mut m = LidarModel::new(LidarNoise::ideal(), 3);
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut p = LidarPose {
            x: 0.0,
            y: 0.0,
            z: 2.5,
            ..Default::default()
        };
        let mut returns = 0;
        for step in 0..4000 {
            // A wandering sensor, a little tilt, and now and then the other world.
            p.x = (p.x + rng.random_range(-0.3..0.5)).clamp(-10.0, 80.0);
            p.y = (p.y + rng.random_range(-0.4..0.4)).clamp(-24.0, 24.0);
            p.roll = rng.random_range(-0.1..0.1);
            p.pitch = rng.random_range(-0.1..0.1);
            p.yaw = rng.random_range(-3.0..3.0);
            let w = &worlds[(step / 500) % 2];
            let ang = rng.random_range(0.0..std::f64::consts::TAU);
            let (r, _) = m.measure(w, &p, ang);
            let truth = trace_beam(w, &p, ang, 12.0, true)
                .map_or(0.0, |h| h.range_m())
                .clamp(0.0, 12.0);
            let truth = if truth < 0.15 { 0.0 } else { truth };
            assert!(
                (r as f64 - truth).abs() < 1e-5,
                "step {step}: {r} vs {truth}"
            );
            returns += (r > 0.0) as usize;
        }
        assert!(
            returns > 400,
            "only {returns} returns: the test sees too little"
        );
    }

    /// Random obstacles of every shape, low and tall (beams pass over, land on roofs).
    fn random_world(rng: &mut ChaCha8Rng, count: usize) -> World {
        use rand::Rng;
        let mut obstacles = Vec::new();
        for k in 0..count {
            let c = [rng.random_range(-18.0..18.0), rng.random_range(-18.0..18.0)];
            let shape = crate::sim::world::random_shape(rng, c, k);
            let top = if rng.random_bool(0.5) {
                rng.random_range(0.3..4.0)
            } else {
                crate::sim::world::DEFAULT_TOP_M
            };
            obstacles.push(Obstacle {
                name: format!("o{k}"),
                kind: ObstacleKind::Other,
                shape,
                top,
                surveyed: true,
            });
        }
        World::new([-20.0, -20.0], [20.0, 20.0], obstacles)
    }

    #[test]
    fn revolution_bins_match_the_brute_force_cast() {
        use rand::Rng;
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let (mut obstacle_hits, mut ground_hits, mut roof_hits, mut beams) = (0, 0, 0, 0);
        let mut bins = ScanBins::default();
        for case in 0..60 {
            let w = random_world(&mut rng, 10 + case);
            let all: Vec<u32> = (0..w.obstacles().len() as u32).collect();
            for _ in 0..20 {
                let pose = LidarPose {
                    x: rng.random_range(-22.0..22.0),
                    y: rng.random_range(-22.0..22.0),
                    z: rng.random_range(0.2..4.0),
                    roll: rng.random_range(-0.3..0.3),
                    pitch: rng.random_range(-0.3..0.3),
                    yaw: rng.random_range(-PI..PI),
                };
                // Short and long ranges: the bound-based pruning and the early exit both act.
                let max_range = if rng.random_bool(0.5) { 4.0 } else { 12.0 };
                let ground = rng.random_bool(0.8);
                bins.rebuild(&w, [pose.x, pose.y], &all, max_range);
                let frame = BeamFrame::new(&pose);
                // Evenly spaced beams (bearing 0 included) and random ones.
                let n = 360;
                let angles = (0..n)
                    .map(|k| k as f64 * std::f64::consts::TAU / n as f64)
                    .chain((0..40).map(|_| rng.random_range(0.0..std::f64::consts::TAU)));
                for a in angles {
                    let d = frame.direction(a);
                    let beam = Beam::new(d);
                    let fast = trace_dir(
                        &w,
                        &pose,
                        &beam,
                        max_range,
                        ground,
                        Candidates::Sorted(bins.for_direction(beam.dir)),
                    );
                    let brute = trace_dir(&w, &pose, &beam, max_range, ground, Candidates::Brute);
                    beams += 1;
                    match (fast, brute) {
                        (None, None) => {}
                        (
                            Some(BeamHit::Obstacle {
                                range_m: r1,
                                index: i1,
                                cos_incidence: c1,
                            }),
                            Some(BeamHit::Obstacle {
                                range_m: r2,
                                index: i2,
                                cos_incidence: c2,
                            }),
                        ) => {
                            assert_eq!(i1, i2, "case {case} {pose:?} at {a}");
                            assert!((r1 - r2).abs() <= 1e-9, "{r1} vs {r2}");
                            assert!((c1 - c2).abs() <= 1e-9, "{c1} vs {c2}");
                            obstacle_hits += 1;
                            // Landed on the roof: the incidence is the beam's own slope.
                            roof_hits += (c1 == d[2].abs()) as usize;
                        }
                        (
                            Some(BeamHit::Ground { range_m: r1, .. }),
                            Some(BeamHit::Ground { range_m: r2, .. }),
                        ) => {
                            assert!((r1 - r2).abs() <= 1e-9, "{r1} vs {r2}");
                            ground_hits += 1;
                        }
                        other => panic!("case {case} {pose:?} at {a}: {other:?}"),
                    }
                }
            }
        }
        // The test must see every kind of answer often.
        assert!(obstacle_hits > beams / 10, "{obstacle_hits} of {beams}");
        assert!(ground_hits > beams / 20, "{ground_hits} of {beams}");
        assert!(roof_hits > 100, "{roof_hits} roof hits");
    }

    #[test]
    fn measure_revolution_equals_measure_in_order() {
        use crate::sim::scenario::Scenario;
        let farm = Scenario::builtin("farm").unwrap();
        let w = farm.world(3);
        let angles: Vec<f64> = (0..360)
            .map(|k| k as f64 * std::f64::consts::TAU / 360.0)
            .collect();
        // Noisier than default so that every noise branch fires within a few revolutions.
        let noise = LidarNoise {
            dropout_prob: 0.05,
            spurious_prob: 0.02,
            ..LidarNoise::default()
        };
        let mut a = LidarModel::new(noise.clone(), 8);
        let mut b = LidarModel::new(noise, 8);
        let mut out = Vec::new();
        let (mut valid, mut zeros) = (0, 0);
        for step in 0..60 {
            let t = step as f64;
            let pose = LidarPose {
                x: -2.0 + 1.3 * t,
                y: 6.0 * (0.1 * t).sin(),
                z: 2.5,
                roll: 0.05 * (0.7 * t).sin(),
                pitch: 0.08 * (0.3 * t).cos(),
                yaw: 0.4 * t,
            };
            a.measure_revolution(&w, &pose, &angles, &mut out);
            assert_eq!(out.len(), angles.len());
            for (k, &ang) in angles.iter().enumerate() {
                let one = b.measure(&w, &pose, ang);
                assert_eq!(out[k].0.to_bits(), one.0.to_bits(), "step {step} beam {k}");
                assert_eq!(out[k].1, one.1);
                valid += (one.0 > 2.0) as usize;
                zeros += (one.0 == 0.0) as usize;
            }
        }
        assert!(valid > 1000 && zeros > 1000, "{valid} valid, {zeros} zeros");
    }

    #[test]
    fn noise_statistics_match_the_parameters() {
        let w = wall_world(10.0);
        let noise = LidarNoise::default();
        let mut m = LidarModel::new(noise.clone(), 42);
        let p = pose(2.5, 0.0, 0.0, 0.0);
        let n = 200_000;
        let (mut zeros, mut spurious, mut good) = (0usize, 0usize, Vec::new());
        for _ in 0..n {
            let (r, q) = m.measure(&w, &p, 0.0);
            if r == 0.0 {
                assert_eq!(q, 0);
                zeros += 1;
            } else if r < 2.0 {
                spurious += 1;
            } else {
                assert_eq!(q, QUALITY_VALID);
                good.push(r as f64);
            }
        }
        let drop = zeros as f64 / n as f64;
        let spur = spurious as f64 / n as f64;
        // Dropouts: 2 % of the non-spurious readings.
        assert!((drop - 0.02 * 0.995).abs() < 0.002, "dropout {drop}");
        assert!((spur - 0.005).abs() < 0.001, "spurious {spur}");
        let mean = good.iter().sum::<f64>() / good.len() as f64;
        let var = good.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / good.len() as f64;
        assert!((mean - 4.9).abs() < 0.001, "mean {mean}");
        // sigma = max(1 % of 4.9 m, 1 cm) = 4.9 cm.
        assert!((var.sqrt() - 0.049).abs() < 0.002, "sigma {}", var.sqrt());
        // Seeded: the same seed gives the same readings.
        let mut a = LidarModel::new(noise.clone(), 5);
        let mut b = LidarModel::new(noise, 5);
        for k in 0..100 {
            let ang = k as f64 * 0.0628;
            assert_eq!(a.measure(&w, &p, ang), b.measure(&w, &p, ang));
        }
    }

    #[test]
    fn grazing_and_range_limits_drop_returns() {
        let w = wall_world(10.0);
        let mut m = LidarModel::new(LidarNoise::default(), 9);
        // At 87° incidence the wall is 4.9 / cos(87°) = 93 m away: beyond range anyway, so aim
        // from near the wall instead: 0.5 m off the face, beam at 85° incidence, 5.7 m range.
        let p = LidarPose {
            x: 4.4,
            y: 0.0,
            z: 2.5,
            ..Default::default()
        };
        let ang = 85f64.to_radians();
        let hits = (0..2000).filter(|_| m.measure(&w, &p, ang).0 > 1.0).count();
        // About half dropped (80°..90° ramp at 85°), less the other noise.
        assert!((800..1150).contains(&hits), "{hits}");
        // Far beyond the maximum range: nothing (bar the spurious readings).
        let far = LidarPose { x: -10.0, ..p };
        let long = (0..2000)
            .filter(|_| m.measure(&w, &far, 0.0).0 > 2.0)
            .count();
        assert_eq!(long, 0);
        assert!(LidarNoise::default().problems().is_empty());
        let bad = LidarNoise {
            dropout_prob: 1.5,
            ..LidarNoise::default()
        };
        assert_eq!(bad.problems()[0].0, "dropout_prob");
    }
}
