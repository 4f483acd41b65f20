//! The relations metric of Kuemmerle et al., "On measuring the accuracy of SLAM algorithms"
//! (Autonomous Robots, 2009), implemented from the paper.
//!
//! For each ground-truth relation `(t1, t2, x, y, yaw)`, the SLAM trajectory gives
//! `delta = inverse(pose(t1)) * pose(t2)`; the errors are `e_t = |trans(delta) - (x, y)|` and
//! `e_r = |wrap(yaw(delta) - yaw)|`. We report their mean and (population) standard deviation.
//! Poses are matched to relation stamps exactly, by integer microseconds.

use super::pose::{compose, inverse, wrap};
use crate::msg::Pose2;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// One ground-truth relation: the true pose at `t2` in the frame of the pose at `t1`.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Relation {
    /// First stamp, microseconds.
    pub t1_us: i64,
    /// Second stamp, microseconds.
    pub t2_us: i64,
    /// Relative translation x, metres.
    pub x: f64,
    /// Relative translation y, metres.
    pub y: f64,
    /// Relative heading, radians.
    pub yaw: f64,
}

/// The metric's summary.
#[derive(Copy, Clone, Debug, PartialEq, serde::Serialize)]
pub struct RelationErrors {
    /// Mean translational error, metres.
    pub trans_mean_m: f64,
    /// Standard deviation of the translational error, metres.
    pub trans_std_m: f64,
    /// Mean rotational error, degrees.
    pub rot_mean_deg: f64,
    /// Standard deviation of the rotational error, degrees.
    pub rot_std_deg: f64,
    /// Relations scored.
    pub used: usize,
    /// Relations skipped because a stamp had no pose.
    pub missing: usize,
}

/// Errors of the relations reader and the evaluator.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// Reading failed.
    #[error("{path}: {source}")]
    Io {
        /// The relations file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// A line is malformed.
    #[error("{path}:{line}: {msg}")]
    Parse {
        /// The relations file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// No relation had both poses.
    #[error("no relation could be scored ({missing} relations lack a pose at t1 or t2)")]
    NothingToScore {
        /// Relations without poses.
        missing: usize,
    },
}

fn to_us(s: &str) -> Option<i64> {
    let v: f64 = s.parse().ok()?;
    v.is_finite().then(|| (v * 1e6).round() as i64)
}

/// Parses a relations file (`t1 t2 x y z roll pitch yaw` per line; `#` comments, blank lines ok).
pub fn parse_relations(text: &str, path: &Path) -> Result<Vec<Relation>, EvalError> {
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let body = line.split('#').next().unwrap_or("").trim();
        if body.is_empty() {
            continue;
        }
        let err = |msg: String| EvalError::Parse {
            path: path.to_path_buf(),
            line: i + 1,
            msg,
        };
        let t: Vec<&str> = body.split_whitespace().collect();
        if t.len() != 8 {
            return Err(err(format!(
                "expected 8 fields (t1 t2 x y z roll pitch yaw), found {}",
                t.len()
            )));
        }
        let f = |k: usize, name: &str| -> Result<f64, EvalError> {
            t[k].parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| err(format!("{name} `{}` is not a number", t[k])))
        };
        f(0, "t1")?;
        f(1, "t2")?;
        out.push(Relation {
            t1_us: to_us(t[0]).ok_or_else(|| err("bad t1".into()))?,
            t2_us: to_us(t[1]).ok_or_else(|| err("bad t2".into()))?,
            x: f(2, "x")?,
            y: f(3, "y")?,
            yaw: f(7, "yaw")?,
        });
    }
    Ok(out)
}

/// Reads a relations file.
pub fn read_relations(path: &Path) -> Result<Vec<Relation>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|source| EvalError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_relations(&text, path)
}

/// Scores `trajectory` (robot poses keyed by stamp in microseconds; the first pose wins for a
/// repeated stamp) against `relations`. Relations whose stamps have no pose are counted as
/// missing, not scored.
pub fn evaluate(
    trajectory: &[(i64, Pose2)],
    relations: &[Relation],
) -> Result<RelationErrors, EvalError> {
    evaluate_within(trajectory, relations, None)
}

/// Like [`evaluate`], but scores only relations whose stamps are at most `max_gap_us` apart
/// (None: all). Short-gap relations measure local accuracy (scan matching); long-gap ones
/// (revisits) also measure drift, which only loop closure removes.
pub fn evaluate_within(
    trajectory: &[(i64, Pose2)],
    relations: &[Relation],
    max_gap_us: Option<i64>,
) -> Result<RelationErrors, EvalError> {
    let relations: Vec<&Relation> = relations
        .iter()
        .filter(|r| max_gap_us.is_none_or(|g| (r.t2_us - r.t1_us).abs() <= g))
        .collect();
    let mut by_stamp: HashMap<i64, Pose2> = HashMap::with_capacity(trajectory.len());
    for &(t, p) in trajectory {
        by_stamp.entry(t).or_insert(p);
    }
    let mut et = Vec::new();
    let mut er = Vec::new();
    let mut missing = 0;
    for r in &relations {
        let (Some(&a), Some(&b)) = (by_stamp.get(&r.t1_us), by_stamp.get(&r.t2_us)) else {
            missing += 1;
            continue;
        };
        let d = compose(inverse(a), b);
        et.push(((d.x - r.x).powi(2) + (d.y - r.y).powi(2)).sqrt());
        er.push(wrap(d.yaw - r.yaw).abs().to_degrees());
    }
    if et.is_empty() {
        return Err(EvalError::NothingToScore { missing });
    }
    let stats = |v: &[f64]| {
        let n = v.len() as f64;
        let m = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n;
        (m, var.sqrt())
    };
    let (tm, ts) = stats(&et);
    let (rm, rs) = stats(&er);
    Ok(RelationErrors {
        trans_mean_m: tm,
        trans_std_m: ts,
        rot_mean_deg: rm,
        rot_std_deg: rs,
        used: et.len(),
        missing,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_made_trajectory_known_answer() {
        // Truth: straight along x, 1 m per step, then a 90 degree left turn in place.
        // Estimate: the second step is 1.1 m (0.1 m too long), the turn reads 92 degrees.
        let traj = vec![
            (
                1_000_000,
                Pose2 {
                    x: 0.0,
                    y: 0.0,
                    yaw: 0.0,
                },
            ),
            (
                2_000_000,
                Pose2 {
                    x: 1.0,
                    y: 0.0,
                    yaw: 0.0,
                },
            ),
            (
                3_000_000,
                Pose2 {
                    x: 2.1,
                    y: 0.0,
                    yaw: 0.0,
                },
            ),
            (
                4_000_000,
                Pose2 {
                    x: 2.1,
                    y: 0.0,
                    yaw: 92f64.to_radians(),
                },
            ),
        ];
        let text = "1.0 2.0 1.0 0.0 0 0 0 0.0\n\
                    2.0 3.0 1.0 0.0 0 0 0 0.0\n\
                    3.0 4.0 0.0 0.0 0 0 0 1.5707963267948966\n\
                    # a relation with an unknown stamp\n\
                    4.0 9.0 0.0 0.0 0 0 0 0.0\n";
        let rel = parse_relations(text, Path::new("r")).expect("parse");
        assert_eq!(rel.len(), 4);
        let e = evaluate(&traj, &rel).expect("score");
        assert_eq!((e.used, e.missing), (3, 1));
        // e_t = [0, 0.1, 0]: mean 1/30, std sqrt(((1/30)^2 * 2 + (0.1 - 1/30)^2) / 3).
        let m: f64 = 0.1 / 3.0;
        let s = ((2.0 * m * m + (0.1 - m).powi(2)) / 3.0).sqrt();
        assert!(
            (e.trans_mean_m - m).abs() < 1e-12 && (e.trans_std_m - s).abs() < 1e-12,
            "{e:?}"
        );
        // e_r = [0, 0, 2] degrees.
        let m: f64 = 2.0 / 3.0;
        let s = ((2.0 * m * m + (2.0 - m).powi(2)) / 3.0).sqrt();
        assert!(
            (e.rot_mean_deg - m).abs() < 1e-9 && (e.rot_std_deg - s).abs() < 1e-9,
            "{e:?}"
        );
    }

    #[test]
    fn gap_filter() {
        let traj = vec![
            (0, Pose2::default()),
            (
                1_000_000,
                Pose2 {
                    x: 1.0,
                    ..Default::default()
                },
            ),
            (
                100_000_000,
                Pose2 {
                    x: 3.0,
                    ..Default::default()
                },
            ),
        ];
        let rel = [
            Relation {
                t1_us: 0,
                t2_us: 1_000_000,
                x: 1.0,
                y: 0.0,
                yaw: 0.0,
            },
            Relation {
                t1_us: 0,
                t2_us: 100_000_000,
                x: 2.0,
                y: 0.0,
                yaw: 0.0,
            },
        ];
        let all = evaluate(&traj, &rel).expect("all");
        assert!((all.trans_mean_m - 0.5).abs() < 1e-12);
        let local = evaluate_within(&traj, &rel, Some(10_000_000)).expect("local");
        assert_eq!(local.used, 1);
        assert!(local.trans_mean_m < 1e-12);
    }

    #[test]
    fn relation_in_the_frame_of_t1() {
        // The robot faces north; moving 1 m north is x = 1 in its own frame.
        let traj = vec![
            (
                0,
                Pose2 {
                    x: 5.0,
                    y: 5.0,
                    yaw: std::f64::consts::FRAC_PI_2,
                },
            ),
            (
                1,
                Pose2 {
                    x: 5.0,
                    y: 6.0,
                    yaw: std::f64::consts::FRAC_PI_2,
                },
            ),
        ];
        let rel = [Relation {
            t1_us: 0,
            t2_us: 1,
            x: 1.0,
            y: 0.0,
            yaw: 0.0,
        }];
        let e = evaluate(&traj, &rel).expect("score");
        assert!(e.trans_mean_m < 1e-12 && e.rot_mean_deg < 1e-12, "{e:?}");
    }

    #[test]
    fn errors() {
        let e = parse_relations("1 2 3\n", Path::new("r.rel"))
            .expect_err("short")
            .to_string();
        assert!(e.contains("r.rel:1") && e.contains("8 fields"), "{e}");
        let e = parse_relations("\n1 2 3 4 5 6 7 yaw\n", Path::new("r.rel"))
            .expect_err("nan")
            .to_string();
        assert!(e.contains("r.rel:2") && e.contains("yaw"), "{e}");
        assert!(matches!(
            evaluate(
                &[],
                &[Relation {
                    t1_us: 0,
                    t2_us: 1,
                    x: 0.0,
                    y: 0.0,
                    yaw: 0.0
                }]
            ),
            Err(EvalError::NothingToScore { missing: 1 })
        ));
    }
}
