//! The SITL survey: relax flies a circuit of the arena in mapping mode; the SITL's ground truth
//! scores the map (precision and recall of occupied cells) and the mapper's trajectory (ATE).

mod common;

use relax::config::Config;
use relax::flight::Flight;
use relax::mapping::live::SaveReason;
use relax::sim::lockstep::{Fault, LockstepOptions, run_mission};
use relax::sim::pilot::{PilotEyes, PilotPhase, PilotPlan};
use relax::sim::px4::NavMode;
use relax::sim::scenario::Scenario;
use relax::sim::survey::{
    SCAN_MIDDLE_US, arena_survey, ate_rms, score_map, score_survey, survey_heading_error,
};

#[test]
fn arena_survey_builds_an_accurate_map() {
    // The survey `relax bench slam` scores, with switches for experiments.
    let (mut sc, mut cfg, mut opts) = arena_survey();
    // RELAX_SURVEY_LIDAR: the lidar's noise as LidarNoise JSON (experiments).
    if let Ok(j) = std::env::var("RELAX_SURVEY_LIDAR") {
        sc.lidar = serde_json::from_str(&j).expect("RELAX_SURVEY_LIDAR is LidarNoise JSON");
    }
    // Experiments (not the test's configuration): switch pieces off.
    if std::env::var_os("RELAX_SURVEY_NO_LOOPS").is_some() {
        cfg.mapping.slam.loop_closure.enabled = false;
    }
    if std::env::var_os("RELAX_SURVEY_NO_HEADING").is_some() {
        cfg.mapping.heading_sigma_rad = 0.0;
    }
    if std::env::var_os("RELAX_SURVEY_NO_DESKEW").is_some() {
        cfg.mapping.deskew_translation = false;
    }
    // RELAX_SURVEY_MAPPING: a whole `[mapping]` section as JSON (tuning experiments).
    if let Ok(j) = std::env::var("RELAX_SURVEY_MAPPING") {
        cfg.mapping = serde_json::from_str(&j).expect("RELAX_SURVEY_MAPPING is [mapping] JSON");
    }
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    if let Ok(j) = std::env::var("RELAX_SURVEY_PX4SIM") {
        opts.px4_sim = serde_json::from_str(&j).expect("RELAX_SURVEY_PX4SIM is Px4Sim JSON");
    }
    // RELAX_SURVEY_SEED: another seed (one seed is a noisy yardstick; the bounds are seed 1's).
    let seed = std::env::var("RELAX_SURVEY_SEED")
        .map_or(1, |s| s.parse().expect("RELAX_SURVEY_SEED is an integer"));
    let run = run_mission(sc.clone(), seed, cfg, policy, None, &opts);
    assert!(run.report.collisions.is_empty(), "{}", run.report.summary());
    assert!(run.report.landed, "{}", run.report.summary());
    let survey = score_survey(&sc, seed, &run).expect("mapping mode produces a map and a track");
    let (ate, online, score) = (survey.ate_m, survey.online_ate_m, survey.map);
    println!(
        "arena survey: {} scans, ATE RMS {:.3} m (online {:.3} m, aligned {:.3} m), map precision {:.3}, recall {:.3} ({} occupied, {} observed surface cells), loops {:?}, {}",
        run.map_trajectory.len(),
        ate,
        online,
        survey.ate_aligned_m,
        score.precision,
        score.recall,
        score.occupied_cells,
        score.observed_surface_cells,
        run.map_loop_stats,
        run.report.summary()
    );
    if std::env::var_os("RELAX_SURVEY_DEBUG").is_some() {
        // How much of the error is a rotation of the whole map about the start (PX4's heading
        // error at the first scan): the best rotation and the ATE after it.
        let (mut sc_, mut ss_) = (0.0, 0.0);
        let mut rot = Vec::new();
        for (t, p) in &run.map_trajectory {
            let tq = *t + std::time::Duration::from_micros(SCAN_MIDDLE_US as u64);
            let k = run.truth.partition_point(|(tt, _)| *tt <= tq);
            if let Some((_, q)) = run.truth.get(k) {
                sc_ += p.x * q.x + p.y * q.y;
                ss_ += q.x * p.y - q.y * p.x;
                rot.push((*p, *q));
            }
        }
        let a = ss_.atan2(sc_);
        let (s_, c_) = (-a).sin_cos();
        let e2: f64 = rot
            .iter()
            .map(|(p, q)| (c_ * p.x - s_ * p.y - q.x).powi(2) + (s_ * p.x + c_ * p.y - q.y).powi(2))
            .sum();
        println!(
            "map rotated by {a:.4} rad against truth; ATE after undoing it {:.3} m",
            (e2 / rot.len().max(1) as f64).sqrt()
        );
        // The pose graph's constraints against the truth: sequential edges' length ratio, and
        // each loop closure's error (in the older keyframe's frame, and radially from the
        // middle of the flown area).
        if let Some((stamps, edges)) = &run.map_graph {
            let truth_at = |t: relax::time::Timestamp| {
                let tq = t + std::time::Duration::from_micros(SCAN_MIDDLE_US as u64);
                let k = run.truth.partition_point(|(tt, _)| *tt <= tq);
                run.truth.get(k).map(|(_, q)| *q)
            };
            let n = run.truth.len().max(1) as f64;
            let cx = run.truth.iter().map(|(_, q)| q.x).sum::<f64>() / n;
            let cy = run.truth.iter().map(|(_, q)| q.y).sum::<f64>() / n;
            let (mut zl, mut tl) = (0.0, 0.0);
            let mut loops = Vec::new();
            for e in edges {
                let (Some(a), Some(b)) = (truth_at(stamps[e.from]), truth_at(stamps[e.to])) else {
                    continue;
                };
                let (sa, ca) = a.yaw.sin_cos();
                let (dx, dy) = (b.x - a.x, b.y - a.y);
                let (tx, ty) = (ca * dx + sa * dy, -sa * dx + ca * dy);
                let (ex, ey) = (e.measurement.x - tx, e.measurement.y - ty);
                let eyaw = (e.measurement.yaw - (b.yaw - a.yaw) + std::f64::consts::PI)
                    .rem_euclid(std::f64::consts::TAU)
                    - std::f64::consts::PI;
                if e.to == e.from + 1 {
                    zl += e.measurement.x.hypot(e.measurement.y);
                    tl += tx.hypot(ty);
                } else {
                    // The error in the world, and its part along the outward radius at `b`.
                    let (wx, wy) = (ca * ex - sa * ey, sa * ex + ca * ey);
                    let (rx, ry) = (b.x - cx, b.y - cy);
                    let r = rx.hypot(ry).max(1e-9);
                    let radial = (wx * rx + wy * ry) / r;
                    loops.push((e.from, e.to, ex, ey, eyaw, radial, r));
                }
            }
            println!("sequential edges: length ratio {:.4}", zl / tl.max(1e-9));
            let m = loops.len().max(1) as f64;
            println!(
                "loop edges: {}, mean error ({:.4}, {:.4}) m {:.4} rad, mean radial {:.4} m",
                loops.len(),
                loops.iter().map(|l| l.2).sum::<f64>() / m,
                loops.iter().map(|l| l.3).sum::<f64>() / m,
                loops.iter().map(|l| l.4).sum::<f64>() / m,
                loops.iter().map(|l| l.5).sum::<f64>() / m
            );
            for l in &loops {
                println!(
                    "loop {} -> {}: error ({:.3}, {:.3}) m {:.4} rad, radial {:.3} m at r {:.1} m",
                    l.0, l.1, l.2, l.3, l.4, l.5, l.6
                );
            }
        }
        for off in (-300_000..=300_000).step_by(50_000) {
            let a = ate_rms(&run.truth, &run.map_trajectory, off).unwrap_or(f64::NAN);
            println!("offset {off} us: ATE {a:.3} m");
        }
        // Online pose against truth on the first minute (where the offset builds up).
        for (t, p) in run.map_online_trajectory.iter().take(400).step_by(4) {
            let tq = *t + std::time::Duration::from_micros(SCAN_MIDDLE_US as u64);
            let k = run.truth.partition_point(|(tt, _)| *tt <= tq);
            if let (Some((_, q)), Some((_, q0))) =
                (run.truth.get(k), run.truth.get(k.saturating_sub(5)))
            {
                let (vx, vy) = ((q.x - q0.x) / 0.1, (q.y - q0.y) / 0.1);
                println!(
                    "online t {:6.2} truth ({:7.2},{:7.2},{:6.3}) v ({:5.2},{:5.2}) err ({:6.3},{:6.3}) yaw err {:7.4}",
                    t.as_secs_f64(),
                    q.x,
                    q.y,
                    q.yaw,
                    vx,
                    vy,
                    p.x - q.x,
                    p.y - q.y,
                    (p.yaw - q.yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                        - std::f64::consts::PI
                );
            }
        }
        for (t, p) in run.map_trajectory.iter().step_by(40) {
            let k = run.truth.partition_point(|(tt, _)| {
                *tt <= *t + std::time::Duration::from_micros(SCAN_MIDDLE_US as u64)
            });
            if let Some((_, q)) = run.truth.get(k) {
                println!(
                    "t {:6.1} truth ({:7.2},{:7.2},{:6.3}) est ({:7.2},{:7.2},{:6.3}) err {:.3} m {:.4} rad",
                    t.as_secs_f64(),
                    q.x,
                    q.y,
                    q.yaw,
                    p.x,
                    p.y,
                    p.yaw,
                    ((p.x - q.x).powi(2) + (p.y - q.y).powi(2)).sqrt(),
                    (p.yaw - q.yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                        - std::f64::consts::PI
                );
            }
        }
    }
    // Regression bounds on today's figures (seed 1): ATE 0.178 m (online 0.277 m, aligned
    // 0.127 m), precision 0.675, recall 0.977, with the matcher's log-odds temperature 2 and
    // heading priors that share PX4's heading error over 60 s (each keyframe's error taken as
    // its own gave ATE 0.214 m, precision 0.569, recall 0.944). The heading priors act only at
    // loop closures: with an optimisation every 10 keyframes for them it was 0.334 m, 0.517
    // and 0.875 (seeds 1-6: 0.306 m, 0.545, 0.895). Free passes stop short of the returns and
    // translation deskew is on; without both: ATE 0.49 m, precision 0.48, recall 0.68. With a
    // noiseless lidar and PX4's heading exact (RELAX_SURVEY_LIDAR,
    // RELAX_SURVEY_PX4SIM='{"yaw_error_sigma_rad":0.0}') the ATE is 0.04 m; range noise and
    // the heading wander make the rest. The target is 5 cm.
    assert!(run.map_trajectory.len() > 300);
    assert!(ate < 0.25, "ATE {ate:.3} m");
    let loops = run.map_loop_stats.expect("mapping mode");
    assert!(loops.accepted >= 1, "the circuit closes: {loops:?}");
    assert!(score.precision > 0.6, "{score:?}");
    assert!(score.recall > 0.94, "{score:?}");
}

#[test]
fn arena_survey_flown_by_a_manual_pilot_is_mapped_and_saved_on_disarm() {
    // GIVEN relax in pure mapping mode: no mission target, so it flies nothing
    let mut sc = Scenario::builtin("arena").unwrap();
    sc.time_limit_s = 240.0;
    let mut cfg = Config::default();
    cfg.mission.target_m = None;
    cfg.mapping.enabled = true;
    cfg.mapping.slam.resolution_m = 0.05;
    // AND a pilot with a joystick flying the circuit in Position mode, by stick
    let plan = PilotPlan {
        waypoints: relax::sim::survey::ARENA_PILOT_CIRCUIT.to_vec(),
        altitude_m: sc.altitude,
        eyes: PilotEyes::Telemetry,
        ..PilotPlan::default()
    };
    let opts = LockstepOptions {
        px4_sim: survey_heading_error(),
        pilot: Some(plan),
        ..Default::default()
    };
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    let run = run_mission(sc.clone(), 1, cfg, policy, None, &opts);
    let notes = common::Notes::of(&run);
    // THEN the pilot flew the whole circuit and disarmed; relax never took control
    assert_eq!(run.pilot_phase, Some(PilotPhase::Done), "{notes:?}");
    assert!(run.report.collisions.is_empty(), "{}", run.report.summary());
    assert!(!(notes.any("Offboard") || notes.any("arming")), "{notes:?}");
    assert!(notes.any("no mission target"), "{notes:?}");
    // AND the map was handed out for saving on the disarm, and it is the final map
    assert_eq!(
        run.map_saves.last().map(|s| s.1),
        Some(SaveReason::Disarmed),
        "{:?}",
        run.map_saves
    );
    let saved = run.saved_map.as_ref().expect("a map was saved");
    let map = run.map.as_ref().expect("mapping mode produces a map");
    assert_eq!(saved, map);
    let ate =
        ate_rms(&run.truth, &run.map_trajectory, SCAN_MIDDLE_US).expect("trajectory overlaps");
    let online = ate_rms(&run.truth, &run.map_online_trajectory, SCAN_MIDDLE_US).expect("overlap");
    let score = score_map(&sc.world(1), saved, [sc.start.x, sc.start.y], 0.1);
    println!(
        "arena manual survey: {} scans, ATE RMS {:.3} m (online {:.3} m), map precision {:.3}, recall {:.3} ({} occupied, {} observed surface cells), loops {:?}, saves {:?}, {:.1} s, path {:.1} m",
        run.map_trajectory.len(),
        ate,
        online,
        score.precision,
        score.recall,
        score.occupied_cells,
        score.observed_surface_cells,
        run.map_loop_stats,
        run.map_saves,
        run.report.time_s,
        run.report.path_m,
    );
    // Measured (seed 1, PX4 heading error as in the Offboard survey, the vehicle holding its
    // heading in PX4's estimate as PX4 does): 793 scans, ATE 0.285 m (online 0.340 m),
    // precision 0.605, recall 0.904, 5 loop closures, saves at 34, 64, 94, 124 s
    // (checkpoints) and 152 s (disarm), 155 s and 135 m flown. Heading priors that took
    // each keyframe's heading error as its own held the map to PX4's wandering heading: ATE
    // 0.328 m, precision 0.548, recall 0.839. Regression bounds:
    assert!(run.map_trajectory.len() > 600);
    assert!(ate < 0.31, "ATE {ate:.3} m");
    assert!(run.map_loop_stats.expect("mapping mode").accepted >= 1);
    assert!(score.precision > 0.58, "{score:?}");
    assert!(score.recall > 0.88, "{score:?}");
}

#[test]
fn sigterm_to_a_passenger_in_flight_leaves_the_vehicle_to_its_pilot() {
    // GIVEN relax in mapping mode with no mission target, and a pilot flying two legs by stick
    let mut sc = Scenario::builtin("arena").unwrap();
    sc.time_limit_s = 120.0;
    let mut cfg = Config::default();
    cfg.mission.target_m = None;
    cfg.mapping.enabled = true;
    let plan = PilotPlan {
        waypoints: relax::sim::survey::ARENA_PILOT_CIRCUIT[..2].to_vec(),
        altitude_m: sc.altitude,
        eyes: PilotEyes::Telemetry,
        ..PilotPlan::default()
    };
    // WHEN relaxd is told to stop (systemctl stop) 20 s into the flight
    let opts = LockstepOptions {
        pilot: Some(plan),
        faults: vec![Fault::Shutdown {
            from_s: 20.0,
            until_s: 20.0,
        }],
        ..Default::default()
    };
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    let run = run_mission(sc, 1, cfg, policy, None, &opts);
    let notes = common::Notes::of(&run);
    // THEN relax says so and does not land the vehicle: the pilot flies on and lands it
    assert!(notes.any("the pilot keeps the vehicle"), "{notes:?}");
    assert!(!notes.any("landing"), "{notes:?}");
    assert!(
        !run.px4_states
            .iter()
            .any(|s| matches!(s.1, NavMode::Land | NavMode::Offboard)),
        "{:?}",
        run.px4_states
    );
    assert_eq!(run.pilot_phase, Some(PilotPhase::Done), "{notes:?}");
    assert!(run.report.collisions.is_empty(), "{}", run.report.summary());
}

#[test]
fn relaxd_started_while_a_pilot_flies_commands_nothing() {
    // GIVEN a pilot flying two legs by stick, and relaxd (re)started 20 s into that flight
    // with a mission target and the simulator's own go (the most it could be allowed)
    let mut sc = Scenario::builtin("arena").unwrap();
    sc.time_limit_s = 120.0;
    let mut cfg = Config::default();
    cfg.mission.target_m = Some([14.0, 10.0]);
    cfg.mission.start = relax::mission::StartMode::Auto;
    let plan = PilotPlan {
        waypoints: relax::sim::survey::ARENA_PILOT_CIRCUIT[..2].to_vec(),
        altitude_m: sc.altitude,
        eyes: PilotEyes::Telemetry,
        ..PilotPlan::default()
    };
    let opts = LockstepOptions {
        pilot: Some(plan),
        daemon_start: std::time::Duration::from_secs(20),
        start: relax::mission::StartMode::Auto,
        ..Default::default()
    };
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    let run = run_mission(sc, 1, cfg, policy, None, &opts);
    let notes = common::Notes::of(&run);
    // THEN relaxd only reports: no Offboard, no Land, no arming of its own; the pilot flies
    // the flight to its end and lands
    assert!(notes.any("already armed or flying"), "{notes:?}");
    assert!(
        !run.px4_states
            .iter()
            .any(|s| matches!(s.1, NavMode::Land | NavMode::Offboard)),
        "{:?}",
        run.px4_states
    );
    assert!(!notes.any("landing"), "{notes:?}");
    assert_eq!(run.pilot_phase, Some(PilotPhase::Done), "{notes:?}");
    assert!(run.report.collisions.is_empty(), "{}", run.report.summary());
}

#[test]
fn arena_localization_in_the_survey_map_tracks_truth() {
    let (_, run) = common::arena_localization_flight(Default::default(), Vec::new());
    assert!(run.report.landed, "{}", run.report.summary());
    let notes = common::Notes::of(&run);
    assert!(!notes.any("refused"), "{notes:?}");
    // Only scans in the air (after the climb, before the landing): on the ground the scan plane
    // grazes the ground.
    let airborne: Vec<_> = run
        .loc_trajectory
        .iter()
        .filter(|(t, _)| t.as_secs_f64() > 10.0 && t.as_secs_f64() < run.report.time_s - 15.0)
        .copied()
        .collect();
    let ate = ate_rms(&run.truth, &airborne, SCAN_MIDDLE_US).expect("overlap");
    println!(
        "arena localization: {} scans matched in the air, ATE RMS {:.3} m; notes: {:?}",
        airborne.len(),
        ate,
        notes.containing("localization")
    );
    assert!(airborne.len() > 300);
    // Today's figure: 0.098 m over 643 scans, no Degraded spell (the localizer's weak prior
    // lets the scan match lead; with a stronger one it was 0.102 m). Seeds 1-40
    // (RELAX_LOC_SEED): 0.097 m mean, at most 0.106 m. Regression bound:
    assert!(ate < 0.15, "ATE {ate:.3} m");
    // PX4 flies on GPS here and ignores vision (the stand-in's EKF2_EV_CTRL is 0): the poses
    // stay off the link, which PX4 would forward to the ground station's radio.
    assert!(
        !run.companion_sent.contains_key("ODOMETRY"),
        "{:?}",
        run.companion_sent
    );
    assert!(notes.any("its ODOMETRY is not sent"), "{notes:?}");
}

#[test]
fn localization_sends_odometry_px4_ignores_only_when_asked_to() {
    // GIVEN PX4 on GPS that ignores vision (EKF2_EV_CTRL 0), and odometry = "always"
    let (mut sc, mut cfg, opts) = relax::sim::survey::arena_localization(Default::default());
    sc.time_limit_s = 20.0;
    cfg.localization.odometry = relax::localization::OdometrySend::Always;
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    let run = run_mission(sc, 1, cfg, policy, None, &opts);
    // THEN every pose goes out anyway, at the configured 30 Hz
    let odometry = run
        .companion_sent
        .get("ODOMETRY")
        .copied()
        .unwrap_or_default();
    let hz = odometry.count as f64 / run.report.time_s;
    assert!(hz > 25.0, "{hz:.1} Hz over {:.0} s", run.report.time_s);
    assert!(odometry.to_all);
    assert!(!common::Notes::of(&run).any("its ODOMETRY is not sent"));
}

#[test]
fn localization_diverged_before_takeoff_means_no_takeoff() {
    // GIVEN localization in the wrong map: the arena's walls while standing in the empty field
    let arena = Scenario::builtin("arena").unwrap();
    let sc = Scenario::builtin("empty").unwrap();
    let mut cfg = Config::default();
    cfg.localization.enabled = true;
    let opts = LockstepOptions {
        localization_map: Some(relax::sim::survey::survey_map(&arena, 0.05)),
        ..Default::default()
    };
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    let run = run_mission(sc, 1, cfg, policy, None, &opts);
    let notes = common::Notes::of(&run);
    // THEN the divergence is reported on the ground and relax never takes off (it must not
    // arm, climb and only then land)
    assert!(notes.any("localization Diverged"), "{notes:?}");
    assert!(
        notes.any("aborted: localization diverged before takeoff"),
        "{notes:?}"
    );
    assert!(!notes.any("climbing"), "{notes:?}");
    assert!(run.report.path_m < 0.1, "{}", run.report.summary());
    assert!(run.report.collisions.is_empty());
}

#[test]
fn localization_divergence_in_flight_lands() {
    // GIVEN a survey map that holds only what lies within 10 m of the start: the localizer
    // tracks on the ground and on the way out, until the arena's walls come into view
    let (sc, cfg, mut opts) = relax::sim::survey::arena_localization(Default::default());
    let mut map = relax::sim::survey::survey_map(&sc, 0.05);
    for iy in 0..map.height as i64 {
        for ix in 0..map.width as i64 {
            let (x, y) = map.cell_center(ix, iy);
            if (x - sc.start.x).hypot(y - sc.start.y) > 10.0 {
                map.set(ix, iy, relax::mapping::map_file::Cell::Unknown);
            }
        }
    }
    opts.localization_map = Some(map);
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    let run = run_mission(sc, 1, cfg, policy, None, &opts);
    let notes = common::Notes::of(&run);
    // THEN it climbs, the divergence is reported in the air and the vehicle lands, short of
    // the target
    let climb = run.notes.iter().position(|(_, n)| n.contains("climbing"));
    let diverged = run
        .notes
        .iter()
        .position(|(_, n)| n.contains("localization Diverged"));
    assert!(
        matches!((climb, diverged), (Some(c), Some(d)) if c < d),
        "{notes:?}"
    );
    assert!(notes.any("localization diverged: landing"), "{notes:?}");
    assert!(run.report.landed, "{notes:?}");
    assert!(run.report.collisions.is_empty());
    assert!(
        run.report.final_distance_m > 1.0,
        "{}",
        run.report.summary()
    );
}
