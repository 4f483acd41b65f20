//! The mapper: Hector-style SLAM with keyframes, a pose graph and loop closure. Each scan is
//! matched against the map pyramid from a prediction (odometry if given, else the last pose);
//! the map takes the scan only after the robot moved enough since the last map update, which
//! keeps the map from smearing while the robot stands still. Every map update stores a keyframe
//! (pose and scan points) and a node of a [`PoseGraph`], tied to the previous keyframe by the
//! scan-matched motion.
//!
//! Loop closure: when a new keyframe comes within `search_radius_m` of a keyframe at least
//! `min_keyframe_gap` keyframes older, the new scan is matched against a local map rendered from
//! that old keyframe and its neighbours only (a correlative search on the coarsest level by
//! branch and bound, then Gauss-Newton coarse to fine). A good enough match becomes a graph
//! edge; one that would move the graph by more than a few centimetres waits until a second
//! match, a few keyframes later, agrees with it (`LoopClosureOptions::agree_within_keyframes`).
//! An absolute heading
//! (the autopilot's EKF yaw) can be given per scan; it becomes a heading prior on the keyframe's
//! node. After a new loop edge, or every `optimise_every_keyframes` heading priors, the graph is
//! optimised and the map is re-rendered from the keyframes' stored scans at their optimised
//! poses (only the part covered by keyframes that moved by more than a tolerance, see
//! `LoopClosureOptions::rerender_tolerance_m`); the current pose moves with its keyframe.

use super::correlative::{SearchWindow, branch_and_bound};
use super::graph::{Edge, HeadingPrior, PoseGraph, between, information};
use super::grid::UpdateOptions;
use super::map_file::MapImage;
use super::matcher::{MatchResult, MatcherOptions, match_scan};
use super::pose::{compose, inverse, wrap};
use super::pyramid::MapPyramid;
use crate::msg::{Pose2, Scan};
use crate::time::Timestamp;
use nalgebra::Vector2;

/// Loop closure and pose-graph settings.
#[derive(Copy, Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoopClosureOptions {
    /// Look for loop closures (needs `keep_keyframes`).
    pub enabled: bool,
    /// Only keyframes at least this many keyframes older than the new one are candidates, >= 1.
    pub min_keyframe_gap: usize,
    /// Candidates lie within this distance of the new keyframe's estimated pose, metres, > 0.
    pub search_radius_m: f64,
    /// Try a loop closure at most once every this many keyframes, >= 1.
    pub attempt_every_keyframes: usize,
    /// The local map of a candidate holds this many keyframes on each side of it, >= 0.
    pub local_map_keyframes: usize,
    /// Brute-force search half-width in x and y around the estimated pose, metres, >= 0.
    pub window_m: f64,
    /// Brute-force search half-width in yaw, radians, >= 0.
    pub window_rad: f64,
    /// Yaw step of the brute-force search, radians, > 0.
    pub step_rad: f64,
    /// A match is accepted when this fraction of the scan points lands on cells the local map
    /// holds as occupied (interpolated probability above 0.6), 0..1.
    pub min_score: f64,
    /// Standard deviation of a sequential (keyframe to keyframe) constraint, metres, > 0.
    pub odometry_sigma_m: f64,
    /// Standard deviation of a sequential constraint's yaw, radians, > 0.
    pub odometry_sigma_rad: f64,
    /// Standard deviation of a loop-closure constraint, metres, > 0.
    pub loop_sigma_m: f64,
    /// Standard deviation of a loop-closure constraint's yaw, radians, > 0.
    pub loop_sigma_rad: f64,
    /// With heading priors: optimise (and re-render the map) after this many new keyframes even
    /// without a loop closure; 0 = only after loop closures.
    pub optimise_every_keyframes: usize,
    /// Gauss-Newton iterations per optimisation, 1-100.
    pub iterations: u32,
    /// After an optimisation, a keyframe is drawn again only when it moved by more than this
    /// since it was last drawn, metres (its shift plus its turn times its longest beam), >= 0;
    /// only the part of the map those keyframes cover, old and new, is re-rendered. 0 redraws
    /// every keyframe that moved at all (the whole-map rebuild's result). The newest
    /// `local_map_keyframes + 1` keyframes are always drawn exactly. Default 0: with 5 mm or
    /// more a slightly stale map sent ACES or fr079 into false loop closures, and 2 mm took the
    /// simulated manual survey's ATE just past its 0.40 m bound.
    pub rerender_tolerance_m: f64,
    /// A loop-closure match that corrects the graph by more than `agree_m` or `agree_rad`
    /// becomes an edge only when another match, at most this many keyframes later, agrees
    /// with it (both then go in); 0 accepts every match alone. *(ours)* Default 6: with
    /// single matches fr079 scored 0.226 m, with agreement 0.036 m; ACES 0.043 m either way
    /// (`relax bench slam`, see BENCHMARKS.md).
    pub agree_within_keyframes: usize,
    /// Two matches agree when they put the later keyframe within this distance of each other,
    /// metres: one through the earlier match and the new chain since, one through the later
    /// match and the old chain between the two old keyframes. A match correcting less than
    /// this (and `agree_rad`) needs no agreement. Default 0.15.
    pub agree_m: f64,
    /// As `agree_m`, for yaw, radians. Default 0.03.
    pub agree_rad: f64,
    /// The agreement tolerances grow to this fraction of the correction the new match makes
    /// (a long loop's large drift is measured less precisely), 0..1. Default 0.5: ACES's
    /// first loop corrects 1.6 m and 0.29 rad, and its matches there differ by 0.25 m.
    pub agree_frac: f64,
}

impl Default for LoopClosureOptions {
    fn default() -> Self {
        LoopClosureOptions {
            enabled: true,
            min_keyframe_gap: 40,
            search_radius_m: 5.0,
            attempt_every_keyframes: 2,
            local_map_keyframes: 10,
            window_m: 1.0,
            window_rad: 0.2,
            step_rad: 0.01,
            min_score: 0.5,
            odometry_sigma_m: 0.02,
            odometry_sigma_rad: 0.005,
            loop_sigma_m: 0.05,
            loop_sigma_rad: 0.01,
            optimise_every_keyframes: 10,
            iterations: 10,
            rerender_tolerance_m: 0.0,
            agree_within_keyframes: 6,
            agree_m: 0.15,
            agree_rad: 0.03,
            agree_frac: 0.5,
        }
    }
}

/// Mapper settings (Hector's defaults unless noted).
#[derive(Copy, Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlamOptions {
    /// Finest cell size, metres (Hector: 0.05), 0.01-1.
    pub resolution_m: f64,
    /// Finest grid side, cells (the map is a square of `cells * resolution_m` metres centred on
    /// the first pose), 16-16384. Default 2048 (102 m at 0.05 m); memory is 8 bytes per cell
    /// (f32 log-odds + u32 update mark), about 45 MB for 2048 cells and 3 levels.
    pub cells: u32,
    /// Pyramid levels, each half the resolution of the one below (Hector: 2-3), 1-6.
    pub levels: usize,
    /// Log-odds update rules.
    pub update: UpdateOptions,
    /// Scan matcher settings.
    pub matcher: MatcherOptions,
    /// Travel since the last map update that triggers the next one, metres (Hector: 0.4), >= 0.
    pub map_update_distance_m: f64,
    /// Turn since the last map update that triggers the next one, radians (Hector: 0.9;
    /// 0.06 in some launch files), >= 0.
    pub map_update_angle_rad: f64,
    /// Returns closer than this are dropped, metres, >= 0.
    pub range_min_m: f64,
    /// Returns at or beyond this are dropped (no free-space update either), metres.
    pub range_max_m: f64,
    /// Whether to keep keyframes (pose + scan points at every map update); loop closure needs
    /// them.
    pub keep_keyframes: bool,
    /// Loop closure and the pose graph.
    pub loop_closure: LoopClosureOptions,
}

impl Default for SlamOptions {
    fn default() -> Self {
        SlamOptions {
            resolution_m: 0.05,
            cells: 2048,
            levels: 3,
            update: UpdateOptions::default(),
            matcher: MatcherOptions::default(),
            map_update_distance_m: 0.4,
            map_update_angle_rad: 0.9,
            range_min_m: 0.1,
            range_max_m: 30.0,
            keep_keyframes: true,
            loop_closure: LoopClosureOptions::default(),
        }
    }
}

impl LoopClosureOptions {
    /// Problems with the values, each naming its key under `key`.
    pub fn problems(&self, key: &str) -> Vec<String> {
        let mut p = Vec::new();
        for (name, v) in [
            ("min_keyframe_gap", self.min_keyframe_gap),
            ("attempt_every_keyframes", self.attempt_every_keyframes),
        ] {
            if v == 0 {
                p.push(format!("{key}.{name} must be >= 1"));
            }
        }
        if !(1..=100).contains(&self.iterations) {
            p.push(format!(
                "{key}.iterations must be within 1..=100, got {}",
                self.iterations
            ));
        }
        let sigmas = [
            ("search_radius_m", self.search_radius_m),
            ("step_rad", self.step_rad),
            ("odometry_sigma_m", self.odometry_sigma_m),
            ("odometry_sigma_rad", self.odometry_sigma_rad),
            ("loop_sigma_m", self.loop_sigma_m),
            ("loop_sigma_rad", self.loop_sigma_rad),
        ];
        super::check_each(&mut p, key, &sigmas, super::positive, "a finite number > 0");
        let windows = [
            ("window_m", self.window_m),
            ("window_rad", self.window_rad),
            ("rerender_tolerance_m", self.rerender_tolerance_m),
            ("agree_m", self.agree_m),
            ("agree_rad", self.agree_rad),
        ];
        super::check_each(
            &mut p,
            key,
            &windows,
            super::non_negative,
            "a finite number >= 0",
        );
        let fractions = [
            ("min_score", self.min_score),
            ("agree_frac", self.agree_frac),
        ];
        super::check_each(
            &mut p,
            key,
            &fractions,
            |v| (0.0..=1.0).contains(&v),
            "in [0, 1]",
        );
        p
    }
}

impl SlamOptions {
    /// Problems with the values, each naming its key under `key` (e.g. `mapping.slam`): a
    /// mapper is only built on options without any.
    pub fn problems(&self, key: &str) -> Vec<String> {
        let mut p = Vec::new();
        if !(0.01..=1.0).contains(&self.resolution_m) {
            p.push(format!(
                "{key}.resolution_m must be within 0.01..=1 m, got {}",
                self.resolution_m
            ));
        }
        if !(16..=16384).contains(&self.cells) {
            p.push(format!(
                "{key}.cells must be within 16..=16384, got {}",
                self.cells
            ));
        }
        if !(1..=6).contains(&self.levels) {
            p.push(format!(
                "{key}.levels must be within 1..=6, got {}",
                self.levels
            ));
        }
        let gates = [
            ("map_update_distance_m", self.map_update_distance_m),
            ("map_update_angle_rad", self.map_update_angle_rad),
            ("range_min_m", self.range_min_m),
        ];
        super::check_each(
            &mut p,
            key,
            &gates,
            super::non_negative,
            "a finite number >= 0",
        );
        if self.range_max_m.is_nan() || self.range_max_m <= self.range_min_m {
            p.push(format!(
                "{key}.range_max_m must be greater than range_min_m, got {} (range_min_m {})",
                self.range_max_m, self.range_min_m
            ));
        }
        if self.loop_closure.enabled && !self.keep_keyframes {
            p.push(format!(
                "{key}.loop_closure.enabled needs {key}.keep_keyframes = true"
            ));
        }
        p.extend(self.update.problems(&format!("{key}.update")));
        p.extend(self.matcher.problems(&format!("{key}.matcher")));
        p.extend(self.loop_closure.problems(&format!("{key}.loop_closure")));
        p
    }
}

/// A scan that went into the map, kept for the pose graph and for re-rendering the map.
#[derive(Clone, Debug, PartialEq)]
pub struct Keyframe {
    /// When the scan was taken.
    pub stamp: Timestamp,
    /// Robot pose in the map frame (optimised when the graph was).
    pub pose: Pose2,
    /// Scan end points in the robot frame, metres.
    pub points: Vec<Vector2<f64>>,
}

/// A pose tied to a keyframe: the keyframe's index and the pose in that keyframe's frame. It
/// follows the keyframe when the graph moves it ([`Slam::resolve`]).
pub type Anchor = (usize, Pose2);

fn to_world(pose: Pose2, pts: &[Vector2<f64>]) -> Vec<Vector2<f64>> {
    let (s, c) = pose.yaw.sin_cos();
    pts.iter()
        .map(|p| Vector2::new(pose.x + c * p.x - s * p.y, pose.y + s * p.x + c * p.y))
        .collect()
}

/// The box around a sensor position and its beam end points (world metres).
fn bounds(origin: Vector2<f64>, world: &[Vector2<f64>]) -> (Vector2<f64>, Vector2<f64>) {
    world
        .iter()
        .fold((origin, origin), |(a, b), p| (a.inf(p), b.sup(p)))
}

/// The box a keyframe's beams cover when drawn at `pose`.
fn footprint(pose: Pose2, pts: &[Vector2<f64>]) -> (Vector2<f64>, Vector2<f64>) {
    bounds(Vector2::new(pose.x, pose.y), &to_world(pose, pts))
}

/// Where a keyframe is drawn in the map: its pose there, its longest beam (metres) and the box
/// its beams cover at that pose (world metres), kept so a re-render finds the keyframes that
/// reach a box without transforming every scan.
#[derive(Copy, Clone, Debug)]
struct Drawn {
    pose: Pose2,
    reach: f64,
    lo: Vector2<f64>,
    hi: Vector2<f64>,
}

/// Loop-closure and optimisation counters.
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct LoopStats {
    /// Hit fraction of the last loop-closure match (see `LoopClosureOptions::min_score`).
    pub last_score: f64,
    /// Loop-closure matches tried.
    pub attempts: u32,
    /// Matches accepted as graph edges.
    pub accepted: u32,
    /// Graph optimisations (each followed by a map re-render).
    pub optimisations: u32,
    /// Keyframes drawn again by the re-renders (see `LoopClosureOptions::rerender_tolerance_m`).
    pub keyframes_redrawn: u64,
}

/// Hector-style online mapper with a pose graph. See the module doc.
#[derive(Clone, Debug)]
pub struct Slam {
    opts: SlamOptions,
    center: Vector2<f64>,
    pyramid: MapPyramid,
    pose: Pose2,
    last_map_update: Option<Pose2>,
    last_odom: Option<Pose2>,
    last_match: Option<MatchResult>,
    keyframes: Vec<Keyframe>,
    /// Per keyframe: where it is drawn in the map.
    drawn: Vec<Drawn>,
    graph: PoseGraph,
    last_attempt: Option<usize>,
    /// A loop-closure match waiting for a second one to agree.
    unconfirmed: Option<LoopMatch>,
    headings_pending: usize,
    stats: LoopStats,
    scans: u64,
    map_updates: u64,
}

impl Slam {
    /// A mapper with an empty map centred on the origin; the first scan is placed at the origin.
    pub fn new(opts: SlamOptions) -> Self {
        Slam {
            pyramid: MapPyramid::new(
                opts.cells,
                opts.resolution_m,
                Vector2::zeros(),
                opts.levels,
                opts.update,
            ),
            center: Vector2::zeros(),
            opts,
            pose: Pose2::default(),
            last_map_update: None,
            last_odom: None,
            last_match: None,
            keyframes: Vec::new(),
            drawn: Vec::new(),
            graph: PoseGraph::new(),
            last_attempt: None,
            unconfirmed: None,
            headings_pending: 0,
            stats: LoopStats::default(),
            scans: 0,
            map_updates: 0,
        }
    }

    /// A mapper whose frame is an outside one (e.g. the autopilot's local frame): the empty map is
    /// centred on `first`, and the first scan is placed at `first`.
    pub fn starting_at(opts: SlamOptions, first: Pose2) -> Self {
        let mut slam = Slam::new(opts);
        slam.center = Vector2::new(first.x, first.y);
        slam.pyramid = MapPyramid::new(
            opts.cells,
            opts.resolution_m,
            slam.center,
            opts.levels,
            opts.update,
        );
        slam.pose = first;
        slam
    }

    /// The current robot pose estimate.
    pub fn pose(&self) -> Pose2 {
        self.pose
    }

    /// The map pyramid.
    pub fn pyramid(&self) -> &MapPyramid {
        &self.pyramid
    }

    /// The finest map as a three-state map image.
    pub fn map_image(&self) -> MapImage {
        self.pyramid.to_map_image()
    }

    /// Keyframes so far, oldest first.
    pub fn keyframes(&self) -> &[Keyframe] {
        &self.keyframes
    }

    /// The pose graph over the keyframes (node `k` is keyframe `k`).
    pub fn graph(&self) -> &PoseGraph {
        &self.graph
    }

    /// Loop-closure counters.
    pub fn loop_stats(&self) -> LoopStats {
        self.stats
    }

    /// The last scan-match result (None before the second scan).
    pub fn last_match(&self) -> Option<&MatchResult> {
        self.last_match.as_ref()
    }

    /// Scans processed and map updates done.
    pub fn counts(&self) -> (u64, u64) {
        (self.scans, self.map_updates)
    }

    /// The current pose tied to the newest keyframe (None before the first keyframe).
    pub fn anchor(&self) -> Option<Anchor> {
        let k = self.keyframes.len().checked_sub(1)?;
        Some((k, between(self.keyframes[k].pose, self.pose)))
    }

    /// Where an anchored pose is now (after any optimisation since); None for a keyframe index
    /// this mapper does not have.
    pub fn resolve(&self, anchor: Anchor) -> Option<Pose2> {
        let kf = self.keyframes.get(anchor.0)?;
        Some(compose(kf.pose, anchor.1))
    }

    /// Processes one scan: `points` are beam end points in the robot frame (metres), `odometry`
    /// the robot's odometry pose at the scan (any fixed frame), used only as a motion prior.
    /// Returns the robot pose in the map frame.
    pub fn add_scan(
        &mut self,
        stamp: Timestamp,
        points: &[Vector2<f64>],
        odometry: Option<Pose2>,
    ) -> Pose2 {
        self.add_scan_with_heading(stamp, points, odometry, None)
    }

    /// [`Slam::add_scan`] with an absolute heading in the map frame, `(yaw, sigma)` in radians
    /// (the autopilot's EKF yaw when the map frame is the autopilot's local frame): it becomes a
    /// heading prior on the keyframe this scan may create.
    pub fn add_scan_with_heading(
        &mut self,
        stamp: Timestamp,
        points: &[Vector2<f64>],
        odometry: Option<Pose2>,
        heading: Option<(f64, f64)>,
    ) -> Pose2 {
        let r2min = self.opts.range_min_m * self.opts.range_min_m;
        let r2max = self.opts.range_max_m * self.opts.range_max_m;
        let pts: Vec<Vector2<f64>> = points
            .iter()
            .copied()
            .filter(|p| {
                let r2 = p.norm_squared();
                r2.is_finite() && r2 >= r2min && r2 < r2max
            })
            .collect();
        let prediction = match (self.last_odom, odometry) {
            (Some(prev), Some(now)) => compose(self.pose, compose(inverse(prev), now)),
            _ => self.pose,
        };
        if odometry.is_some() {
            self.last_odom = odometry;
        }
        self.scans += 1;
        if self.last_map_update.is_some() && pts.len() >= 3 {
            let m = match_scan(&self.pyramid, &pts, prediction, &self.opts.matcher);
            self.pose = m.pose;
            self.last_match = Some(m);
        } else {
            self.pose = prediction;
        }
        let due = match self.last_map_update {
            None => true,
            Some(last) => {
                let d = compose(inverse(last), self.pose);
                (d.x * d.x + d.y * d.y).sqrt() > self.opts.map_update_distance_m
                    || d.yaw.abs() > self.opts.map_update_angle_rad
            }
        };
        if due && !pts.is_empty() {
            let world = to_world(self.pose, &pts);
            self.pyramid
                .insert_scan(Vector2::new(self.pose.x, self.pose.y), &world);
            self.last_map_update = Some(self.pose);
            self.map_updates += 1;
            if self.opts.keep_keyframes {
                let reach = pts.iter().map(|p| p.norm()).fold(0.0, f64::max);
                let (lo, hi) = bounds(Vector2::new(self.pose.x, self.pose.y), &world);
                self.drawn.push(Drawn {
                    pose: self.pose,
                    reach,
                    lo,
                    hi,
                });
                self.keyframes.push(Keyframe {
                    stamp,
                    pose: self.pose,
                    points: pts,
                });
                self.on_keyframe(heading);
            }
        }
        self.pose
    }

    /// Graph bookkeeping for the keyframe just pushed: its node, its sequential edge, its heading
    /// prior, a loop-closure attempt and, when due, an optimisation.
    fn on_keyframe(&mut self, heading: Option<(f64, f64)>) {
        let lc = self.opts.loop_closure;
        let k = self.keyframes.len() - 1;
        let node = self.graph.add_node(self.keyframes[k].pose);
        debug_assert_eq!(node, k);
        if k > 0 {
            self.graph.add_edge(Edge {
                from: k - 1,
                to: k,
                measurement: between(self.keyframes[k - 1].pose, self.keyframes[k].pose),
                information: information(lc.odometry_sigma_m, lc.odometry_sigma_rad),
            });
        }
        if let Some((yaw, sigma)) = heading
            && sigma.is_finite()
            && sigma > 0.0
            && self.graph.add_heading(HeadingPrior {
                node: k,
                yaw,
                information: 1.0 / (sigma * sigma),
            })
        {
            self.headings_pending += 1;
        }
        if !lc.enabled {
            return;
        }
        let mut closed = false;
        let attempt_due = self
            .last_attempt
            .is_none_or(|a| k >= a + lc.attempt_every_keyframes.max(1));
        if attempt_due && let Some((j, z)) = self.try_loop_closure(k) {
            let new = LoopMatch {
                from: j,
                to: k,
                measurement: z,
            };
            for m in self.confirmed(new) {
                if self.graph.add_edge(Edge {
                    from: m.from,
                    to: m.to,
                    measurement: m.measurement,
                    information: information(lc.loop_sigma_m, lc.loop_sigma_rad),
                }) {
                    closed = true;
                    self.stats.accepted += 1;
                }
            }
        }
        let heading_due =
            lc.optimise_every_keyframes > 0 && self.headings_pending >= lc.optimise_every_keyframes;
        if closed || heading_due {
            self.optimise();
        }
    }

    /// The loop-closure edges a new match lets in: itself alone when no agreement is asked
    /// for or when it corrects the graph by less than `agree_m` and `agree_rad`; else itself
    /// and the waiting match when the two agree ([`matches_agree`]), and none when they do not
    /// (the new one waits instead). A false match (a corridor's next door, a repeated room)
    /// rarely finds a second one that puts the vehicle in the same place.
    fn confirmed(&mut self, new: LoopMatch) -> Vec<LoopMatch> {
        let lc = self.opts.loop_closure;
        let kf = |i: usize| self.keyframes[i].pose;
        let c = correction(new, kf);
        let small = (c.x * c.x + c.y * c.y).sqrt() <= lc.agree_m && c.yaw.abs() <= lc.agree_rad;
        if lc.agree_within_keyframes == 0 || small {
            return vec![new];
        }
        let waiting = self.unconfirmed.replace(new);
        match waiting {
            Some(first)
                if new.to - first.to <= lc.agree_within_keyframes
                    && matches_agree(first, new, kf, &lc) =>
            {
                self.unconfirmed = None;
                vec![first, new]
            }
            _ => Vec::new(),
        }
    }

    /// Matches keyframe `k`'s scan against the local map of the nearest old enough keyframe;
    /// returns that keyframe and the measured pose of `k` in its frame.
    fn try_loop_closure(&mut self, k: usize) -> Option<(usize, Pose2)> {
        let lc = self.opts.loop_closure;
        let newest_candidate = k.checked_sub(lc.min_keyframe_gap.max(1))?;
        let here = self.keyframes[k].pose;
        let dist = |p: Pose2| ((p.x - here.x).powi(2) + (p.y - here.y).powi(2)).sqrt();
        let (j, d) = self.keyframes[..=newest_candidate]
            .iter()
            .enumerate()
            .map(|(i, kf)| (i, dist(kf.pose)))
            .min_by(|a, b| a.1.total_cmp(&b.1))?;
        if d > lc.search_radius_m {
            return None;
        }
        self.last_attempt = Some(k);
        self.stats.attempts += 1;
        let lo = j.saturating_sub(lc.local_map_keyframes);
        let hi = (j + lc.local_map_keyframes).min(newest_candidate);
        // The local map covers where the new scan's points can land within the search window,
        // cut to where the local keyframes' beams reach (elsewhere it stays unknown anyway).
        let (reach_k, pts_k) = (self.drawn[k].reach, &self.keyframes[k].points);
        let (mut a, mut b) = footprint(here, pts_k);
        let slack = lc.window_m + lc.window_rad * reach_k + 4.0 * self.coarsest_resolution();
        a -= Vector2::repeat(slack);
        b += Vector2::repeat(slack);
        // Each local keyframe is transformed once, for its box and for the local map.
        let local_scans: Vec<(Vector2<f64>, Vec<Vector2<f64>>)> = self.keyframes[lo..=hi]
            .iter()
            .map(|kf| {
                (
                    Vector2::new(kf.pose.x, kf.pose.y),
                    to_world(kf.pose, &kf.points),
                )
            })
            .collect();
        let (c, d) = local_scans
            .iter()
            .map(|(origin, world)| bounds(*origin, world))
            .fold(
                (
                    Vector2::repeat(f64::INFINITY),
                    Vector2::repeat(f64::NEG_INFINITY),
                ),
                |(c, d), (p, q)| (c.inf(&p), d.sup(&q)),
            );
        let (a, b) = (a.sup(&c), b.inf(&d));
        if a.x >= b.x || a.y >= b.y {
            return None;
        }
        let block = 1u32 << (self.opts.levels.max(1) - 1);
        let side = (b - a).max();
        let cells = (((side / self.opts.resolution_m).ceil() as u32).div_ceil(block) * block)
            .clamp(64, 2048);
        let mut local = MapPyramid::new(
            cells,
            self.opts.resolution_m,
            (a + b) / 2.0,
            self.opts.levels,
            self.opts.update,
        );
        for (origin, world) in &local_scans {
            local.insert_scan(*origin, world);
        }
        let pts = &self.keyframes[k].points;
        let guess = correlative_search(&local, pts, here, &lc);
        let matcher = MatcherOptions {
            prior_weight_translation: 0.05 * self.opts.matcher.prior_weight_translation,
            prior_weight_rotation: 0.05 * self.opts.matcher.prior_weight_rotation,
            ..self.opts.matcher
        };
        let m = match_scan(&local, pts, guess, &matcher);
        // Unknown cells read 0.5, so the mean probability says little; count the points that
        // land on cells the local map holds as occupied.
        let world = to_world(m.pose, pts);
        let hits = world
            .iter()
            .filter(|p| local.finest().sample(**p).value > 0.6)
            .count();
        let score = hits as f64 / pts.len().max(1) as f64;
        self.stats.last_score = score;
        if score.is_nan() || score < lc.min_score {
            return None;
        }
        Some((j, between(self.keyframes[j].pose, m.pose)))
    }

    /// Cell size of the coarsest pyramid level, metres.
    fn coarsest_resolution(&self) -> f64 {
        self.pyramid
            .levels()
            .last()
            .map_or(self.opts.resolution_m, |g| g.resolution())
    }

    /// Optimises the graph, moves the keyframes and the current pose, and re-renders the map.
    fn optimise(&mut self) {
        let Some(anchor) = self.anchor() else {
            return;
        };
        self.graph
            .optimise(self.opts.loop_closure.iterations.max(1));
        self.headings_pending = 0;
        self.stats.optimisations += 1;
        for (kf, p) in self.keyframes.iter_mut().zip(self.graph.nodes()) {
            kf.pose = *p;
        }
        if let Some(p) = self.resolve(anchor) {
            self.pose = p;
        }
        self.last_map_update = self.keyframes.last().map(|kf| kf.pose);
        self.redraw_moved();
    }

    /// Re-renders the part of the map covered by the keyframes that moved by more than
    /// `rerender_tolerance_m` since they were drawn (at their old and their new poses), from
    /// every keyframe whose beams reach that part, each at the pose it is drawn at.
    fn redraw_moved(&mut self) {
        let tol = self.opts.loop_closure.rerender_tolerance_m.max(0.0);
        let mut lo = Vector2::repeat(f64::INFINITY);
        let mut hi = Vector2::repeat(f64::NEG_INFINITY);
        let mut grow = |(a, b): (Vector2<f64>, Vector2<f64>)| {
            lo = lo.inf(&a);
            hi = hi.sup(&b);
        };
        // The newest keyframes, which the robot matches against now, are drawn exactly: drawn
        // a little off, they would pull the robot off its optimised pose and bias its next
        // sequential edge.
        let exact_from = self
            .keyframes
            .len()
            .saturating_sub(self.opts.loop_closure.local_map_keyframes + 1);
        // The moved keyframes at their new poses (index, origin, beam ends), transformed once.
        let mut fresh: Vec<(usize, Vector2<f64>, Vec<Vector2<f64>>)> = Vec::new();
        for (k, (kf, d)) in self.keyframes.iter().zip(self.drawn.iter_mut()).enumerate() {
            let p = d.pose;
            let shift = ((kf.pose.x - p.x).powi(2) + (kf.pose.y - p.y).powi(2)).sqrt()
                + wrap(kf.pose.yaw - p.yaw).abs() * d.reach;
            if shift > if k >= exact_from { 0.0 } else { tol } {
                grow((d.lo, d.hi));
                let origin = Vector2::new(kf.pose.x, kf.pose.y);
                let world = to_world(kf.pose, &kf.points);
                (d.lo, d.hi) = bounds(origin, &world);
                grow((d.lo, d.hi));
                d.pose = kf.pose;
                fresh.push((k, origin, world));
            }
        }
        if fresh.is_empty() {
            return;
        }
        // Every keyframe whose drawn box meets the box to redraw, at the pose it is drawn at.
        let mut fresh = fresh.into_iter().peekable();
        let scans: Vec<(Vector2<f64>, Vec<Vector2<f64>>)> = self
            .keyframes
            .iter()
            .zip(&self.drawn)
            .enumerate()
            .filter_map(|(k, (kf, d))| {
                let moved = fresh.next_if(|f| f.0 == k).map(|(_, o, w)| (o, w));
                let meets = d.lo.x <= hi.x && d.lo.y <= hi.y && d.hi.x >= lo.x && d.hi.y >= lo.y;
                if !meets {
                    return None;
                }
                Some(moved.unwrap_or_else(|| {
                    (
                        Vector2::new(d.pose.x, d.pose.y),
                        to_world(d.pose, &kf.points),
                    )
                }))
            })
            .collect();
        self.stats.keyframes_redrawn += scans.len() as u64;
        self.pyramid
            .rerender_box(lo, hi, scans.iter().map(|(o, w)| (*o, w.as_slice())));
    }

    /// Processes one lidar revolution: `laser_offset` is the sensor's pose in the robot frame.
    /// Dropouts (range 0) are skipped. Samples are not deskewed here.
    pub fn add_lidar_scan(
        &mut self,
        scan: &Scan,
        laser_offset: Pose2,
        odometry: Option<Pose2>,
    ) -> Pose2 {
        let pts: Vec<Vector2<f64>> = scan
            .samples
            .iter()
            .filter(|s| s.is_valid())
            .map(|s| {
                let a = s.angle_rad as f64;
                let r = s.range_m as f64;
                let p = compose(
                    laser_offset,
                    Pose2 {
                        x: r * a.cos(),
                        y: r * a.sin(),
                        yaw: 0.0,
                    },
                );
                Vector2::new(p.x, p.y)
            })
            .collect();
        self.add_scan(scan.stamp, &pts, odometry)
    }
}

/// The best pose on the coarsest level of `map` over a grid of poses around `around`: x and y
/// within `window_m` in steps of half a coarse cell, yaw within `window_rad` in `step_rad`.
/// Scores are sums, over (at most 180 of) the scan points, of the coarse level's interpolated
/// occupancy at the centre of the half-cell each point lands in; the search is branch and bound
/// ([`branch_and_bound`]), which finds the same pose as scoring every one.
/// A loop-closure match: keyframe `to` seen from the older keyframe `from` at `measurement`.
#[derive(Copy, Clone, Debug, PartialEq)]
struct LoopMatch {
    from: usize,
    to: usize,
    measurement: Pose2,
}

/// How a match would move keyframe `to` from where the graph has it, in its own frame.
fn correction(m: LoopMatch, pose: impl Fn(usize) -> Pose2) -> Pose2 {
    between(between(pose(m.from), pose(m.to)), m.measurement)
}

/// Whether two loop-closure matches agree (`second` the later): they put `second.to` in
/// `first.from`'s frame at nearly the same pose, once through `first` and the new chain
/// (`first.to` to `second.to`), once through the old chain (`first.from` to `second.from`) and
/// `second`. Both chains are short, so their drift is small next to a false match's error. The
/// tolerance is `agree_m` / `agree_rad`, grown to `agree_frac` of the correction `second`
/// makes: a long loop's large drift is measured less precisely.
fn matches_agree(
    first: LoopMatch,
    second: LoopMatch,
    pose: impl Fn(usize) -> Pose2,
    lc: &LoopClosureOptions,
) -> bool {
    let via_first = compose(first.measurement, between(pose(first.to), pose(second.to)));
    let via_second = compose(
        between(pose(first.from), pose(second.from)),
        second.measurement,
    );
    let d = between(via_first, via_second);
    let c = correction(second, &pose);
    let tol_m = lc
        .agree_m
        .max(lc.agree_frac * (c.x * c.x + c.y * c.y).sqrt());
    let tol_rad = lc.agree_rad.max(lc.agree_frac * c.yaw.abs());
    (d.x * d.x + d.y * d.y).sqrt() <= tol_m && d.yaw.abs() <= tol_rad
}

fn correlative_search(
    map: &MapPyramid,
    pts: &[Vector2<f64>],
    around: Pose2,
    lc: &LoopClosureOptions,
) -> Pose2 {
    let Some(grid) = map.levels().last() else {
        return around;
    };
    let stride = pts.len().div_ceil(180).max(1);
    let sub: Vec<Vector2<f64>> = pts.iter().step_by(stride).copied().collect();
    let window = SearchWindow {
        linear_m: lc.window_m,
        angular_rad: lc.window_rad,
        angular_step_rad: lc.step_rad,
        lattice_m: grid.resolution() / 2.0,
    };
    branch_and_bound(grid, &sub, around, &window).pose
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::matcher::tests::{cast, room};
    use crate::msg::ScanSample;
    use rand::Rng;
    use rand::SeedableRng;

    fn small() -> SlamOptions {
        SlamOptions {
            cells: 512,
            map_update_distance_m: 0.1,
            map_update_angle_rad: 0.1,
            ..Default::default()
        }
    }

    #[test]
    fn loop_matches_agree_only_when_they_place_the_vehicle_alike() {
        // GIVEN a true path: out along y = 0 (keyframes 0-3), back along y = 2 (4-7), where 4
        // and 6 see 1 and 3 again; the graph's estimate of the way back has drifted 0.8 m
        // and 0.05 rad.
        let truth: Vec<Pose2> = (0..8)
            .map(|i| {
                let (x, y, yaw) = if i < 4 {
                    (i as f64, 0.0, 0.0)
                } else {
                    (7.0 - i as f64, 2.0, std::f64::consts::PI)
                };
                Pose2 { x, y, yaw }
            })
            .collect();
        let drift = Pose2 {
            x: 0.8,
            y: -0.3,
            yaw: 0.05,
        };
        let est: Vec<Pose2> = (0..8)
            .map(|i| {
                if i < 4 {
                    truth[i]
                } else {
                    compose(drift, truth[i])
                }
            })
            .collect();
        let pose = |i: usize| est[i];
        let seen = |from: usize, to: usize| LoopMatch {
            from,
            to,
            measurement: between(truth[from], truth[to]),
        };
        let lc = LoopClosureOptions {
            agree_m: 0.1,
            agree_rad: 0.03,
            agree_frac: 0.0,
            ..LoopClosureOptions::default()
        };
        // THEN two true matches agree, though each corrects the drift by nearly a metre
        let (first, second) = (seen(1, 4), seen(3, 6));
        let c = correction(second, pose);
        assert!((c.x * c.x + c.y * c.y).sqrt() > 0.5, "{c:?}");
        assert!(matches_agree(first, second, pose, &lc));
        // AND a false first match, one metre down the corridor, does not
        let mut false_first = first;
        false_first.measurement.x += 1.0;
        assert!(!matches_agree(false_first, second, pose, &lc));
        // AND nor does one turned by 0.1 rad
        let mut turned = first;
        turned.measurement.yaw += 0.1;
        assert!(!matches_agree(turned, second, pose, &lc));
        // AND the tolerance grows with the correction: 0.5 of a ~1 m correction lets a
        // 0.3 m disagreement pass
        let mut near = first;
        near.measurement.x += 0.3;
        assert!(!matches_agree(near, second, pose, &lc));
        let loose = LoopClosureOptions {
            agree_frac: 0.5,
            ..lc
        };
        assert!(matches_agree(near, second, pose, &loose));
    }

    #[test]
    fn pose_algebra() {
        let a = Pose2 {
            x: 1.0,
            y: 2.0,
            yaw: 0.7,
        };
        let b = Pose2 {
            x: -0.3,
            y: 0.5,
            yaw: -2.0,
        };
        let ab = compose(a, b);
        let back = compose(inverse(a), ab);
        assert!((back.x - b.x).abs() < 1e-12 && (back.y - b.y).abs() < 1e-12);
        assert!((wrap(back.yaw - b.yaw)).abs() < 1e-12);
        let id = compose(a, inverse(a));
        assert!(id.x.abs() < 1e-12 && id.y.abs() < 1e-12 && id.yaw.abs() < 1e-12);
    }

    /// Drives through the synthetic room with noisy, biased odometry; the mapper must track
    /// the true path much better than the odometry does.
    #[test]
    fn tracks_a_path_through_the_room() {
        let world = room();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut slam = Slam::new(small());
        let mut odo = Pose2::default();
        let mut truth = Pose2::default();
        let mut max_err: f64 = 0.0;
        let mut odo_err: f64 = 0.0;
        for k in 0..80 {
            let pts: Vec<_> = cast(&world, truth, 360, 20.0)
                .into_iter()
                .map(|p| p * (1.0 + rng.random_range(-0.002..0.002)))
                .collect();
            let est = slam.add_scan(Timestamp::from_micros(k * 100_000), &pts, Some(odo));
            let e = ((est.x - truth.x).powi(2) + (est.y - truth.y).powi(2)).sqrt();
            max_err = max_err.max(e);
            odo_err = odo_err.max(((odo.x - truth.x).powi(2) + (odo.y - truth.y).powi(2)).sqrt());
            // An S-shaped path inside the room: forward 4 cm per step, turning.
            let step = Pose2 {
                x: 0.04,
                y: 0.0,
                yaw: 0.03 * ((k as f64) / 20.0).sin(),
            };
            let prev = truth;
            truth = compose(truth, step);
            // Odometry: 10 % over-reading and a yaw drift.
            let d = compose(inverse(prev), truth);
            odo = compose(
                odo,
                Pose2 {
                    x: d.x * 1.1,
                    y: d.y,
                    yaw: d.yaw + 0.01,
                },
            );
        }
        assert!(odo_err > 0.3, "odometry should drift: {odo_err}");
        assert!(max_err < 0.03, "max error {max_err}");
        let (scans, updates) = slam.counts();
        assert_eq!(scans, 80);
        assert!(updates > 10 && updates < 80, "{updates}");
        assert_eq!(slam.keyframes().len() as u64, updates);
        let m = slam.map_image();
        assert!(
            m.cells
                .iter()
                .filter(|c| **c == crate::mapping::Cell::Occupied)
                .count()
                > 100
        );
    }

    #[test]
    fn lidar_scan_matches_points() {
        // A msg::Scan from the room equals the same points handed in directly.
        let world = room();
        let pts = cast(&world, Pose2::default(), 360, 20.0);
        let scan = Scan {
            stamp: Timestamp::ZERO,
            samples: pts
                .iter()
                .map(|p| ScanSample {
                    angle_rad: p.y.atan2(p.x).rem_euclid(std::f64::consts::TAU) as f32,
                    range_m: p.norm() as f32,
                    quality: 40,
                    offset_us: 0,
                })
                .chain([ScanSample {
                    angle_rad: 0.0,
                    range_m: 0.0,
                    quality: 0,
                    offset_us: 0,
                }])
                .collect(),
        };
        let mut a = Slam::new(small());
        let mut b = Slam::new(small());
        a.add_scan(Timestamp::ZERO, &pts, None);
        b.add_lidar_scan(&scan, Pose2::default(), None);
        assert_eq!(a.keyframes()[0].points.len(), b.keyframes()[0].points.len());
        for (p, q) in a.keyframes()[0].points.iter().zip(&b.keyframes()[0].points) {
            assert!((p - q).norm() < 1e-5);
        }
    }

    #[test]
    fn no_map_update_while_standing_still() {
        let pts = cast(&room(), Pose2::default(), 360, 20.0);
        let mut slam = Slam::new(small());
        for k in 0..20 {
            slam.add_scan(Timestamp::from_micros(k), &pts, Some(Pose2::default()));
        }
        assert_eq!(slam.counts(), (20, 1));
        let p = slam.pose();
        assert!(
            p.x.abs() < 0.01 && p.y.abs() < 0.01 && p.yaw.abs() < 0.01,
            "{p:?}"
        );
    }
}

/// The front end's keyframe steps against the truth on a synthetic circuit (under
/// range-proportional noise they come out short).
#[cfg(test)]
mod keyframe_steps {
    use super::*;
    use crate::mapping::matcher::tests::cast;
    use rand::{Rng, SeedableRng};

    /// Flies `path` ("line": 16 m east; else two laps of a 16 x 10 m rectangle round a block)
    /// in a 24 x 16 m room with exact odometry and range noise `max(rel * r, abs)`; returns the
    /// keyframe steps' summed length over the true one and the last keyframe's error, metres.
    fn run(rel: f64, abs: f64, path: &str, tweak: &dyn Fn(&mut SlamOptions)) -> (f64, f64) {
        let v = Vector2::new;
        let s = v(0.025, 0.025);
        let mut world: Vec<(Vector2<f64>, Vector2<f64>)> = vec![
            (v(-12.0, -8.0), v(12.0, -8.0)),
            (v(12.0, -8.0), v(12.0, 8.0)),
            (v(12.0, 8.0), v(-12.0, 8.0)),
            (v(-12.0, 8.0), v(-12.0, -8.0)),
            (v(-3.0, -2.0), v(3.0, -2.0)),
            (v(3.0, -2.0), v(3.0, 2.0)),
            (v(3.0, 2.0), v(-3.0, 2.0)),
            (v(-3.0, 2.0), v(-3.0, -2.0)),
        ];
        for (p, q) in world.iter_mut() {
            *p += s;
            *q += s;
        }
        let mut opts = SlamOptions {
            resolution_m: 0.05,
            ..SlamOptions::default()
        };
        opts.loop_closure.enabled = false;
        opts.update.free_stop_m = 0.05;
        opts.update.free_stop_per_m = 0.05;
        tweak(&mut opts);
        let mut slam = Slam::starting_at(
            opts,
            Pose2 {
                x: -8.0,
                y: -5.0,
                yaw: 0.0,
            },
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        // A rectangle circuit round the block, 3 m from the outer walls, 0.27 m per scan.
        let corners = [v(-8.0, -5.0), v(8.0, -5.0), v(8.0, 5.0), v(-8.0, 5.0)];
        let mut truths = Vec::new();
        let laps = if path == "line" { 1 } else { 2 };
        for lap in 0..laps {
            for c in 0..4 {
                if path == "line" && c > 0 {
                    break;
                }
                let (a, b) = (corners[c], corners[(c + 1) % 4]);
                let yaw = (b - a).y.atan2((b - a).x);
                let n = ((b - a).norm() / 0.27).round() as usize;
                for k in 0..n {
                    let p = a + (b - a) * (k as f64 / n as f64);
                    truths.push(Pose2 {
                        x: p.x,
                        y: p.y,
                        yaw,
                    });
                }
                let _ = lap;
            }
        }
        let mut kf_truth = Vec::new();
        for (k, t) in truths.iter().enumerate() {
            let pts: Vec<_> = cast(&world, *t, 360, 12.0)
                .into_iter()
                .map(|p| {
                    let r = p.norm();
                    let sigma = (rel * r).max(abs);
                    let (u1, u2): (f64, f64) = (rng.random(), rng.random());
                    let g = (-2.0 * (1.0 - u1).ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
                    p * ((r + sigma * g) / r)
                })
                .collect();
            let before = slam.keyframes().len();
            slam.add_scan(Timestamp::from_micros(k as u64 * 180_000), &pts, Some(*t));
            if slam.keyframes().len() > before {
                kf_truth.push(*t);
            }
        }
        let kfs = slam.keyframes();
        let (mut zl, mut tl) = (0.0, 0.0);
        for i in 1..kfs.len() {
            let z = between(kfs[i - 1].pose, kfs[i].pose);
            let t = between(kf_truth[i - 1], kf_truth[i]);
            zl += z.x.hypot(z.y);
            tl += t.x.hypot(t.y);
        }
        let last = kfs.last().unwrap().pose;
        let lt = *kf_truth.last().unwrap();
        (zl / tl, (last.x - lt.x).hypot(last.y - lt.y))
    }

    #[test]
    fn keyframe_steps_keep_their_length_under_range_independent_noise() {
        for path in ["line", "circuit"] {
            for (rel, abs) in [(0.0, 0.0), (0.0, 0.01)] {
                let (ratio, end) = run(rel, abs, path, &|_| {});
                assert!(
                    (ratio - 1.0).abs() < 2e-3,
                    "{path}, noise {rel} / {abs} m: steps {ratio:.4} of the truth"
                );
                assert!(
                    end < 0.05,
                    "{path}, noise {rel} / {abs} m: end error {end:.3} m"
                );
            }
        }
    }
}
