//! PX4 without GPS, on relax's ODOMETRY: the stand-in's horizontal position is dead reckoning
//! (a seeded accelerometer error, see `relax::sim::estimator`) corrected by the external vision
//! relax sends in localization mode, as EKF2 does with EKF2_GPS_CTRL 0 and EKF2_EV_CTRL 1.

mod common;

use relax::sim::lockstep::{Fault, LockstepRun};
use relax::sim::px4::NavMode;
use relax::sim::scenario::Scenario;
use relax::sim::survey::{estimate_errors, gps_denied, score_estimate};

/// relax localizing in the arena's survey map and flying its circuit, PX4 without GPS.
fn localization_flight(faults: Vec<Fault>) -> (Scenario, LockstepRun) {
    common::arena_localization_flight(gps_denied(), faults)
}

fn max(e: &[(f64, f64)]) -> f64 {
    e.iter().map(|(_, v)| *v).fold(0.0, f64::max)
}

#[test]
fn circuit_without_gps_on_relax_odometry_keeps_px4_estimate_bounded() {
    let (_, run) = localization_flight(Vec::new());
    let notes: Vec<&String> = run.notes.iter().map(|(_, n)| n).collect();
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
    // Measured (seed 1, session 14): error RMS 0.102 m, max 0.313 m over 5700 airborne
    // samples (every 20 ms); 4161 vision positions fused, none rejected, one reset (the first
    // fusion). Over seeds 1-320 (RELAX_LOC_SEED) 318 flights pass these bounds; the two others
    // declare divergence and land. `relax bench slam --loc-seeds N` flies the sweep. Bounds:
    assert!(score.samples > 5000);
    assert!(vision.fused > 3000, "{vision:?}");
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
    let notes: Vec<&String> = run.notes.iter().map(|(_, n)| n).collect();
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
    assert!(
        notes.iter().any(|n| n.contains("left Offboard")),
        "{notes:?}"
    );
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
    // Measured (seed 1): with the session-3 navigator 0.018 m when the position went invalid
    // (the filter had learnt the accelerometer bias, so 5 s of dead reckoning stay close) and
    // 0.326 m at touchdown; with session 4's shield (another path) 0.178 m and 0.230 m. What
    // holds either way: the descent on dead reckoning alone only drifts further.
    let at_invalid = after.last().map_or(f64::NAN, |e| e.1);
    let at_end = descent.last().map_or(0.0, |e| e.1);
    assert!(
        at_end > 0.2 && at_end > at_invalid,
        "the estimate drifts without vision: {at_invalid:.3} -> {at_end:.3} m"
    );
}
