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
//! while a plan fails (the failure is reported); the policy and the shield still judge every
//! move, so a wrong route costs time, never a collision.
//!
//! Pure: [`Replanner::observe`] takes the scan's returns and the vehicle's pose and only says
//! whether to re-plan; [`crate::mission::Mission`] plans with [`crate::route::RoutePlanner`].

use crate::perception::LevelSample;
use crate::perception::memory::{MemoryOptions, ObstacleMemory};
use crate::time::Timestamp;
use serde::{Deserialize, Serialize};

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
        }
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
        if !due {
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
}
