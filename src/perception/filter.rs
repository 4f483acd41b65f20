//! The paper's real-time 2D-lidar noise filter (Algorithm 2), per sector, exactly as written.
//!
//! Rationale (paper): one action moves the drone at most √2 < 1.5 m, so a sector distance cannot
//! honestly drop by 1.5 m or more between two decisions; such a drop is probably noise. A drop
//! that keeps recurring for about `det_range/2` decisions is believed.
//!
//! ```text
//! for each sector i:
//!     if last[i] - now[i] >= 1.5:
//!         count[i] += 1
//!         d_r = floor(0.5 * det_range)
//!         if count[i] >= d_r:
//!             now[i] = det_range - d_r + 1
//!             count[i] -= det_range - d_r - 1
//!         else:
//!             now[i] = last[i] - 1
//!     else if count[i] > 0:
//!         count[i] -= 1
//! ```
//!
//! # Choices *(ours)*
//! - `last` is the previous step's **filtered** output (the paper's "lidar data from last
//!   episode" is the state it returned), so a drop keeps being compared against the value the
//!   filter reported. The first call after [`NoiseFilter::new`] or [`NoiseFilter::reset`] has no
//!   `last` and passes its input through.
//! - Counters are `f32` so that the arithmetic stays literal for a non-integer `det_range`
//!   (for an integer `det_range` they only take integer values).
//!
//! # A property of the algorithm worth knowing
//! With `last` = filtered, a drop that persists is never reported at its true value when that
//! value is 1.5 m or less: after the first reset to `det_range - d_r + 1` the output ramps down by
//! 1 per step and jumps back up whenever the counter reaches `d_r`, so it oscillates between 3 and
//! `det_range - d_r + 1` (for any `det_range` ≥ 4; see the tests). A real obstacle that appears
//! suddenly within 1.5 m is therefore hidden by the filter. The navigator's `trust_raw_below_m`
//! option (see [`crate::navigator::NavigatorOptions`]) guards against that; the filter itself
//! stays the paper's.

use super::sectors::SECTORS;

/// A drop of at least this much between two steps is suspected noise, metres (paper: √2 < 1.5).
pub const NOISE_JUMP_M: f32 = 1.5;

/// Algorithm 2's state: the last filtered sector vector and one noise counter per sector.
#[derive(Clone, Debug, PartialEq)]
pub struct NoiseFilter {
    det_range: f32,
    d_r: f32,
    last: Option<[f32; SECTORS]>,
    count: [f32; SECTORS],
}

impl NoiseFilter {
    /// A filter for sector distances capped at `det_range_m` (the same cap as Eq. 3);
    /// `d_r = floor(0.5 · det_range)`.
    pub fn new(det_range_m: f32) -> Self {
        NoiseFilter {
            det_range: det_range_m,
            d_r: (0.5 * det_range_m).floor(),
            last: None,
            count: [0.0; SECTORS],
        }
    }

    /// Filters this step's sector distances (Algorithm 2) and remembers the result as `last`.
    pub fn apply(&mut self, raw: [f32; SECTORS]) -> [f32; SECTORS] {
        let Some(last) = self.last else {
            self.last = Some(raw);
            return raw;
        };
        let mut now = raw;
        for i in 0..SECTORS {
            if last[i] - now[i] >= NOISE_JUMP_M {
                self.count[i] += 1.0;
                if self.count[i] >= self.d_r {
                    now[i] = self.det_range - self.d_r + 1.0;
                    self.count[i] -= self.det_range - self.d_r - 1.0;
                } else {
                    now[i] = last[i] - 1.0;
                }
            } else if self.count[i] > 0.0 {
                self.count[i] -= 1.0;
            }
        }
        self.last = Some(now);
        now
    }

    /// Forgets `last` and zeroes the counters (new episode, new flight, a gap in the scans).
    pub fn reset(&mut self) {
        self.last = None;
        self.count = [0.0; SECTORS];
    }

    /// The noise counters (Algorithm 2's `index_list`).
    pub fn counters(&self) -> [f32; SECTORS] {
        self.count
    }

    /// `floor(0.5 · det_range)`.
    pub fn d_r(&self) -> f32 {
        self.d_r
    }

    /// The last filtered vector (`None` before the first step).
    pub fn last(&self) -> Option<[f32; SECTORS]> {
        self.last
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs sector 0 through a sequence (the other sectors stay at det_range).
    fn run(det: f32, seq: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let mut f = NoiseFilter::new(det);
        let mut out = Vec::new();
        let mut counts = Vec::new();
        for &v in seq {
            let mut raw = [det; SECTORS];
            raw[0] = v;
            let o = f.apply(raw);
            assert!(o[1..].iter().all(|&x| x == det), "other sectors untouched");
            out.push(o[0]);
            counts.push(f.counters()[0]);
        }
        (out, counts)
    }

    #[test]
    fn first_call_passes_through() {
        // GIVEN a fresh filter WHEN the first vector is very low THEN it is returned unchanged
        let mut f = NoiseFilter::new(5.0);
        let raw = [0.5, 5.0, 1.0, 2.0, 3.0, 4.0, 5.0, 0.2];
        assert_eq!(f.apply(raw), raw);
        assert_eq!(f.counters(), [0.0; SECTORS]);
        assert_eq!(f.d_r(), 2.0);
    }

    #[test]
    fn one_step_spurious_drop_is_suppressed_to_last_minus_one() {
        // GIVEN det_range 5 and a steady 5 m, WHEN one scan reads 1 m and the next 5 m again
        let (out, counts) = run(5.0, &[5.0, 5.0, 1.0, 5.0, 5.0]);
        // THEN the spike is reported as last - 1 = 4 and the counter rises then decays
        assert_eq!(out, vec![5.0, 5.0, 4.0, 5.0, 5.0]);
        assert_eq!(counts, vec![0.0, 0.0, 1.0, 0.0, 0.0]);
    }

    #[test]
    fn small_changes_pass_unfiltered() {
        // GIVEN drops below 1.5 m per step (an honest approach at up to √2 per step)
        let seq = [5.0, 3.6, 2.2, 0.8, 0.8, 2.0];
        let (out, counts) = run(5.0, &seq);
        // THEN every value is believed at once
        assert_eq!(out, seq.to_vec());
        assert!(counts.iter().all(|&c| c == 0.0));
    }

    #[test]
    fn persistent_drop_triggers_the_reset_after_d_r_steps() {
        // GIVEN det_range 10 (d_r = 5) and a wall that appears at 2 m and stays
        let (out, counts) = run(
            10.0,
            &[10.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0],
        );
        // THEN the output ramps down by 1 for d_r - 1 steps, at the d_r-th step it is set to
        // det - d_r + 1 = 6 with the counter reduced by det - d_r - 1 = 4, ramps again,
        // and once the ramp is within 1.5 m of the reading the reading is believed
        assert_eq!(
            out,
            vec![10.0, 9.0, 8.0, 7.0, 6.0, 6.0, 5.0, 4.0, 3.0, 2.0, 2.0]
        );
        assert_eq!(
            counts,
            vec![0.0, 1.0, 2.0, 3.0, 4.0, 1.0, 2.0, 3.0, 4.0, 3.0, 2.0]
        );
    }

    #[test]
    fn persistent_drop_with_det_range_5() {
        // GIVEN det_range 5 (d_r = 2) and an obstacle that appears at 2.4 m and stays
        let (out, counts) = run(5.0, &[5.0, 2.4, 2.4, 2.4, 2.4, 2.4]);
        // THEN 4 (last-1), then at d_r steps det-d_r+1 = 4 (counter -2), 3, then believed
        assert_eq!(out, vec![5.0, 4.0, 4.0, 3.0, 2.4, 2.4]);
        assert_eq!(counts, vec![0.0, 1.0, 0.0, 1.0, 0.0, 0.0]);
    }

    #[test]
    fn counters_decay_by_one_per_quiet_step() {
        // GIVEN det_range 10 and three spikes in a row, then quiet steps
        let (out, counts) = run(10.0, &[10.0, 1.0, 1.0, 1.0, 10.0, 10.0, 10.0, 10.0]);
        // THEN the counter climbs to 3 and then falls by one per step to 0 and stays there
        assert_eq!(counts, vec![0.0, 1.0, 2.0, 3.0, 2.0, 1.0, 0.0, 0.0]);
        assert_eq!(out, vec![10.0, 9.0, 8.0, 7.0, 10.0, 10.0, 10.0, 10.0]);
    }

    #[test]
    fn a_drop_to_within_1_5_m_is_never_reported_at_its_value() {
        // GIVEN an obstacle that appears at 1 m and stays for many steps, for several det_ranges
        for det in [4.0f32, 5.0, 6.0, 8.0, 10.0, 12.0] {
            let mut seq = vec![det];
            seq.extend(std::iter::repeat_n(1.0, 60));
            let (out, _) = run(det, &seq);
            // THEN the filter keeps reporting between 3 m and det - d_r + 1 (the documented hazard)
            let d_r = (0.5 * det).floor();
            let top = (det - d_r + 1.0).max(det - 1.0);
            assert!(
                out[1..].iter().all(|&v| (3.0..=top).contains(&v)),
                "det {det}: {out:?}"
            );
        }
    }

    #[test]
    fn reset_forgets_last_and_counters() {
        let mut f = NoiseFilter::new(5.0);
        f.apply([5.0; SECTORS]);
        f.apply([1.0; SECTORS]);
        assert_eq!(f.counters(), [1.0; SECTORS]);
        // WHEN reset THEN the next vector passes through
        f.reset();
        assert_eq!(f.last(), None);
        assert_eq!(f.apply([1.0; SECTORS]), [1.0; SECTORS]);
        assert_eq!(f.counters(), [0.0; SECTORS]);
    }

    #[test]
    fn rises_are_never_filtered() {
        // GIVEN an obstacle that disappears (0.5 m -> 5 m) THEN the rise is believed immediately
        let (out, _) = run(5.0, &[0.5, 5.0]);
        assert_eq!(out, vec![0.5, 5.0]);
    }
}
