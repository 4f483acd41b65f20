//! PX4's TIMESYNC filter, as the stand-in's MAVLink receiver uses it to put an ODOMETRY's
//! `time_usec` on PX4's own clock (`src/lib/timesync/Timesync.cpp` in PX4 v1.16):
//!
//! - PX4 sends TIMESYNC requests (`tc1 = 0`, `ts1` = its time in ns) at 10 Hz on the companion's
//!   link; the companion answers with its own time in `tc1`.
//! - A reply with a round trip under 10 ms gives the sample `offset = (ts1 + now) / 2 - tc1`,
//!   smoothed by a double exponential filter whose gains fall from 0.05 to 0.003 over the first
//!   500 samples (a sigmoid schedule).
//! - Until those 500 samples (50 s at 10 Hz), `sync_stamp` ignores the companion's stamp and
//!   returns the arrival time. After that, a sample more than 100 ms off the estimate is not
//!   used, and more than 10 of them in a row reset the filter (a time jump on the companion).

/// PX4's constants.
const ALPHA_GAIN_INITIAL: f64 = 0.05;
const BETA_GAIN_INITIAL: f64 = 0.05;
const ALPHA_GAIN_FINAL: f64 = 0.003;
const BETA_GAIN_FINAL: f64 = 0.003;
const CONVERGENCE_WINDOW: u32 = 500;
const MAX_RTT_SAMPLE_US: i64 = 10_000;
const MAX_DEVIATION_SAMPLE_US: f64 = 100_000.0;
const MAX_CONSECUTIVE_HIGH_DEVIATION: u32 = 10;

/// The filter state.
#[derive(Clone, Debug)]
pub struct Timesync {
    sequence: u32,
    offset_us: f64,
    skew_us: f64,
    alpha: f64,
    beta: f64,
    high_deviation: u32,
}

impl Default for Timesync {
    fn default() -> Self {
        Timesync {
            sequence: 0,
            offset_us: 0.0,
            skew_us: 0.0,
            alpha: ALPHA_GAIN_INITIAL,
            beta: BETA_GAIN_INITIAL,
            high_deviation: 0,
        }
    }
}

impl Timesync {
    /// A reply to one of our requests: `now_us` local time, `tc1` the companion's time (ns),
    /// `ts1` our request's time (ns).
    pub fn on_reply(&mut self, now_us: u64, tc1_ns: i64, ts1_ns: i64) {
        if tc1_ns <= 0 || ts1_ns <= 0 {
            return;
        }
        let offset_us = (ts1_ns / 1000 + now_us as i64 - (tc1_ns / 1000) * 2) / 2;
        let rtt_us = now_us as i64 - ts1_ns / 1000;
        if !(0..MAX_RTT_SAMPLE_US).contains(&rtt_us) {
            return;
        }
        let deviation = (self.offset_us - offset_us as f64).abs();
        if self.converged() && deviation > MAX_DEVIATION_SAMPLE_US {
            self.high_deviation += 1;
            if self.high_deviation > MAX_CONSECUTIVE_HIGH_DEVIATION {
                *self = Timesync::default();
            }
            return;
        }
        if self.converged() {
            self.alpha = ALPHA_GAIN_FINAL;
            self.beta = BETA_GAIN_FINAL;
        } else {
            let progress = self.sequence as f64 / CONVERGENCE_WINDOW as f64;
            let p = 1.0 - (0.5 * (1.0 - 1.0 / (1.0 - progress))).exp();
            self.alpha = p * ALPHA_GAIN_FINAL + (1.0 - p) * ALPHA_GAIN_INITIAL;
            self.beta = p * BETA_GAIN_FINAL + (1.0 - p) * BETA_GAIN_INITIAL;
        }
        let prev = self.offset_us;
        if self.sequence == 0 {
            self.offset_us = offset_us as f64;
        } else {
            self.offset_us = self.alpha * offset_us as f64
                + (1.0 - self.alpha) * (self.offset_us + self.skew_us);
            self.skew_us = self.beta * (self.offset_us - prev) + (1.0 - self.beta) * self.skew_us;
        }
        self.sequence += 1;
        self.high_deviation = 0;
    }

    /// Whether 500 good samples have come.
    pub fn converged(&self) -> bool {
        self.sequence >= CONVERGENCE_WINDOW
    }

    /// A companion's stamp on the local clock, or the arrival time before convergence.
    pub fn sync_stamp(&self, remote_us: u64, now_us: u64) -> u64 {
        if self.converged() {
            (remote_us as i64 + self.offset_us as i64).max(0) as u64
        } else {
            now_us
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn converges_after_500_samples_and_then_maps_the_companion_clock() {
        let mut ts = Timesync::default();
        // The companion's clock runs 7 s behind ours; replies come back 2 ms later.
        let behind_us: i64 = 7_000_000;
        let mut now_us: u64 = 10_000_000;
        for k in 0..600 {
            let ts1 = (now_us * 1000) as i64;
            let reply_at = now_us + 2_000;
            let tc1 = ((now_us + 1_000) as i64 - behind_us) * 1000;
            ts.on_reply(reply_at, tc1, ts1);
            assert_eq!(ts.converged(), k + 1 >= 500, "sample {k}");
            if k == 10 {
                assert_eq!(
                    ts.sync_stamp(123, reply_at),
                    reply_at,
                    "arrival time before"
                );
            }
            now_us += 100_000;
        }
        let remote = (now_us as i64 - behind_us) as u64;
        let local = ts.sync_stamp(remote, now_us + 50_000);
        assert!(
            (local as i64 - now_us as i64).abs() < 100,
            "{local} vs {now_us}"
        );
        // A slow reply (RTT 20 ms) is not a sample.
        let before = ts.clone().offset_us;
        ts.on_reply(now_us + 20_000, 1_000, (now_us * 1000) as i64);
        assert_eq!(ts.offset_us, before);
    }
}
