//! What a simulated mission came to: the ground truth's verdict, shared by the lockstep harness
//! and the real-time `relax sim`.

use super::sitl::Sitl;
use super::surroundings::{Collision, Surroundings};
use crate::time::Timestamp;
use serde::Serialize;

/// The verdict on a simulated mission, from the simulator's ground truth (not from relaxd).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SimOutcome {
    /// Touched down within the reach radius of the target, with no collision.
    Reached,
    /// Touched an obstacle.
    Collided,
    /// Touched down, but outside the reach radius (a landing past the target, or a failsafe
    /// landing on the way).
    Missed,
    /// None of these within the time limit (or the daemon gave up before flying).
    Timeout,
}

impl std::fmt::Display for SimOutcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            SimOutcome::Reached => "reached",
            SimOutcome::Collided => "collided",
            SimOutcome::Missed => "missed",
            SimOutcome::Timeout => "timeout",
        })
    }
}

/// A finished simulated mission.
#[derive(Clone, Debug, Serialize)]
pub struct MissionReport {
    /// Scenario name.
    pub scenario: String,
    /// Seed of the random obstacles and noise.
    pub seed: u64,
    /// The verdict.
    pub outcome: SimOutcome,
    /// Collisions (the first one ends the flight).
    pub collisions: Vec<Collision>,
    /// Simulated seconds from start to the end of the flight.
    pub time_s: f64,
    /// Horizontal path flown, metres.
    pub path_m: f64,
    /// Straight-line distance from start to target, metres.
    pub direct_m: f64,
    /// Near-shortest collision-free path length in the true world (bars included), metres,
    /// keeping the vehicle radius plus the path margin ([`super::scenario::shortest_path_m`]);
    /// the direct distance if none is found.
    pub optimal_m: f64,
    /// Distance from the target at the end, metres.
    pub final_distance_m: f64,
    /// Where the vehicle touched down (first disarm after arming), metres from the target.
    pub touchdown_m: Option<f64>,
    /// Whether the vehicle ended landed and disarmed.
    pub landed: bool,
    /// Whether the vehicle was ever armed.
    pub armed: bool,
    /// How the daemon's mission ended, in its own words (None if it never said).
    pub daemon_outcome: Option<String>,
}

impl MissionReport {
    /// The verdict for the SITL as it stands now.
    pub fn from_sitl(sitl: &Sitl, seed: u64, daemon_outcome: Option<String>) -> Self {
        Self::from_surroundings(sitl.surroundings(), sitl.now(), seed, daemon_outcome)
    }

    /// The verdict on a flight in `env` at `now` (whichever vehicle flew it).
    pub fn from_surroundings(
        env: &Surroundings,
        now: Timestamp,
        seed: u64,
        daemon_outcome: Option<String>,
    ) -> Self {
        let sc = env.scenario();
        let outcome = match env.touchdown_distance_m() {
            _ if !env.collisions().is_empty() => SimOutcome::Collided,
            Some(d) if d <= sc.reach_radius => SimOutcome::Reached,
            Some(_) => SimOutcome::Missed,
            None => SimOutcome::Timeout,
        };
        MissionReport {
            scenario: sc.name.clone(),
            seed,
            outcome,
            collisions: env.collisions().to_vec(),
            time_s: now.as_secs_f64(),
            path_m: env.path_m(),
            direct_m: (sc.target.x - sc.start.x).hypot(sc.target.y - sc.start.y),
            optimal_m: super::scenario::shortest_path_m(
                env.world(),
                sc.start_xy(),
                sc.target_xy(),
                sc.vehicle.radius + super::scenario::PATH_MARGIN_M,
            )
            .unwrap_or((sc.target.x - sc.start.x).hypot(sc.target.y - sc.start.y)),
            final_distance_m: env.distance_to_target(),
            touchdown_m: env.touchdown_distance_m(),
            landed: env.flight_over(),
            armed: env.was_armed(),
            daemon_outcome,
        }
    }

    /// The one-line human summary.
    pub fn summary(&self) -> String {
        format!(
            "{} seed {}: {} in {:.1} s, path {:.1} m (direct {:.1} m), {} collision(s), {}",
            self.scenario,
            self.seed,
            self.outcome,
            self.time_s,
            self.path_m,
            self.direct_m,
            self.collisions.len(),
            if self.landed {
                "landed and disarmed"
            } else {
                "not landed"
            }
        )
    }
}
