//! The mission planner's side of a mission: the saved survey map, the chosen planner, and the
//! transform from the map frame to PX4's local frame. Pure: the daemon loads the map file once at
//! start-up (refusing to run when it cannot be read) and the mission plans before takeoff.

use crate::frames::{Geodetic, geodetic_to_enu};
use crate::mapping::map_file::{MapFileError, MapGeo, MapImage, load_map_geo};
use crate::planning::api::PLANNER_NAMES;
use crate::planning::api::plan_on_grid;
use crate::planning::{CostGrid, InflateOptions, OccGrid, PlanOptions, PlannedPath, UnknownPolicy};
use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The `[planning]` section of the daemon config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanningConfig {
    /// The survey map (ROS map_server YAML). Unset: no mission planning; the navigator steers
    /// straight for the target (plus any configured waypoints).
    pub map: Option<PathBuf>,
    /// Planner: rrt, rrt-connect, rrt-star, astar, dijkstra, theta-star, lazy-theta-star.
    pub planner: String,
    /// Inflation: vehicle radius and margin, unknown-cell policy.
    pub inflate: InflateOptions,
    /// The margin kept by the vehicle-radius grid, the fallback when a pocket of bars leaves
    /// no way out at the full clearance, metres (0 to `inflate.margin_m`). Default 0.15: a
    /// route with none passes the vehicle's edge along the bar, and real PX4 (SIH) holds a
    /// position setpoint only to 0.1-0.3 m: its farm collisions came from passing a bar's or a
    /// gate post's end at 0.22-0.27 m.
    pub squeeze_margin_m: f64,
    /// Seed of the sampling planners (plans are reproducible).
    pub seed: u64,
    /// Where the map frame's origin lies in PX4's local frame (east, north, metres): the map is
    /// the flight frame shifted by this (the identity when the survey started at the takeoff
    /// point). A rotation and scale fit from corner correspondences is in
    /// `planning::transform`.
    pub map_origin_in_local_m: [f64; 2],
    /// How the map is placed in PX4's local frame before planning (see [`MapPlacement`]).
    pub placement: MapPlacement,
}

/// How a survey map is placed in the local frame of this flight (`[planning] placement`).
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MapPlacement {
    /// By the map's geodetic origin (its YAML's `geo_origin`) and PX4's global origin of this
    /// boot, when the map has one; otherwise by `map_origin_in_local_m`.
    #[default]
    Auto,
    /// Only by the geodetic origin: a map without one is refused at start, and relax does not
    /// take control until PX4 reports its global origin.
    Geo,
    /// Only by `map_origin_in_local_m`.
    Offset,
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
                // Real PX4 (SIH) passed gate posts 0.3 m closer than the route at 0.3: on the
                // stand-in's farm 0.5 flies as well or better (BENCHMARKS.md).
                margin_m: 0.5,
                ..InflateOptions::default()
            },
            squeeze_margin_m: 0.15,
            seed: 1,
            map_origin_in_local_m: [0.0, 0.0],
            placement: MapPlacement::Auto,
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
        for (key, v) in [
            ("inflate.vehicle_radius_m", self.inflate.vehicle_radius_m),
            ("inflate.margin_m", self.inflate.margin_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                p.push(format!(
                    "planning.{key} must be a finite number >= 0 m, got {v}"
                ));
            }
        }
        let m = self.squeeze_margin_m;
        if !(0.0..=self.inflate.margin_m).contains(&m) {
            p.push(format!(
                "planning.squeeze_margin_m must be within [0, inflate.margin_m = {}] m, got {m}",
                self.inflate.margin_m
            ));
        }
        if !self.map_origin_in_local_m.iter().all(|v| v.is_finite()) {
            p.push(format!(
                "planning.map_origin_in_local_m must be two finite numbers, got {:?}",
                self.map_origin_in_local_m
            ));
        }
        if self.map.as_ref().is_some_and(|m| m.as_os_str().is_empty()) {
            p.push("planning.map must name a map file (or be left out)".into());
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
    /// The map's place on Earth cannot be used as `[planning] placement` asks.
    #[error("survey map {path}: {why}")]
    Placement {
        /// The map file.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
}

/// Node expansions (or samples) a local re-plan may spend.
const LOCAL_BUDGET: u64 = 200_000;

/// A local re-plan's detour to its rejoin point is at most this times the old route there
/// (plus [`LOCAL_DETOUR_SLACK_M`]); a longer way round is left to the whole-map plan.
pub const LOCAL_DETOUR_FACTOR: f64 = 1.5;
/// See [`LOCAL_DETOUR_FACTOR`], metres.
pub const LOCAL_DETOUR_SLACK_M: f64 = 10.0;

/// A loaded survey map ready to plan on.
#[derive(Clone, Debug)]
pub struct RoutePlanner {
    grid: OccGrid,
    /// The survey map inflated once (shared by clones), at the full clearance and at the
    /// vehicle radius ([`RoutePlanner::flight_grid`]); `None` when the unknown-cell policy
    /// depends on the start point, so every plan inflates afresh. The first also plans the
    /// route: its clearances are capped for the obstacles added in flight, which shortens only
    /// the jumps of a segment check, never what it answers.
    flight: Option<Arc<[CostGrid; 2]>>,
    cfg: PlanningConfig,
    /// The map's place on Earth, from its YAML.
    geo: Option<MapGeo>,
    /// Whether [`RoutePlanner::place`] has placed the map by its geodetic origin.
    placed: bool,
}

impl RoutePlanner {
    /// Loads `cfg.map` (None when no map is configured).
    pub fn load(cfg: &PlanningConfig) -> Result<Option<RoutePlanner>, RouteError> {
        match &cfg.map {
            None => Ok(None),
            Some(path) => {
                let (image, geo) = load_map_geo(path)?;
                Ok(Some(
                    RoutePlanner::from_image(&image, cfg, path)?.with_geo(geo, path)?,
                ))
            }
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
        let flight = if cfg.inflate.unknown == UnknownPolicy::OccupiedFreeStart {
            None
        } else {
            let mut full = CostGrid::new(&grid, &cfg.inflate, None)?;
            full.cap_clearance();
            let mut tight = tight_grid(&grid, cfg, None)?;
            // The same map under another inflation: one copy of its classes and distances
            // serves both grids.
            tight.share_map_layers(&full);
            Some(Arc::new([full, tight]))
        };
        Ok(RoutePlanner {
            grid,
            flight,
            cfg: cfg.clone(),
            geo: None,
            placed: false,
        })
    }

    /// The map's place on Earth (`source` names the map in errors). Refused: a rotated map
    /// (relax places by translation only), and `placement = "geo"` without a place.
    pub fn with_geo(mut self, geo: Option<MapGeo>, source: &Path) -> Result<Self, RouteError> {
        let refuse = |why: String| RouteError::Placement {
            path: source.to_path_buf(),
            why,
        };
        match geo {
            Some(g) if g.heading_deg.abs() > 1e-6 && self.cfg.placement != MapPlacement::Offset => {
                return Err(refuse(format!(
                    "geo_heading {} degrees: relax places only maps whose axes are east and north (geo_heading 0), or by planning.map_origin_in_local_m with placement = \"offset\"",
                    g.heading_deg
                )));
            }
            None if self.cfg.placement == MapPlacement::Geo => {
                return Err(refuse(
                    "planning.placement = \"geo\" but the map has no geo_origin (it was surveyed without a global origin; use placement = \"offset\" and map_origin_in_local_m)".into(),
                ));
            }
            _ => {}
        }
        self.geo = geo;
        Ok(self)
    }

    /// The map's place on Earth, from its YAML.
    pub fn geo(&self) -> Option<&MapGeo> {
        self.geo.as_ref()
    }

    /// Never place the map by its geodetic origin (localization mode: scan matching sets
    /// the map frame).
    pub fn placed_by_offset(mut self) -> Self {
        self.cfg.placement = MapPlacement::Offset;
        self
    }

    /// Whether the map is placed by its geodetic origin and so waits for PX4's global origin.
    pub fn wants_global_origin(&self) -> bool {
        self.cfg.placement != MapPlacement::Offset && self.geo.is_some()
    }

    /// Places the map by its geodetic origin, PX4's global origin of this boot being
    /// `px4_origin`; returns where the map's (0, 0) lies in the local frame. Without a
    /// geodetic origin (or with placement `offset`) the configured offset stays.
    pub fn place(&mut self, px4_origin: &Geodetic) -> [f64; 2] {
        if let (true, Some(g)) = (self.wants_global_origin(), &self.geo) {
            let enu = geodetic_to_enu(px4_origin, &g.origin);
            self.cfg.map_origin_in_local_m = [enu.x, enu.y];
            self.placed = true;
        }
        self.cfg.map_origin_in_local_m
    }

    /// Where the map's (0, 0) lies in PX4's local frame (east, north, metres).
    pub fn map_origin_in_local(&self) -> [f64; 2] {
        self.cfg.map_origin_in_local_m
    }

    /// Whether [`RoutePlanner::place`] placed the map by its geodetic origin.
    pub fn placed_by_geo(&self) -> bool {
        self.placed
    }

    /// The geodetic position of PX4's local origin when the map's (0, 0) is at
    /// `map_origin_in_local_m` there: what PX4 is told when it has no global origin.
    pub fn local_origin_on_earth(&self) -> Option<Geodetic> {
        let g = self.geo.as_ref()?;
        let o = self.cfg.map_origin_in_local_m;
        Some(crate::frames::enu_to_geodetic(
            &g.origin,
            nalgebra::Vector3::new(-o[0], -o[1], 0.0),
        ))
    }

    /// The survey map planned on, as a map image (what the flight recorder keeps).
    pub fn map_image(&self) -> MapImage {
        use crate::mapping::map_file::Cell;
        use crate::planning::CellClass;
        let g = &self.grid;
        MapImage {
            width: g.width as u32,
            height: g.height as u32,
            resolution: g.resolution,
            origin: g.origin,
            cells: g
                .cells
                .iter()
                .map(|c| match c {
                    CellClass::Free => Cell::Free,
                    CellClass::Occupied => Cell::Occupied,
                    CellClass::Unknown => Cell::Unknown,
                })
                .collect(),
        }
    }

    /// The planning settings this planner was made with.
    pub fn planning(&self) -> &PlanningConfig {
        &self.cfg
    }

    /// The planner's obstacle clearance: the vehicle radius plus the margin, metres.
    pub fn radius_m(&self) -> f64 {
        self.cfg.inflate.radius_m()
    }

    fn to_map(&self, p: [f64; 2]) -> [f64; 2] {
        let o = self.cfg.map_origin_in_local_m;
        [p[0] - o[0], p[1] - o[1]]
    }

    /// The survey map at the full clearance: made once, or for this start point.
    fn survey_cost(&self, from_map: [f64; 2]) -> Result<Cow<'_, CostGrid>, RouteError> {
        Ok(match &self.flight {
            Some(made) => Cow::Borrowed(&made[0]),
            None => Cow::Owned(CostGrid::new(
                &self.grid,
                &self.cfg.inflate,
                Some(from_map),
            )?),
        })
    }

    /// Plans from `from` to `to` (PX4 local frame, metres); returns the path in the local frame.
    pub fn plan(&self, from: [f64; 2], to: [f64; 2]) -> Result<PlannedPath, RouteError> {
        let grid = self.survey_cost(self.to_map(from))?;
        self.plan_on(&grid, from, to, None)
    }

    /// The survey map as the in-flight re-planner's grid (obstacles are added to it with
    /// [`RoutePlanner::add_obstacles`]), inflated by the vehicle radius plus the margin, or with
    /// `tight` by the vehicle radius plus `squeeze_margin_m` (the fallback when a pocket of bars leaves no way
    /// out at the full clearance); `from` (local frame) is only used by the
    /// `occupied-free-start` unknown-cell policy.
    pub fn flight_grid(&self, from: [f64; 2], tight: bool) -> Result<CostGrid, RouteError> {
        if let Some(made) = &self.flight {
            return Ok(made[usize::from(tight)].clone());
        }
        if tight {
            return tight_grid(&self.grid, &self.cfg, Some(self.to_map(from)));
        }
        let mut g = self.survey_cost(self.to_map(from))?.into_owned();
        g.cap_clearance();
        Ok(g)
    }

    /// Whether [`RoutePlanner::flight_grid`] is the same from every start point (the
    /// unknown-cell policy does not depend on it), and ready made.
    pub fn flight_grids_ready(&self) -> bool {
        self.flight.is_some()
    }

    /// Adds obstacles the lidar saw (local frame: centres of square cells of side `cell_m`,
    /// the flight's [`crate::perception::memory::ObstacleMemory`]) to a [`RoutePlanner::flight_grid`].
    pub fn add_obstacles(&self, grid: &mut CostGrid, obstacles: &[[f64; 2]], cell_m: f64) {
        let centres: Vec<[f64; 2]> = obstacles.iter().map(|&c| self.to_map(c)).collect();
        grid.add_obstacles(&centres, cell_m * std::f64::consts::FRAC_1_SQRT_2);
    }

    /// The distance from `p` (local frame) to the nearest obstacle of `grid` (a
    /// [`RoutePlanner::flight_grid`]), metres, exact up to the grid's inflation radius; None off
    /// the map.
    pub fn obstacle_distance_m(&self, grid: &CostGrid, p: [f64; 2]) -> Option<f64> {
        grid.obstacle_distance_m(self.to_map(p))
    }

    /// Blocks the disc of radius `disc_m` round `centre` (local frame) in `grid`, as if an
    /// obstacle stood there (the grid's inflation is added to it).
    pub fn block_disc(&self, grid: &mut CostGrid, centre: [f64; 2], disc_m: f64) {
        grid.add_obstacles(&[self.to_map(centre)], disc_m);
    }

    /// The vehicle's own radius (without the planner's margin), metres.
    pub fn vehicle_radius_m(&self) -> f64 {
        self.cfg.inflate.vehicle_radius_m
    }

    /// Whether the straight line `a`-`b` (local frame) keeps at least `clearance_m` from every
    /// obstacle of `grid` (a [`RoutePlanner::flight_grid`] with the seen obstacles added),
    /// sampled every half cell. Only clearances up to the grid's inflation radius are exact
    /// there, so `clearance_m` should not exceed [`CostGrid::radius_m`]. Points off the map
    /// count as clear: the survey map says nothing about them.
    pub fn line_clear(&self, grid: &CostGrid, a: [f64; 2], b: [f64; 2], clearance_m: f64) -> bool {
        let (a, b) = (self.to_map(a), self.to_map(b));
        let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        let n = (len / (0.5 * grid.resolution())).ceil().max(1.0) as usize;
        (0..=n).all(|k| {
            let t = k as f64 / n as f64;
            let p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
            grid.obstacle_distance_m(p).is_none_or(|d| d >= clearance_m)
        })
    }

    /// Plans the route again in flight on `grid` (a [`RoutePlanner::flight_grid`] with the
    /// obstacles seen so far). `rest` is the route still to fly (its last point the target).
    ///
    /// With `rejoin_m > 0` the plan is local: from `from` to the first point of `rest` at least
    /// `rejoin_m` along it that is free now, then the old route on (a short search: it gives up
    /// when the detour would be longer than [`LOCAL_DETOUR_FACTOR`] times the old route to that
    /// point plus [`LOCAL_DETOUR_SLACK_M`]); when that fails, or with `rejoin_m = 0`, to the
    /// target over the whole map. A `from` inside the inflation (next to a bar it is passing,
    /// or in a gate) plans from the nearest free point within one clearance radius plus two
    /// cells; the navigator's shield guards those metres.
    ///
    /// Returns the new route still to fly (its last point the target) and the plan that made it.
    pub fn replan(
        &self,
        grid: &CostGrid,
        from: [f64; 2],
        rest: &[[f64; 2]],
        rejoin_m: f64,
    ) -> Result<(Vec<[f64; 2]>, PlannedPath), RouteError> {
        let start = self.replan_start(grid, from);
        match self.replan_local(grid, from, start, rest, rejoin_m) {
            Some(local) => Ok(local),
            None => self.replan_whole(grid, start, rest),
        }
    }

    /// The local half of [`RoutePlanner::replan`], from `start` (the vehicle at `from`,
    /// [`RoutePlanner::replan_start`]): `None` when it plans no local route (no rejoin point,
    /// or no detour to it short enough).
    pub fn replan_local(
        &self,
        grid: &CostGrid,
        from: [f64; 2],
        start: [f64; 2],
        rest: &[[f64; 2]],
        rejoin_m: f64,
    ) -> Option<(Vec<[f64; 2]>, PlannedPath)> {
        if rejoin_m <= 0.0 {
            return None;
        }
        // The rejoin point: far enough along the old route, and free now.
        let mut along = 0.0;
        let mut prev = from;
        let mut rejoin = None;
        for (j, &p) in rest.iter().enumerate() {
            along += ((p[0] - prev[0]).powi(2) + (p[1] - prev[1]).powi(2)).sqrt();
            prev = p;
            if j + 1 < rest.len() && along >= rejoin_m && grid.is_free(self.to_map(p)) {
                rejoin = Some((j, along));
                break;
            }
        }
        let (j, along) = rejoin?;
        let max_m = LOCAL_DETOUR_FACTOR * along + LOCAL_DETOUR_SLACK_M;
        let path = self.plan_on(grid, start, rest[j], Some(max_m)).ok()?;
        let mut route = path.waypoints.clone();
        route.extend_from_slice(&rest[j + 1..]);
        Some((route, path))
    }

    /// The whole-map half of [`RoutePlanner::replan`]: from `start`
    /// ([`RoutePlanner::replan_start`]) to the target, the last point of `rest`.
    pub fn replan_whole(
        &self,
        grid: &CostGrid,
        start: [f64; 2],
        rest: &[[f64; 2]],
    ) -> Result<(Vec<[f64; 2]>, PlannedPath), RouteError> {
        let Some(&target) = rest.last() else {
            return Err(RouteError::Plan(crate::planning::PlanError::BadParameter {
                name: "route",
                why: "no route left to re-plan".into(),
            }));
        };
        let path = self.plan_on(grid, start, target, None)?;
        Ok((path.waypoints.clone(), path))
    }

    /// Whether every route [`RoutePlanner::replan_whole`] could plan from `start` to
    /// `target` on `grid` is longer than `len_m`, counted from `from` (the vehicle), or there
    /// is none: a flood fill (milliseconds) that proves a plan over the whole map (up to a
    /// second) unneeded when only a route that short would be taken. False when it cannot
    /// tell.
    pub fn replan_longer_than(
        &self,
        grid: &CostGrid,
        (from, start): ([f64; 2], [f64; 2]),
        target: [f64; 2],
        len_m: f64,
    ) -> bool {
        // A micrometre of slack for the rounding of the route's length.
        let within = len_m - (start[0] - from[0]).hypot(start[1] - from[1]) + 1e-6;
        within < 0.0
            || !crate::planning::validate::connected_within(
                grid,
                self.to_map(start),
                self.to_map(target),
                within,
            )
    }

    /// Where a re-plan from `from` starts: `from` itself, or the nearest free point within
    /// one clearance radius plus two cells when `from` is inside the inflation.
    pub fn replan_start(&self, grid: &CostGrid, from: [f64; 2]) -> [f64; 2] {
        let o = self.cfg.map_origin_in_local_m;
        let escape = grid.radius_m() + 2.0 * grid.resolution();
        match grid.nearest_free(self.to_map(from), escape) {
            Some(p) => [p[0] + o[0], p[1] + o[1]],
            None => from,
        }
    }

    /// Plans on `grid` from `from` to `to` (local frame): over the whole map, or with
    /// `local_max_m` a local detour at most that long.
    fn plan_on(
        &self,
        grid: &CostGrid,
        from: [f64; 2],
        to: [f64; 2],
        local_max_m: Option<f64>,
    ) -> Result<PlannedPath, RouteError> {
        let o = self.cfg.map_origin_in_local_m;
        let mut opts = PlanOptions {
            inflate: self.cfg.inflate,
            seed: self.cfg.seed,
            ..PlanOptions::default()
        };
        if let Some(max_m) = local_max_m {
            // A local detour: no whole-map flood fill first, a fill confined to the detours
            // short enough instead, and a budget, so that a rejoin point cut off from the
            // vehicle fails in milliseconds (the whole-map plan follows).
            opts.precheck_connectivity = false;
            opts.max_expansions = LOCAL_BUDGET;
            opts.max_iterations = LOCAL_BUDGET;
            opts.max_length_m = Some(max_m);
        }
        let mut path = plan_on_grid(
            grid,
            self.to_map(from),
            self.to_map(to),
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

/// The vehicle-radius flight grid of `map`: inflated by the vehicle radius and the squeeze
/// margin, capped.
fn tight_grid(
    map: &OccGrid,
    cfg: &PlanningConfig,
    start: Option<[f64; 2]>,
) -> Result<CostGrid, RouteError> {
    let inflate = InflateOptions {
        margin_m: cfg.squeeze_margin_m,
        ..cfg.inflate
    };
    let mut g = CostGrid::new(map, &inflate, start)?;
    g.cap_clearance();
    Ok(g)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::map_file::Cell;

    /// A 20 x 10 m free field at 0.1 m with a wall across x = 10 m, open for 2 m at y = 1..3.
    fn field() -> RoutePlanner {
        let mut m = MapImage::new(200, 100, 0.1, [0.0, 0.0, 0.0], Cell::Free);
        for iy in 0..100 {
            if !(10..30).contains(&iy) {
                m.set(100, iy, Cell::Occupied);
            }
        }
        let cfg = PlanningConfig::default();
        RoutePlanner::from_image(&m, &cfg, Path::new("<field>")).unwrap()
    }

    use crate::replan::polyline_distance_m as min_distance;

    #[test]
    fn a_blocked_route_is_replanned_around_the_seen_obstacle_and_rejoins() {
        let rp = field();
        let from = [3.0, 2.0];
        let target = [18.0, 2.0];
        let route = rp.plan(from, target).unwrap().waypoints;
        // GIVEN a bar seen lying across the old route at x = 6, y = 0.5..3.5
        let bar: Vec<[f64; 2]> = (5..35).map(|k| [6.05, f64::from(k) * 0.1 + 0.05]).collect();
        assert!(min_distance(&route, [6.05, 2.05]) < 0.1);
        let mut grid = rp.flight_grid(from, false).unwrap();
        rp.add_obstacles(&mut grid, &bar, 0.1);
        // WHEN the route is re-planned locally (rejoin 8 m ahead)
        let (new, _) = rp.replan(&grid, from, &route[1..], 8.0).unwrap();
        // THEN it keeps the clearance from every bar cell, still ends at the target, and passes
        // the gate
        for &c in &bar {
            assert!(
                min_distance(&new, c) >= rp.radius_m() - 1e-6,
                "{c:?}: {new:?}"
            );
        }
        assert_eq!(*new.last().unwrap(), target);
        assert!(
            new.iter()
                .any(|p| (p[0] - 10.0).abs() < 0.6 && (1.0..3.0).contains(&p[1]))
        );
        // AND from inside the inflation (0.4 m from the wall, in the gate) it still plans
        let (out, _) = rp.replan(&grid, [9.6, 3.3], &[target], 0.0).unwrap();
        assert_eq!(*out.last().unwrap(), target);
    }

    #[test]
    fn line_of_sight_sees_walls_and_seen_bars_but_not_the_inflation() {
        let rp = field();
        let mut grid = rp.flight_grid([3.0, 2.0], false).unwrap();
        let r = rp.vehicle_radius_m();
        // Through the gate and along the field: clear; through the wall: not.
        assert!(rp.line_clear(&grid, [8.0, 2.0], [12.0, 2.0], r));
        assert!(!rp.line_clear(&grid, [8.0, 6.0], [12.0, 6.0], r));
        // 0.45 m from a seen bar: inside the inflation, but farther than the vehicle radius.
        let bar: Vec<[f64; 2]> = (5..35).map(|k| [6.05, f64::from(k) * 0.1 + 0.05]).collect();
        rp.add_obstacles(&mut grid, &bar, 0.1);
        assert!(!grid.is_free([5.55, 2.0]));
        assert!(rp.line_clear(&grid, [5.55, 0.0], [5.55, 4.0], r));
        // Across the bar, or grazing it: not clear.
        assert!(!rp.line_clear(&grid, [4.0, 2.0], [8.0, 2.0], r));
        assert!(!rp.line_clear(&grid, [5.85, 0.0], [5.85, 4.0], r));
    }

    #[test]
    fn a_route_cut_off_by_seen_obstacles_fails_with_a_reason() {
        let rp = field();
        // GIVEN the gate itself seen blocked
        let plug: Vec<[f64; 2]> = (10..30)
            .map(|k| [10.05, f64::from(k) * 0.1 + 0.05])
            .collect();
        let mut grid = rp.flight_grid([3.0, 2.0], false).unwrap();
        rp.add_obstacles(&mut grid, &plug, 0.1);
        // THEN re-planning fails and says why
        let e = rp
            .replan(&grid, [3.0, 2.0], &[[18.0, 2.0]], 15.0)
            .unwrap_err();
        assert!(e.to_string().contains("no path"), "{e}");
    }

    #[test]
    fn ready_made_flight_grids_are_the_ones_a_start_point_would_make() {
        let rp = field();
        assert!(rp.flight_grids_ready());
        let from = [3.0, 2.0];
        let mut full = CostGrid::new(&rp.grid, &rp.cfg.inflate, None).unwrap();
        full.cap_clearance();
        let tight = tight_grid(&rp.grid, &rp.cfg, Some(rp.to_map(from))).unwrap();
        for (made, fresh) in [(false, &full), (true, &tight)] {
            let made = rp.flight_grid(from, made).unwrap();
            for row in 0..fresh.height() as i64 {
                for col in 0..fresh.width() as i64 {
                    let p = fresh.to_world([col as f64 + 0.5, row as f64 + 0.5]);
                    assert_eq!(made.blocked_reason(p), fresh.blocked_reason(p));
                    assert_eq!(made.obstacle_distance_m(p), fresh.obstacle_distance_m(p));
                    assert_eq!(
                        made.clearance_cells(col, row),
                        fresh.clearance_cells(col, row)
                    );
                }
            }
        }
        // A grid that depends on where it is made from is made each time.
        let cfg = PlanningConfig {
            inflate: InflateOptions {
                unknown: UnknownPolicy::OccupiedFreeStart,
                ..PlanningConfig::default().inflate
            },
            ..PlanningConfig::default()
        };
        let m = MapImage::new(50, 40, 0.1, [0.0, 0.0, 0.0], Cell::Unknown);
        let rp = RoutePlanner::from_image(&m, &cfg, Path::new("<unknown>")).unwrap();
        assert!(!rp.flight_grids_ready());
        let g = rp.flight_grid([1.0, 1.0], true).unwrap();
        assert!(g.is_free([1.0, 1.0]) && !g.is_free([4.0, 3.0]));
    }

    #[test]
    fn a_route_as_short_as_a_plan_is_never_ruled_out_and_a_wall_rules_out_the_rest() {
        let rp = field();
        let grid = rp.flight_grid([3.0, 7.0], false).unwrap();
        // GIVEN the route from (3, 7) to (18, 7), through the gate at y = 1..3
        let (from, target) = ([3.0, 7.0], [18.0, 7.0]);
        let start = rp.replan_start(&grid, from);
        let (route, _) = rp.replan_whole(&grid, start, &[target]).unwrap();
        let len = crate::replan::polyline_m(from, &route);
        assert!(len > 16.5, "{len}");
        // THEN no route that long is ruled out
        assert!(!rp.replan_longer_than(&grid, (from, start), target, len));
        // AND one shorter than the way through the gate is (the straight line is walled)
        assert!(rp.replan_longer_than(&grid, (from, start), target, 15.5));
        assert!(rp.replan_longer_than(&grid, (from, start), target, 14.0));
    }

    #[test]
    fn the_squeeze_grid_keeps_its_margin_and_a_bad_one_is_named() {
        let rp = field();
        // GIVEN the wall at x = 10 (cells 100.0-100.1 m) and the default squeeze margin 0.15
        let tight = rp.flight_grid([3.0, 2.0], true).unwrap();
        let r = rp.vehicle_radius_m() + rp.cfg.squeeze_margin_m;
        // THEN the vehicle-radius grid is closed within radius + margin of the wall, open beyond
        assert!(!tight.is_free([10.0 - (r - 0.15), 6.0]));
        assert!(tight.is_free([10.0 - (r + 0.15), 6.0]));
        // AND a margin over the full one is refused by name
        let cfg = PlanningConfig {
            squeeze_margin_m: 0.6,
            ..PlanningConfig::default()
        };
        let p = cfg.problems();
        assert!(
            p.len() == 1 && p[0].contains("planning.squeeze_margin_m") && p[0].contains("0.6"),
            "{p:?}"
        );
    }
}
