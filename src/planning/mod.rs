//! Mission planning: the paper's "path planner" and "point transformer" (Sec. mission planner,
//! Algorithm 1), on an inflated occupancy grid.
//!
//! # Layout
//! - [`grid`]: the occupancy grid the planners read (cell classes, resolution, origin) and the
//!   world <-> cell conversions.
//! - [`distance`]: the exact Euclidean distance transform (Felzenszwalb-Huttenlocher).
//! - [`inflate`]: [`inflate::CostGrid`], occupancy inflated by the vehicle radius plus a margin, with
//!   a distance field and an exact segment check that never misses a thin obstacle.
//! - [`rrt`], [`rrt_connect`], [`rrt_star`], [`astar`]: the planners behind [`Planner`]: RRT as in
//!   Algorithm 1, RRT-Connect, RRT*, A*/Dijkstra on the 8-connected grid and Theta* (any angle).
//! - [`smooth`]: shortcutting against the inflated grid and resampling into waypoints.
//! - [`transform`]: the map -> world similarity (the general form of the paper's Eq. 1-2).
//! - [`validate`]: start/goal checks and the "no path: disconnected?" flood fill.
//! - [`api`]: [`api::plan_on_map`], the one call behind `relax plan`.
//! - [`mod@bench`]: generated benchmark maps and the planner benchmark (the only place that reads a
//!   clock).
//!
//! # Determinism
//! Everything but [`mod@bench`] is pure: no clock, no I/O (except [`api::write_csv`]/[`api::write_json`],
//! which write to a caller-provided writer). Sampling planners take a seeded
//! [`rand_chacha::ChaCha8Rng`] and a [`Budget`] counted in iterations, so the same seed gives the
//! same path on every machine.
//!
//! # Coordinates
//! [`Problem`] start/goal and every [`Plan`] waypoint are world metres. Inside, planners work in
//! continuous cell coordinates: `(x, y)` lies in cell `(floor(x), floor(y))`, row 0 at the bottom.

pub mod api;
pub mod astar;
pub mod bench;
pub mod distance;
pub mod grid;
pub mod inflate;
pub(crate) mod nn;
pub mod render;
pub mod rrt;
pub mod rrt_connect;
pub mod rrt_star;
pub mod smooth;
pub mod transform;
pub mod validate;

use rand_chacha::ChaCha8Rng;

pub use api::{PlanOptions, PlannedPath, plan_on_map};

/// Frees the search state this thread keeps between plans (the grid searches' per-cell state,
/// the flood fills' marks), which is what makes the next plan on the same grid cheap. For a
/// thread that plans once and then flies for minutes (relaxd's mission thread plans its route
/// before takeoff; its re-plans run on another).
pub fn release_thread_state() {
    astar::release_scratch();
    validate::release_fill();
}
pub use grid::{CellClass, OccGrid};
pub use inflate::{CostGrid, InflateOptions, UnknownPolicy};

/// A point in world metres (ENU x east, y north).
pub type Point = [f64; 2];

/// Which endpoint of a planning problem an error is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Endpoint {
    /// The start point.
    Start,
    /// The goal point.
    Goal,
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Endpoint::Start => write!(f, "start"),
            Endpoint::Goal => write!(f, "goal"),
        }
    }
}

/// Everything that can go wrong while planning.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// The grid description is inconsistent.
    #[error("invalid grid: {0}")]
    InvalidGrid(String),
    /// A start or goal lies outside the map.
    #[error("{which} ({x:.3}, {y:.3}) m is outside the map")]
    OutsideMap {
        /// Start or goal.
        which: Endpoint,
        /// World x, m.
        x: f64,
        /// World y, m.
        y: f64,
    },
    /// A start or goal lies in an occupied cell.
    #[error("{which} ({x:.3}, {y:.3}) m is inside an obstacle")]
    InObstacle {
        /// Start or goal.
        which: Endpoint,
        /// World x, m.
        x: f64,
        /// World y, m.
        y: f64,
    },
    /// A start or goal lies in free space closer to an obstacle than the inflation radius.
    #[error(
        "{which} ({x:.3}, {y:.3}) m is {clearance_m:.2} m from an obstacle, inside the inflation radius {radius_m:.2} m"
    )]
    InInflation {
        /// Start or goal.
        which: Endpoint,
        /// World x, m.
        x: f64,
        /// World y, m.
        y: f64,
        /// Distance from the point's cell centre to the nearest obstacle cell centre, m.
        clearance_m: f64,
        /// The inflation radius, m.
        radius_m: f64,
    },
    /// A start or goal lies in (or within the inflation radius of) unknown space that the unknown
    /// policy treats as blocked.
    #[error("{which} ({x:.3}, {y:.3}) m is in or next to unknown space")]
    InUnknown {
        /// Start or goal.
        which: Endpoint,
        /// World x, m.
        x: f64,
        /// World y, m.
        y: f64,
    },
    /// No path was found. `disconnected` tells whether start and goal lie in different connected
    /// components of the inflated free space (then no planner can succeed); otherwise the budget
    /// ran out.
    #[error("no path found ({})", if *disconnected { "start and goal are in disconnected free space" } else { "budget exhausted" })]
    NoPath {
        /// True if a flood fill proved start and goal disconnected.
        disconnected: bool,
    },
    /// No path as short as [`api::PlanOptions::max_length_m`] exists, or the grid search found
    /// none before it would have had to look farther.
    #[error("no path found within {max_length_m:.1} m")]
    NoPathWithin {
        /// The bound, m.
        max_length_m: f64,
    },
    /// The planner name is not one of [`api::PLANNER_NAMES`].
    #[error(
        "unknown planner {0:?} (known: rrt, rrt-connect, rrt-star, astar, dijkstra, theta-star, lazy-theta-star)"
    )]
    UnknownPlanner(String),
    /// A parameter is out of range.
    #[error("bad parameter {name}: {why}")]
    BadParameter {
        /// Parameter name.
        name: &'static str,
        /// What is wrong.
        why: String,
    },
}

/// One planning query on an inflated grid.
#[derive(Debug, Clone, Copy)]
pub struct Problem<'a> {
    /// The inflated grid to plan on.
    pub grid: &'a CostGrid,
    /// Start, world m.
    pub start: Point,
    /// Goal, world m.
    pub goal: Point,
}

/// How much work a planner may do. There is no clock in the core: planners stop after
/// `max_iterations` samples (sampling planners) or `max_expansions` node expansions (grid search).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Budget {
    /// Maximum sampling iterations (RRT family), 1..; each iteration draws one sample.
    pub max_iterations: u64,
    /// Maximum node expansions (A*, Dijkstra, Theta*), 1..
    pub max_expansions: u64,
    /// RRT* only: iterations to keep refining after the first solution (0 = return the first).
    pub refine_iterations: u64,
}

impl Default for Budget {
    fn default() -> Self {
        Budget {
            max_iterations: 2_000_000,
            max_expansions: 50_000_000,
            refine_iterations: 0,
        }
    }
}

/// A planner's answer.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Plan {
    /// Waypoints from start to goal inclusive, world m.
    pub waypoints: Vec<Point>,
    /// Polyline length, m.
    pub length_m: f64,
    /// Cell validity look-ups spent (comparable to OMPL's state validity checks).
    pub checks: u64,
    /// Sampling iterations (RRT family) or node expansions (grid search) used.
    pub iterations: u64,
}

/// A path planner. Implementations are deterministic given the rng state.
pub trait Planner {
    /// Short name, as accepted by [`api::make_planner`].
    fn name(&self) -> &str;
    /// Plans from `problem.start` to `problem.goal`. Start and goal must be free (see
    /// [`validate::check_endpoints`]); a planner returns `NoPath { disconnected: false }` when its
    /// budget runs out (the caller may classify with [`validate::connected`]).
    fn plan(
        &mut self,
        problem: &Problem,
        rng: &mut ChaCha8Rng,
        budget: &Budget,
    ) -> Result<Plan, PlanError>;
}

/// Length of a polyline, in the units of its points.
pub fn polyline_length(points: &[Point]) -> f64 {
    points
        .windows(2)
        .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polyline_length_sums_segments() {
        assert_eq!(polyline_length(&[]), 0.0);
        assert_eq!(polyline_length(&[[1.0, 1.0]]), 0.0);
        let l = polyline_length(&[[0.0, 0.0], [3.0, 4.0], [3.0, 6.0]]);
        assert!((l - 7.0).abs() < 1e-12);
    }

    #[test]
    fn errors_name_the_point() {
        let e = PlanError::InObstacle {
            which: Endpoint::Goal,
            x: 1.5,
            y: 2.25,
        };
        assert_eq!(e.to_string(), "goal (1.500, 2.250) m is inside an obstacle");
        let e = PlanError::NoPath { disconnected: true };
        assert!(e.to_string().contains("disconnected"));
    }
}
