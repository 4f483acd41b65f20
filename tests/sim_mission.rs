//! Whole missions: the daemon's core (`Flight` + the lidar session) against the SITL core, in
//! lockstep (simulated time), with real MAVLink frames and RPLiDAR bytes between them. Faults are
//! injected to check the failsafes end in a safe state (landed, disarmed, no collision).

use relax::config::Config;
use relax::flight::Flight;
use relax::route::RoutePlanner;
use relax::sim::lockstep::{Fault, LockstepOptions, LockstepRun, run_mission};
use relax::sim::report::SimOutcome;
use relax::sim::scenario::Scenario;
use std::path::Path;

fn planner(sc: &Scenario, cfg: &Config) -> RoutePlanner {
    let image = relax::sim::survey::survey_map(sc, 0.1);
    let mut planning = cfg.planning.clone();
    planning.map_origin_in_local_m = [-sc.start.x, -sc.start.y];
    RoutePlanner::from_image(&image, &planning, Path::new("survey")).expect("survey map plans")
}

fn fly(sc: &Scenario, seed: u64, plan: bool, faults: Vec<Fault>) -> LockstepRun {
    let opts = LockstepOptions {
        faults,
        ..Default::default()
    };
    fly_with(sc, seed, plan, &opts)
}

fn fly_with(sc: &Scenario, seed: u64, plan: bool, opts: &LockstepOptions) -> LockstepRun {
    let cfg = Config::default();
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    let planner = plan.then(|| planner(sc, &cfg));
    run_mission(sc.clone(), seed, cfg, policy, planner, opts)
}

/// The empty field, seed 1, planned, with one fault; the run and its status lines.
fn empty_with_fault(fault: Fault) -> (LockstepRun, String) {
    let run = fly(&Scenario::builtin("empty").unwrap(), 1, true, vec![fault]);
    let text = notes(&run);
    (run, text)
}

fn notes(run: &LockstepRun) -> String {
    run.notes
        .iter()
        .map(|(t, n)| format!("{t:.1}s {n}"))
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn empty_is_reached_every_time() {
    let sc = Scenario::builtin("empty").unwrap();
    for seed in 0..4 {
        let run = fly(&sc, seed, true, vec![]);
        let r = &run.report;
        assert_eq!(
            r.outcome,
            SimOutcome::Reached,
            "seed {seed}:\n{}",
            notes(&run)
        );
        assert!(r.collisions.is_empty());
        assert!(r.landed, "seed {seed} not landed:\n{}", notes(&run));
        assert!(
            r.final_distance_m <= sc.reach_radius + 0.5,
            "{}",
            r.final_distance_m
        );
        assert_eq!(r.daemon_outcome.as_deref(), Some("Reached"));
        // Straight line, little detour.
        assert!(r.path_m < r.direct_m * 1.15, "path {:.1} m", r.path_m);
    }
}

#[test]
fn farm_mission_follows_the_plan_through_unmapped_bars() {
    let sc = Scenario::builtin("farm").unwrap();
    let run = fly(&sc, 1, true, vec![]);
    let text = notes(&run);
    assert!(text.contains("planned: theta-star"), "{text}");
    assert_eq!(run.report.outcome, SimOutcome::Reached, "{text}");
    assert!(run.report.collisions.is_empty());
    assert!(run.report.landed);
    // Outside localization mode relax sends no ODOMETRY (nor OBSTACLE_DISTANCE), and of what
    // it sends PX4 would forward to the ground station (the untargeted messages) only its
    // heartbeat and its status lines.
    let sent = &run.companion_sent;
    assert!(!sent.contains_key("ODOMETRY"), "{sent:?}");
    assert!(!sent.contains_key("OBSTACLE_DISTANCE"), "{sent:?}");
    let to_all: Vec<&str> = sent
        .iter()
        .filter(|(_, s)| s.to_all)
        .map(|(n, _)| *n)
        .collect();
    assert_eq!(to_all, ["HEARTBEAT", "STATUSTEXT"], "{sent:?}");
    let forwarded: u64 = sent.values().filter(|s| s.to_all).map(|s| s.bytes).sum();
    let per_s = forwarded as f64 / run.report.time_s;
    println!(
        "farm seed 1: {per_s:.0} B/s of relax's untargeted traffic over {:.0} s; sent {sent:?}",
        run.report.time_s
    );
    // Measured: 50 B/s (HEARTBEAT at 1 Hz, the phase changes and re-plans as STATUSTEXT).
    assert!(per_s < 150.0, "{per_s:.0} B/s");
}

/// The farm, seed 1, with every in-flight re-plan taking `latency_s` of simulated time (run
/// off the decision loop, as relaxd runs it).
fn farm_with_replan_latency(latency_s: f64) -> (LockstepRun, String) {
    let opts = LockstepOptions {
        replan_latency: Some(std::time::Duration::from_secs_f64(latency_s)),
        ..Default::default()
    };
    let run = fly_with(&Scenario::builtin("farm").unwrap(), 1, true, &opts);
    let text = notes(&run);
    (run, text)
}

#[test]
fn a_slow_replan_flies_the_old_route_meanwhile_then_the_new_one() {
    // GIVEN re-plans that take 0.8 s each (a slow computer), under the 2 s deadline
    let (run, text) = farm_with_replan_latency(0.8);
    // THEN they are flown, and the mission is reached without a collision
    assert!(text.contains("re-planned ("), "{text}");
    assert!(!text.contains("deadline"), "{text}");
    assert_eq!(run.report.outcome, SimOutcome::Reached, "{text}");
    assert!(run.report.collisions.is_empty(), "{text}");
}

#[test]
fn a_replan_past_its_deadline_is_reported_and_joined_from_where_the_vehicle_is() {
    // GIVEN re-plans that take 3 s, past the 2 s deadline
    let (run, text) = farm_with_replan_latency(3.0);
    // THEN each is reported at the deadline
    assert!(text.contains("still running after 2.0 s"), "{text}");
    // AND its route is joined where the vehicle is when it comes, or dropped when the vehicle
    // cannot see it from there
    assert!(
        text.contains("it took 3.0 s (over mission.replan.deadline_s): joined at waypoint"),
        "{text}"
    );
    // AND the vehicle, under the shield throughout, hits nothing, and lands
    assert!(run.report.collisions.is_empty(), "{text}");
    assert!(run.report.landed, "{text}");
}

#[test]
fn no_path_means_no_takeoff() {
    // GIVEN a target inside the house (occupied on the survey map)
    let mut sc = Scenario::builtin("farm").unwrap();
    sc.target.x = -30.0;
    sc.target.y = 0.0;
    let run = fly(&sc, 1, true, vec![]);
    // THEN the mission is refused before arming, with a reason
    assert!(!run.report.armed, "armed although there is no path");
    let outcome = run.report.daemon_outcome.clone().unwrap_or_default();
    assert!(outcome.contains("no mission"), "{outcome}\n{}", notes(&run));
}

#[test]
fn lidar_loss_in_flight_holds_then_lands() {
    let (run, text) = empty_with_fault(Fault::LidarSilent {
        from_s: 20.0,
        until_s: 1e9,
    });
    assert!(text.contains("holding (lidar stale)"), "{text}");
    assert!(text.contains("lidar lost: landing"), "{text}");
    assert!(run.report.collisions.is_empty());
    assert!(run.report.landed, "{text}");
    assert_ne!(run.report.outcome, SimOutcome::Reached);
}

#[test]
fn short_lidar_glitch_is_ridden_out() {
    let (run, text) = empty_with_fault(Fault::LidarSilent {
        from_s: 20.0,
        until_s: 21.5,
    });
    assert!(text.contains("holding (lidar stale)"), "{text}");
    assert!(text.contains("lidar back"), "{text}");
    assert_eq!(run.report.outcome, SimOutcome::Reached, "{text}");
    assert!(run.report.landed);
}

#[test]
fn telemetry_loss_stops_the_stream_and_px4_lands() {
    let (run, text) = empty_with_fault(Fault::Px4ToCompanionLost {
        from_s: 20.0,
        until_s: 1e9,
    });
    assert!(text.contains("autopilot link lost"), "{text}");
    assert!(run.report.collisions.is_empty());
    assert!(run.report.landed, "PX4's failsafe should land:\n{text}");
}

#[test]
fn uplink_loss_triggers_px4_failsafe_and_relax_hands_back() {
    let (run, text) = empty_with_fault(Fault::CompanionToPx4Lost {
        from_s: 20.0,
        until_s: 1e9,
    });
    assert!(text.contains("left Offboard"), "{text}");
    assert!(run.report.collisions.is_empty());
    assert!(run.report.landed, "{text}");
}

/// Farm seed 39 with PX4's heading wandering as the real PX4 v1.16 (SIH) did in flight (20
/// degrees, smoothed over 3 s, from takeoff; `relax eval --heading-error-deg 20`).
fn farm_with_a_wandering_heading(aid: bool) -> LockstepRun {
    let sc = Scenario::builtin("farm").unwrap();
    let seed = 39;
    let mut opts = LockstepOptions::default();
    let px4 = &mut opts.px4_sim;
    px4.yaw_error_sigma_rad = 20f64.to_radians();
    px4.yaw_error_tau_s = 20.0;
    px4.yaw_error_in_flight_only = true;
    px4.yaw_error_smooth_s = 3.0;
    px4.yaw_error_seed = seed ^ 0x6865_6164_696e_6700;
    let mut cfg = Config::default();
    cfg.heading_aid.enabled = aid;
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    let planner = Some(planner(&sc, &cfg));
    run_mission(sc, seed, cfg, policy, planner, &opts)
}

#[test]
fn the_heading_aid_keeps_a_wandering_compass_off_the_bars() {
    // GIVEN PX4's heading wandering in flight, the vehicle holding its true heading
    // WHEN the mission flies with the heading aid (the default) and without it
    let with = farm_with_a_wandering_heading(true);
    let without = farm_with_a_wandering_heading(false);
    // THEN without it the scans are turned by PX4's error and the vehicle hits a bar;
    // with it the scans are turned back by the survey map and it lands at the target
    assert_eq!(
        without.report.outcome,
        SimOutcome::Collided,
        "{}",
        notes(&without)
    );
    assert_eq!(with.report.outcome, SimOutcome::Reached, "{}", notes(&with));
    assert!(with.report.collisions.is_empty());
    let text = notes(&with);
    assert!(
        text.contains("heading aid tracking the survey map"),
        "{text}"
    );
}

/// The farm, seed 0, with the committed D3QN; `shield` on or off.
fn farm_d3qn(shield: bool) -> LockstepRun {
    let sc = Scenario::builtin("farm").unwrap();
    let mut cfg = Config::default();
    cfg.policy.kind = "onnx".into();
    if !shield {
        cfg.navigator.shield_m = 0.0;
    }
    let policy = Flight::policy_from_config(&cfg).expect("the built-in D3QN loads");
    let planner = Some(planner(&sc, &cfg));
    run_mission(sc, 0, cfg, policy, planner, &LockstepOptions::default())
}

#[test]
fn the_shields_overrides_and_the_least_clearance_are_counted() {
    // GIVEN the D3QN behind the shield on the farm
    let run = farm_d3qn(true);
    assert!(run.shield.decisions > 100, "{:?}", run.shield);
    // THEN the shield replaced some of its moves, and the flight kept clear of everything
    assert!(run.shield.replaced > 0, "{:?}", run.shield);
    let share = run.shield.overrides_per_100();
    assert!(share > 0.0 && share < 100.0, "{share}");
    assert!(
        run.report.collisions.is_empty(),
        "{:?}",
        run.report.collisions
    );
    assert!(
        run.min_clearance_m > 0.0 && run.min_clearance_m < 2.0,
        "{}",
        run.min_clearance_m
    );
    // GIVEN the same without the shield THEN nothing is replaced, and where the judge saw a
    // collision the least clearance is below zero
    let bare = farm_d3qn(false);
    assert_eq!((bare.shield.replaced, bare.shield.held), (0, 0));
    assert!(bare.shield.decisions > 0);
    assert_eq!(
        bare.report.collisions.is_empty(),
        bare.min_clearance_m >= 0.0,
        "{} {:?}",
        bare.min_clearance_m,
        bare.report.collisions
    );
}
