//! Mapping mode: the survey map built live from the lidar while the drone flies its circuit (a
//! pilot in any manual mode, or relax's own mission). Pure: it decides *when* a map is due for
//! saving (a checkpoint period, the disarm after the survey, shutdown) and hands out the map; the
//! daemon writes the files (`map_file::save_map` writes to temporary files and renames them, so a
//! crash or power cut never leaves a torn or lost map).
//!
//! Each scan is levelled with the autopilot's roll and pitch and deskewed with its yaw rate
//! (the same `perception::level` the navigator uses), then matched and inserted by [`Slam`], with
//! the autopilot's local position and heading as the motion prior.

use super::grid::UpdateOptions;
use super::map_file::MapImage;
use super::matcher::MatcherOptions;
use super::slam::{Anchor, LoopClosureOptions, LoopStats, Slam, SlamOptions};
use crate::msg::{Pose2, Scan, VehicleState};
use crate::perception::LevelOptions;
use crate::perception::level::MatchInput;
use crate::time::Timestamp;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// The `[mapping]` section of the daemon config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MappingConfig {
    /// Build the map live from every scan.
    pub enabled: bool,
    /// Folder for the map files (created if missing).
    pub maps_dir: PathBuf,
    /// File stem: the map is `<maps_dir>/<name>.yaml` + `.pgm`, the trajectory
    /// `<name>.trajectory.csv`.
    pub name: String,
    /// Save a checkpoint this often while mapping, seconds (> 0).
    pub checkpoint_s: f64,
    /// Scans are mapped only above this height over the local origin, metres: on the ground the
    /// scan plane grazes the ground itself.
    pub min_height_m: f64,
    /// Standard deviation of the autopilot's heading (PX4's EKF yaw from gyro and
    /// magnetometer), radians; the keyframes get heading priors with it (shared over
    /// `heading_correlation_s`), which hold the map's heading to the autopilot's over a long
    /// circuit. 0 = no heading prior. Default 0.02
    /// (about 1 degree, a calibrated magnetometer away from steel), >= 0.
    pub heading_sigma_rad: f64,
    /// How long the autopilot's heading error stays the same error, seconds, >= 0 (0: a fresh
    /// error at every keyframe). A magnetometer's bias changes over tens of seconds, so the
    /// priors of the keyframes within this time share one error: each prior carries only its
    /// share of the time (its sigma grows by `sqrt(correlation / keyframe interval)`), so
    /// together they hold the map to `heading_sigma_rad` over that time, not to
    /// `heading_sigma_rad / sqrt(keyframes)`. Default 60.
    pub heading_correlation_s: f64,
    /// Deskew each scan for the vehicle's translation during the revolution (the autopilot's
    /// velocity), to the middle of the revolution: at 2 m/s a 5.5 Hz revolution smears the scan
    /// over 0.36 m. On by default. (It looked harmful in the SITL arena survey only while the
    /// map's walls were being pushed back by range noise, see `slam.update.free_stop_per_m`;
    /// with a noiseless lidar it takes the survey's ATE from 0.21 m to 0.04 m.)
    pub deskew_translation: bool,
    /// The mapper; the default here is 0.1 m cells over 204.8 m (about 45 MB with 3 levels),
    /// free passes that stop 5 cm + 5 % of the range short of each return (the RPLiDAR A1's
    /// range noise is 1-2.5 % of the range), and the matcher at log-odds temperature 2.
    pub slam: SlamOptions,
}

impl Default for MappingConfig {
    fn default() -> Self {
        MappingConfig {
            enabled: false,
            maps_dir: PathBuf::from("/var/lib/relaxd/maps"),
            name: "survey".into(),
            checkpoint_s: 30.0,
            min_height_m: 0.5,
            heading_sigma_rad: 0.02,
            heading_correlation_s: 60.0,
            deskew_translation: true,
            slam: SlamOptions {
                resolution_m: 0.1,
                cells: 2048,
                update: UpdateOptions {
                    free_stop_m: 0.05,
                    free_stop_per_m: 0.05,
                    ..UpdateOptions::default()
                },
                // The heading priors act at loop closures only: optimising every 10 keyframes
                // for them took the lockstep survey's ATE from 0.208 to 0.306 m (seeds 1-6, all
                // six worse; aligned 0.168 and 0.167 m).
                loop_closure: LoopClosureOptions {
                    optimise_every_keyframes: 0,
                    ..LoopClosureOptions::default()
                },
                // Walls seen through range noise are bands of saturated cells; at 2 the matcher
                // keeps their hit counts (3 was better for the navigator's circuit and worse
                // for a pilot's survey).
                matcher: MatcherOptions {
                    log_odds_temperature: 2.0,
                    ..MatcherOptions::default()
                },
                ..SlamOptions::default()
            },
        }
    }
}

impl MappingConfig {
    /// Problems with the values, each naming its key.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        if !(self.checkpoint_s.is_finite() && self.checkpoint_s > 0.0) {
            p.push(format!(
                "mapping.checkpoint_s must be a finite number > 0 s, got {}",
                self.checkpoint_s
            ));
        }
        if !(self.min_height_m.is_finite() && self.min_height_m >= 0.0) {
            p.push(format!(
                "mapping.min_height_m must be a finite number >= 0 m, got {}",
                self.min_height_m
            ));
        }
        if self.maps_dir.as_os_str().is_empty() {
            p.push("mapping.maps_dir must name a folder".into());
        }
        if self.name.is_empty() || self.name.contains('/') {
            p.push("mapping.name must be a plain file stem".into());
        }
        if !(self.heading_sigma_rad >= 0.0 && self.heading_sigma_rad.is_finite()) {
            p.push("mapping.heading_sigma_rad must be a finite number >= 0".into());
        }
        if !(self.heading_correlation_s >= 0.0 && self.heading_correlation_s.is_finite()) {
            p.push("mapping.heading_correlation_s must be a finite number >= 0".into());
        }
        p.extend(self.slam.problems("mapping.slam"));
        p
    }

    /// The YAML path the map is saved to.
    pub fn yaml_path(&self) -> PathBuf {
        self.maps_dir.join(format!("{}.yaml", self.name))
    }
}

/// The sigma of the heading prior on the keyframe `stamp` may create: `heading_sigma_rad`
/// spread over the keyframes within `heading_correlation_s` (see there).
fn heading_sigma(cfg: &MappingConfig, slam: &Slam, stamp: Timestamp) -> f64 {
    let tau = cfg.heading_correlation_s;
    let Some(last) = slam.keyframes().last() else {
        return cfg.heading_sigma_rad;
    };
    let interval = stamp.secs_since(last.stamp).max(1e-3);
    if interval >= tau {
        cfg.heading_sigma_rad
    } else {
        cfg.heading_sigma_rad * (tau / interval).sqrt()
    }
}

/// Why a map is being handed out for saving.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum SaveReason {
    /// The periodic checkpoint.
    Checkpoint,
    /// The vehicle disarmed after flying: the survey is over.
    Disarmed,
    /// The daemon is stopping.
    Shutdown,
}

/// A map due for saving ([`LiveMapper::poll_save`]).
#[derive(Clone, Debug)]
pub struct MapSave {
    /// Why now.
    pub reason: SaveReason,
    /// The map so far.
    pub image: MapImage,
    /// One pose per mapped scan (its stamp in seconds on the daemon's clock, the pose in the
    /// autopilot's local frame as the map has it now): saved beside the map
    /// ([`super::map_file::trajectory_path`]).
    pub trajectory: Vec<(f64, Pose2)>,
    /// Where the map frame (the autopilot's local frame) is on Earth: the autopilot's global
    /// origin, which the caller knows (`Flight::poll_map_save` fills it in); `None` without
    /// one, and the map is saved without a place.
    pub geo: Option<super::map_file::MapGeo>,
}

/// The live mapper. See the module doc.
pub struct LiveMapper {
    cfg: MappingConfig,
    /// Created at the first scan, in the autopilot's local frame.
    slam: Option<Slam>,
    level: LevelOptions,
    input: MatchInput,
    last_save: Option<Timestamp>,
    dirty: bool,
    was_armed: bool,
    save_due: Option<SaveReason>,
    /// Per scan: its time, the pose estimated then, and the same pose tied to its keyframe.
    trajectory: Vec<(Timestamp, Pose2, Option<Anchor>)>,
}

impl LiveMapper {
    /// A mapper with nothing in it yet.
    pub fn new(cfg: MappingConfig) -> Self {
        LiveMapper {
            slam: None,
            cfg,
            level: LevelOptions::default(),
            input: MatchInput::default(),
            last_save: None,
            dirty: false,
            was_armed: false,
            save_due: None,
            trajectory: Vec::new(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &MappingConfig {
        &self.cfg
    }

    /// Feeds one scan with the vehicle state at that time; returns the mapper's pose in the
    /// autopilot's local frame, or None when the vehicle is too low to map.
    pub fn on_scan(&mut self, now: Timestamp, scan: &Scan, v: &VehicleState) -> Option<Pose2> {
        if v.armed {
            self.was_armed = true;
        }
        if v.position.z < self.cfg.min_height_m {
            return None;
        }
        let odom = self
            .input
            .prepare(scan, v, &self.level, self.cfg.deskew_translation);
        let opts = self.cfg.slam;
        let slam = self
            .slam
            .get_or_insert_with(|| Slam::starting_at(opts, odom));
        let heading = (self.cfg.heading_sigma_rad > 0.0)
            .then(|| (v.yaw, heading_sigma(&self.cfg, slam, scan.stamp)));
        let local =
            slam.add_scan_with_heading(scan.stamp, self.input.points(), Some(odom), heading);
        self.dirty = true;
        self.trajectory.push((scan.stamp, local, slam.anchor()));
        self.last_save.get_or_insert(now);
        Some(local)
    }

    /// The vehicle's armed state from telemetry: a disarm after a flight makes the map due.
    pub fn on_armed(&mut self, armed: bool) {
        if self.was_armed && !armed && self.dirty {
            self.save_due = Some(SaveReason::Disarmed);
        }
        self.was_armed = armed;
    }

    /// The daemon is stopping: the map is due if anything is unsaved.
    pub fn on_shutdown(&mut self) {
        if self.dirty {
            self.save_due = Some(SaveReason::Shutdown);
        }
    }

    /// A map to save now, why, and the trajectory; None when nothing is due. Clears the due
    /// flag.
    pub fn poll_save(&mut self, now: Timestamp) -> Option<MapSave> {
        let reason = self.save_due.take().or_else(|| {
            let last = self.last_save?;
            (self.dirty && now.secs_since(last) >= self.cfg.checkpoint_s)
                .then_some(SaveReason::Checkpoint)
        })?;
        self.last_save = Some(now);
        self.dirty = false;
        Some(MapSave {
            reason,
            image: self.map_image(),
            trajectory: self
                .trajectory()
                .into_iter()
                .map(|(t, p)| (t.as_secs_f64(), p))
                .collect(),
            geo: None,
        })
    }

    /// The map so far, in the autopilot's local frame (axes east and north); an all-unknown
    /// map before the first scan.
    pub fn map_image(&self) -> MapImage {
        match &self.slam {
            Some(slam) => slam.map_image(),
            None => Slam::new(self.cfg.slam).map_image(),
        }
    }

    /// Poses per scan in the autopilot's local frame, as the map has them now: each scan's pose
    /// follows its keyframe through the pose graph's optimisations (loop closures).
    pub fn trajectory(&self) -> Vec<(Timestamp, Pose2)> {
        self.trajectory
            .iter()
            .map(|&(t, p, a)| {
                let now = a
                    .and_then(|a| self.slam.as_ref().and_then(|s| s.resolve(a)))
                    .unwrap_or(p);
                (t, now)
            })
            .collect()
    }

    /// Poses per scan in the autopilot's local frame as estimated at the time (online).
    pub fn online_trajectory(&self) -> Vec<(Timestamp, Pose2)> {
        self.trajectory.iter().map(|&(t, p, _)| (t, p)).collect()
    }

    /// The mapper's loop-closure counters (all zero before the first scan).
    pub fn loop_stats(&self) -> LoopStats {
        self.slam.as_ref().map(Slam::loop_stats).unwrap_or_default()
    }

    /// The mapper itself (keyframes, pose graph), once the first scan is in.
    pub fn slam(&self) -> Option<&Slam> {
        self.slam.as_ref()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::ScanSample;
    use nalgebra::Vector3;

    fn ring(stamp: Timestamp) -> Scan {
        // A 6 m circle around the sensor.
        let samples = (0..360)
            .map(|i| ScanSample {
                angle_rad: (i as f32).to_radians(),
                range_m: 6.0,
                quality: 47,
                offset_us: i * 500,
            })
            .collect();
        Scan { stamp, samples }
    }

    #[test]
    fn keyframes_within_the_heading_correlation_share_one_priors_weight() {
        let mut cfg = MappingConfig::default();
        let mut slam = Slam::starting_at(cfg.slam, Pose2::default());
        let t0 = Timestamp::from_secs_f64(10.0);
        assert_eq!(heading_sigma(&cfg, &slam, t0), 0.02, "the first keyframe");
        let pts: Vec<_> = (0..90)
            .map(|i| 3.0 * nalgebra::Vector2::new((i as f64 * 0.07).cos(), (i as f64 * 0.07).sin()))
            .collect();
        slam.add_scan(t0, &pts, None);
        assert_eq!(slam.keyframes().len(), 1);
        // 0.6 s after it: a hundredth of the 60 s, so ten times the sigma.
        let soon = Timestamp::from_secs_f64(10.6);
        assert!((heading_sigma(&cfg, &slam, soon) - 0.2).abs() < 1e-9);
        // A minute or more after it: an error of its own.
        let late = Timestamp::from_secs_f64(75.0);
        assert_eq!(heading_sigma(&cfg, &slam, late), 0.02);
        cfg.heading_correlation_s = 0.0;
        assert_eq!(
            heading_sigma(&cfg, &slam, soon),
            0.02,
            "0: independent errors"
        );
        cfg.heading_correlation_s = f64::NAN;
        assert_eq!(
            cfg.problems(),
            ["mapping.heading_correlation_s must be a finite number >= 0"]
        );
    }

    #[test]
    fn bad_loop_closure_agreement_values_name_their_keys() {
        assert!(MappingConfig::default().problems().is_empty());
        let mut cfg = MappingConfig::default();
        cfg.slam.loop_closure.agree_m = f64::NAN;
        cfg.slam.loop_closure.agree_rad = -0.1;
        cfg.slam.loop_closure.agree_frac = 1.5;
        let p = cfg.problems();
        for key in ["agree_m", "agree_rad", "agree_frac"] {
            let full = format!("mapping.slam.loop_closure.{key} must");
            assert!(p.iter().any(|m| m.starts_with(&full)), "{key}: {p:?}");
        }
        assert_eq!(p.len(), 3, "{p:?}");
    }

    #[test]
    fn bad_grid_matcher_and_update_values_name_their_keys() {
        let mut cfg = MappingConfig::default();
        cfg.slam.cells = 0;
        cfg.slam.levels = 0;
        cfg.slam.range_max_m = 0.05;
        cfg.slam.matcher.iterations_fine = 0;
        cfg.slam.matcher.max_angle_step_rad = f64::INFINITY;
        cfg.slam.matcher.prior_weight_translation = -1.0;
        cfg.slam.matcher.log_odds_temperature = 0.0;
        cfg.slam.update.update_factor_free = 0.6;
        cfg.slam.loop_closure.step_rad = 0.0;
        cfg.slam.loop_closure.min_score = 2.0;
        let p = cfg.problems();
        for key in [
            "slam.cells",
            "slam.levels",
            "slam.range_max_m",
            "slam.matcher.iterations_fine",
            "slam.matcher.max_angle_step_rad",
            "slam.matcher.prior_weight_translation",
            "slam.matcher.log_odds_temperature",
            "slam.update.update_factor_free",
            "slam.loop_closure.step_rad",
            "slam.loop_closure.min_score",
        ] {
            let full = format!("mapping.{key} must");
            assert!(p.iter().any(|m| m.starts_with(&full)), "{key}: {p:?}");
        }
        assert_eq!(p.len(), 10, "{p:?}");
    }

    fn state(z: f64, armed: bool, t: Timestamp) -> VehicleState {
        VehicleState {
            stamp: t,
            attitude_at: Some(t),
            position: Vector3::new(1.0, 2.0, z),
            armed,
            ..VehicleState::default()
        }
    }

    #[test]
    fn saves_on_checkpoint_disarm_and_shutdown_only_when_dirty() {
        let cfg = MappingConfig {
            enabled: true,
            checkpoint_s: 10.0,
            ..MappingConfig::default()
        };
        let mut m = LiveMapper::new(cfg);
        let t = Timestamp::from_secs_f64;
        // GIVEN scans on the ground: not mapped, nothing to save
        assert_eq!(
            m.on_scan(t(0.0), &ring(t(0.0)), &state(0.0, true, t(0.0))),
            None
        );
        m.on_shutdown();
        assert!(m.poll_save(t(1.0)).is_none());
        // WHEN airborne scans arrive, THEN a checkpoint is due after checkpoint_s, not before
        let p = m
            .on_scan(t(1.0), &ring(t(1.0)), &state(2.5, true, t(1.0)))
            .unwrap();
        assert!((p.x - 1.0).abs() < 1e-9 && (p.y - 2.0).abs() < 1e-9);
        assert!(m.poll_save(t(5.0)).is_none());
        let save = m.poll_save(t(11.5)).expect("checkpoint");
        assert_eq!(save.reason, SaveReason::Checkpoint);
        assert!(
            save.image
                .cells
                .contains(&crate::mapping::map_file::Cell::Occupied)
        );
        // AND the trajectory so far comes with it: the one mapped scan, at its stamp
        assert_eq!(save.trajectory.len(), 1);
        assert_eq!(save.trajectory[0].0, 1.0);
        // AND a disarm after more mapping makes it due at once
        m.on_scan(t(12.0), &ring(t(12.0)), &state(2.5, true, t(12.0)));
        m.on_armed(false);
        assert_eq!(
            m.poll_save(t(12.1)).map(|s| s.reason),
            Some(SaveReason::Disarmed)
        );
        // AND nothing is due when nothing changed since
        m.on_shutdown();
        assert!(m.poll_save(t(30.0)).is_none());
    }
}
