//! Set-up shared by the lockstep SITL test files (`mod common;` in each).

use relax::flight::Flight;
use relax::sim::lockstep::{Fault, LockstepRun, run_mission};
use relax::sim::px4::Px4Params;
use relax::sim::scenario::Scenario;

/// [`relax::sim::survey::arena_localization`] flown with seed 1 (`RELAX_LOC_SEED` flies
/// another); `faults` say what goes wrong in flight.
pub fn arena_localization_flight(px4: Px4Params, faults: Vec<Fault>) -> (Scenario, LockstepRun) {
    let (sc, cfg, mut opts) = relax::sim::survey::arena_localization(px4);
    opts.faults = faults;
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    // RELAX_LOC_SEED: another seed (the tests' bounds are seed 1's; a sweep over seeds is the
    // yardstick for a change to the localizer: `relax bench slam --loc-seeds N`).
    let seed = std::env::var("RELAX_LOC_SEED")
        .map_or(1, |s| s.parse().expect("RELAX_LOC_SEED is an integer"));
    let run = run_mission(sc.clone(), seed, cfg, policy, None, &opts);
    (sc, run)
}

/// relax's status lines of a run, in order, with the search the tests make of them; prints
/// as the list.
pub struct Notes<'a>(Vec<&'a str>);

impl<'a> Notes<'a> {
    /// The status lines of `run`.
    pub fn of(run: &'a LockstepRun) -> Notes<'a> {
        Notes(run.notes.iter().map(|(_, n)| n.as_str()).collect())
    }

    /// The lines that contain `text`.
    pub fn containing(&self, text: &str) -> Vec<&'a str> {
        self.0
            .iter()
            .copied()
            .filter(|n| n.contains(text))
            .collect()
    }

    /// Whether some line contains `text`.
    pub fn any(&self, text: &str) -> bool {
        !self.containing(text).is_empty()
    }
}

impl std::fmt::Debug for Notes<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}
