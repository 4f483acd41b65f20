//! The SITL survey: relax flies a circuit of the arena in mapping mode; the SITL's ground truth
//! scores the map (precision and recall of occupied cells) and the mapper's trajectory (ATE).

use relax::config::Config;
use relax::flight::Flight;
use relax::sim::lockstep::{LockstepOptions, run_mission};
use relax::sim::scenario::Scenario;
use relax::sim::survey::{ate_rms, score_map};

#[test]
fn arena_survey_builds_an_accurate_map() {
    let mut sc = Scenario::builtin("arena").unwrap();
    sc.time_limit_s = 240.0;
    sc.target.x = 0.0;
    sc.target.y = -14.0;
    let mut cfg = Config::default();
    cfg.mapping.enabled = true;
    cfg.mapping.slam.resolution_m = 0.05;
    cfg.mission.waypoints_m = vec![[14.0, -14.0], [14.0, 14.0], [-14.0, 14.0], [-14.0, -14.0]];
    let policy = Flight::policy_from_config(&cfg);
    let run = run_mission(
        sc.clone(),
        1,
        cfg,
        policy,
        None,
        &LockstepOptions::default(),
    );
    assert!(run.report.collisions.is_empty(), "{}", run.report.summary());
    assert!(run.report.landed, "{}", run.report.summary());
    let map = run.map.as_ref().expect("mapping mode produces a map");
    // Pose per scan is referred to the middle of the revolution (~91 ms after its first sample).
    let ate = ate_rms(&run.truth, &run.map_trajectory, 91_000).expect("trajectory overlaps");
    let score = score_map(&sc.world(1), map, [sc.start.x, sc.start.y], 0.1);
    println!(
        "arena survey: {} scans, ATE RMS {:.3} m, map precision {:.3}, recall {:.3} ({} occupied, {} observed surface cells), {}",
        run.map_trajectory.len(),
        ate,
        score.precision,
        score.recall,
        score.occupied_cells,
        score.observed_surface_cells,
        run.report.summary()
    );
    // Regression bounds on today's figures (ATE 0.41 m, precision 0.58, recall 0.70): the
    // mapper has no loop closure or absolute heading prior yet and its heading drifts ~0.05 rad
    // over the circuit; the target is an ATE of 5 cm.
    assert!(run.map_trajectory.len() > 300);
    assert!(ate < 0.6, "ATE {ate:.3} m");
    assert!(score.precision > 0.5, "{score:?}");
    assert!(score.recall > 0.6, "{score:?}");
}

#[test]
fn arena_localization_in_the_survey_map_tracks_truth() {
    let mut sc = Scenario::builtin("arena").unwrap();
    sc.time_limit_s = 240.0;
    sc.target.x = 0.0;
    sc.target.y = -14.0;
    let mut cfg = Config::default();
    cfg.localization.enabled = true;
    cfg.planning.map_origin_in_local_m = [-sc.start.x, -sc.start.y];
    cfg.mission.waypoints_m = vec![[14.0, -14.0], [14.0, 14.0], [-14.0, 14.0], [-14.0, -14.0]];
    let opts = LockstepOptions {
        localization_map: Some(relax::sim::survey::survey_map(&sc, 0.05)),
        ..Default::default()
    };
    let policy = Flight::policy_from_config(&cfg);
    let run = run_mission(sc.clone(), 1, cfg, policy, None, &opts);
    assert!(run.report.landed, "{}", run.report.summary());
    let notes: Vec<&String> = run.notes.iter().map(|(_, n)| n).collect();
    assert!(!notes.iter().any(|n| n.contains("refused")), "{notes:?}");
    // Only scans in the air (after the climb, before the landing): on the ground the scan plane
    // grazes the ground.
    let airborne: Vec<_> = run
        .loc_trajectory
        .iter()
        .filter(|(t, _)| t.as_secs_f64() > 10.0 && t.as_secs_f64() < run.report.time_s - 15.0)
        .copied()
        .collect();
    let ate = ate_rms(&run.truth, &airborne, 91_000).expect("overlap");
    println!(
        "arena localization: {} scans matched in the air, ATE RMS {:.3} m; notes: {:?}",
        airborne.len(),
        ate,
        notes
            .iter()
            .filter(|n| n.contains("localization"))
            .collect::<Vec<_>>()
    );
    assert!(airborne.len() > 300);
    // Today's figure: 0.14 m (the matcher pulls points into wall cells at 0.05 m cells; see the
    // localizer's notes). Regression bound:
    assert!(ate < 0.2, "ATE {ate:.3} m");
}

#[test]
fn localization_divergence_in_flight_lands() {
    // GIVEN localization in the wrong map: the arena's walls while flying the empty field
    let arena = Scenario::builtin("arena").unwrap();
    let sc = Scenario::builtin("empty").unwrap();
    let mut cfg = Config::default();
    cfg.localization.enabled = true;
    let opts = LockstepOptions {
        localization_map: Some(relax::sim::survey::survey_map(&arena, 0.05)),
        ..Default::default()
    };
    let policy = Flight::policy_from_config(&cfg);
    let run = run_mission(sc, 1, cfg, policy, None, &opts);
    let notes: Vec<&String> = run.notes.iter().map(|(_, n)| n).collect();
    // THEN the divergence is reported and the vehicle lands, short of the target
    assert!(
        notes.iter().any(|n| n.contains("localization Diverged")),
        "{notes:?}"
    );
    assert!(
        notes
            .iter()
            .any(|n| n.contains("localization diverged: landing")),
        "{notes:?}"
    );
    assert!(run.report.landed, "{notes:?}");
    assert!(run.report.collisions.is_empty());
}
