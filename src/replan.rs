//! In-flight re-planning of the mission route around obstacles the survey map does not have.
//!
//! The learned re-planner (the navigator's policy) dodges what its eight sectors show, but it
//! sees 5 m and remembers nothing: a bar lying across a field gate, or two bars forming a pocket,
//! trap it until the time limit. The route is therefore planned again, on the survey map plus
//! the [`ObstacleMemory`], when
//! - **blocked**: a newly confirmed obstacle cell lies within the planner's inflation radius of
//!   the route still to fly, or
//! - **stalled**: the route's next point has come no closer by `stall_progress_m` for
//!   `stall_s` (the policy is stuck in front of something).
//!
//! Re-plans are spaced at least `min_interval_s` apart. The navigator keeps flying the old route
//! while a plan runs or fails (the failure is reported); the policy and the shield still judge
//! every move, so a wrong route costs time, never a collision.
//!
//! Pure: [`Replanner::observe`] takes the scan's returns and the vehicle's pose and only says
//! whether to re-plan; [`crate::mission::Mission`] then makes a [`ReplanJob`], which plans with
//! [`crate::route::RoutePlanner`] on its own copy of everything, so the daemon can run it off
//! its decision loop (the loop that streams the setpoints PX4 needs every second).

use crate::perception::LevelSample;
use crate::perception::memory::{MemoryOptions, ObstacleMemory};
use crate::planning::{CostGrid, PlannedPath};
use crate::route::{RouteError, RoutePlanner};
use crate::time::Timestamp;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Re-planning settings: `[mission.replan]` in the daemon's TOML.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplanOptions {
    /// Re-plan in flight (needs a survey map: `[planning] map`). Default `true`.
    pub enabled: bool,
    /// The obstacle memory.
    pub memory: MemoryOptions,
    /// Re-plan when the route's next point came no closer by `stall_progress_m` for this long,
    /// seconds, `> 0`. Default 12.
    pub stall_s: f64,
    /// See `stall_s`, metres, `> 0`. Default 1.0.
    pub stall_progress_m: f64,
    /// At least this long between two re-plans, seconds, `>= 0`. Default 1.0.
    pub min_interval_s: f64,
    /// A blocked route is re-planned locally, to the old route this far ahead, metres, `>= 0`
    /// (0: always to the target). Default 15: past a bar or a gate, and a search of a few
    /// thousand cells instead of the whole site. A stall re-plans to the target.
    pub rejoin_m: f64,
    /// A re-plan still running this long after it was asked for is reported, and its route
    /// is dropped when it comes (planned from where the vehicle was), seconds, `> 0`.
    /// Default 2.
    pub deadline_s: f64,
}

impl Default for ReplanOptions {
    fn default() -> Self {
        ReplanOptions {
            enabled: true,
            memory: MemoryOptions::default(),
            stall_s: 12.0,
            stall_progress_m: 1.0,
            min_interval_s: 1.0,
            rejoin_m: 15.0,
            deadline_s: 2.0,
        }
    }
}

impl ReplanOptions {
    /// Problems with the values, each naming its key.
    pub fn problems(&self) -> Vec<String> {
        let mut p = self.memory.problems("mission.replan.memory");
        if !(self.stall_s.is_finite() && self.stall_s > 0.0) {
            p.push(format!(
                "mission.replan.stall_s must be > 0 s, got {}",
                self.stall_s
            ));
        }
        if !(self.stall_progress_m.is_finite() && self.stall_progress_m > 0.0) {
            p.push(format!(
                "mission.replan.stall_progress_m must be > 0 m, got {}",
                self.stall_progress_m
            ));
        }
        if !(self.min_interval_s.is_finite() && self.min_interval_s >= 0.0) {
            p.push(format!(
                "mission.replan.min_interval_s must be >= 0 s, got {}",
                self.min_interval_s
            ));
        }
        if !(self.deadline_s.is_finite() && self.deadline_s > 0.0) {
            p.push(format!(
                "mission.replan.deadline_s must be > 0 s, got {}",
                self.deadline_s
            ));
        }
        if !(self.rejoin_m.is_finite() && self.rejoin_m >= 0.0) {
            p.push(format!(
                "mission.replan.rejoin_m must be >= 0 m, got {}",
                self.rejoin_m
            ));
        }
        p
    }

    /// How far ahead a re-plan for `why` rejoins the old route (0: it plans to the target).
    pub fn rejoin_for(&self, why: ReplanReason) -> f64 {
        match why {
            ReplanReason::Blocked(_) => self.rejoin_m,
            ReplanReason::Stalled => 0.0,
        }
    }
}

/// Why the route should be planned again.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum ReplanReason {
    /// This many newly seen obstacle cells lie on the route still to fly.
    Blocked(usize),
    /// No progress toward the route's next point for `stall_s`.
    Stalled,
}

impl std::fmt::Display for ReplanReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ReplanReason::Blocked(n) => write!(f, "{n} new obstacle cell(s) on the route"),
            ReplanReason::Stalled => write!(f, "no progress"),
        }
    }
}

/// The re-planning state of one flight.
#[derive(Clone, Debug)]
pub struct Replanner {
    opts: ReplanOptions,
    memory: ObstacleMemory,
    /// Blocked cells not yet acted on (a re-plan was due but too soon after the last one).
    pending_blocked: usize,
    last_replan: Option<Timestamp>,
    /// Progress tracking: (route index, best distance to that point, when it was set).
    progress: Option<(usize, f64, Timestamp)>,
    /// The re-plan running, if any: scans are still recorded meanwhile, and what they find is
    /// kept for the re-plan after it.
    running: Option<Running>,
}

/// A re-plan asked for and not finished yet.
#[derive(Copy, Clone, Debug)]
struct Running {
    since: Timestamp,
    why: ReplanReason,
    /// Its deadline has been reported.
    reported: bool,
}

impl Replanner {
    /// A re-planner with an empty memory; `opts` must be valid ([`ReplanOptions::problems`]).
    pub fn new(opts: ReplanOptions) -> Replanner {
        Replanner {
            memory: ObstacleMemory::new(opts.memory.clone()),
            opts,
            pending_blocked: 0,
            last_replan: None,
            progress: None,
            running: None,
        }
    }

    /// A re-plan for `why` started at `now`: [`Replanner::observe`] asks for no other until
    /// [`Replanner::finish`].
    pub fn start(&mut self, now: Timestamp, why: ReplanReason) {
        self.running = Some(Running {
            since: now,
            why,
            reported: false,
        });
    }

    /// The running re-plan is over (done, or lost).
    pub fn finish(&mut self) {
        self.running = None;
    }

    /// The running re-plan, once it has run past `deadline_s`: why it was asked for (once).
    pub fn overdue(&mut self, now: Timestamp) -> Option<ReplanReason> {
        let deadline_s = self.opts.deadline_s;
        let r = self.running.as_mut()?;
        if r.reported || now.secs_since(r.since) <= deadline_s {
            return None;
        }
        r.reported = true;
        Some(r.why)
    }

    /// The options.
    pub fn options(&self) -> &ReplanOptions {
        &self.opts
    }

    /// The obstacle memory.
    pub fn memory(&self) -> &ObstacleMemory {
        &self.memory
    }

    /// One scan in cruise: records the returns (seen from `position`, local frame, at `yaw`),
    /// then says whether to re-plan `route` (the points still to fly, `route[0]` the one the
    /// navigator steers for, which has index `route_index` in the whole route) with an obstacle
    /// clearance of `radius_m` (the planner's inflation).
    #[allow(clippy::too_many_arguments)]
    pub fn observe(
        &mut self,
        now: Timestamp,
        position: [f64; 2],
        yaw: f64,
        returns: &[LevelSample],
        min_range_m: f64,
        route: &[[f64; 2]],
        route_index: usize,
        radius_m: f64,
    ) -> Option<ReplanReason> {
        let fresh = self.memory.add_scan(position, yaw, returns, min_range_m);
        if !self.opts.enabled {
            return None;
        }
        let new = &self.memory.confirmed()[self.memory.confirmed().len() - fresh..];
        // The route still to fly starts where the vehicle is.
        let blocked = new
            .iter()
            .filter(|&&c| {
                let mut prev = position;
                route.iter().any(|&p| {
                    let near = point_segment_m(c, prev, p) < radius_m;
                    prev = p;
                    near
                })
            })
            .count();
        self.pending_blocked += blocked;
        let stalled = match (route.first(), self.progress) {
            (Some(&goal), Some((idx, best, since))) if idx == route_index => {
                let d = (goal[0] - position[0]).hypot(goal[1] - position[1]);
                if d < best - self.opts.stall_progress_m {
                    self.progress = Some((idx, d, now));
                    false
                } else {
                    now.secs_since(since) >= self.opts.stall_s
                }
            }
            (Some(&goal), _) => {
                let d = (goal[0] - position[0]).hypot(goal[1] - position[1]);
                self.progress = Some((route_index, d, now));
                false
            }
            (None, _) => false,
        };
        let due = self
            .last_replan
            .is_none_or(|t| now.secs_since(t) >= self.opts.min_interval_s);
        if !due || self.running.is_some() {
            return None;
        }
        let reason = if self.pending_blocked > 0 {
            ReplanReason::Blocked(self.pending_blocked)
        } else if stalled {
            ReplanReason::Stalled
        } else {
            return None;
        };
        self.pending_blocked = 0;
        self.last_replan = Some(now);
        // Progress is measured afresh against the new route.
        self.progress = None;
        Some(reason)
    }
}

/// The in-flight re-planner's grids: the survey map plus the remembered obstacles, and how many
/// of them each has, at the full clearance (`[0]`) and at the vehicle radius alone (`[1]`);
/// each built on first need.
pub type FlightGrids = [Option<(CostGrid, usize)>; 2];

/// The obstacles a re-plan adds to its grids: the memory's confirmed cells (local frame).
#[derive(Clone, Debug)]
struct SeenObstacles {
    cells: Vec<[f64; 2]>,
    cell_m: f64,
}

/// One re-plan, owning everything it needs, so that it can run away from the decision loop.
///
/// A plan over the whole site takes up to a second on a fast PC (several on a Raspberry Pi);
/// the daemon runs it on a blocking thread while the setpoint stream, the heartbeats and the
/// navigator go on flying the old route, which is what a failed re-plan does too. The lockstep
/// simulator runs it at once, in the scan that asked for it. Made by
/// [`crate::mission::Mission`], run by [`ReplanJob::run`], handed back with
/// [`crate::flight::Flight::handle_replan`].
#[derive(Debug)]
pub struct ReplanJob {
    planner: Arc<RoutePlanner>,
    grids: FlightGrids,
    seen: SeenObstacles,
    ask: ReplanRequest,
}

/// What a [`ReplanJob`] is asked to plan, and why.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplanRequest {
    /// Where the vehicle is (local frame, metres): the new route starts here.
    pub here: [f64; 2],
    /// The route still to fly, target last.
    pub rest: Vec<[f64; 2]>,
    /// Why the re-plan was asked for.
    pub why: ReplanReason,
    /// How far along `rest` the new route may rejoin it, metres
    /// ([`ReplanOptions::rejoin_for`]).
    pub rejoin_m: f64,
    /// Stalled on a route only the vehicle-radius grid opens: close that gap first
    /// (`close_stalled_gap`).
    pub close_gap: bool,
    /// When it was asked for (the scan's time).
    pub started: Timestamp,
}

/// A finished [`ReplanJob`]: the grids back, and the new route or why there is none.
#[derive(Debug)]
pub struct ReplanDone {
    /// The job's grids, with the obstacles it added (and a gap it closed).
    pub grids: FlightGrids,
    /// Why the re-plan was asked for.
    pub why: ReplanReason,
    /// When it was asked for (the scan's time).
    pub started: Timestamp,
    /// Where the vehicle was then (local frame): the route starts there.
    pub from: [f64; 2],
    /// The new route, or the planner's last error (`None`: no grid could be built).
    pub result: Result<NewRoute, Option<RouteError>>,
    /// Status lines of the job itself (a gap it closed).
    pub notes: Vec<String>,
}

/// A re-planned route.
#[derive(Debug)]
pub struct NewRoute {
    /// Local frame, metres; its last point is the target.
    pub route: Vec<[f64; 2]>,
    /// The planner's path it came from.
    pub path: PlannedPath,
    /// Planned on the vehicle-radius grid (the full clearance found no way or a detour).
    pub tight: bool,
}

impl ReplanJob {
    /// The re-plan `ask` describes, on `grids` with the obstacles of `memory` added.
    pub fn new(
        planner: Arc<RoutePlanner>,
        grids: FlightGrids,
        memory: &ObstacleMemory,
        ask: ReplanRequest,
    ) -> ReplanJob {
        ReplanJob {
            planner,
            grids,
            seen: SeenObstacles {
                cells: memory.confirmed().to_vec(),
                cell_m: memory.cell_m(),
            },
            ask,
        }
    }

    /// When the re-plan was asked for.
    pub fn started(&self) -> Timestamp {
        self.ask.started
    }

    /// Plans: full clearance first; a pocket of bars may only open at the vehicle radius
    /// alone, and a bar in a gate can turn the full-clearance route into a long detour round
    /// the site that the gap beside the bar would save: then the tight route is tried as well
    /// and the shorter one kept.
    pub fn run(mut self) -> ReplanDone {
        let (planner, here, rest) = (&*self.planner, self.ask.here, &self.ask.rest[..]);
        let detour_m = DETOUR_FACTOR * polyline_m(here, rest) + DETOUR_SLACK_M;
        let mut notes = Vec::new();
        sync_grids(planner, &mut self.grids, &self.seen, here);
        // Stalled at a gap only the vehicle-radius grid opens: close it, unless the way round
        // is itself a detour (then the gap is still the best chance, and it stays open).
        let mut closed = self
            .ask
            .close_gap
            .then(|| close_stalled_gap(planner, &mut self.grids, &self.seen, here, rest))
            .flatten();
        let (best, error) = loop {
            let (best, error) = best_replan(
                planner,
                &mut self.grids,
                &self.seen,
                here,
                rest,
                self.ask.rejoin_m,
                detour_m,
            );
            match closed.take() {
                Some((_, open)) if best.as_ref().is_none_or(|b| b.0 > detour_m) => {
                    // The way round is a detour itself: the gap stays open, plan again.
                    self.grids[1] = Some(open);
                }
                Some((text, _)) => {
                    notes.push(text);
                    break (best, error);
                }
                None => break (best, error),
            }
        };
        ReplanDone {
            grids: self.grids,
            why: self.ask.why,
            started: self.ask.started,
            from: self.ask.here,
            result: best
                .map(|(_, route, path, tight)| NewRoute { route, path, tight })
                .ok_or(error),
            notes,
        }
    }
}

/// A re-planned route longer than this times the old route still to fly (plus
/// [`DETOUR_SLACK_M`]) is a detour: the tight grid is tried too.
const DETOUR_FACTOR: f64 = 1.5;
/// See [`DETOUR_FACTOR`], metres.
const DETOUR_SLACK_M: f64 = 10.0;

/// Length of the polyline from `from` through `points`, metres.
pub(crate) fn polyline_m(from: [f64; 2], points: &[[f64; 2]]) -> f64 {
    let mut prev = from;
    points
        .iter()
        .map(|&p| {
            let d = (p[0] - prev[0]).hypot(p[1] - prev[1]);
            prev = p;
            d
        })
        .sum()
}

/// (length, route, path, tight) of a re-planned route.
type Replanned = (f64, Vec<[f64; 2]>, PlannedPath, bool);

/// Where a vehicle that flew on from `from` to `at` while a re-plan ran joins the new `route`
/// (planned from `from`): the index of the point nearest `at` among the first
/// `moved + lookahead_m` metres of the route, provided the straight line to it keeps the
/// vehicle's clearance on `grid`; `None` when it does not. A vehicle that has not moved (less
/// than [`STILL_M`]) joins at the start.
pub fn rejoin_index(
    planner: &RoutePlanner,
    grid: &CostGrid,
    route: &[[f64; 2]],
    from: [f64; 2],
    at: [f64; 2],
    lookahead_m: f64,
) -> Option<usize> {
    let moved = (at[0] - from[0]).hypot(at[1] - from[1]);
    if moved < STILL_M {
        return Some(0);
    }
    let mut along = 0.0;
    let mut prev = from;
    let mut best: Option<(f64, usize)> = None;
    for (j, &p) in route.iter().enumerate() {
        along += (p[0] - prev[0]).hypot(p[1] - prev[1]);
        prev = p;
        if along > moved + lookahead_m && best.is_some() {
            break;
        }
        let d = (p[0] - at[0]).hypot(p[1] - at[1]);
        if best.is_none_or(|(bd, _)| d < bd) {
            best = Some((d, j));
        }
    }
    let (_, j) = best?;
    let clearance = planner.vehicle_radius_m().min(grid.radius_m());
    planner
        .line_clear(grid, at, route[j], clearance)
        .then_some(j)
}

/// Closer than this to where it asked for a re-plan, a vehicle has not moved, metres.
pub const STILL_M: f64 = 0.05;

/// The route re-planned on the full-clearance grid and, when that fails or is longer than
/// `detour_m`, on the vehicle-radius grid too: the shorter plan, or the last error if none.
///
/// When the full-clearance grid has no local route, its plan over the whole map (the slowest
/// part, up to a second) is left until it is needed: not when flood fills prove it longer
/// than `detour_m` and longer than the vehicle-radius route (which is then taken, as the
/// longer one would lose to it anyway).
#[allow(clippy::too_many_arguments)]
fn best_replan(
    planner: &RoutePlanner,
    grids: &mut FlightGrids,
    seen: &SeenObstacles,
    here: [f64; 2],
    rest: &[[f64; 2]],
    rejoin: f64,
    detour_m: f64,
) -> (Option<Replanned>, Option<RouteError>) {
    let mut best: Option<Replanned> = None;
    let mut error: Option<RouteError> = None;
    let target = rest.last().copied();
    // The full-clearance plan over the whole map, put off (from this start): it is longer
    // than `detour_m`.
    let mut put_off = None;
    for (k, slot) in grids.iter_mut().enumerate() {
        let tight = k == 1;
        let planned = with_memory(planner, slot, seen, here, tight).and_then(|grid| {
            let start = planner.replan_start(grid, here);
            if let Some(local) = planner.replan_local(grid, here, start, rest, rejoin) {
                return Ok(Some(local));
            }
            if !tight
                && target
                    .is_some_and(|t| planner.replan_longer_than(grid, (here, start), t, detour_m))
            {
                put_off = Some(start);
                return Ok(None);
            }
            planner.replan_whole(grid, start, rest).map(Some)
        });
        match planned {
            Ok(Some((route, path))) => {
                let len = polyline_m(here, &route);
                if best.as_ref().is_none_or(|b| len < b.0) {
                    best = Some((len, route, path, tight));
                }
            }
            Ok(None) => {}
            Err(e) => error = Some(e),
        }
        if best.as_ref().is_some_and(|b| b.0 <= detour_m) {
            break;
        }
    }
    if let (Some(start), Some(target), Some((full, _))) = (put_off, target, &grids[0]) {
        // It loses to the vehicle-radius route when that is no detour, or when it is proved
        // longer still; otherwise it is planned now, and it wins ties, as when planned first.
        let loses = best.as_ref().is_some_and(|b| {
            b.0 <= detour_m || planner.replan_longer_than(full, (here, start), target, b.0)
        });
        if !loses {
            match planner.replan_whole(full, start, rest) {
                Ok((route, path)) => {
                    let len = polyline_m(here, &route);
                    if best.as_ref().is_none_or(|b| len <= b.0) {
                        best = Some((len, route, path, false));
                    }
                }
                // The vehicle-radius plan's error, planned after it, is the one reported.
                Err(e) => {
                    error.get_or_insert(e);
                }
            }
        }
    }
    (best, error)
}

/// How far along the route ahead a stalled squeeze looks for the gap, metres.
const GAP_SEARCH_M: f64 = 6.0;
/// The disc that closes a gap on the vehicle-radius grid, metres beyond the vehicle radius.
const GAP_CLOSE_DISC_M: f64 = 0.35;

/// The vehicle stalled on a route through a gap only the vehicle-radius grid opens: the policy
/// and the shield cannot take it (a bar across a gate leaves the airframe room on paper, not
/// the shield's). The gap, the narrowest point of the route within [`GAP_SEARCH_M`] ahead on
/// the full-clearance grid, is closed on the vehicle-radius grid for the rest of the flight, so
/// the re-plan that follows finds another way instead of sending the vehicle back into it.
/// Not when the vehicle is so close to the gap that the closed disc would hold its start.
/// Returns the status line and the vehicle-radius grid as it was (to open the gap again), or
/// None when no gap was closed.
fn close_stalled_gap(
    planner: &RoutePlanner,
    grids: &mut FlightGrids,
    seen: &SeenObstacles,
    here: [f64; 2],
    rest: &[[f64; 2]],
) -> Option<(String, (CostGrid, usize))> {
    let full = with_memory(planner, &mut grids[0], seen, here, false).ok()?;
    let step = 0.5 * full.resolution();
    // Along the planned route itself: the vehicle may have been pushed off it, and the line
    // from there to the route can cross the very obstacle it stalled at.
    let (first, rest) = rest.split_first()?;
    let (mut prev, mut along) = (*first, 0.0);
    // (clearance, point) of the narrowest sample so far.
    let mut narrowest: Option<(f64, [f64; 2])> = None;
    'route: for &p in rest {
        let len = (p[0] - prev[0]).hypot(p[1] - prev[1]);
        let n = (len / step).ceil().max(1.0) as usize;
        for k in 1..=n {
            let t = k as f64 / n as f64;
            let q = [
                prev[0] + t * (p[0] - prev[0]),
                prev[1] + t * (p[1] - prev[1]),
            ];
            if let Some(d) = planner.obstacle_distance_m(full, q)
                && d > 0.0
                && narrowest.is_none_or(|(best, _)| d < best)
            {
                narrowest = Some((d, q));
            }
            if along + t * len >= GAP_SEARCH_M {
                break 'route;
            }
        }
        along += len;
        prev = p;
    }
    let (d, gap) = narrowest?;
    let block_m = GAP_CLOSE_DISC_M + planner.vehicle_radius_m();
    let from_gap = (gap[0] - here[0]).hypot(gap[1] - here[1]);
    if d >= planner.radius_m() || from_gap < block_m + planner.vehicle_radius_m() {
        return None;
    }
    let slot = grids[1].as_mut()?;
    let open = slot.clone();
    planner.block_disc(&mut slot.0, gap, GAP_CLOSE_DISC_M);
    let text = format!(
        "relax: closing the gap at ({:.1}, {:.1}) ({:.2} m to the nearest obstacle) to vehicle-radius routes: stalled in front of it",
        gap[0], gap[1], d
    );
    Some((text, open))
}

/// Both grids brought up to date with the memory when the planner has them ready made: a
/// re-plan that first needs the vehicle-radius grid then finds it current, instead of adding
/// the whole flight's obstacles to it. (Grids that depend on where they are first built from
/// are left to [`with_memory`], as they are needed.)
fn sync_grids(
    planner: &RoutePlanner,
    grids: &mut FlightGrids,
    seen: &SeenObstacles,
    here: [f64; 2],
) {
    if planner.flight_grids_ready() {
        for (k, slot) in grids.iter_mut().enumerate() {
            // Ready-made grids are copied, which cannot fail.
            let _ = with_memory(planner, slot, seen, here, k == 1);
        }
    }
}

/// The flight grid in `slot` (built on first use) with every remembered obstacle added once.
fn with_memory<'a>(
    planner: &RoutePlanner,
    slot: &'a mut Option<(CostGrid, usize)>,
    seen: &SeenObstacles,
    here: [f64; 2],
    tight: bool,
) -> Result<&'a CostGrid, RouteError> {
    let (grid, applied) = match slot {
        Some(s) => s,
        None => slot.insert((planner.flight_grid(here, tight)?, 0)),
    };
    planner.add_obstacles(grid, &seen.cells[*applied..], seen.cell_m);
    *applied = seen.cells.len();
    Ok(grid)
}

/// Distance from `p` to the polyline through `points`, metres (infinite with fewer than two).
#[cfg(test)]
pub(crate) fn polyline_distance_m(points: &[[f64; 2]], p: [f64; 2]) -> f64 {
    points
        .windows(2)
        .map(|w| point_segment_m(p, w[0], w[1]))
        .fold(f64::INFINITY, f64::min)
}

/// Distance from `p` to the segment `a`-`b`, metres.
pub(crate) fn point_segment_m(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (ex, ey) = (p[0] - a[0] - t * dx, p[1] - a[1] - t * dy);
    (ex * ex + ey * ey).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(s: f64) -> Timestamp {
        Timestamp::from_secs_f64(s)
    }

    /// A wall of returns 3 m ahead (north), 1 m wide, as seen from the origin facing north.
    fn wall() -> Vec<LevelSample> {
        (-9..=9)
            .map(|i| {
                let x = f64::from(i) * 0.05;
                LevelSample {
                    bearing_rad: (-x.atan2(3.0)).rem_euclid(std::f64::consts::TAU) as f32,
                    range_m: x.hypot(3.0) as f32,
                }
            })
            .collect()
    }

    #[test]
    fn an_obstacle_on_the_route_asks_for_a_replan_once_it_is_confirmed() {
        let mut r = Replanner::new(ReplanOptions::default());
        let yaw = std::f64::consts::FRAC_PI_2;
        let route = [[0.0, 10.0]];
        // GIVEN a wall across the route, first seen in one scan: not yet confirmed
        assert_eq!(
            r.observe(at(0.0), [0.0; 2], yaw, &wall(), 0.15, &route, 0, 0.6),
            None
        );
        // WHEN a second scan confirms it
        let why = r.observe(at(0.2), [0.0; 2], yaw, &wall(), 0.15, &route, 0, 0.6);
        // THEN the route is re-planned for a blocked route
        assert!(
            matches!(why, Some(ReplanReason::Blocked(n)) if n > 5),
            "{why:?}"
        );
        // AND the same wall seen again asks for nothing more
        assert_eq!(
            r.observe(at(2.0), [0.0; 2], yaw, &wall(), 0.15, &route, 0, 0.6),
            None
        );
    }

    #[test]
    fn an_obstacle_beside_the_route_does_not_ask_for_a_replan() {
        let mut r = Replanner::new(ReplanOptions::default());
        // GIVEN the wall 3 m north while the route runs east, 3 m from it
        for k in 0..4 {
            let why = r.observe(
                at(f64::from(k) * 0.2),
                [0.0; 2],
                std::f64::consts::FRAC_PI_2,
                &wall(),
                0.15,
                &[[20.0, 0.0]],
                0,
                0.6,
            );
            assert_eq!(why, None);
        }
    }

    #[test]
    fn no_progress_for_stall_s_asks_for_a_replan_then_waits_again() {
        let o = ReplanOptions::default();
        let mut r = Replanner::new(o.clone());
        let route = [[10.0, 0.0]];
        let mut t = 0.0;
        let mut first = None;
        // GIVEN a vehicle hovering in place, 10 m short of its next point
        while t < 30.0 {
            if let Some(why) = r.observe(at(t), [0.0; 2], 0.0, &[], 0.15, &route, 0, 0.6) {
                assert_eq!(why, ReplanReason::Stalled);
                first.get_or_insert(t);
                // THEN the second stall is a full stall_s after the first
                if t > first.unwrap() {
                    assert!(t - first.unwrap() >= o.stall_s - 1e-9);
                    return;
                }
            }
            t += 0.2;
        }
        panic!("no stall reported (first at {first:?})");
    }

    #[test]
    fn progress_keeps_the_stall_timer_quiet() {
        let mut r = Replanner::new(ReplanOptions::default());
        let route = [[100.0, 0.0]];
        for k in 0..300 {
            let t = f64::from(k) * 0.2;
            // 0.5 m/s toward the point
            let why = r.observe(at(t), [t * 0.5, 0.0], 0.0, &[], 0.15, &route, 0, 0.6);
            assert_eq!(why, None, "at {t} s");
        }
    }

    #[test]
    fn bad_options_name_their_key() {
        let o = ReplanOptions {
            stall_s: 0.0,
            ..ReplanOptions::default()
        };
        assert!(o.problems()[0].contains("mission.replan.stall_s"));
    }

    use crate::mapping::map_file::{Cell, MapImage};
    use crate::route::PlanningConfig;

    /// A 20 x 10 m field at 0.1 m, a wall across x = 10 m with a 1 m gate at y = 2..3 (open at
    /// the vehicle radius only: the full clearance needs 1.2 m) and a 3 m one at y = 6.5..9.5.
    fn gated_field() -> RoutePlanner {
        let mut m = MapImage::new(200, 100, 0.1, [0.0, 0.0, 0.0], Cell::Free);
        for iy in 0..100 {
            if !(20..30).contains(&iy) && !(65..95).contains(&iy) {
                m.set(100, iy, Cell::Occupied);
            }
        }
        RoutePlanner::from_image(&m, &PlanningConfig::default(), std::path::Path::new("<f>"))
            .unwrap()
    }

    use polyline_distance_m as min_distance;

    #[test]
    fn a_stalled_squeeze_closes_its_gate_to_vehicle_radius_routes() {
        let rp = gated_field();
        let seen = SeenObstacles {
            cells: Vec::new(),
            cell_m: 0.1,
        };
        let (here, target) = ([8.0, 2.5], [18.0, 2.5]);
        let tight = rp.flight_grid(here, true).unwrap();
        // GIVEN the vehicle-radius route through the narrow gate, stalled 2 m before it
        let (route, _) = rp.replan(&tight, here, &[target], 0.0).unwrap();
        assert!(min_distance(&route, [10.05, 2.5]) < 0.2, "{route:?}");
        let mut grids = [None, Some((tight, 0))];
        // WHEN the stall closes the gap
        let (text, open) =
            close_stalled_gap(&rp, &mut grids, &seen, here, &route).expect("the gate is closed");
        assert!(text.contains("closing the gap"), "{text}");
        // THEN a vehicle-radius plan takes the wide gate instead
        let closed = &grids[1].as_ref().unwrap().0;
        let (round, _) = rp.replan(closed, here, &[target], 0.0).unwrap();
        assert!(min_distance(&round, [10.05, 2.5]) > 0.5, "{round:?}");
        assert!(min_distance(&round, [10.05, 8.0]) < 1.5, "{round:?}");
        // AND the grid handed back still has the gate open
        let (again, _) = rp.replan(&open.0, here, &[target], 0.0).unwrap();
        assert!(min_distance(&again, [10.05, 2.5]) < 0.2, "{again:?}");
        // AND a vehicle stalled right at the gate does not close it on itself
        let mut grids = [None, Some((rp.flight_grid(here, true).unwrap(), 0))];
        assert!(close_stalled_gap(&rp, &mut grids, &seen, [9.6, 2.5], &route[1..]).is_none());
    }

    #[test]
    fn a_job_plans_on_its_own_grids_and_hands_them_back_with_the_obstacles_it_added() {
        let rp = Arc::new(gated_field());
        let mut memory = ObstacleMemory::new(MemoryOptions::default());
        // GIVEN a wall seen (twice, so confirmed) 3 m north of the vehicle at (5, 5)
        for _ in 0..2 {
            memory.add_scan([5.0, 5.0], std::f64::consts::FRAC_PI_2, &wall(), 0.15);
        }
        assert!(!memory.confirmed().is_empty());
        let (here, target) = ([5.0, 5.0], [5.0, 9.5]);
        // WHEN a job re-plans the straight route through it
        let job = ReplanJob::new(
            rp,
            [None, None],
            &memory,
            ReplanRequest {
                here,
                rest: vec![target],
                why: ReplanReason::Blocked(1),
                rejoin_m: 0.0,
                close_gap: false,
                started: at(3.0),
            },
        );
        assert_eq!(job.started(), at(3.0));
        let done = job.run();
        // THEN the route goes round the wall, and the full-clearance grid comes back with
        // every confirmed cell in it
        let NewRoute { route, tight, .. } = done.result.expect("a way round");
        assert!(!tight);
        assert!(route.len() > 2, "{route:?}");
        assert!(min_distance(&route, [5.0, 8.0]) > 0.5, "{route:?}");
        let (_, applied) = done.grids[0].as_ref().expect("the grid built");
        assert_eq!(*applied, memory.confirmed().len());
        assert_eq!(done.why, ReplanReason::Blocked(1));
    }

    #[test]
    fn a_busy_replanner_asks_for_nothing_and_keeps_what_it_saw_for_after() {
        let mut r = Replanner::new(ReplanOptions::default());
        let yaw = std::f64::consts::FRAC_PI_2;
        let route = [[0.0, 10.0]];
        // GIVEN a re-plan running
        r.start(at(0.0), ReplanReason::Stalled);
        // WHEN the wall across the route is confirmed meanwhile
        for k in 0..3 {
            let why = r.observe(
                at(f64::from(k) * 0.2),
                [0.0; 2],
                yaw,
                &wall(),
                0.15,
                &route,
                0,
                0.6,
            );
            // THEN no second re-plan is asked for
            assert_eq!(why, None);
        }
        // AND once it is done, the next scan asks for one for what was seen
        r.finish();
        let why = r.observe(at(1.0), [0.0; 2], yaw, &[], 0.15, &route, 0, 0.6);
        assert!(
            matches!(why, Some(ReplanReason::Blocked(n)) if n > 5),
            "{why:?}"
        );
    }

    #[test]
    fn a_vehicle_that_flew_on_joins_the_new_route_where_it_can_see_it() {
        let rp = gated_field();
        let grid = rp.flight_grid([5.0, 5.0], false).unwrap();
        // GIVEN a route planned from (2, 5) east along y = 5, then north through the wide gate
        let route: Vec<[f64; 2]> = (2..=8)
            .map(|x| [f64::from(x), 5.0])
            .chain([[9.0, 8.0], [11.0, 8.0], [18.0, 8.0]])
            .collect();
        // WHEN the vehicle had not moved: it joins at the start
        assert_eq!(
            rejoin_index(&rp, &grid, &route, [2.0, 5.0], [2.01, 5.0], 3.0),
            Some(0)
        );
        // WHEN it flew on to (4.4, 5.3): it joins at the nearest point, (4, 5), not back at the start
        assert_eq!(
            rejoin_index(&rp, &grid, &route, [2.0, 5.0], [4.4, 5.3], 3.0),
            Some(2)
        );
        // WHEN it flew to (9.5, 5) beside the wall: (8, 5), 1.5 m back, is nearer than the
        // gate's (9, 8) and in view
        assert_eq!(
            rejoin_index(&rp, &grid, &route, [2.0, 5.0], [9.5, 5.0], 3.0),
            Some(6)
        );
        // WHEN it is across the wall from the nearest point, (8, 5): it cannot join
        assert_eq!(
            rejoin_index(&rp, &grid, &route, [2.0, 5.0], [11.0, 4.5], 3.0),
            None
        );
    }

    /// The re-plan of [`best_replan`] with every plan made in turn, none put off.
    fn best_replan_in_turn(
        planner: &RoutePlanner,
        grids: &mut FlightGrids,
        seen: &SeenObstacles,
        (here, rest, rejoin, detour_m): ([f64; 2], &[[f64; 2]], f64, f64),
    ) -> (Option<Replanned>, Option<RouteError>) {
        let mut best: Option<Replanned> = None;
        let mut error = None;
        for (k, slot) in grids.iter_mut().enumerate() {
            match with_memory(planner, slot, seen, here, k == 1)
                .and_then(|grid| planner.replan(grid, here, rest, rejoin))
            {
                Ok((route, path)) => {
                    let len = polyline_m(here, &route);
                    if best.as_ref().is_none_or(|b| len < b.0) {
                        best = Some((len, route, path, k == 1));
                    }
                }
                Err(e) => error = Some(e),
            }
            if best.as_ref().is_some_and(|b| b.0 <= detour_m) {
                break;
            }
        }
        (best, error)
    }

    #[test]
    fn putting_off_the_full_clearance_plan_changes_no_re_plan() {
        use rand::{Rng, SeedableRng};
        // GIVEN a 40 x 20 m field split by a wall at x = 20, with a gate only the vehicle
        // radius passes at y = 3..4 and a wide one far north at y = 16..19
        let mut m = MapImage::new(400, 200, 0.1, [0.0, 0.0, 0.0], Cell::Free);
        for iy in 0..200 {
            if !(30..40).contains(&iy) && !(160..190).contains(&iy) {
                m.set(200, iy, Cell::Occupied);
            }
        }
        let rp =
            RoutePlanner::from_image(&m, &PlanningConfig::default(), std::path::Path::new("<f>"))
                .unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (mut detours, mut tight) = (0, 0);
        for case in 0..60 {
            // WHEN the vehicle re-plans from the west field to the east one, with bars seen
            // here and there, locally or (a stall) to the target
            let here: [f64; 2] = [rng.random_range(5.0..18.0), rng.random_range(1.0..7.0)];
            let target: [f64; 2] = [rng.random_range(23.0..38.0), rng.random_range(1.0..7.0)];
            let n = (here[0] - target[0]).hypot(here[1] - target[1]).ceil() as usize;
            let rest: Vec<[f64; 2]> = (1..=n)
                .map(|k| {
                    let t = k as f64 / n as f64;
                    [
                        here[0] + t * (target[0] - here[0]),
                        here[1] + t * (target[1] - here[1]),
                    ]
                })
                .collect();
            let mut cells = Vec::new();
            for _ in 0..rng.random_range(0..4) {
                let (x, y) = (rng.random_range(2.0..38.0), rng.random_range(0.5..19.5));
                let vertical = rng.random_bool(0.5);
                cells.extend((0..25).map(|k| {
                    let t = f64::from(k) * 0.1;
                    if vertical { [x, y + t] } else { [x + t, y] }
                }));
            }
            let seen = SeenObstacles { cells, cell_m: 0.1 };
            let rejoin = if case % 3 == 0 { 0.0 } else { 15.0 };
            let detour_m = DETOUR_FACTOR * polyline_m(here, &rest) + DETOUR_SLACK_M;
            let mut later: FlightGrids = [None, None];
            sync_grids(&rp, &mut later, &seen, here);
            let mut in_turn: FlightGrids = [None, None];
            let (a, a_err) = best_replan(&rp, &mut later, &seen, here, &rest, rejoin, detour_m);
            let (b, b_err) =
                best_replan_in_turn(&rp, &mut in_turn, &seen, (here, &rest, rejoin, detour_m));
            // THEN both give the same route (or fail for the same reason)
            let key = |r: &Option<Replanned>| r.as_ref().map(|r| (r.0, r.1.clone(), r.3));
            assert_eq!(key(&a), key(&b), "case {case}: {here:?} -> {target:?}");
            if a.is_none() {
                let msg = |e: &Option<RouteError>| e.as_ref().map(|e| e.to_string());
                assert_eq!(msg(&a_err), msg(&b_err), "case {case}");
            }
            // (counting the re-plans whose full-clearance route was a detour, or none)
            let full = with_memory(&rp, &mut in_turn[0], &seen, here, false)
                .ok()
                .and_then(|g| rp.replan(g, here, &rest, rejoin).ok());
            let full_len = full.map(|(route, _)| polyline_m(here, &route));
            if full_len.is_none_or(|l| l > detour_m) {
                detours += 1;
            }
            tight += usize::from(a.as_ref().is_some_and(|a| a.3));
        }
        assert!(
            detours >= 5 && tight >= 5,
            "{detours} detours, {tight} tight"
        );
    }
}
