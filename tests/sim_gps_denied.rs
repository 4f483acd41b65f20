//! PX4 without GPS, on relax's ODOMETRY: the stand-in's horizontal position is dead reckoning
//! (a seeded accelerometer error, see `relax::sim::estimator`) corrected by the external vision
//! relax sends in localization mode, as EKF2 does with EKF2_GPS_CTRL 0 and EKF2_EV_CTRL 1.

mod common;

use relax::flight::Flight;
use relax::sim::lockstep::run_mission;
use relax::sim::lockstep::{Fault, LockstepRun, OdometrySent};
use relax::sim::px4::NavMode;
use relax::sim::scenario::Scenario;
use relax::sim::survey::{
    SCAN_MIDDLE_US, arena_localization, ate_rms, estimate_errors, gps_denied, score_estimate,
};

/// relax localizing in the arena's survey map and flying its circuit, PX4 without GPS.
fn localization_flight(faults: Vec<Fault>) -> (Scenario, LockstepRun) {
    common::arena_localization_flight(gps_denied(), faults)
}

fn max(e: &[(f64, f64)]) -> f64 {
    e.iter().map(|(_, v)| *v).fold(0.0, f64::max)
}

/// The arena's GPS-denied localization flight (seed 2) with the configured map origin putting
/// the takeoff point `shift` metres from where the vehicle stands; `edit` changes the rest of
/// the config. Returns the scenario too: its target, moved by `shift`, is where the mission
/// should land in the world.
fn displaced_flight(
    shift: [f64; 2],
    edit: impl FnOnce(&mut relax::config::Config),
) -> (Scenario, LockstepRun) {
    let (sc, mut cfg, opts) = arena_localization(gps_denied());
    cfg.planning.map_origin_in_local_m = [-(sc.start.x + shift[0]), -(sc.start.y + shift[1])];
    edit(&mut cfg);
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    let run = run_mission(sc.clone(), 2, cfg, policy, None, &opts);
    (sc, run)
}

/// The flight landed within the reach radius (plus the estimate's slack) of the scenario's
/// target moved by `shift`: where the map, placed by the configured origin, puts it.
fn assert_landed_at_shifted_target(sc: &Scenario, run: &LockstepRun, shift: [f64; 2]) {
    let end = run.track.last().expect("a track");
    let goal = [sc.target.x + shift[0], sc.target.y + shift[1]];
    assert!(
        (end[0] - goal[0]).hypot(end[1] - goal[1]) < 1.0 + 0.6,
        "landed at {end:?}, the mission's target is at {goal:?} in the world"
    );
}

#[test]
fn circuit_without_gps_on_relax_odometry_keeps_px4_estimate_bounded() {
    let (_, run) = localization_flight(Vec::new());
    let notes = common::Notes::of(&run);
    let vision = run.px4_vision.expect("GPS off");
    let score = score_estimate(&run);
    let all = estimate_errors(&run, 0.0, f64::INFINITY);
    // Printed before any assertion, so that a sweep over RELAX_LOC_SEED sees every outcome.
    println!(
        "GPS-denied circuit: {}; PX4 estimate error RMS {:.3} m, max {:.3} m in the air ({} samples; max {:.3} m overall); vision {:?}; states {:?}",
        run.report.summary(),
        score.rms_m,
        score.max_m,
        score.samples,
        max(&all),
        vision,
        run.px4_states
    );
    assert!(run.report.landed, "{} {notes:?}", run.report.summary());
    assert!(run.report.collisions.is_empty(), "{}", run.report.summary());
    assert!(
        // Reached by relax's estimate (1 m), landed by PX4's (its error is bounded below).
        run.report.final_distance_m < 1.0 + 0.8,
        "final distance {:.2} m: {} {notes:?}",
        run.report.final_distance_m,
        run.report.summary()
    );
    // PX4 never lost its position on the way.
    assert!(
        !run.px4_states.iter().any(|s| s.2),
        "no failsafe: {:?}",
        run.px4_states
    );
    assert!(score.flown, "{score:?}");
    // Measured (seed 1): error RMS 0.102 m, max 0.313 m over 5700 airborne
    // samples (every 20 ms); 4161 vision positions fused, none rejected, one reset (the first
    // fusion). Over seeds 1-320 (RELAX_LOC_SEED) 318 flights pass these bounds; the two others
    // declare divergence and land. `relax bench slam --loc-seeds N` flies the sweep. Bounds:
    assert!(score.samples > 5000);
    assert!(vision.fused > 3000, "{vision:?}");
    // PX4 fuses vision (EKF2_EV_CTRL 1): relax streams its pose at the configured 30 Hz.
    let odometry = run.companion_sent["ODOMETRY"];
    let hz = odometry.count as f64 / run.report.time_s;
    assert!(hz > 25.0, "{hz:.1} Hz over {:.0} s", run.report.time_s);
    assert!(score.rms_m < 0.18, "{:.3}", score.rms_m);
    assert!(score.max_m < 0.6, "{:.3}", score.max_m);
}

#[test]
fn odometry_cut_in_flight_drifts_and_px4_descends_not_silently() {
    // GIVEN the same flight, with relax's ODOMETRY lost from 40 s on
    let cut = 40.0;
    let (_, run) = localization_flight(vec![Fault::OdometryLost {
        from_s: cut,
        until_s: f64::INFINITY,
    }]);
    let notes = common::Notes::of(&run);
    // THEN PX4 flags its local position invalid EKF2_NOAID_TOUT after the cut and fails safe
    // into Land (a descent without horizontal position control)
    let invalid = run
        .px4_states
        .iter()
        .find(|s| s.0 > cut && !s.3)
        .expect("the position goes invalid");
    let failsafe = run
        .px4_states
        .iter()
        .find(|s| s.0 > cut && s.2)
        .expect("a failsafe");
    assert!(
        (invalid.0 - cut - 5.0).abs() < 0.1,
        "invalid at {:.2} s",
        invalid.0
    );
    assert_eq!(failsafe.1, NavMode::Land, "{:?}", run.px4_states);
    assert!(failsafe.0 - invalid.0 < 0.1, "{:?}", run.px4_states);
    // AND relax sees it (PX4 left Offboard) and hands back; the vehicle lands, unharmed
    assert!(notes.any("left Offboard"), "{notes:?}");
    assert!(run.report.landed, "{}", run.report.summary());
    assert!(run.report.collisions.is_empty(), "{}", run.report.summary());
    assert!(run.report.final_distance_m > 1.0);
    // AND the estimate drifted from the truth once the vision stopped
    let before = estimate_errors(&run, cut - 10.0, cut);
    let after = estimate_errors(&run, cut, invalid.0);
    let descent = estimate_errors(&run, invalid.0, run.report.time_s);
    println!(
        "odometry cut at {cut} s: invalid at {:.2} s, failsafe {:?}; estimate error before the cut max {:.3} m, at invalidation {:.3} m, at the end {:.3} m; {}",
        invalid.0,
        failsafe,
        max(&before),
        after.last().map_or(f64::NAN, |e| e.1),
        descent.last().map_or(f64::NAN, |e| e.1),
        run.report.summary()
    );
    // Measured (seed 1): 0.018 m when the position went invalid (the filter had learnt the
    // accelerometer bias, so 5 s of dead reckoning stay close) and 0.326 m at touchdown; on
    // another path (with the navigator's shield) 0.178 m and 0.230 m. What holds on any path:
    // the descent on dead reckoning alone only drifts further.
    let at_invalid = after.last().map_or(f64::NAN, |e| e.1);
    let at_end = descent.last().map_or(0.0, |e| e.1);
    assert!(
        at_end > 0.2 && at_end > at_invalid,
        "the estimate drifts without vision: {at_invalid:.3} -> {at_end:.3} m"
    );
}

#[test]
fn a_scan_lost_in_the_floor_on_landing_holds_the_last_fused_pose_until_disarmed() {
    // GIVEN the circuit, with every revolution below 0.4 m empty once airborne: the scan
    // plane in the floor, as the real PX4 SITL's vehicle touched down tilted
    let (_, run) = localization_flight(vec![Fault::LidarBlindBelow {
        from_s: 30.0,
        until_s: f64::INFINITY,
        below_m: 0.4,
    }]);
    let notes = common::Notes::of(&run);
    let (held_at, _) = run
        .notes
        .iter()
        .find(|(_, n)| n.contains("the scan plane nears the floor"))
        .unwrap_or_else(|| panic!("no hold: {notes:?}"));
    let landing = run.notes.iter().find(|(_, n)| n.contains("landing:"));
    assert!(
        landing.is_some_and(|(t, _)| t <= held_at),
        "the hold is for the landing only: {notes:?}"
    );
    let (done_at, _) = run
        .notes
        .iter()
        .find(|(_, n)| n.contains("done:"))
        .expect("the mission ends");
    // THEN from then on until the vehicle disarms every ODOMETRY carries the pose last sent
    // before it, with its quality (PX4 fuses it), however the match slides
    let (before, after): (Vec<&OdometrySent>, Vec<_>) = run
        .odometry_sent
        .iter()
        .filter(|o| o.t_s < *done_at)
        .partition(|o| o.t_s < *held_at);
    let last = before.last().expect("poses before the hold");
    assert!(last.quality > 0, "the held pose was fused: {last:?}");
    assert!(after.len() > 30, "{} poses after the hold", after.len());
    for o in &after {
        assert_eq!(
            (o.xy, o.quality),
            (last.xy, last.quality),
            "at {:.2} s",
            o.t_s
        );
    }
    // AND the held pose is where the vehicle was (it descends on the spot)
    let truth = run
        .truth
        .iter()
        .find(|(t, _)| t.as_secs_f64() >= *held_at)
        .expect("truth")
        .1;
    let off = (truth.x - last.xy[0]).hypot(truth.y - last.xy[1]);
    assert!(off < 0.3, "held {:?}, truth {truth:?}: {off:.2} m", last.xy);
    // AND the mission ends as without the fault: landed at the target, nothing hit
    assert!(notes.any("done: target reached"), "{notes:?}");
    assert!(run.report.collisions.is_empty(), "{}", run.report.summary());
}

#[test]
fn a_start_displaced_from_the_surveyed_takeoff_point_is_found_and_flown_in_the_map() {
    // GIVEN the configured map origin puts the takeoff point at map (0.6, -0.4) while the
    // vehicle stands at (0, 0): the localizer starts 0.72 m off, PX4 without GPS
    let shift = [0.6, -0.4];
    // Seed 2: over seeds 1-40 this flight is flown on 38; on seed 1 the localization
    // diverges on the last leg (110 s) and relax lands, on seed 10 the baseline policy runs
    // out of time among the obstacles, the localization fine (0.097 m).
    let (sc, run) = displaced_flight(shift, |_| {});
    let notes = common::Notes::of(&run);
    // The map frame is the world's, and the truth is logged in PX4's local frame, which the
    // SITL puts at the true start (0, 0): both compare directly.
    let first = run.loc_trajectory.first().expect("a scan was matched");
    let ate = ate_rms(&run.truth, &run.loc_trajectory, SCAN_MIDDLE_US).expect("overlap");
    // PX4's estimate minus the truth, averaged in the air: the frame PX4 flies in.
    let airborne = |t: f64| t > 10.0 && t < run.report.time_s - 15.0;
    let (mut dx, mut dy, mut n) = (0.0, 0.0, 0.0);
    for ((t, q), (_, e)) in run.truth.iter().zip(&run.px4_estimate) {
        if airborne(t.as_secs_f64()) {
            (dx, dy, n) = (dx + e.x - q.x, dy + e.y - q.y, n + 1.0);
        }
    }
    let offset = [dx / n, dy / n];
    println!(
        "displaced start: first match ({:.3}, {:.3}), ATE {ate:.3} m over {} scans; PX4's frame offset ({:.3}, {:.3}); {}; notes {:?}",
        first.1.x,
        first.1.y,
        run.loc_trajectory.len(),
        offset[0],
        offset[1],
        run.report.summary(),
        notes
    );
    // THEN the very first match finds the true pose (the start search around the prediction)
    assert!(first.1.x.hypot(first.1.y) < 0.15, "{first:?}");
    assert!(ate < 0.2, "ATE {ate:.3} m");
    assert!(!notes.any("Diverged"), "{notes:?}");
    // AND PX4's local frame is moved onto the map's as the configured origin defines it (its
    // estimate is off the SITL's local truth by minus the shift), so the mission, given in
    // that frame, is flown where the map says
    assert!(
        (offset[0] + shift[0]).hypot(offset[1] + shift[1]) < 0.15,
        "PX4's frame offset {offset:?}"
    );
    assert!(run.report.landed, "{}", run.report.summary());
    assert!(run.report.collisions.is_empty(), "{}", run.report.summary());
    assert!(!run.px4_states.iter().any(|s| s.2), "{:?}", run.px4_states);
    assert_landed_at_shifted_target(&sc, &run, shift);
}

#[test]
fn a_vehicle_started_anywhere_is_found_by_a_map_search_and_only_then_flies() {
    // GIVEN the configured origin puts the takeoff point 5 m from where the vehicle stands,
    // beyond the takeoff start's 1 m search, PX4 without GPS
    let shift = [-4.0, 3.0];
    let fly = |start: relax::localization::StartPose| {
        displaced_flight(shift, |cfg| {
            // Straight to the target, which is at map (-4, -11) in the frame the origin defines.
            cfg.mission.waypoints_m.clear();
            cfg.localization.start = start;
        })
    };
    // WHEN the localizer starts from the takeoff point: it never tracks, and relax stays down
    let (_, takeoff) = fly(relax::localization::StartPose::Takeoff);
    let notes = common::Notes::of(&takeoff);
    assert!(
        notes.any("aborted: localization diverged before takeoff"),
        "{notes:?}"
    );
    assert!(takeoff.report.path_m < 0.1, "{}", takeoff.report.summary());
    // WHEN it starts with a search of the whole map: the first match is the true pose, and
    // the mission flies in the map's frame as the configured origin defines it
    let (sc, search) = fly(relax::localization::StartPose::Search);
    let notes = common::Notes::of(&search);
    println!(
        "map-search start: first match {:?}; {}; notes {:?}",
        search.loc_trajectory.first(),
        search.report.summary(),
        notes
    );
    assert!(notes.any("start found by a map search"), "{notes:?}");
    let first = search.loc_trajectory.first().expect("a scan was matched");
    assert!(first.1.x.hypot(first.1.y) < 0.15, "{first:?}");
    let ate = ate_rms(&search.truth, &search.loc_trajectory, SCAN_MIDDLE_US).expect("overlap");
    assert!(ate < 0.2, "ATE {ate:.3} m");
    assert!(search.report.landed, "{}", search.report.summary());
    assert!(
        search.report.collisions.is_empty(),
        "{}",
        search.report.summary()
    );
    assert!(notes.any("done: target reached"), "{notes:?}");
    assert_landed_at_shifted_target(&sc, &search, shift);
}
