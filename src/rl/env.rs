//! The training environment: `reset(seed)` / `step(action)` over the SITL's own world, vehicle
//! dynamics, lidar model and the flight [`Navigator`], without sockets or protocol bytes.
//!
//! One step is one navigator decision, as in flight: the action becomes the navigator's
//! position setpoint ([`Navigator::command`]), the vehicle flies towards it behind the PX4-like
//! position controller of [`crate::sim::vehicle`] for one lidar revolution, the lidar model
//! measures a revolution at the new pose, and [`Navigator::perceive`] turns it into the next
//! observation (levelling, min-pooling, the Algorithm 2 filter). Reward and done are
//! [`RewardConfig`]'s Eq. 7-9, with Eq. 9's sector rule on the filter's output (the paper's
//! state) and a true contact from the world as a collision too. What differs from the full lockstep SITL: no MAVLink and no
//! RPLiDAR framing (the same numbers, without the bytes), the vehicle state is the truth (no
//! estimator lag), and the revolution is measured at one pose, the end of the step.
//!
//! Episodes *(ours, after the paper's training details)*: the bar layout comes from a pool of
//! `worlds` seeds of the scenario; the start is a random free point, the target a random free
//! point at a distance in `target_distance_m` (the paper keeps its start fixed and draws the
//! target in a range); lidar noise is scaled per episode by a factor in `noise_scale`.

use crate::msg::{Scan, ScanSample, VehicleState};
use crate::navigator::{Navigator, NavigatorError, NavigatorOptions, Percept, ShieldVerdict};
use crate::policy::{Action, Done, Observation, ReactiveBaseline, RewardConfig, StepFacts};
use crate::sim::lidar_model::{LidarModel, LidarNoise, LidarPose};
use crate::sim::scenario::{Scenario, ScenarioError};
use crate::sim::vehicle::{ControlTarget, Vehicle, VehicleParams};
use crate::sim::world::World;
use crate::time::Timestamp;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::TAU;
use std::sync::Arc;

/// Errors building an environment.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// The scenario could not be read.
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    /// A navigator option is out of range.
    #[error(transparent)]
    Navigator(#[from] NavigatorError),
    /// An environment option is out of range.
    #[error("env option `{0}`")]
    Option(String),
    /// No free start/target pair was found.
    #[error(
        "scenario {scenario}: no free start and target {min}-{max} m apart after {tries} tries"
    )]
    NoEpisode {
        /// Scenario name.
        scenario: String,
        /// Distance range, metres.
        min: f64,
        /// Distance range, metres.
        max: f64,
        /// Attempts made.
        tries: usize,
    },
}

/// Environment settings (`[env]` of a training config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnvConfig {
    /// Scenario: a built-in name (`train`, `finetune`, `farm`, ...) or a scenario TOML path.
    pub scenario: String,
    /// Distinct random-bar layouts drawn from, `>= 1` (seeds `0..worlds` of the scenario).
    pub worlds: usize,
    /// Start-to-target distance range, metres, `0 < min <= max`.
    pub target_distance_m: [f64; 2],
    /// Start and target keep at least this clearance from every obstacle, metres, `> 0`.
    pub free_clearance_m: f64,
    /// Duration of one step (one lidar revolution), seconds, `(0, 1]`. Default 0.18 (A1 at
    /// 5.5 Hz).
    pub step_period_s: f64,
    /// Physics step, seconds, `(0, step_period_s]`.
    pub physics_dt_s: f64,
    /// Beams per revolution, `[8, 2000]`. Default 360 (the paper's one per degree).
    pub beams: usize,
    /// The lidar's noise; the range is cut to `det_range_m + 1` (nothing beyond matters to the
    /// sectors and it keeps the ray casts short).
    pub noise: LidarNoise,
    /// Per episode, the dropout and spurious-return probabilities are scaled by a factor drawn
    /// uniformly from this range, `0 <= min <= max`.
    pub noise_scale: [f64; 2],
    /// The navigator's options (as in flight; its shield is not applied to the trainer's
    /// actions).
    pub navigator: NavigatorOptions,
    /// Eq. 7-9.
    pub reward: RewardConfig,
}

/// The navigator's final approach in the trainer's environment, metres: the committed models
/// were trained with it (the flight default is larger, see
/// [`NavigatorOptions::approach_m`]). Kept short so that episodes in the open are the policy's
/// to fly, and it learns the way to a target as well as the way round a bar.
pub const TRAINED_APPROACH_M: f64 = 2.0;

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            scenario: "train".into(),
            worlds: 64,
            target_distance_m: [3.0, 12.0],
            free_clearance_m: 1.0,
            step_period_s: 0.18,
            physics_dt_s: 0.02,
            beams: 360,
            noise: LidarNoise::default(),
            noise_scale: [0.0, 3.0],
            navigator: NavigatorOptions {
                approach_m: TRAINED_APPROACH_M,
                ..NavigatorOptions::default()
            },
            reward: RewardConfig {
                // Our navigator's reach radius: the policy flies the last metres too.
                reach_m: 1.0,
                max_steps: 150,
                ..RewardConfig::default()
            },
        }
    }
}

impl EnvConfig {
    fn check(&self) -> Result<(), EnvError> {
        let bad = |s: &str| Err(EnvError::Option(s.to_string()));
        let [a, b] = self.target_distance_m;
        if !(a > 0.0 && a <= b && b.is_finite()) {
            return bad("target_distance_m must be [min, max] with 0 < min <= max");
        }
        if self.worlds == 0 {
            return bad("worlds must be >= 1");
        }
        if self.free_clearance_m.is_nan() || self.free_clearance_m <= 0.0 {
            return bad("free_clearance_m must be > 0");
        }
        if !(self.step_period_s > 0.0 && self.step_period_s <= 1.0) {
            return bad("step_period_s must be in (0, 1]");
        }
        if !(self.physics_dt_s > 0.0 && self.physics_dt_s <= self.step_period_s) {
            return bad("physics_dt_s must be in (0, step_period_s]");
        }
        if !(8..=2000).contains(&self.beams) {
            return bad("beams must be in [8, 2000]");
        }
        let [n0, n1] = self.noise_scale;
        if !(n0 >= 0.0 && n0 <= n1 && n1.is_finite()) {
            return bad("noise_scale must be [min, max] with 0 <= min <= max");
        }
        if let Some(p) = self.reward.problems().first() {
            return Err(EnvError::Option(p.clone()));
        }
        self.navigator.validate()?;
        Ok(())
    }
}

/// What one step returned.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Transition {
    /// The observation after the step.
    pub observation: Observation,
    /// Eq. 8's reward.
    pub reward: f32,
    /// Eq. 9's verdict.
    pub done: Done,
    /// The simulator saw a true contact during the step.
    pub contact: bool,
}

/// The scenario's worlds, built once and shared by every environment of a run.
#[derive(Debug)]
pub struct WorldPool {
    scenario: Scenario,
    worlds: Vec<World>,
}

impl WorldPool {
    /// Loads the scenario and builds its `cfg.worlds` bar layouts.
    pub fn new(cfg: &EnvConfig) -> Result<Arc<WorldPool>, EnvError> {
        cfg.check()?;
        let scenario = load_scenario(&cfg.scenario)?;
        let worlds = (0..cfg.worlds as u64).map(|s| scenario.world(s)).collect();
        Ok(Arc::new(WorldPool { scenario, worlds }))
    }

    /// The scenario.
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }
}

fn load_scenario(name: &str) -> Result<Scenario, ScenarioError> {
    if Scenario::builtin_names().contains(&name) {
        Scenario::builtin(name)
    } else {
        Scenario::load(std::path::Path::new(name))
    }
}

/// One environment.
pub struct Env {
    cfg: EnvConfig,
    pool: Arc<WorldPool>,
    world: usize,
    vehicle: Vehicle,
    lidar: LidarModel,
    nav: Navigator,
    rng: ChaCha8Rng,
    now: Timestamp,
    start: [f64; 2],
    target: [f64; 2],
    steps: u32,
    percept: Percept,
    scan: Scan,
    /// Beam bearings of a revolution, sensor frame (fixed by `cfg.beams`).
    angles: Vec<f64>,
    /// Each beam's time offset into the revolution, microseconds (fixed by the config).
    offsets_us: Vec<u32>,
    /// The lidar model's readings for the last revolution.
    readings: Vec<(f32, u8)>,
}

impl std::fmt::Debug for Env {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Env")
            .field("scenario", &self.pool.scenario.name)
            .field("world", &self.world)
            .field("start", &self.start)
            .field("target", &self.target)
            .field("steps", &self.steps)
            .finish()
    }
}

impl Env {
    /// An environment over `pool`'s worlds; call [`Env::reset`] before stepping.
    pub fn new(cfg: &EnvConfig, pool: Arc<WorldPool>) -> Result<Env, EnvError> {
        cfg.check()?;
        let sc = &pool.scenario;
        let params = VehicleParams {
            radius_m: sc.vehicle.radius,
            max_speed_xy: sc.vehicle.max_speed,
            ..VehicleParams::default()
        };
        // The navigator's own policy is never asked here: the trainer picks the actions.
        let nav = Navigator::new(cfg.navigator.clone(), Box::new(ReactiveBaseline::default()))?;
        let vehicle = Vehicle::new(params, Vector3::zeros(), 0.0);
        let percept = Percept {
            observation: Observation {
                direction: [0.0; 3],
                sectors: [0.0; 8],
            },
            raw_sectors: [0.0; 8],
            filtered_sectors: [0.0; 8],
            level_stats: Default::default(),
            corridor_m: [0.0; 8],
        };
        Ok(Env {
            lidar: LidarModel::new(cfg.noise.clone(), 0),
            cfg: cfg.clone(),
            world: 0,
            vehicle,
            nav,
            rng: ChaCha8Rng::seed_from_u64(0),
            now: Timestamp::ZERO,
            start: [0.0; 2],
            target: [0.0; 2],
            steps: 0,
            percept,
            scan: Scan {
                stamp: Timestamp::ZERO,
                samples: Vec::with_capacity(cfg.beams),
            },
            angles: (0..cfg.beams)
                .map(|k| k as f64 * TAU / cfg.beams as f64)
                .collect(),
            offsets_us: {
                let period_us = (cfg.step_period_s * 1e6) as u32 as u64;
                (0..cfg.beams as u64)
                    .map(|k| (k * period_us / cfg.beams as u64) as u32)
                    .collect()
            },
            readings: Vec::with_capacity(cfg.beams),
            pool,
        })
    }

    /// Starts an episode drawn from `seed` and returns its first observation.
    pub fn reset(&mut self, seed: u64) -> Result<Observation, EnvError> {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        let pool = Arc::clone(&self.pool);
        self.world = self.rng.random_range(0..pool.worlds.len());
        let world = &pool.worlds[self.world];
        let (start, target) = self.draw_episode(world)?;
        self.start = start;
        self.target = target;
        let mut noise = self.cfg.noise.clone();
        let [n0, n1] = self.cfg.noise_scale;
        let k = if n1 > n0 {
            self.rng.random_range(n0..=n1)
        } else {
            n0
        };
        noise.dropout_prob = (noise.dropout_prob * k).min(1.0);
        noise.spurious_prob = (noise.spurious_prob * k).min(1.0);
        noise.max_range_m = noise.max_range_m.min(self.cfg.navigator.det_range_m + 1.0);
        self.lidar = LidarModel::new(noise, self.rng.random());
        let alt = pool.scenario.altitude;
        let yaw = self
            .rng
            .random_range(-std::f64::consts::PI..std::f64::consts::PI);
        let mut v = Vehicle::new(
            self.vehicle.params.clone(),
            Vector3::new(start[0], start[1], alt),
            yaw,
        );
        v.on_ground = false;
        self.vehicle = v;
        self.now = Timestamp::from_secs_f64(1.0);
        self.steps = 0;
        self.nav.reset();
        self.nav.set_target(Vector3::new(target[0], target[1], alt));
        self.observe();
        Ok(self.percept.observation)
    }

    fn draw_episode(&mut self, world: &World) -> Result<([f64; 2], [f64; 2]), EnvError> {
        let (lo, hi) = (world.bounds_min(), world.bounds_max());
        let c = self.cfg.free_clearance_m + self.pool.scenario.vehicle.radius;
        let [dmin, dmax] = self.cfg.target_distance_m;
        let free = |p: [f64; 2]| world.in_bounds(p) && world.clearance(p).0 >= c;
        const TRIES: usize = 10_000;
        for _ in 0..TRIES {
            let s = [
                self.rng.random_range(lo[0] + c..hi[0] - c),
                self.rng.random_range(lo[1] + c..hi[1] - c),
            ];
            if !free(s) {
                continue;
            }
            let d = self.rng.random_range(dmin..=dmax);
            let a = self.rng.random_range(0.0..TAU);
            let t = [s[0] + d * a.cos(), s[1] + d * a.sin()];
            if free(t) {
                return Ok((s, t));
            }
        }
        Err(EnvError::NoEpisode {
            scenario: self.pool.scenario.name.clone(),
            min: dmin,
            max: dmax,
            tries: TRIES,
        })
    }

    fn state(&self) -> VehicleState {
        let v = &self.vehicle;
        VehicleState {
            stamp: self.now,
            position_at: Some(self.now),
            attitude_at: Some(self.now),
            position: v.position,
            velocity: v.velocity,
            roll: v.roll,
            pitch: v.pitch,
            yaw: v.yaw,
            yaw_rate: v.yaw_rate,
            armed: true,
            ..Default::default()
        }
    }

    /// Measures a revolution at the current pose and runs the navigator's perception on it.
    fn observe(&mut self) {
        let v = &self.vehicle;
        let pose = LidarPose {
            x: v.position.x,
            y: v.position.y,
            z: v.position.z,
            roll: v.roll,
            pitch: v.pitch,
            yaw: v.yaw,
        };
        let world = &self.pool.worlds[self.world];
        let period_us = (self.cfg.step_period_s * 1e6) as u32;
        self.scan.stamp = Timestamp(self.now.0.saturating_sub(period_us as u64));
        self.lidar
            .measure_revolution(world, &pose, &self.angles, &mut self.readings);
        // The bearings and times are the same every revolution: only the readings change.
        if self.scan.samples.len() != self.angles.len() {
            self.scan.samples.clear();
            self.scan
                .samples
                .extend(
                    self.angles
                        .iter()
                        .zip(&self.offsets_us)
                        .map(|(&angle, &offset_us)| ScanSample {
                            angle_rad: angle as f32,
                            range_m: 0.0,
                            quality: 0,
                            offset_us,
                        }),
                );
        }
        for (s, &(range_m, quality)) in self.scan.samples.iter_mut().zip(&self.readings) {
            s.range_m = range_m;
            s.quality = if range_m > 0.0 { quality } else { 0 };
        }
        let state = self.state();
        self.percept = self.nav.perceive(&self.scan, &state);
    }

    /// The current observation.
    pub fn observation(&self) -> Observation {
        self.percept.observation
    }

    /// The current percept (observation and raw sectors).
    pub fn percept(&self) -> &Percept {
        &self.percept
    }

    /// Horizontal distance to the target, metres.
    pub fn distance_to_target(&self) -> f64 {
        let p = self.vehicle.position;
        (self.target[0] - p.x).hypot(self.target[1] - p.y)
    }

    /// Start and target of this episode, world frame metres.
    pub fn endpoints(&self) -> ([f64; 2], [f64; 2]) {
        (self.start, self.target)
    }

    /// Flies `action` for one step and returns what happened.
    pub fn step(&mut self, action: Action) -> Transition {
        self.step_shielded(action, ShieldVerdict::Off)
    }

    /// As [`Env::step`], with the shield's verdict on the action ([`ShieldVerdict::Held`]
    /// holds position instead of moving).
    pub fn step_shielded(&mut self, action: Action, verdict: ShieldVerdict) -> Transition {
        let d_last = self.distance_to_target() as f32;
        let state = self.state();
        let decision = self.nav.command(&self.percept, action, verdict, &state);
        let target = match decision.setpoint {
            crate::msg::Setpoint::Position { position, yaw } => ControlTarget::Position {
                position,
                yaw: Some(yaw),
            },
            crate::msg::Setpoint::Velocity { velocity, yaw } => ControlTarget::Velocity {
                velocity,
                yaw: Some(yaw),
            },
        };
        let world = &self.pool.worlds[self.world];
        let radius = self.pool.scenario.vehicle.radius;
        let dt = self.cfg.physics_dt_s;
        let n = (self.cfg.step_period_s / dt).round().max(1.0) as usize;
        let mut contact = false;
        for _ in 0..n {
            self.vehicle.step(dt, &target, true);
            let p = self.vehicle.position;
            contact |= world.collision([p.x, p.y], radius).is_some();
        }
        self.now += std::time::Duration::from_secs_f64(n as f64 * dt);
        self.observe();
        self.steps += 1;
        let p = self.vehicle.position;
        let facts = StepFacts {
            d_current: self.distance_to_target() as f32,
            d_last,
            steps: self.steps,
            offset_from_start: [(p.x - self.start[0]) as f32, (p.y - self.start[1]) as f32],
            // Eq. 9 on the paper's state (the filter's output): a single spurious short return
            // passed by the trust guard is not a collision; a real one is a contact.
            min_sector_m: self
                .percept
                .filtered_sectors
                .iter()
                .fold(f32::INFINITY, |a, &b| a.min(b)),
            contact,
        };
        let done = self.cfg.reward.done(&facts);
        Transition {
            observation: self.percept.observation,
            reward: self.cfg.reward.reward(&facts, done),
            done,
            contact,
        }
    }
}

/// What [`drive`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Drive {
    /// Episodes begun.
    pub episodes: u64,
    /// FNV-1a over the bits of every step's observation, raw sectors, shield corridor, reward
    /// and done verdict: equal fingerprints mean the environment computed the same steps, so a
    /// speed change can show it left the simulation bit for bit as it was.
    pub fingerprint: u64,
}

/// Drives `env` for `steps` steps with a fixed action cycle (action `k mod 8` at step `k`),
/// resetting with seeds `first_seed`, `first_seed + 1`, ... whenever an episode ends. The
/// workload of `relax bench env` and the speed probe: every part of a step runs, resets
/// included, as in training.
pub fn drive(env: &mut Env, steps: u64, first_seed: u64) -> Result<Drive, EnvError> {
    const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut mix = |bits: u32| {
        for b in bits.to_le_bytes() {
            h = (h ^ b as u64).wrapping_mul(FNV_PRIME);
        }
    };
    let mut seed = first_seed;
    env.reset(seed)?;
    let mut episodes = 1;
    for k in 0..steps {
        let t = env.step(Action::ALL[(k % 8) as usize]);
        let p = env.percept();
        let o = &t.observation;
        o.direction
            .iter()
            .chain(&o.sectors)
            .chain(&p.raw_sectors)
            .chain(&p.corridor_m)
            .chain(std::iter::once(&t.reward))
            .for_each(|v| mix(v.to_bits()));
        mix(t.done.is_done() as u32);
        if t.done.is_done() {
            seed += 1;
            env.reset(seed)?;
            episodes += 1;
        }
    }
    Ok(Drive {
        episodes,
        fingerprint: h,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> EnvConfig {
        EnvConfig {
            worlds: 4,
            ..EnvConfig::default()
        }
    }

    #[test]
    fn drive_fingerprints_the_steps_it_computed() {
        let cfg = small();
        let pool = WorldPool::new(&cfg).unwrap();
        let mut env = Env::new(&cfg, pool.clone()).unwrap();
        let a = drive(&mut env, 300, 7).unwrap();
        // Another environment, another history before: the same seeds give the same steps.
        let mut other = Env::new(&cfg, pool.clone()).unwrap();
        drive(&mut other, 50, 1000).unwrap();
        assert_eq!(drive(&mut other, 300, 7).unwrap(), a);
        assert!(a.episodes >= 1);
        // Other seeds, or other noise, compute other steps.
        assert_ne!(drive(&mut env, 300, 8).unwrap().fingerprint, a.fingerprint);
        let noisier = EnvConfig {
            noise_scale: [3.0, 3.0],
            ..small()
        };
        let mut n = Env::new(&noisier, WorldPool::new(&noisier).unwrap()).unwrap();
        assert_ne!(drive(&mut n, 300, 7).unwrap().fingerprint, a.fingerprint);
    }

    #[test]
    fn reset_is_deterministic_and_draws_free_endpoints() {
        let cfg = small();
        let pool = WorldPool::new(&cfg).unwrap();
        let mut a = Env::new(&cfg, pool.clone()).unwrap();
        let mut b = Env::new(&cfg, pool.clone()).unwrap();
        for seed in 0..20 {
            let oa = a.reset(seed).unwrap();
            let ob = b.reset(seed).unwrap();
            assert_eq!(oa, ob);
            let (s, t) = a.endpoints();
            let d = (s[0] - t[0]).hypot(s[1] - t[1]);
            assert!((3.0..=12.0 + 1e-9).contains(&d), "{d}");
            let w = &pool.worlds[a.world];
            assert!(w.clearance(s).0 >= 1.25 && w.clearance(t).0 >= 1.25);
            // the observation's direction is target - start
            assert!((oa.direction[0] as f64 - (t[0] - s[0])).abs() < 1e-4);
            // AND the same actions give the same transitions
            for k in 0..10 {
                let act = Action::ALL[(seed as usize + k) % 8];
                assert_eq!(a.step(act), b.step(act));
            }
        }
    }

    #[test]
    fn flying_towards_the_target_in_the_open_reaches_it() {
        // GIVEN the empty scenario, WHEN the action nearest the target bearing is flown
        let cfg = EnvConfig {
            scenario: "empty".into(),
            worlds: 1,
            ..EnvConfig::default()
        };
        let pool = WorldPool::new(&cfg).unwrap();
        let mut env = Env::new(&cfg, pool).unwrap();
        for seed in 0..5 {
            let mut obs = env.reset(seed).unwrap();
            let mut last = None;
            for _ in 0..150 {
                let t = env.step(Action::nearest(obs.target_bearing()));
                obs = t.observation;
                last = Some(t);
                if t.done.is_done() {
                    break;
                }
            }
            // THEN it is reached with the paper's +3000 in the reward
            let t = last.unwrap();
            assert_eq!(t.done, Done::Reached, "seed {seed}");
            assert!(t.reward > 2900.0);
        }
    }

    #[test]
    fn flying_into_a_wall_is_a_collision() {
        // GIVEN the training arena, WHEN always flying east
        let cfg = small();
        let pool = WorldPool::new(&cfg).unwrap();
        let mut env = Env::new(&cfg, pool).unwrap();
        let mut collisions = 0;
        for seed in 0..10 {
            env.reset(seed).unwrap();
            for _ in 0..150 {
                let t = env.step(Action::ALL[1]);
                if t.done.is_done() {
                    collisions += (t.done == Done::Collision) as u32;
                    if t.done == Done::Collision {
                        assert!(t.reward <= -4000.0);
                    }
                    break;
                }
            }
        }
        // THEN most episodes end in a collision (some reach a target that lies east)
        assert!(collisions >= 5, "{collisions}");
    }
}

#[cfg(test)]
mod speed {
    use super::*;
    /// `cargo test --release --lib rl::env::speed -- --ignored --nocapture`: a rough figure only
    /// (the benchmark is `relax bench env`).
    #[test]
    #[ignore]
    fn steps_per_second() {
        let beams = std::env::var("BEAMS").map_or(360, |b| b.parse().unwrap());
        let cfg = EnvConfig {
            beams,
            ..EnvConfig::default()
        };
        let pool = WorldPool::new(&cfg).unwrap();
        let mut env = Env::new(&cfg, pool).unwrap();
        let t0 = std::time::Instant::now();
        let n = 200_000;
        let run = drive(&mut env, n, 0).unwrap();
        let s = t0.elapsed().as_secs_f64();
        println!(
            "{n} steps, {} episodes in {s:.2} s: {:.0} steps/s",
            run.episodes,
            n as f64 / s
        );
    }
}
