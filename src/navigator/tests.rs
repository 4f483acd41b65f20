//! Tests of the navigator step, including a small closed loop in a world of circles.

use super::*;
use crate::msg::ScanSample;
use crate::policy::{ReactiveBaseline, ScriptedPolicy};
use crate::time::Timestamp;
use std::f64::consts::{PI, TAU};

/// A circular obstacle (pole, tree) in the map frame.
#[derive(Copy, Clone, Debug)]
struct Circle {
    x: f64,
    y: f64,
    r: f64,
}

/// An ideal 360-sample revolution from `(px, py)` with heading `yaw`, ranges computed
/// analytically against the circles; beyond `max_range` there is no return (0).
fn scan_of(circles: &[Circle], px: f64, py: f64, yaw: f64, max_range: f64) -> Scan {
    scan_yawing(circles, px, py, yaw, 0.0, max_range)
}

/// As [`scan_of`], for a vehicle yawing at `yaw_rate` whose heading is `yaw` at the state's
/// attitude time (180 ms after the scan's stamp; sample `k` is taken `k · 0.5 ms` after it).
fn scan_yawing(
    circles: &[Circle],
    px: f64,
    py: f64,
    yaw: f64,
    yaw_rate: f64,
    max_range: f64,
) -> Scan {
    let samples = (0..360)
        .map(|k| {
            let sensor = k as f64 * TAU / 360.0;
            let heading = yaw + yaw_rate * (k as f64 * 500e-6 - 0.18);
            let (uy, ux) = (heading + sensor).sin_cos();
            let mut best = f64::INFINITY;
            for c in circles {
                // |p + t·u - c|² = r²  =>  t² + 2bt + q = 0
                let (ox, oy) = (px - c.x, py - c.y);
                let b = ux * ox + uy * oy;
                let q = ox * ox + oy * oy - c.r * c.r;
                let disc = b * b - q;
                if disc >= 0.0 {
                    let t = -b - disc.sqrt();
                    if t > 0.0 && t < best {
                        best = t;
                    }
                }
            }
            ScanSample {
                angle_rad: sensor as f32,
                range_m: if best <= max_range { best as f32 } else { 0.0 },
                quality: 47,
                offset_us: k * 500,
            }
        })
        .collect();
    Scan {
        stamp: Timestamp(1_000_000),
        samples,
    }
}

fn state_at(x: f64, y: f64, z: f64, yaw: f64) -> VehicleState {
    VehicleState {
        stamp: Timestamp(1_180_000),
        attitude_at: Some(Timestamp(1_180_000)),
        position: Vector3::new(x, y, z),
        yaw,
        ..Default::default()
    }
}

fn baseline_nav(opts: NavigatorOptions) -> Navigator {
    Navigator::new(opts, Box::new(ReactiveBaseline::default())).expect("valid options")
}

fn setpoint_pos(d: &NavDecision) -> (Vector3<f64>, f64) {
    match d.setpoint {
        Setpoint::Position { position, yaw } => (position, yaw),
        Setpoint::Velocity { .. } => panic!("the navigator only makes position setpoints"),
    }
}

#[test]
fn options_defaults_validate_and_parse() {
    // GIVEN the defaults THEN they validate and match the documented values
    let o = NavigatorOptions::default();
    assert!(o.validate().is_ok());
    assert_eq!(
        (o.step_m, o.det_range_m, o.min_range_m, o.reach_radius_m),
        (1.0, 5.0, 0.15, 1.0)
    );
    // AND a partial TOML fills the rest with defaults, unknown keys are rejected
    let o: NavigatorOptions = toml::from_str("step_m = 0.5\ndet_range_m = 6.0").expect("parses");
    assert_eq!((o.step_m, o.det_range_m, o.reach_radius_m), (0.5, 6.0, 1.0));
    assert!(toml::from_str::<NavigatorOptions>("stepm = 1.0").is_err());
    // AND out-of-range values are refused by name
    for bad in [
        NavigatorOptions {
            step_m: 0.0,
            ..Default::default()
        },
        NavigatorOptions {
            det_range_m: 1.0,
            ..Default::default()
        },
        NavigatorOptions {
            min_range_m: 6.0,
            ..Default::default()
        },
        NavigatorOptions {
            reach_radius_m: f64::NAN,
            ..Default::default()
        },
        NavigatorOptions {
            ground_min_depression_deg: 90.0,
            ..Default::default()
        },
    ] {
        let e = Navigator::new(bad, Box::new(ReactiveBaseline::default())).expect_err("invalid");
        assert!(e.to_string().contains("out of range"), "{e}");
    }
}

#[test]
fn setpoint_is_position_plus_step_times_delta_at_target_altitude_yaw_held() {
    // GIVEN a scripted policy that plays east, north-east, south-west, and step 0.5 m
    let script = ScriptedPolicy::new(vec![Action::ALL[1], Action::ALL[2], Action::ALL[6]])
        .expect("non-empty");
    let opts = NavigatorOptions {
        step_m: 0.5,
        ..Default::default()
    };
    let mut nav = Navigator::new(opts, Box::new(script)).expect("valid");
    nav.set_target(Vector3::new(20.0, 2.0, 5.0));
    let st = state_at(1.0, 2.0, 3.0, 0.7);
    let scan = scan_of(&[], 1.0, 2.0, 0.7, 12.0);
    // WHEN it steps three times from the same state
    let want = [(1.5, 2.0), (1.5, 2.5), (0.5, 1.5)];
    for (k, (wx, wy)) in want.into_iter().enumerate() {
        let d = nav.step(&scan, &st);
        let (p, yaw) = setpoint_pos(&d);
        // THEN the setpoint is position + 0.5·delta, at the target's z, at the current yaw
        assert!(
            (p - Vector3::new(wx, wy, 5.0)).norm() < 1e-12,
            "step {k}: {p}"
        );
        assert_eq!(yaw, 0.7);
        assert_eq!(d.action, Action::ALL[[1, 2, 6][k]]);
        assert!(!d.final_approach && !d.reached);
        // AND the observation is target - position and the empty world reads det_range
        assert_eq!(d.observation.direction, [19.0, 0.0, 2.0]);
        assert_eq!(d.observation.sectors, [5.0; 8]);
        assert!((d.distance_to_target - 19.0).abs() < 1e-12);
    }
}

#[test]
fn close_target_with_clear_line_is_the_setpoint_itself() {
    // GIVEN the target 0.6 m north-east of the vehicle, nothing around
    let mut nav = baseline_nav(NavigatorOptions::default());
    let t = Vector3::new(5.0 + 0.6 * 0.6, 5.0 + 0.6 * 0.8, 4.0);
    nav.set_target(t);
    let st = state_at(5.0, 5.0, 4.0, 1.0);
    let d = nav.step(&scan_of(&[], 5.0, 5.0, 1.0, 12.0), &st);
    // THEN the setpoint is the target and it is reached (within 1 m)
    assert_eq!(setpoint_pos(&d).0, t);
    assert!(d.final_approach && d.reached);
    assert!((d.distance_to_target - 0.6).abs() < 1e-12);
}

#[test]
fn look_ahead_point_in_the_open_is_flown_straight_and_not_past_a_pole() {
    // GIVEN the route's look-ahead point 4 m east (a mission's 3 m look-ahead and more), and
    // the default options (approach_m 5)
    let t = Vector3::new(14.0, 0.0, 2.0);
    let st = state_at(10.0, 0.0, 2.0, 0.0);
    let mut nav = baseline_nav(NavigatorOptions::default());
    nav.set_target(t);
    // WHEN nothing is near the line, THEN the setpoint is the point itself
    let d = nav.step(&scan_of(&[], 10.0, 0.0, 0.0, 12.0), &st);
    assert!(d.final_approach && !d.reached);
    assert_eq!(setpoint_pos(&d).0, t);
    // WHEN a pole stands on the line 2.5 m ahead, THEN it steps one move instead
    let pole = Circle {
        x: 12.5,
        y: 0.0,
        r: 0.1,
    };
    let mut nav = baseline_nav(NavigatorOptions::default());
    nav.set_target(t);
    let d = nav.step(&scan_of(&[pole], 10.0, 0.0, 0.0, 12.0), &st);
    assert!(!d.final_approach);
    let (p, _) = setpoint_pos(&d);
    assert!(
        (p - Vector3::new(10.0, 0.0, 2.0)).norm() <= 1.0 + 1e-9,
        "{p}"
    );
    // AND with the trainer's 2 m approach the open-field point is the policy's to fly
    let mut nav = baseline_nav(NavigatorOptions {
        approach_m: crate::rl::env::TRAINED_APPROACH_M,
        ..Default::default()
    });
    nav.set_target(t);
    assert!(
        !nav.step(&scan_of(&[], 10.0, 0.0, 0.0, 12.0), &st)
            .final_approach
    );
}

#[test]
fn close_target_behind_an_obstacle_is_not_flown_to() {
    // GIVEN the target 0.8 m east and a pole whose face is 1.0 m east (< 0.8 + 0.5 margin)
    let pole = Circle {
        x: 11.3,
        y: 0.0,
        r: 0.3,
    };
    let mut nav = baseline_nav(NavigatorOptions::default());
    nav.set_target(Vector3::new(10.8, 0.0, 2.0));
    let st = state_at(10.0, 0.0, 2.0, 0.0);
    let d = nav.step(&scan_of(&[pole], 10.0, 0.0, 0.0, 12.0), &st);
    // THEN the navigator does not aim at the target; it steps along the action instead
    assert!(!d.final_approach);
    assert!(d.reached, "0.8 m is inside the 1 m reach radius");
    assert!((d.raw_sectors[1] - 1.0).abs() < 1e-3, "{:?}", d.raw_sectors);
    let (p, _) = setpoint_pos(&d);
    let (dx, dy) = d.action.delta();
    assert!((p - Vector3::new(10.0 + dx, dy, 2.0)).norm() < 1e-12);
    assert_ne!(d.action.index(), 1, "not into the pole");
}

#[test]
fn no_target_holds_position() {
    // GIVEN no target set and a wall-like pole 0.5 m east
    let mut nav = baseline_nav(NavigatorOptions::default());
    let st = state_at(3.0, 4.0, 2.0, 0.0);
    let d = nav.step(
        &scan_of(
            &[Circle {
                x: 3.8,
                y: 4.0,
                r: 0.3,
            }],
            3.0,
            4.0,
            0.0,
            12.0,
        ),
        &st,
    );
    // THEN the setpoint is the current position, reached
    assert_eq!(setpoint_pos(&d).0, Vector3::new(3.0, 4.0, 2.0));
    assert!(d.reached && d.final_approach);
    assert_eq!(nav.target(), None);
}

#[test]
fn sectors_follow_the_map_frame_whatever_the_heading() {
    // GIVEN a pole 2 m north of the vehicle, seen with four different headings
    let pole = Circle {
        x: 0.0,
        y: 2.3,
        r: 0.3,
    };
    for yaw in [0.0, 1.0, PI, -2.5] {
        let mut nav = baseline_nav(NavigatorOptions::default());
        nav.set_target(Vector3::new(10.0, 0.0, 1.0));
        let d = nav.step(
            &scan_of(&[pole], 0.0, 0.0, yaw, 12.0),
            &state_at(0.0, 0.0, 1.0, yaw),
        );
        // THEN sector 3 (north, action [0,1]) reads 2 m and the south sectors are empty
        assert!(
            (d.raw_sectors[3] - 2.0).abs() < 0.01,
            "yaw {yaw}: {:?}",
            d.raw_sectors
        );
        assert_eq!(d.raw_sectors[7], 5.0);
    }
}

#[test]
fn filter_suppresses_a_one_scan_spike_and_trust_guard_reports_close_obstacles() {
    // GIVEN a clear scan, then a scan with a spurious return at 3 m east, then a clear scan
    let mut nav = baseline_nav(NavigatorOptions::default());
    nav.set_target(Vector3::new(10.0, 0.0, 1.0));
    let st = state_at(0.0, 0.0, 1.0, 0.0);
    let clear = scan_of(&[], 0.0, 0.0, 0.0, 12.0);
    let mut spike = clear.clone();
    spike.samples[0].range_m = 3.0;
    nav.step(&clear, &st);
    let d = nav.step(&spike, &st);
    // THEN the raw sector sees 3 m, the observation last - 1 = 4 m, and the drone goes east
    assert_eq!(d.raw_sectors[1], 3.0);
    assert_eq!(d.observation.sectors[1], 4.0);
    assert_eq!(d.action.index(), 1);
    // WHEN a pole suddenly appears 1 m east (a sudden drop to within 1.5 m)
    let near = scan_of(
        &[Circle {
            x: 1.3,
            y: 0.0,
            r: 0.3,
        }],
        0.0,
        0.0,
        0.0,
        12.0,
    );
    let d = nav.step(&near, &st);
    // THEN the trust guard reports the raw 1 m and the baseline does not go east
    assert!((d.observation.sectors[1] - 1.0).abs() < 1e-3);
    assert_ne!(d.action.index(), 1);
    // AND with the guard off, the paper's filter alone would have hidden it
    let mut paper = baseline_nav(NavigatorOptions {
        trust_raw_below_m: 0.0,
        ..Default::default()
    });
    paper.set_target(Vector3::new(10.0, 0.0, 1.0));
    paper.step(&clear, &st);
    let d = paper.step(&near, &st);
    assert_eq!(d.observation.sectors[1], 4.0);
    // AND reset makes the next scan pass through
    nav.reset();
    let d = nav.step(&spike, &st);
    assert_eq!(d.observation.sectors[1], 3.0);
}

#[test]
fn tilted_scan_ground_hits_do_not_block() {
    // GIVEN the drone 1 m up, pitched 20° nose down, the front beams hitting flat ground
    let mut scan = scan_of(&[], 0.0, 0.0, 0.0, 12.0);
    let p = 20f64.to_radians();
    for s in scan.samples.iter_mut() {
        let down = p * (s.angle_rad as f64).cos(); // depression of this beam (small-angle)
        if down > 0.02 {
            s.range_m = (1.0 / down.sin()) as f32;
        }
    }
    let mut st = state_at(0.0, 0.0, 1.0, 0.0);
    st.pitch = p;
    let mut nav = baseline_nav(NavigatorOptions::default());
    nav.set_target(Vector3::new(10.0, 0.0, 1.0));
    let d = nav.step(&scan, &st);
    // THEN the ground hits are dropped, the way east is open
    assert!(d.level_stats.ground > 100, "{:?}", d.level_stats);
    assert_eq!(d.raw_sectors[1], 5.0);
    assert_eq!(d.action.index(), 1);
    // AND without ground rejection the same scan blocks the way east
    let mut blind = baseline_nav(NavigatorOptions {
        ground_reject: false,
        ..Default::default()
    });
    blind.set_target(Vector3::new(10.0, 0.0, 1.0));
    let d = blind.step(&scan, &st);
    assert!(d.raw_sectors[1] < 3.0);
}

/// Result of one closed-loop run.
struct Run {
    reached: bool,
    steps: usize,
    min_clearance: f64,
    path: Vec<(f64, f64)>,
}

/// A point mass that jumps to each setpoint, in a world of circles.
fn closed_loop(circles: &[Circle], start: (f64, f64), target: (f64, f64), yaw: f64) -> Run {
    let mut nav = baseline_nav(NavigatorOptions::default());
    nav.set_target(Vector3::new(target.0, target.1, 3.0));
    let (mut x, mut y) = start;
    let mut min_clearance = f64::INFINITY;
    let mut path = vec![(x, y)];
    for steps in 0..200 {
        let d = nav.step(
            &scan_of(circles, x, y, yaw, 12.0),
            &state_at(x, y, 3.0, yaw),
        );
        if d.reached && d.final_approach {
            return Run {
                reached: true,
                steps,
                min_clearance,
                path,
            };
        }
        let (p, held_yaw) = setpoint_pos(&d);
        assert_eq!(held_yaw, yaw);
        // Clearance along the straight segment to the setpoint (sampled finely).
        for k in 0..=20 {
            let f = k as f64 / 20.0;
            let (sx, sy) = (x + f * (p.x - x), y + f * (p.y - y));
            for c in circles {
                min_clearance = min_clearance.min((sx - c.x).hypot(sy - c.y) - c.r);
            }
        }
        (x, y) = (p.x, p.y);
        path.push((x, y));
    }
    Run {
        reached: false,
        steps: 200,
        min_clearance,
        path,
    }
}

#[test]
fn closed_loop_reaches_a_target_behind_an_obstacle() {
    // GIVEN a 1.5 m pole straight between start and target
    let pole = [Circle {
        x: 6.0,
        y: 0.0,
        r: 1.5,
    }];
    for yaw in [0.0, 0.8, -2.0] {
        // WHEN the baseline flies the loop
        let run = closed_loop(&pole, (0.0, 0.0), (12.0, 0.0), yaw);
        // THEN it arrives, without touching the pole (0.3 m body radius), in a sensible time
        assert!(run.reached, "yaw {yaw}: {:?}", run.path);
        assert!(
            run.min_clearance > 0.3,
            "yaw {yaw}: clearance {} {:?}",
            run.min_clearance,
            run.path
        );
        assert!(run.steps < 30, "yaw {yaw}: {} steps", run.steps);
        // AND it did go around: the path left the straight line
        assert!(run.path.iter().any(|&(_, y)| y.abs() > 1.5));
    }
}

#[test]
fn closed_loop_threads_a_field_of_poles() {
    // GIVEN a seeded random field of poles between start and target (start and target kept free)
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut reached = 0;
    for _ in 0..10 {
        let mut poles = Vec::new();
        while poles.len() < 6 {
            let c = Circle {
                x: rng.random_range(3.0..13.0),
                y: rng.random_range(-4.0..4.0),
                r: rng.random_range(0.2..0.8),
            };
            let far = |px: f64, py: f64| (c.x - px).hypot(c.y - py) > c.r + 2.0;
            let apart = poles
                .iter()
                .all(|o: &Circle| (o.x - c.x).hypot(o.y - c.y) > o.r + c.r + 2.5);
            if far(0.0, 0.0) && far(16.0, 0.0) && apart {
                poles.push(c);
            }
        }
        let run = closed_loop(&poles, (0.0, 0.0), (16.0, 0.0), 0.0);
        // THEN it never touches a pole, and it gets through most fields
        assert!(
            run.min_clearance > 0.3,
            "{poles:?}: {} {:?}",
            run.min_clearance,
            run.path
        );
        reached += run.reached as usize;
    }
    assert!(reached >= 8, "reached {reached}/10");
}

#[test]
fn deskew_puts_a_pole_in_its_sector_while_yawing() {
    // GIVEN the vehicle yawing at 6 rad/s (a fast spin; heading 0 at the attitude's time, 180 ms
    // into the revolution) and a pole 2 m due north, which the sensor sees at about 130° because
    // the vehicle had turned 40° less when those samples were taken
    let pole = Circle {
        x: 0.0,
        y: 2.3,
        r: 0.3,
    };
    let scan = scan_yawing(&[pole], 0.0, 0.0, 0.0, 6.0, 12.0);
    let mut st = state_at(0.0, 0.0, 1.0, 0.0);
    st.yaw_rate = 6.0;
    // WHEN deskewed THEN the pole is in the north sector (3)
    let mut nav = baseline_nav(NavigatorOptions::default());
    let d = nav.step(&scan, &st);
    assert!((d.raw_sectors[3] - 2.0).abs() < 0.02, "{:?}", d.raw_sectors);
    assert_eq!(d.raw_sectors[4], 5.0);
    // AND without deskew it lands in the north-west sector (4) instead
    let mut skewed = baseline_nav(NavigatorOptions {
        deskew: false,
        ..Default::default()
    });
    let d = skewed.step(&scan, &st);
    assert!(d.raw_sectors[4] < 2.1, "{:?}", d.raw_sectors);
    assert_eq!(d.raw_sectors[3], 5.0);
}

/// A policy whose preferences are fixed scores (to drive the shield).
struct Scores([f32; ACTIONS]);
impl Policy for Scores {
    fn name(&self) -> &str {
        "scores"
    }
    fn act(&mut self, _obs: &Observation) -> Action {
        panic!("the shield must ask for preferences, not act")
    }
    fn preferences(&mut self, _obs: &Observation) -> [f32; ACTIONS] {
        self.0
    }
}

#[test]
fn shield_replaces_a_move_into_a_close_pole_and_holds_when_boxed_in() {
    // GIVEN a policy that prefers east (action 1), then north-east (2), and a pole 0.8 m east
    let pole = [Circle {
        x: 0.8 + 0.1,
        y: 0.0,
        r: 0.1,
    }];
    let mut prefs = [0.0; ACTIONS];
    prefs[1] = 3.0;
    prefs[2] = 2.0;
    // (a 0.5 m swept disc: the default 0.7 m one would exclude north-east too)
    let narrow = NavigatorOptions {
        shield_corridor_m: 0.5,
        ..Default::default()
    };
    let mut nav = Navigator::new(narrow, Box::new(Scores(prefs))).unwrap();
    nav.set_target(Vector3::new(10.0, 0.0, 2.0));
    // WHEN it steps
    let d = nav.step(
        &scan_of(&pole, 0.0, 0.0, 0.0, 12.0),
        &state_at(0.0, 0.0, 2.0, 0.0),
    );
    // THEN east is excluded and the next preference is flown
    assert_eq!(d.shield, ShieldVerdict::Replaced);
    assert_eq!(d.action.index(), 2);
    let (p, _) = setpoint_pos(&d);
    assert!((p - Vector3::new(1.0, 1.0, 2.0)).norm() < 1e-9);

    // GIVEN a ring of poles 0.6 m away in every sector
    let ring: Vec<Circle> = (0..16)
        .map(|k| {
            let a = k as f64 * TAU / 16.0;
            Circle {
                x: 0.7 * a.cos(),
                y: 0.7 * a.sin(),
                r: 0.1,
            }
        })
        .collect();
    let mut nav = Navigator::new(NavigatorOptions::default(), Box::new(Scores(prefs))).unwrap();
    nav.set_target(Vector3::new(10.0, 0.0, 2.0));
    let d = nav.step(
        &scan_of(&ring, 0.0, 0.0, 0.0, 12.0),
        &state_at(0.0, 0.0, 2.0, 0.0),
    );
    // THEN every move is excluded and the setpoint holds position
    assert_eq!(d.shield, ShieldVerdict::Held);
    let (p, _) = setpoint_pos(&d);
    assert!((p - Vector3::new(0.0, 0.0, 2.0)).norm() < 1e-9);

    // AND with the shield off the policy's act() is used (Scores panics on act: use the baseline)
    let opts = NavigatorOptions {
        shield_m: 0.0,
        ..Default::default()
    };
    let mut nav = baseline_nav(opts);
    nav.set_target(Vector3::new(10.0, 0.0, 2.0));
    let d = nav.step(
        &scan_of(&[], 0.0, 0.0, 0.0, 12.0),
        &state_at(0.0, 0.0, 2.0, 0.0),
    );
    assert_eq!(d.shield, ShieldVerdict::Off);
}

#[test]
fn squeeze_mode_passes_a_gap_the_full_corridor_excludes() {
    // GIVEN a policy that prefers east and a 0.9 m gap between two poles 0.7 m east
    // (pole centres 0.55 m either side of the move, radius 0.1)
    let gap = [
        Circle {
            x: 0.7,
            y: 0.55,
            r: 0.1,
        },
        Circle {
            x: 0.7,
            y: -0.55,
            r: 0.1,
        },
    ];
    let mut prefs = [0.0; ACTIONS];
    prefs[1] = 3.0;
    let scan = scan_of(&gap, 0.0, 0.0, 0.0, 12.0);
    let st = state_at(0.0, 0.0, 2.0, 0.0);
    let mut nav = Navigator::new(NavigatorOptions::default(), Box::new(Scores(prefs))).unwrap();
    nav.set_target(Vector3::new(10.0, 0.0, 2.0));
    // WHEN it steps with the full corridor THEN east is excluded
    let d = nav.step(&scan, &st);
    assert_ne!(d.action.index(), 1, "{:?}", d.shield);
    // WHEN squeeze mode is on (0.35 m disc) THEN east is flown
    nav.set_squeeze(true);
    assert!(nav.squeeze());
    let d = nav.step(&scan, &st);
    assert_eq!((d.action.index(), d.shield), (1, ShieldVerdict::Passed));
    // AND off again, the full corridor is back
    nav.set_squeeze(false);
    assert_ne!(nav.step(&scan, &st).action.index(), 1);
    // GIVEN a pole 0.8 m east and squeeze mode with the sector threshold at 0.7 m (the disc
    // off, to judge by the sector alone)
    let pole = [Circle {
        x: 0.9,
        y: 0.0,
        r: 0.1,
    }];
    let opts = NavigatorOptions {
        squeeze_corridor_m: 0.0,
        squeeze_shield_m: 0.7,
        ..Default::default()
    };
    let mut nav = Navigator::new(opts, Box::new(Scores(prefs))).unwrap();
    nav.set_target(Vector3::new(10.0, 0.0, 2.0));
    let scan = scan_of(&pole, 0.0, 0.0, 0.0, 12.0);
    // THEN east is excluded normally and flown in squeeze mode
    assert_ne!(nav.step(&scan, &st).action.index(), 1);
    nav.set_squeeze(true);
    assert_eq!(nav.step(&scan, &st).action.index(), 1);
    // AND a squeeze disc wider than the corridor, or a squeeze threshold above the shield's,
    // is refused by name
    let wide = NavigatorOptions {
        squeeze_corridor_m: 0.8,
        ..Default::default()
    };
    let high = NavigatorOptions {
        squeeze_shield_m: 1.5,
        ..Default::default()
    };
    for (bad, name) in [(wide, "squeeze_corridor_m"), (high, "squeeze_shield_m")] {
        match bad.validate() {
            Err(NavigatorError::OutOfRange { field, .. }) => assert_eq!(field, name),
            other => panic!("{name}: {other:?}"),
        }
    }
}

proptest::proptest! {
    /// The shield never picks a move into a sector below its threshold, and holds only when
    /// every sector is below it.
    #[test]
    fn shield_never_moves_into_a_close_sector(
        prefs in proptest::array::uniform8(-10.0f32..10.0),
        raw in proptest::array::uniform8(0.0f32..5.0),
        filtered in proptest::array::uniform8(0.0f32..5.0),
        corridor in proptest::array::uniform8(0.0f32..5.0),
        shield in 0.1f32..4.0,
    ) {
        let percept = Percept {
            observation: Observation { direction: [5.0, 0.0, 0.0], sectors: filtered },
            raw_sectors: raw,
            filtered_sectors: filtered,
            level_stats: LevelStats::default(),
            corridor_m: corridor,
        };
        let raw: [f32; ACTIONS] = std::array::from_fn(|i| raw[i].min(corridor[i]));
        let (allowed, first) = shield_choice(&prefs, &percept, shield);
        let best = (0..ACTIONS).fold(0, |b, i| if prefs[i] > prefs[b] { i } else { b });
        proptest::prop_assert_eq!(first.index(), best);
        match allowed {
            Some(a) => {
                proptest::prop_assert!(raw[a.index()].min(filtered[a.index()]) >= shield);
                // the best allowed: no allowed action scores higher
                for i in 0..ACTIONS {
                    if raw[i].min(filtered[i]) >= shield {
                        proptest::prop_assert!(prefs[i] <= prefs[a.index()]);
                    }
                }
            }
            None => {
                for i in 0..ACTIONS {
                    proptest::prop_assert!(raw[i].min(filtered[i]) < shield);
                }
            }
        }
    }
}

#[test]
fn corridor_clearance_sweeps_the_disc_in_the_map_frame() {
    // GIVEN one return 0.5 m east and 0.3 m north of the vehicle (31° off east: outside the
    // east sector), seen from a vehicle facing north (heading-frame bearing 31° - 90°)
    let (x, y) = (0.5f64, 0.3f64);
    let yaw = PI / 2.0;
    let bearing = (y.atan2(x) - yaw).rem_euclid(TAU);
    let returns = [LevelSample {
        bearing_rad: bearing as f32,
        range_m: x.hypot(y) as f32,
    }];
    // WHEN the corridor of radius 0.4 is swept along each move
    let c = corridor_clearance(&returns, yaw, [0.0, 0.0], 0.4, 0.15, 5.0);
    // THEN east is blocked where the disc touches: 0.5 - sqrt(0.4² - 0.3²)
    let want = 0.5 - (0.16f64 - 0.09).sqrt();
    assert!((f64::from(c[1]) - want).abs() < 1e-5, "{c:?}");
    // AND north-east (the return's own sector) too, while west, south and north are free
    // (north: the return is 0.5 m to the side, outside the disc)
    assert!(c[2] < 0.3, "{c:?}");
    for a in [3, 5, 6, 7] {
        assert_eq!(c[a], 5.0, "action {a}: {c:?}");
    }
    // AND the airframe's own returns and a zero radius block nothing
    let own = [LevelSample {
        bearing_rad: 0.0,
        range_m: 0.1,
    }];
    assert_eq!(
        corridor_clearance(&own, 0.0, [0.0, 0.0], 0.4, 0.15, 5.0),
        [5.0; ACTIONS]
    );
    assert_eq!(
        corridor_clearance(&returns, yaw, [0.0, 0.0], 0.0, 0.15, 5.0),
        [5.0; ACTIONS]
    );
}

#[test]
fn the_corridor_is_swept_from_where_the_velocity_carries_the_vehicle() {
    // GIVEN a return 0.8 m east and 0.5 m north of a vehicle facing east
    let (x, y) = (0.8f64, 0.5f64);
    let returns = [LevelSample {
        bearing_rad: y.atan2(x) as f32,
        range_m: x.hypot(y) as f32,
    }];
    let north = Action::ALL
        .iter()
        .position(|a| (a.bearing() - PI / 2.0).abs() < 1e-9)
        .unwrap();
    // WHEN the vehicle hovers, a northward move passes 0.8 m from it: free
    let still = corridor_clearance(&returns, 0.0, [0.0, 0.0], 0.4, 0.15, 5.0);
    assert_eq!(still[north], 5.0, "{still:?}");
    // WHEN it slides east so that it will be 0.5 m further on, the same move passes 0.3 m
    // from the return: the disc touches it after 0.5 - sqrt(0.4² - 0.3²)
    let sliding = corridor_clearance(&returns, 0.0, [0.5, 0.0], 0.4, 0.15, 5.0);
    let want = 0.5 - (0.16f64 - 0.09).sqrt();
    assert!(
        (f64::from(sliding[north]) - want).abs() < 1e-5,
        "{sliding:?}"
    );
    // AND the same holds for a vehicle facing north (the lead is map-frame)
    let yaw = PI / 2.0;
    let facing_north = [LevelSample {
        bearing_rad: (y.atan2(x) - yaw) as f32,
        range_m: x.hypot(y) as f32,
    }];
    let turned = corridor_clearance(&facing_north, yaw, [0.5, 0.0], 0.4, 0.15, 5.0);
    assert!((turned[north] - sliding[north]).abs() < 1e-5, "{turned:?}");
}
