//! The one call behind `relax plan`: inflate a map, validate the endpoints, plan, shortcut and
//! resample into waypoints, plus CSV/JSON writers for the result.

use std::io::Write;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::astar::{GridSearch, GridSearchKind};
use super::grid::OccGrid;
use super::inflate::{CostGrid, InflateOptions};
use super::rrt::{Rrt, RrtParams};
use super::rrt_connect::RrtConnect;
use super::rrt_star::{RrtStar, RrtStarParams};
use super::smooth::{resample, shortcut};
use super::validate::{check_endpoints, connected, connected_within};
use super::{Budget, PlanError, Planner, Point, Problem, polyline_length};

/// Names accepted by [`make_planner`] and [`plan_on_map`].
pub const PLANNER_NAMES: &[&str] = &[
    "rrt",
    "rrt-connect",
    "rrt-star",
    "astar",
    "dijkstra",
    "theta-star",
    "lazy-theta-star",
];

/// Options for [`plan_on_map`].
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanOptions {
    /// Inflation (vehicle radius, margin, unknown policy).
    pub inflate: InflateOptions,
    /// Seed of the sampling planners' ChaCha8 rng.
    pub seed: u64,
    /// Step size, test range, goal bias of the RRT family (see [`RrtParams`]).
    pub rrt: RrtParams,
    /// RRT* rewire factor (> 0).
    pub rewire_factor: f64,
    /// Sampling iterations allowed (RRT family), >= 1.
    pub max_iterations: u64,
    /// Node expansions allowed (grid search), >= 1.
    pub max_expansions: u64,
    /// RRT*: iterations of refinement after the first solution (0 = first solution).
    pub refine_iterations: u64,
    /// Shortcut the raw path against the inflated grid.
    pub shortcut: bool,
    /// Waypoint spacing for the navigator, m (> 0); 1 m.
    pub waypoint_step_m: f64,
    /// Flood-fill start and goal before planning, so a disconnected query fails at once with
    /// `NoPath { disconnected: true }` instead of spending the whole budget.
    pub precheck_connectivity: bool,
    /// Only paths at most this long are wanted, m: a query with no free path this short fails
    /// at once with `NoPathWithin` (a flood fill confined to the ellipse such a path lies in),
    /// and the grid searches give up rather than expand a cell outside that ellipse (a path
    /// they find is the unbounded search's). The sampling planners only get the fill. `None`:
    /// no bound.
    pub max_length_m: Option<f64>,
}

impl Default for PlanOptions {
    fn default() -> Self {
        let b = Budget::default();
        PlanOptions {
            inflate: InflateOptions::default(),
            seed: 1,
            rrt: RrtParams::default(),
            rewire_factor: 1.1,
            max_iterations: b.max_iterations,
            max_expansions: b.max_expansions,
            refine_iterations: 0,
            shortcut: true,
            waypoint_step_m: 1.0,
            precheck_connectivity: true,
            max_length_m: None,
        }
    }
}

impl PlanOptions {
    /// The budget these options describe.
    pub fn budget(&self) -> Budget {
        Budget {
            max_iterations: self.max_iterations,
            max_expansions: self.max_expansions,
            refine_iterations: self.refine_iterations,
        }
    }
}

/// Builds the planner called `name` (one of [`PLANNER_NAMES`]).
pub fn make_planner(name: &str, opts: &PlanOptions) -> Result<Box<dyn Planner>, PlanError> {
    Ok(match name {
        "rrt" => Box::new(Rrt::new(opts.rrt)),
        "rrt-connect" | "rrtconnect" => Box::new(RrtConnect::new(opts.rrt)),
        "rrt-star" | "rrtstar" => Box::new(RrtStar::new(RrtStarParams {
            rrt: opts.rrt,
            rewire_factor: opts.rewire_factor,
        })),
        "astar" | "a-star" => grid_search(GridSearchKind::AStar, opts),
        "dijkstra" => grid_search(GridSearchKind::Dijkstra, opts),
        "theta-star" | "thetastar" => grid_search(GridSearchKind::ThetaStar, opts),
        "lazy-theta-star" => grid_search(GridSearchKind::LazyThetaStar, opts),
        other => return Err(PlanError::UnknownPlanner(other.to_string())),
    })
}

/// A grid search of `kind` with the length bound of `opts`.
fn grid_search(kind: GridSearchKind, opts: &PlanOptions) -> Box<dyn Planner> {
    Box::new(GridSearch {
        max_length_m: opts.max_length_m,
        ..GridSearch::new(kind)
    })
}

/// A planned path in world metres.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PlannedPath {
    /// Planner name.
    pub planner: String,
    /// The planner's own path.
    pub raw: Vec<Point>,
    /// After shortcutting (equal to `raw` if shortcutting is off).
    pub shortcut: Vec<Point>,
    /// `shortcut` resampled at `waypoint_step_m`, vertices kept.
    pub waypoints: Vec<Point>,
    /// Length of `raw`, m.
    pub raw_length_m: f64,
    /// Length of `shortcut` (and `waypoints`), m.
    pub length_m: f64,
    /// Cell look-ups by the planner plus the shortcutting.
    pub checks: u64,
    /// Planner iterations or expansions.
    pub iterations: u64,
}

/// Inflates `map` and plans from `from` to `to` (world m) with `planner_name`.
pub fn plan_on_map(
    map: &OccGrid,
    from: Point,
    to: Point,
    planner_name: &str,
    opts: &PlanOptions,
) -> Result<PlannedPath, PlanError> {
    let grid = CostGrid::new(map, &opts.inflate, Some(from))?;
    plan_on_grid(&grid, from, to, planner_name, opts)
}

/// [`plan_on_map`] on an already inflated grid (reuse it across queries).
pub fn plan_on_grid(
    grid: &CostGrid,
    from: Point,
    to: Point,
    planner_name: &str,
    opts: &PlanOptions,
) -> Result<PlannedPath, PlanError> {
    let mut planner = make_planner(planner_name, opts)?;
    let problem = Problem {
        grid,
        start: from,
        goal: to,
    };
    check_endpoints(&problem)?;
    if let Some(max_length_m) = opts.max_length_m
        && !connected_within(grid, from, to, max_length_m)
    {
        return Err(PlanError::NoPathWithin { max_length_m });
    }
    if opts.precheck_connectivity && !connected(grid, from, to) {
        return Err(PlanError::NoPath { disconnected: true });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let plan = match planner.plan(&problem, &mut rng, &opts.budget()) {
        Ok(p) => p,
        Err(PlanError::NoPath { .. }) if !opts.precheck_connectivity => {
            return Err(super::validate::no_path(&problem));
        }
        Err(e) => return Err(e),
    };
    let mut checks = plan.checks;
    let short = if opts.shortcut {
        shortcut(grid, &plan.waypoints, &mut checks)
    } else {
        plan.waypoints.clone()
    };
    let waypoints = resample(&short, opts.waypoint_step_m)?;
    Ok(PlannedPath {
        planner: planner.name().to_string(),
        raw_length_m: plan.length_m,
        length_m: polyline_length(&short),
        raw: plan.waypoints,
        shortcut: short,
        waypoints,
        checks,
        iterations: plan.iterations,
    })
}

/// Writes waypoints as CSV: a header `index,x_m,y_m`, then one row per waypoint.
pub fn write_csv(waypoints: &[Point], mut out: impl Write) -> std::io::Result<()> {
    writeln!(out, "index,x_m,y_m")?;
    for (i, p) in waypoints.iter().enumerate() {
        writeln!(out, "{i},{:.4},{:.4}", p[0], p[1])?;
    }
    Ok(())
}

/// Writes the whole [`PlannedPath`] as pretty JSON.
pub fn write_json(path: &PlannedPath, out: impl Write) -> std::io::Result<()> {
    serde_json::to_writer_pretty(out, path).map_err(std::io::Error::other)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map() -> OccGrid {
        let mut occ = vec![false; 40 * 30];
        for row in 0..25 {
            occ[row * 40 + 20] = true;
        }
        OccGrid::from_occupied(40, 30, 0.25, [-5.0, -2.0, 0.0], &occ).unwrap()
    }

    #[test]
    fn every_planner_plans_and_writes() {
        let m = map();
        for name in PLANNER_NAMES {
            let p = plan_on_map(&m, [-4.0, -1.0], [4.0, -1.0], name, &PlanOptions::default())
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(p.planner, *name);
            assert_eq!(p.waypoints[0], [-4.0, -1.0]);
            assert_eq!(*p.waypoints.last().unwrap(), [4.0, -1.0]);
            assert!(p.length_m <= p.raw_length_m + 1e-9);
            assert!(p.length_m > 8.0);
            let mut csv = Vec::new();
            write_csv(&p.waypoints, &mut csv).unwrap();
            let text = String::from_utf8(csv).unwrap();
            assert!(text.starts_with("index,x_m,y_m\n0,-4.0000,-1.0000\n"));
            let mut js = Vec::new();
            write_json(&p, &mut js).unwrap();
            assert!(String::from_utf8(js).unwrap().contains("\"waypoints\""));
        }
    }

    #[test]
    fn unknown_planner_and_bad_endpoints() {
        let m = map();
        let o = PlanOptions::default();
        assert!(matches!(
            plan_on_map(&m, [-4.0, -1.0], [4.0, -1.0], "bogus", &o),
            Err(PlanError::UnknownPlanner(_))
        ));
        assert!(matches!(
            plan_on_map(&m, [-40.0, -1.0], [4.0, -1.0], "rrt", &o),
            Err(PlanError::OutsideMap { .. })
        ));
    }
}
