//! The lidar part of the check, sans-IO: the lidar driver's output ([`LidarOutput`]) in,
//! [`LidarFacts`] out. It waits up to `answer_wait` for the first revolution (the A1 answers,
//! starts scanning, spins up), then measures for `window`.

use super::{LidarFacts, Revolution};
use crate::lidar::{LidarEvent, LidarOptions, LidarOutput};
use crate::time::Timestamp;
use std::time::Duration;

/// Problems kept (the session can restart many times within the wait).
const MAX_PROBLEMS: usize = 8;

/// Collects what the lidar does.
#[derive(Debug)]
pub struct LidarCollector {
    facts: LidarFacts,
    started: Timestamp,
    answer_wait: Duration,
    window: Duration,
    first_scan_at: Option<Timestamp>,
}

impl LidarCollector {
    /// Starts waiting at `now` for the lidar configured by `opts`; `lidar_timeout_s` is
    /// `mission.lidar_timeout_s`.
    pub fn new(
        now: Timestamp,
        opts: &LidarOptions,
        lidar_timeout_s: f64,
        answer_wait: Duration,
        window: Duration,
    ) -> Self {
        LidarCollector {
            facts: LidarFacts {
                port: opts.port.clone(),
                baud: opts.baud,
                open_error: None,
                answer_wait_s: answer_wait.as_secs_f64(),
                info: None,
                health: None,
                scan_started: false,
                revolutions: Vec::new(),
                window_s: window.as_secs_f64(),
                one_scan: None,
                problems: Vec::new(),
                driver_error: None,
                mount: opts.mount,
                lidar_timeout_s,
            },
            started: now,
            answer_wait,
            window,
            first_scan_at: None,
        }
    }

    /// One item the driver sent, at `now`.
    pub fn on_output(&mut self, now: Timestamp, out: &LidarOutput) {
        match out {
            LidarOutput::Scan(scan) => {
                let first = *self.first_scan_at.get_or_insert(now);
                if now > first + self.window {
                    return;
                }
                if self.facts.one_scan.is_none() {
                    self.facts.one_scan = Some(scan.clone());
                }
                self.facts.revolutions.push(Revolution {
                    stamp_s: scan.stamp.as_secs_f64(),
                    samples: scan.samples.len(),
                    valid: scan.samples.iter().filter(|s| s.is_valid()).count(),
                });
            }
            LidarOutput::Event(ev) => match ev {
                LidarEvent::Health(h) => self.facts.health = Some(*h),
                LidarEvent::Info(i) => self.facts.info = Some(*i),
                LidarEvent::ScanStarted(_) => self.facts.scan_started = true,
                LidarEvent::Stalled => self.problem("no data: the scan stalled".into()),
                LidarEvent::Restarting { reason, .. } => self.problem(reason.clone()),
                LidarEvent::Error(e) => self.problem(e.clone()),
                LidarEvent::Stopped => {}
            },
        }
    }

    fn problem(&mut self, p: String) {
        if self.facts.problems.len() == MAX_PROBLEMS {
            self.facts.problems.remove(0);
        }
        self.facts.problems.push(p);
    }

    /// When the check of the lidar ends: the answer wait until a revolution came, then the end
    /// of the measuring window.
    pub fn deadline(&self) -> Timestamp {
        match self.first_scan_at {
            None => self.started + self.answer_wait,
            Some(t) => t + self.window,
        }
    }

    /// Whether the lidar has been waited for long enough at `now`.
    pub fn done(&self, now: Timestamp) -> bool {
        now >= self.deadline()
    }

    /// The facts; `driver_error` is how the driver ended, if it failed.
    pub fn finish(mut self, driver_error: Option<String>) -> LidarFacts {
        self.facts.driver_error = driver_error;
        self.facts
    }

    /// The facts when the port could not be opened.
    pub fn unopened(mut self, error: String) -> LidarFacts {
        self.facts.open_error = Some(error);
        self.facts
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lidar::{DeviceInfo, Health, HealthStatus, ScanMode};
    use crate::msg::{Scan, ScanSample};

    fn scan(at: Timestamp, valid: usize, total: usize) -> Scan {
        Scan {
            stamp: at,
            samples: (0..total)
                .map(|i| ScanSample {
                    angle_rad: i as f32 * 0.017,
                    range_m: if i < valid { 2.0 } else { 0.0 },
                    quality: 40,
                    offset_us: 0,
                })
                .collect(),
        }
    }

    #[test]
    fn waits_for_the_first_revolution_then_measures_the_window() {
        let t0 = Timestamp::from_secs_f64(1.0);
        let wait = Duration::from_secs(5);
        let window = Duration::from_secs(2);
        let mut c = LidarCollector::new(t0, &LidarOptions::default(), 1.0, wait, window);
        assert_eq!(c.deadline(), t0 + wait);
        let info = DeviceInfo {
            model: 0x18,
            firmware: (1, 29),
            hardware: 7,
            serial: [0; 16],
        };
        let health = Health {
            status: HealthStatus::Good,
            error_code: 0,
        };
        c.on_output(t0, &LidarOutput::Event(LidarEvent::Health(health)));
        c.on_output(t0, &LidarOutput::Event(LidarEvent::Info(info)));
        c.on_output(
            t0,
            &LidarOutput::Event(LidarEvent::ScanStarted(ScanMode::Standard)),
        );
        // GIVEN a revolution every 0.2 s from 1.5 s on
        let first = Timestamp::from_secs_f64(1.5);
        for i in 0..15 {
            let at = first + Duration::from_millis(200 * i);
            c.on_output(at, &LidarOutput::Scan(scan(at, 100, 360)));
            if i == 0 {
                // THEN the window starts at the first revolution
                assert_eq!(c.deadline(), first + window);
            }
        }
        assert!(c.done(first + window));
        let f = c.finish(None);
        // Revolutions after the window are not counted.
        assert_eq!(f.revolutions.len(), 11);
        assert_eq!(f.revolutions[0].valid, 100);
        assert_eq!(f.revolutions[0].samples, 360);
        assert_eq!(f.info, Some(info));
        assert_eq!(f.health, Some(health));
        assert!(f.scan_started && f.open_error.is_none());
        assert_eq!(f.one_scan.as_ref().map(|s| s.stamp), Some(first));
    }

    #[test]
    fn keeps_the_latest_problems() {
        let mut c = LidarCollector::new(
            Timestamp::ZERO,
            &LidarOptions::default(),
            1.0,
            Duration::from_secs(5),
            Duration::from_secs(2),
        );
        for i in 0..20 {
            c.on_output(
                Timestamp::ZERO,
                &LidarOutput::Event(LidarEvent::Restarting {
                    attempt: i,
                    reason: format!("reply timeout {i}"),
                }),
            );
        }
        let f = c.unopened("cannot open".into());
        assert_eq!(f.problems.len(), MAX_PROBLEMS);
        assert_eq!(
            f.problems.last().map(String::as_str),
            Some("reply timeout 19")
        );
        assert_eq!(f.open_error.as_deref(), Some("cannot open"));
    }
}
