//! The classical reactive baseline (the non-learned re-planner we compare the D3QN against) and a
//! scripted policy for tests.

use super::{Action, Observation, Policy};
use crate::frames::wrap_pi;
use crate::perception::SECTORS;
use serde::{Deserialize, Serialize};

/// Thresholds of [`ReactiveBaseline`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReactiveBaselineOptions {
    /// An action is free only if its own sector distance is above this, metres, `> 0` and below
    /// the navigator's `det_range_m`. Default 2.0 (two 1 m steps, or one diagonal step and a
    /// margin, before contact).
    pub clearance_m: f32,
    /// ... and both neighbouring sectors are above this, metres, `>= 0`. Default 1.0: a move
    /// along a wall or between two poles keeps a side margin (sectors are 45° wide, so a diagonal
    /// move sweeps past both neighbours).
    pub neighbour_clearance_m: f32,
}

impl Default for ReactiveBaselineOptions {
    fn default() -> Self {
        ReactiveBaselineOptions {
            clearance_m: 2.0,
            neighbour_clearance_m: 1.0,
        }
    }
}

impl ReactiveBaselineOptions {
    /// Problems with the values, each naming its key under `key` (e.g. `policy.baseline`);
    /// `det_range_m` is the navigator's, which `clearance_m` must stay below (a sector never
    /// reads more, so no move would ever be free).
    pub fn problems(&self, key: &str, det_range_m: f64) -> Vec<String> {
        let mut p = Vec::new();
        let c = self.clearance_m as f64;
        if !(c > 0.0 && c < det_range_m) {
            p.push(format!(
                "{key}.clearance_m must be > 0 and below navigator.det_range_m ({det_range_m}), got {c}"
            ));
        }
        let n = self.neighbour_clearance_m as f64;
        if !(n >= 0.0 && n < det_range_m) {
            p.push(format!(
                "{key}.neighbour_clearance_m must be >= 0 and below navigator.det_range_m ({det_range_m}), got {n}"
            ));
        }
        p
    }
}

/// Greedy "go towards the target through the freest gap".
///
/// Rule (deterministic, stateless):
/// 1. An action `i` is free if `d_i > clearance_m` and `d_{i-1}, d_{i+1} > neighbour_clearance_m`
///    (indices modulo 8).
/// 2. Among free actions, take the one whose bearing is closest to the target's bearing; ties go
///    to the larger `d_i`, then to the lower index.
/// 3. If none is free, take the action with the largest `d_i` (ties: closest to the target's
///    bearing, then lower index): back away into the most open space.
///
/// It has the weaknesses of any local rule (it can oscillate in a concave trap); that is what a
/// learned policy is meant to improve on.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ReactiveBaseline {
    opts: ReactiveBaselineOptions,
}

impl ReactiveBaseline {
    /// A baseline with these thresholds.
    pub fn new(opts: ReactiveBaselineOptions) -> Self {
        ReactiveBaseline { opts }
    }

    /// Its thresholds.
    pub fn options(&self) -> &ReactiveBaselineOptions {
        &self.opts
    }

    /// Whether action `i` is free under rule 1.
    pub fn is_free(&self, sectors: &[f32; SECTORS], i: usize) -> bool {
        let l = sectors[(i + 1) % SECTORS];
        let r = sectors[(i + SECTORS - 1) % SECTORS];
        sectors[i] > self.opts.clearance_m
            && l > self.opts.neighbour_clearance_m
            && r > self.opts.neighbour_clearance_m
    }

    /// The rule, as a pure function of the observation.
    pub fn choose(&self, obs: &Observation) -> Action {
        let target = obs.target_bearing();
        let offs = Action::ALL.map(|a| wrap_pi(a.bearing() - target).abs());
        let off = |a: Action| offs[a.index()];
        let d = &obs.sectors;
        // (angle off target, -distance, index): lexicographic minimum.
        let free_best = Action::ALL
            .into_iter()
            .filter(|a| self.is_free(d, a.index()))
            .min_by(|&a, &b| {
                off(a)
                    .total_cmp(&off(b))
                    .then(d[b.index()].total_cmp(&d[a.index()]))
                    .then(a.index().cmp(&b.index()))
            });
        if let Some(a) = free_best {
            return a;
        }
        Action::ALL
            .into_iter()
            .min_by(|&a, &b| {
                d[b.index()]
                    .total_cmp(&d[a.index()])
                    .then(off(a).total_cmp(&off(b)))
                    .then(a.index().cmp(&b.index()))
            })
            .unwrap_or(Action::ALL[1]) // ALL is non-empty; the fallback is never used.
    }
}

impl Policy for ReactiveBaseline {
    fn name(&self) -> &str {
        "reactive-baseline"
    }

    fn act(&mut self, obs: &Observation) -> Action {
        self.choose(obs)
    }
}

/// The planned path alone, no re-planning: always the move nearest the target's bearing,
/// whatever the lidar sees (the evaluation's "no re-planner" row).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DirectPolicy;

impl Policy for DirectPolicy {
    fn name(&self) -> &str {
        "planned-path-only"
    }
    fn act(&mut self, obs: &Observation) -> Action {
        Action::nearest(obs.target_bearing())
    }
}

/// Plays a fixed sequence of actions, cycling; [`Policy::reset`] restarts it. For tests.
#[derive(Clone, Debug, PartialEq)]
pub struct ScriptedPolicy {
    actions: Vec<Action>,
    next: usize,
}

impl ScriptedPolicy {
    /// A script; `None` if it is empty.
    pub fn new(actions: Vec<Action>) -> Option<Self> {
        (!actions.is_empty()).then_some(ScriptedPolicy { actions, next: 0 })
    }
}

impl Policy for ScriptedPolicy {
    fn name(&self) -> &str {
        "scripted"
    }

    fn act(&mut self, _obs: &Observation) -> Action {
        let a = self.actions[self.next % self.actions.len()];
        self.next = (self.next + 1) % self.actions.len();
        a
    }

    fn reset(&mut self) {
        self.next = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn obs(dir: (f32, f32), sectors: [f32; 8]) -> Observation {
        Observation {
            direction: [dir.0, dir.1, 0.0],
            sectors,
        }
    }

    #[test]
    fn open_space_goes_straight_at_the_target() {
        // GIVEN nothing around WHEN the target is to the north-east THEN move [1,1]
        let b = ReactiveBaseline::default();
        assert_eq!(b.choose(&obs((3.0, 3.0), [5.0; 8])).index(), 2);
        // AND due south THEN [0,-1]
        assert_eq!(b.choose(&obs((0.0, -7.0), [5.0; 8])).index(), 7);
        // AND 10° north of east THEN east
        let (s, c) = 10f32.to_radians().sin_cos();
        assert_eq!(b.choose(&obs((c, s), [5.0; 8])).index(), 1);
    }

    #[test]
    fn blocked_target_direction_turns_to_the_nearest_free_one() {
        // GIVEN the target due east and an obstacle 1.5 m east (sector 1)
        let mut d = [5.0; 8];
        d[1] = 1.5;
        // THEN the diagonals 0 and 2 are equally good; the tie goes to the lower index
        let b = ReactiveBaseline::default();
        assert_eq!(b.choose(&obs((6.0, 0.0), d)).index(), 0);
        // AND if sector 0 is more cluttered than 2, take 2
        d[0] = 3.0;
        assert_eq!(b.choose(&obs((6.0, 0.0), d)).index(), 2);
        // AND if the obstacle is within neighbour clearance of the diagonals, go north or south
        d = [5.0; 8];
        d[1] = 0.8;
        assert_eq!(b.choose(&obs((6.0, 0.1), d)).index(), 3);
    }

    #[test]
    fn nothing_free_backs_into_the_most_open_sector() {
        // GIVEN every sector below the clearance
        let d = [1.0, 0.5, 1.0, 1.2, 1.9, 1.8, 1.3, 1.1];
        let b = ReactiveBaseline::default();
        // THEN the largest distance wins whatever the target
        assert_eq!(b.choose(&obs((5.0, 0.0), d)).index(), 4);
    }

    #[test]
    fn never_picks_a_sector_below_the_threshold_when_a_free_one_exists() {
        // GIVEN many random observations (seeded)
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let b = ReactiveBaseline::default();
        let mut with_free = 0;
        for _ in 0..20_000 {
            let mut d = [0.0f32; 8];
            for v in d.iter_mut() {
                *v = rng.random_range(0.2..5.0);
            }
            let o = obs(
                (rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0)),
                d,
            );
            let a = b.choose(&o);
            let any_free = (0..8).any(|i| b.is_free(&d, i));
            if any_free {
                with_free += 1;
                // THEN the chosen sector is above the clearance and its neighbours above theirs
                assert!(b.is_free(&d, a.index()), "{d:?} -> {a:?}");
                assert!(d[a.index()] > 2.0);
                // AND no free action is closer to the target's bearing
                let off = |x: Action| wrap_pi(x.bearing() - o.target_bearing()).abs();
                for f in (0..8).filter(|&i| b.is_free(&d, i)) {
                    assert!(off(a) <= off(Action::ALL[f]) + 1e-12);
                }
            } else {
                let max = d.iter().cloned().fold(0.0, f32::max);
                assert_eq!(d[a.index()], max);
            }
        }
        assert!(with_free > 1000, "the test exercised the free case");
    }

    #[test]
    fn deterministic() {
        let b = ReactiveBaseline::default();
        let o = obs((1.0, -3.0), [2.5, 1.0, 4.0, 3.0, 2.2, 5.0, 5.0, 0.4]);
        let first = b.choose(&o);
        for _ in 0..10 {
            assert_eq!(b.choose(&o), first);
        }
    }

    #[test]
    fn scripted_cycles_and_resets() {
        let mut p = ScriptedPolicy::new(vec![Action::ALL[3], Action::ALL[5]]).expect("non-empty");
        let o = obs((0.0, 0.0), [5.0; 8]);
        let got: Vec<usize> = (0..3).map(|_| p.act(&o).index()).collect();
        assert_eq!(got, vec![3, 5, 3]);
        p.reset();
        assert_eq!(p.act(&o).index(), 3);
        assert_eq!(p.name(), "scripted");
        assert!(ScriptedPolicy::new(vec![]).is_none());
    }
}
