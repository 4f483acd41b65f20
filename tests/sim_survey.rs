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
