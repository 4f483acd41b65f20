//! Mapping mode: the survey map built live from the lidar while the drone flies its circuit (a
//! pilot in any manual mode, or relax's own mission). Pure: it decides *when* a map is due for
//! saving (a checkpoint period, the disarm after the survey, shutdown) and hands out the map; the
//! daemon writes the files (`map_file::save_map` writes to temporary files and renames them, so a
//! crash or power cut never leaves a torn or lost map).
//!
//! Each scan is levelled with the autopilot's roll and pitch and deskewed with its yaw rate
//! (the same `perception::level` the navigator uses), then matched and inserted by [`Slam`], with
//! the autopilot's local position and heading as the motion prior.

use super::map_file::MapImage;
use super::slam::{Slam, SlamOptions};
use crate::msg::{Pose2, Scan, VehicleState};
use crate::perception::level::horizontal_points;
use crate::perception::{LevelOptions, LevelSample};
use crate::time::Timestamp;
use nalgebra::Vector2;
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
    /// File stem: the map is `<maps_dir>/<name>.yaml` + `.pgm`.
    pub name: String,
    /// Save a checkpoint this often while mapping, seconds (> 0).
    pub checkpoint_s: f64,
    /// Scans are mapped only above this height over the local origin, metres: on the ground the
    /// scan plane grazes the ground itself.
    pub min_height_m: f64,
    /// The mapper; the default here is 0.1 m cells over 204.8 m (about 45 MB with 3 levels).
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
            slam: SlamOptions {
                resolution_m: 0.1,
                cells: 2048,
                ..SlamOptions::default()
            },
        }
    }
}

impl MappingConfig {
    /// Problems with the values, each naming its key.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        if self.checkpoint_s.is_nan() || self.checkpoint_s <= 0.0 {
            p.push("mapping.checkpoint_s must be > 0".into());
        }
        if self.name.is_empty() || self.name.contains('/') {
            p.push("mapping.name must be a plain file stem".into());
        }
        if self.slam.resolution_m.is_nan() || self.slam.resolution_m <= 0.0 {
            p.push("mapping.slam.resolution_m must be > 0".into());
        }
        p
    }

    /// The YAML path the map is saved to.
    pub fn yaml_path(&self) -> PathBuf {
        self.maps_dir.join(format!("{}.yaml", self.name))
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

/// The live mapper. See the module doc.
pub struct LiveMapper {
    cfg: MappingConfig,
    /// Created at the first scan, in the autopilot's local frame.
    slam: Option<Slam>,
    level: LevelOptions,
    buf: Vec<LevelSample>,
    points: Vec<Vector2<f64>>,
    last_save: Option<Timestamp>,
    dirty: bool,
    was_armed: bool,
    save_due: Option<SaveReason>,
    trajectory: Vec<(Timestamp, Pose2)>,
}

impl LiveMapper {
    /// A mapper with nothing in it yet.
    pub fn new(cfg: MappingConfig) -> Self {
        LiveMapper {
            slam: None,
            cfg,
            level: LevelOptions::default(),
            buf: Vec::with_capacity(1024),
            points: Vec::with_capacity(1024),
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
        horizontal_points(scan, v, &self.level, &mut self.buf, &mut self.points);
        let odom = Pose2 {
            x: v.position.x,
            y: v.position.y,
            yaw: v.yaw,
        };
        let opts = self.cfg.slam;
        let slam = self
            .slam
            .get_or_insert_with(|| Slam::starting_at(opts, odom));
        let local = slam.add_scan(scan.stamp, &self.points, Some(odom));
        self.dirty = true;
        self.trajectory.push((scan.stamp, local));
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

    /// A map to save now, and why; None when nothing is due. Clears the due flag.
    pub fn poll_save(&mut self, now: Timestamp) -> Option<(SaveReason, MapImage)> {
        let reason = self.save_due.take().or_else(|| {
            let last = self.last_save?;
            (self.dirty && now.secs_since(last) >= self.cfg.checkpoint_s)
                .then_some(SaveReason::Checkpoint)
        })?;
        self.last_save = Some(now);
        self.dirty = false;
        Some((reason, self.map_image()))
    }

    /// The map so far, in the autopilot's local frame (axes east and north); an all-unknown
    /// map before the first scan.
    pub fn map_image(&self) -> MapImage {
        match &self.slam {
            Some(slam) => slam.map_image(),
            None => Slam::new(self.cfg.slam).map_image(),
        }
    }

    /// Poses per scan in the autopilot's local frame.
    pub fn trajectory(&self) -> &[(Timestamp, Pose2)] {
        &self.trajectory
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
        let (why, img) = m.poll_save(t(11.5)).expect("checkpoint");
        assert_eq!(why, SaveReason::Checkpoint);
        assert!(
            img.cells
                .contains(&crate::mapping::map_file::Cell::Occupied)
        );
        // AND a disarm after more mapping makes it due at once
        m.on_scan(t(12.0), &ring(t(12.0)), &state(2.5, true, t(12.0)));
        m.on_armed(false);
        assert_eq!(
            m.poll_save(t(12.1)).map(|s| s.0),
            Some(SaveReason::Disarmed)
        );
        // AND nothing is due when nothing changed since
        m.on_shutdown();
        assert!(m.poll_save(t(30.0)).is_none());
    }
}
