//! Set-up shared by the lockstep SITL test files (`mod common;` in each).

use relax::config::Config;
use relax::flight::Flight;
use relax::sim::lockstep::{Fault, LockstepOptions, LockstepRun, run_mission};
use relax::sim::px4::Px4Params;
use relax::sim::scenario::Scenario;

/// relax in localization mode in the arena's survey map (0.05 m cells), flying the arena's
/// square circuit with the baseline policy and landing at (0, -14); seed 1. `px4` sets the
/// autopilot's parameters (GPS or not), `faults` what goes wrong in flight.
pub fn arena_localization_flight(px4: Px4Params, faults: Vec<Fault>) -> (Scenario, LockstepRun) {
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
        px4,
        faults,
        ..Default::default()
    };
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    // RELAX_LOC_SEED: another seed (the tests' bounds are seed 1's; a sweep over seeds is the
    // yardstick for a change to the localizer, see the README).
    let seed = std::env::var("RELAX_LOC_SEED")
        .map_or(1, |s| s.parse().expect("RELAX_LOC_SEED is an integer"));
    let run = run_mission(sc.clone(), seed, cfg, policy, None, &opts);
    (sc, run)
}
