//! Reader for CARMEN `.clf` logs (the Radish and Freiburg SLAM benchmark logs).
//!
//! A file-I/O module. It reads plain text: the benchmark logs ship as `.clf.bz2`, and rather than
//! add a decompressor to the daemon's dependencies for a bench-only input, the caller
//! decompresses (`bzip2 -dc aces.clf.bz2 > aces.clf`, or pipes it into [`parse_clf`]).
//!
//! Lines used: `FLASER n r1..rn x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname
//! logger_timestamp` (ranges in metres over 180 degrees, -90 to +90 inclusive), `ODOM x y theta
//! tv rv accel ipc_timestamp ...` and `PARAM name value ...`. Comment lines (`#`) and other
//! message types are skipped. Readings stay in file order (some logs' stamps step backwards).

use crate::msg::Pose2;
use std::io::BufRead;
use std::path::{Path, PathBuf};

/// One front-laser reading.
#[derive(Clone, Debug, PartialEq)]
pub struct LaserReading {
    /// 1-based line in the log.
    pub line: usize,
    /// `ipc_timestamp`, seconds (the key the relations files use).
    pub stamp: f64,
    /// The same stamp in integer microseconds, for exact matching.
    pub stamp_us: i64,
    /// Ranges in metres, beam `i` at bearing `-pi/2 + i * pi / (n - 1)`.
    pub ranges: Vec<f64>,
    /// Laser pose in the odometry frame (CARMEN's `x y theta`).
    pub laser_pose: Pose2,
    /// Robot odometry pose (CARMEN's `odom_x odom_y odom_theta`).
    pub odom: Pose2,
}

impl LaserReading {
    /// Bearing of beam `i` (radians, counter-clockwise from the laser's forward axis).
    pub fn bearing(&self, i: usize) -> f64 {
        let n = self.ranges.len();
        if n < 2 {
            return 0.0;
        }
        -std::f64::consts::FRAC_PI_2 + i as f64 * std::f64::consts::PI / (n - 1) as f64
    }

    /// The laser's pose in the robot frame, from the two poses the line carries.
    pub fn laser_offset(&self) -> Pose2 {
        let (s, c) = self.odom.yaw.sin_cos();
        let dx = self.laser_pose.x - self.odom.x;
        let dy = self.laser_pose.y - self.odom.y;
        Pose2 {
            x: c * dx + s * dy,
            y: -s * dx + c * dy,
            yaw: super::pose::wrap(self.laser_pose.yaw - self.odom.yaw),
        }
    }
}

/// A parsed log.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ClfLog {
    /// FLASER readings in file order.
    pub lasers: Vec<LaserReading>,
    /// ODOM lines: (ipc_timestamp, pose), file order.
    pub odometry: Vec<(f64, Pose2)>,
    /// PARAM lines: (name, value).
    pub params: Vec<(String, String)>,
}

/// Errors reading a log; each names the file and line.
#[derive(Debug, thiserror::Error)]
pub enum ClfError {
    /// Reading failed.
    #[error("{path}: {source}")]
    Io {
        /// The log.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// A line is malformed.
    #[error("{path}:{line}: {msg}")]
    Parse {
        /// The log.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        msg: String,
    },
}

/// Parses a stamp like `151.129999` into microseconds without going through f64 rounding.
fn stamp_us(s: &str) -> Option<i64> {
    let (int, frac) = s.split_once('.').unwrap_or((s, ""));
    if frac.len() > 6 || !frac.bytes().all(|b| b.is_ascii_digit()) {
        // More digits than microseconds: fall back to rounding.
        return s.parse::<f64>().ok().map(|v| (v * 1e6).round() as i64);
    }
    let i: i64 = int.parse().ok()?;
    let f: i64 = if frac.is_empty() {
        0
    } else {
        format!("{frac:0<6}").parse().ok()?
    };
    // Checked: a stamp past i64 microseconds (about 292,000 years) is unreadable, not wrapped.
    // The sign is the text's, so `-0.5` is negative though its integer part is 0.
    let f = if int.starts_with('-') { -f } else { f };
    i.checked_mul(1_000_000)?.checked_add(f)
}

/// Parses a log from any reader; `path` is used in error messages only.
pub fn parse_clf(reader: impl BufRead, path: &Path) -> Result<ClfLog, ClfError> {
    let mut log = ClfLog::default();
    for (i, line) in reader.lines().enumerate() {
        let lineno = i + 1;
        let line = line.map_err(|source| ClfError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let err = |msg: String| ClfError::Parse {
            path: path.to_path_buf(),
            line: lineno,
            msg,
        };
        let toks: Vec<&str> = line.split_whitespace().collect();
        let num = |k: usize, what: &str| -> Result<f64, ClfError> {
            let t = toks
                .get(k)
                .ok_or_else(|| err(format!("{} line ends before {what}", toks[0])))?;
            t.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| err(format!("{what} `{t}` is not a number")))
        };
        match toks.first().copied() {
            Some("FLASER") => {
                let n_tok = toks
                    .get(1)
                    .ok_or_else(|| err("FLASER without beam count".into()))?;
                let n: usize = n_tok
                    .parse()
                    .ok()
                    .filter(|&n| n <= 100_000)
                    .ok_or_else(|| err(format!("beam count `{n_tok}` is not a number")))?;
                let mut ranges = Vec::with_capacity(n);
                for k in 0..n {
                    ranges.push(num(2 + k, &format!("range {k}"))?);
                }
                let b = 2 + n;
                let laser_pose = Pose2 {
                    x: num(b, "x")?,
                    y: num(b + 1, "y")?,
                    yaw: num(b + 2, "theta")?,
                };
                let odom = Pose2 {
                    x: num(b + 3, "odom_x")?,
                    y: num(b + 4, "odom_y")?,
                    yaw: num(b + 5, "odom_theta")?,
                };
                let stamp = num(b + 6, "ipc_timestamp")?;
                let stamp_us = stamp_us(toks[b + 6])
                    .ok_or_else(|| err(format!("ipc_timestamp `{}` unreadable", toks[b + 6])))?;
                log.lasers.push(LaserReading {
                    line: lineno,
                    stamp,
                    stamp_us,
                    ranges,
                    laser_pose,
                    odom,
                });
            }
            Some("ODOM") => {
                let pose = Pose2 {
                    x: num(1, "x")?,
                    y: num(2, "y")?,
                    yaw: num(3, "theta")?,
                };
                log.odometry.push((num(7, "ipc_timestamp")?, pose));
            }
            Some("PARAM") => {
                let name = toks
                    .get(1)
                    .ok_or_else(|| err("PARAM without a name".into()))?;
                let value = toks.get(2).copied().unwrap_or("");
                log.params.push((name.to_string(), value.to_string()));
            }
            _ => {}
        }
    }
    Ok(log)
}

/// Reads an (uncompressed) `.clf` file.
pub fn read_clf(path: &Path) -> Result<ClfLog, ClfError> {
    let f = std::fs::File::open(path).map_err(|source| ClfError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_clf(std::io::BufReader::new(f), path)
}

#[cfg(test)]
mod tests {
    use super::*;

    const LOG: &str = "# CARMEN log\n\
PARAM robot_frontlaser_offset -0.04 1071078718.462495 merci 1071078718.462494\n\
ODOM 1.0 2.0 0.5 0.1 0.0 0.0 10.250000 host 10.25\n\
FLASER 3 1.0 2.5 50.00 1.0 2.0 0.5 0.96 1.98 0.5 10.300001 host 10.3\n\
RLASER 1 1.0 0 0 0 0 0 0 1.0 host 1.0\n";

    #[test]
    fn parses_flaser_odom_param() {
        let log = parse_clf(LOG.as_bytes(), Path::new("t.clf")).expect("parse");
        assert_eq!(
            log.params,
            vec![("robot_frontlaser_offset".into(), "-0.04".into())]
        );
        assert_eq!(log.odometry.len(), 1);
        assert_eq!(log.odometry[0].0, 10.25);
        let l = &log.lasers[0];
        assert_eq!(l.line, 4);
        assert_eq!(l.ranges, vec![1.0, 2.5, 50.0]);
        assert_eq!(l.stamp_us, 10_300_001);
        assert_eq!(
            l.laser_pose,
            Pose2 {
                x: 1.0,
                y: 2.0,
                yaw: 0.5
            }
        );
        assert!((l.bearing(0) + std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!(l.bearing(1).abs() < 1e-12);
        assert!((l.bearing(2) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        // Laser 0.0447 m ahead of the odometry pose along heading 0.5 rad... here the log says
        // (0.04, 0.02) in the world; in the robot frame that is:
        let off = l.laser_offset();
        let (s, c) = 0.5f64.sin_cos();
        assert!((off.x - (c * 0.04 + s * 0.02)).abs() < 1e-12);
        assert!((off.y - (-s * 0.04 + c * 0.02)).abs() < 1e-12);
    }

    #[test]
    fn stamps_are_exact_microseconds() {
        assert_eq!(stamp_us("151.129999"), Some(151_129_999));
        assert_eq!(stamp_us("90.2"), Some(90_200_000));
        assert_eq!(stamp_us("7"), Some(7_000_000));
        assert_eq!(stamp_us("1.12345678"), Some(1_123_457));
        assert_eq!(stamp_us("-0.5"), Some(-500_000));
        assert_eq!(stamp_us("-2.25"), Some(-2_250_000));
    }

    #[test]
    fn a_stamp_too_large_for_microseconds_is_an_error_not_an_overflow() {
        // Found by fuzzing (fuzz/README.md): the integer part times 10^6 overflowed i64.
        assert_eq!(stamp_us("033333333333333333"), None);
        assert_eq!(stamp_us("9223372036854.775807"), Some(i64::MAX));
        assert_eq!(stamp_us("9223372036854.775808"), None);
        let log = "FLASER 1 1 0 0 0 0 0 0 033333333333333333 h 0\n";
        let e = parse_clf(log.as_bytes(), Path::new("big.clf"))
            .expect_err("stamp out of range")
            .to_string();
        assert!(
            e.contains("big.clf:1") && e.contains("ipc_timestamp"),
            "{e}"
        );
    }

    #[test]
    fn errors_name_file_and_line() {
        let bad = "ODOM 1 2 3 0 0 0 5.0 h 5\nFLASER 2 1.0 x 0 0 0 0 0 0 1.0 h 1\n";
        let e = parse_clf(bad.as_bytes(), Path::new("b.clf"))
            .expect_err("bad")
            .to_string();
        assert!(e.contains("b.clf:2") && e.contains("range 1"), "{e}");
        let short = "FLASER 3 1.0 2.0\n";
        let e = parse_clf(short.as_bytes(), Path::new("s.clf"))
            .expect_err("short")
            .to_string();
        assert!(
            e.contains("s.clf:1") && e.contains("ends before range 2"),
            "{e}"
        );
        let e = parse_clf("FLASER many\n".as_bytes(), Path::new("c.clf"))
            .expect_err("count")
            .to_string();
        assert!(e.contains("c.clf:1") && e.contains("beam count"), "{e}");
        let e = parse_clf("ODOM 1 2\n".as_bytes(), Path::new("o.clf"))
            .expect_err("odom")
            .to_string();
        assert!(e.contains("o.clf:1") && e.contains("theta"), "{e}");
        let e = read_clf(Path::new("/nonexistent/x.clf"))
            .expect_err("io")
            .to_string();
        assert!(e.contains("/nonexistent/x.clf"), "{e}");
    }
}
