//! The paper's reward (Eq. 7-8) and done rule (Eq. 9), in one place for the trainer and the
//! tests.
//!
//! Eq. 7 gives `r_t` by cases: 3000 when `d_current <= 3`, -3000 when the step budget is spent,
//! -50 when the step moved away from the target, -4000 on a collision. Eq. 8: the reward is
//! `r = r_t - d_current² / 100`. Eq. 9 ends the episode when the target is reached, the vehicle
//! leaves the `limit_x`/`limit_y` box, the step counter reaches its threshold, or any sector
//! distance is at or below `col_threshold` (the paper's stand-in for a collision).
//!
//! Choices *(ours)*, where the paper is silent:
//! - Several cases can hold at once; precedence is collision, reached, timeout, moving away.
//!   Otherwise `r_t = 0`.
//! - A collision is the Eq. 9 sector rule or a true contact reported by the simulator; both
//!   get -4000.
//! - Leaving the limits ends the episode as a failure with the timeout's -3000: with `r_t = 0`
//!   there, leaving would be the cheapest way out of the distance penalty.
//! - Distances are horizontal (the paper's moves are horizontal and its `z` is fixed).

use serde::{Deserialize, Serialize};

/// Parameters of Eq. 7-9. The defaults are the paper's where it states them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// Eq. 7/9: the target is reached within this distance, metres (`> 0`). Paper: 3.
    pub reach_m: f32,
    /// Eq. 7: reward for reaching the target. Paper: 3000.
    pub reached: f32,
    /// Eq. 7: reward when the step budget is spent. Paper: -3000.
    pub timeout: f32,
    /// Eq. 7: reward for a step that ends farther from the target than it began. Paper: -50.
    pub moved_away: f32,
    /// Eq. 7: reward for a collision. Paper: -4000.
    pub collision: f32,
    /// Eq. 8: the distance penalty is `d² / distance_divisor` (`> 0`). Paper: 100.
    pub distance_divisor: f32,
    /// Eq. 9: the episode ends after this many steps (`>= 1`). Paper (Table III): 50.
    pub max_steps: u32,
    /// Eq. 9: a sector distance at or below this counts as a collision, metres (`>= 0`).
    /// Not given in the paper; default 0.35 (the airframe radius 0.25 m plus 0.1 m).
    pub col_threshold_m: f32,
    /// Eq. 9: the episode ends when `|x - x_0| > limit_x`, metres east of the start (`> 0`).
    /// Not given in the paper; default 30.
    pub limit_x_m: f32,
    /// Eq. 9: as `limit_x_m`, north.
    pub limit_y_m: f32,
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            reach_m: 3.0,
            reached: 3000.0,
            timeout: -3000.0,
            moved_away: -50.0,
            collision: -4000.0,
            distance_divisor: 100.0,
            max_steps: 50,
            col_threshold_m: 0.35,
            limit_x_m: 30.0,
            limit_y_m: 30.0,
        }
    }
}

/// Why an episode ended (or `Running`).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Done {
    /// Not done.
    Running,
    /// A sector at or below `col_threshold_m`, or a true contact.
    Collision,
    /// Within `reach_m` of the target.
    Reached,
    /// The step counter reached `max_steps`.
    Timeout,
    /// Outside the `limit_x`/`limit_y` box around the start.
    OutOfLimits,
}

impl Done {
    /// Whether the episode is over.
    pub fn is_done(self) -> bool {
        self != Done::Running
    }
}

/// What one step's reward and done rule look at.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct StepFacts {
    /// Horizontal distance to the target after the step, metres.
    pub d_current: f32,
    /// ... before the step, metres.
    pub d_last: f32,
    /// Steps taken in this episode, this one included.
    pub steps: u32,
    /// Position after the step relative to the episode's start, metres `(east, north)`.
    pub offset_from_start: [f32; 2],
    /// The smallest of the eight sector distances after the step, metres.
    pub min_sector_m: f32,
    /// The simulator reports contact with an obstacle.
    pub contact: bool,
}

impl RewardConfig {
    /// Eq. 9 with the precedence above.
    pub fn done(&self, f: &StepFacts) -> Done {
        if f.contact || f.min_sector_m <= self.col_threshold_m {
            Done::Collision
        } else if f.d_current <= self.reach_m {
            Done::Reached
        } else if f.offset_from_start[0].abs() > self.limit_x_m
            || f.offset_from_start[1].abs() > self.limit_y_m
        {
            Done::OutOfLimits
        } else if f.steps >= self.max_steps {
            Done::Timeout
        } else {
            Done::Running
        }
    }

    /// Eq. 7-8 for a step whose done verdict is `done` ([`RewardConfig::done`]).
    pub fn reward(&self, f: &StepFacts, done: Done) -> f32 {
        let r_t = match done {
            Done::Collision => self.collision,
            Done::Reached => self.reached,
            Done::Timeout | Done::OutOfLimits => self.timeout,
            Done::Running if f.d_current > f.d_last => self.moved_away,
            Done::Running => 0.0,
        };
        r_t - f.d_current * f.d_current / self.distance_divisor
    }

    /// Problems with the values, each naming its key.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        let all = [
            ("reach_m", self.reach_m),
            ("reached", self.reached),
            ("timeout", self.timeout),
            ("moved_away", self.moved_away),
            ("collision", self.collision),
            ("distance_divisor", self.distance_divisor),
            ("col_threshold_m", self.col_threshold_m),
            ("limit_x_m", self.limit_x_m),
            ("limit_y_m", self.limit_y_m),
        ];
        for (k, v) in all {
            if !v.is_finite() {
                p.push(format!("reward.{k} must be a finite number (is {v})"));
            }
        }
        if self.reach_m <= 0.0 {
            p.push("reward.reach_m must be > 0".into());
        }
        if self.distance_divisor <= 0.0 {
            p.push("reward.distance_divisor must be > 0".into());
        }
        if self.max_steps == 0 {
            p.push("reward.max_steps must be >= 1".into());
        }
        if self.col_threshold_m < 0.0 {
            p.push("reward.col_threshold_m must be >= 0".into());
        }
        if self.limit_x_m <= 0.0 || self.limit_y_m <= 0.0 {
            p.push("reward.limit_x_m and limit_y_m must be > 0".into());
        }
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn facts(d_current: f32, d_last: f32, steps: u32) -> StepFacts {
        StepFacts {
            d_current,
            d_last,
            steps,
            offset_from_start: [1.0, 1.0],
            min_sector_m: 4.0,
            contact: false,
        }
    }

    #[test]
    fn rewards_are_the_papers_equations_by_hand() {
        let c = RewardConfig::default();
        // Closer, mid-episode: r_t = 0, r = -10²/100 = -1
        let f = facts(10.0, 11.0, 5);
        assert_eq!(c.done(&f), Done::Running);
        assert_eq!(c.reward(&f, Done::Running), -1.0);
        // Moved away: -50 - 12²/100 = -51.44
        let f = facts(12.0, 11.0, 5);
        assert!((c.reward(&f, c.done(&f)) - (-51.44)).abs() < 1e-4);
        // Reached at 2.5 m: 3000 - 6.25/100
        let f = facts(2.5, 4.0, 7);
        assert_eq!(c.done(&f), Done::Reached);
        assert!((c.reward(&f, Done::Reached) - 2999.9375).abs() < 1e-3);
        // Exactly 3 m is reached (<=)
        assert_eq!(c.done(&facts(3.0, 4.0, 7)), Done::Reached);
        // Step 50 of 50 and not reached: -3000 - 8²/100
        let f = facts(8.0, 7.0, 50);
        assert_eq!(c.done(&f), Done::Timeout);
        assert!((c.reward(&f, Done::Timeout) - (-3000.64)).abs() < 1e-3);
        // A sector at the collision threshold: -4000 - 5²/100, even when also reached
        let mut f = facts(2.0, 3.0, 50);
        f.min_sector_m = 0.35;
        assert_eq!(c.done(&f), Done::Collision);
        assert!((c.reward(&f, Done::Collision) - (-4000.04)).abs() < 1e-3);
        // A true contact with clear sectors is a collision too
        let mut f = facts(10.0, 11.0, 3);
        f.contact = true;
        assert_eq!(c.done(&f), Done::Collision);
        // Leaving the limits: done, scored as the timeout
        let mut f = facts(10.0, 11.0, 3);
        f.offset_from_start = [-30.5, 0.0];
        assert_eq!(c.done(&f), Done::OutOfLimits);
        assert!((c.reward(&f, Done::OutOfLimits) - (-3001.0)).abs() < 1e-3);
        assert!(!Done::Running.is_done() && Done::Reached.is_done());
    }

    #[test]
    fn problems_name_the_key() {
        let c = RewardConfig {
            reach_m: 0.0,
            max_steps: 0,
            distance_divisor: f32::NAN,
            ..Default::default()
        };
        let p = c.problems().join("; ");
        assert!(p.contains("reward.reach_m"), "{p}");
        assert!(p.contains("reward.max_steps"), "{p}");
        assert!(p.contains("reward.distance_divisor"), "{p}");
        assert!(RewardConfig::default().problems().is_empty());
    }
}
