//! The mission planner's side of a mission: the saved survey map, the chosen planner, and the
//! transform from the map frame to PX4's local frame. Pure: the daemon loads the map file once at
//! start-up (refusing to run when it cannot be read) and the mission plans before takeoff.

use crate::mapping::map_file::{MapFileError, MapImage, load_map};
use crate::planning::api::PLANNER_NAMES;
use crate::planning::{InflateOptions, OccGrid, PlanOptions, PlannedPath, plan_on_map};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The `[planning]` section of the daemon config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanningConfig {
    /// The survey map (ROS map_server YAML). Unset: no mission planning; the navigator steers
    /// straight for the target (plus any configured waypoints).
    pub map: Option<PathBuf>,
    /// Planner: rrt, rrt-connect, rrt-star, astar, dijkstra, theta-star.
    pub planner: String,
    /// Inflation: vehicle radius and margin, unknown-cell policy.
    pub inflate: InflateOptions,
    /// Seed of the sampling planners (plans are reproducible).
    pub seed: u64,
    /// Where the map frame's origin lies in PX4's local frame (east, north, metres): the map is
    /// the flight frame shifted by this (the identity when the survey started at the takeoff
    /// point). A rotation and scale fit from corner correspondences is in
    /// `planning::transform`.
    pub map_origin_in_local_m: [f64; 2],
}

impl Default for PlanningConfig {
    fn default() -> Self {
        PlanningConfig {
            map: None,
            // Theta*: the shortest (any-angle) path, through the fields' gates; RRT-Connect is
            // faster but its first solution often takes the long way round.
            planner: "theta-star".into(),
            inflate: InflateOptions {
                vehicle_radius_m: 0.3,
                margin_m: 0.3,
                ..InflateOptions::default()
            },
            seed: 1,
            map_origin_in_local_m: [0.0, 0.0],
        }
    }
}

impl PlanningConfig {
    /// Problems with the values, each naming its key.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        if !PLANNER_NAMES.contains(&self.planner.as_str()) {
            p.push(format!(
                "planning.planner = {:?} is not known (known: {})",
                self.planner,
                PLANNER_NAMES.join(", ")
            ));
        }
        if self.inflate.vehicle_radius_m.is_nan()
            || self.inflate.margin_m.is_nan()
            || self.inflate.vehicle_radius_m < 0.0
            || self.inflate.margin_m < 0.0
        {
            p.push("planning.inflate.vehicle_radius_m and margin_m must be >= 0".into());
        }
        p
    }
}

/// Why a route could not be made.
#[derive(Debug, thiserror::Error)]
pub enum RouteError {
    /// The map file could not be read.
    #[error("survey map: {0}")]
    Map(#[from] MapFileError),
    /// The planner refused (point outside, in an obstacle, no path, ...).
    #[error("{0}")]
    Plan(#[from] crate::planning::PlanError),
}

/// A loaded survey map ready to plan on.
#[derive(Clone, Debug)]
pub struct RoutePlanner {
    grid: OccGrid,
    cfg: PlanningConfig,
}

impl RoutePlanner {
    /// Loads `cfg.map` (None when no map is configured).
    pub fn load(cfg: &PlanningConfig) -> Result<Option<RoutePlanner>, RouteError> {
        match &cfg.map {
            None => Ok(None),
            Some(path) => Ok(Some(RoutePlanner::from_image(&load_map(path)?, cfg, path)?)),
        }
    }

    /// Plans on an in-memory map (`source` only names it in errors).
    pub fn from_image(
        image: &MapImage,
        cfg: &PlanningConfig,
        source: &Path,
    ) -> Result<RoutePlanner, RouteError> {
        let grid = OccGrid::try_from_map(image).map_err(|e| {
            RouteError::Map(MapFileError::InvalidMap {
                path: source.to_path_buf(),
                msg: e.to_string(),
            })
        })?;
        Ok(RoutePlanner {
            grid,
            cfg: cfg.clone(),
        })
    }

    /// Plans from `from` to `to` (PX4 local frame, metres); returns the path in the local frame.
    pub fn plan(&self, from: [f64; 2], to: [f64; 2]) -> Result<PlannedPath, RouteError> {
        let o = self.cfg.map_origin_in_local_m;
        let to_map = |p: [f64; 2]| [p[0] - o[0], p[1] - o[1]];
        let opts = PlanOptions {
            inflate: self.cfg.inflate,
            seed: self.cfg.seed,
            ..PlanOptions::default()
        };
        let mut path = plan_on_map(
            &self.grid,
            to_map(from),
            to_map(to),
            &self.cfg.planner,
            &opts,
        )?;
        for list in [&mut path.raw, &mut path.shortcut, &mut path.waypoints] {
            for p in list.iter_mut() {
                *p = [p[0] + o[0], p[1] + o[1]];
            }
        }
        Ok(path)
    }
}
