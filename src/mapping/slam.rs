//! The mapper: Hector-style SLAM without loop closure. Each scan is matched against the map
//! pyramid from a prediction (odometry if given, else the last pose); the map takes the scan
//! only after the robot moved enough since the last map update, which keeps the map from
//! smearing while the robot stands still. Every map update also stores a keyframe (pose and
//! scan points) so a pose graph can be built on top later.

use super::grid::UpdateOptions;
use super::map_file::MapImage;
use super::matcher::{MatchResult, MatcherOptions, match_scan};
use super::pyramid::MapPyramid;
use crate::msg::{Pose2, Scan};
use crate::time::Timestamp;
use nalgebra::Vector2;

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
    /// Whether to keep keyframes (pose + scan points at every map update).
    pub keep_keyframes: bool,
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
        }
    }
}

/// A scan that went into the map, kept for a later pose graph.
#[derive(Clone, Debug, PartialEq)]
pub struct Keyframe {
    /// When the scan was taken.
    pub stamp: Timestamp,
    /// Matched robot pose in the map frame.
    pub pose: Pose2,
    /// Scan end points in the robot frame, metres.
    pub points: Vec<Vector2<f64>>,
}

/// Composes `a` then `b` (b expressed in a's frame).
pub fn compose(a: Pose2, b: Pose2) -> Pose2 {
    let (s, c) = a.yaw.sin_cos();
    Pose2 {
        x: a.x + c * b.x - s * b.y,
        y: a.y + s * b.x + c * b.y,
        yaw: wrap(a.yaw + b.yaw),
    }
}

/// The inverse transform of `p`.
pub fn inverse(p: Pose2) -> Pose2 {
    let (s, c) = p.yaw.sin_cos();
    Pose2 {
        x: -(c * p.x + s * p.y),
        y: -(-s * p.x + c * p.y),
        yaw: wrap(-p.yaw),
    }
}

/// Wraps an angle into (-pi, pi].
pub fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = a.rem_euclid(t);
    if r > std::f64::consts::PI { r - t } else { r }
}

/// Hector-style online mapper.
#[derive(Clone, Debug)]
pub struct Slam {
    opts: SlamOptions,
    pyramid: MapPyramid,
    pose: Pose2,
    last_map_update: Option<Pose2>,
    last_odom: Option<Pose2>,
    last_match: Option<MatchResult>,
    keyframes: Vec<Keyframe>,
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
            opts,
            pose: Pose2::default(),
            last_map_update: None,
            last_odom: None,
            last_match: None,
            keyframes: Vec::new(),
            scans: 0,
            map_updates: 0,
        }
    }

    /// A mapper whose frame is an outside one (e.g. the autopilot's local frame): the empty map is
    /// centred on `first`, and the first scan is placed at `first`.
    pub fn starting_at(opts: SlamOptions, first: Pose2) -> Self {
        let mut slam = Slam::new(opts);
        slam.pyramid = MapPyramid::new(
            opts.cells,
            opts.resolution_m,
            Vector2::new(first.x, first.y),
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

    /// The last scan-match result (None before the second scan).
    pub fn last_match(&self) -> Option<&MatchResult> {
        self.last_match.as_ref()
    }

    /// Scans processed and map updates done.
    pub fn counts(&self) -> (u64, u64) {
        (self.scans, self.map_updates)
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
            let (s, c) = self.pose.yaw.sin_cos();
            let world: Vec<Vector2<f64>> = pts
                .iter()
                .map(|p| {
                    Vector2::new(
                        self.pose.x + c * p.x - s * p.y,
                        self.pose.y + s * p.x + c * p.y,
                    )
                })
                .collect();
            self.pyramid
                .insert_scan(Vector2::new(self.pose.x, self.pose.y), &world);
            self.last_map_update = Some(self.pose);
            self.map_updates += 1;
            if self.opts.keep_keyframes {
                self.keyframes.push(Keyframe {
                    stamp,
                    pose: self.pose,
                    points: pts,
                });
            }
        }
        self.pose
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
