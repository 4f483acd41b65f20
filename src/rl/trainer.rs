//! The trainer: D3QN (dueling + double DQN, the paper's) and plain DQN (its baseline), after the
//! paper's Algorithm 1 with Table III's hyperparameters as the defaults.
//!
//! Per environment step: ε-greedy action, [`Env::step`], push `(s, a, r, s', done)` into the
//! replay memory; once it holds a batch, one gradient step on a sampled minibatch. Targets:
//! `y = r + γ (1 - done) Q_target(s', a*)` with `a* = argmax_a Q_online(s', a)` for D3QN
//! (double DQN) and `a* = argmax_a Q_target(s', a)` for DQN. The target network is synced every
//! `target_update_steps` steps (Table III's `f_u`).
//!
//! Deterministic: one thread, one seeded `ChaCha8Rng` for exploration and sampling, episode
//! seeds derived from the run's seed and the episode index. Several environments are stepped in
//! turn (`envs`), which decorrelates the replay stream without threads.
//!
//! Choices *(ours)*:
//! - ε decays linearly by `epsilon_decay` per step (`ε ← max(ε - decay, ε_min)`), the usual
//!   reading of Table III's "decay factor 1e-4": from 1.0 to 0.01 in 9,900 steps.
//! - Rewards are multiplied by `reward_scale` (default 1/1000) before they enter the memory: the
//!   paper's ±3000/4000 would otherwise give Q-values in the tens of thousands and gradients to
//!   match. Scaling every reward by a positive constant leaves the optimal policy unchanged.
//! - Observations are scaled by fixed constants (direction / 10 m, sectors / `det_range`) for
//!   the network; the exported model folds the scale into its first layer and takes the raw
//!   observation.
//! - Stages: train in one scenario, then fine-tune in another (the paper's procedure), with
//!   the same network, optimiser and memory; ε restarts at `finetune_epsilon` for the second.

use super::env::{Env, EnvConfig, EnvError, WorldPool};
use super::net::{Activations, Adam, Grads, NetConfig, QNet, huber};
use super::replay::{Minibatch, Replay, ReplayError};
use crate::navigator::{ShieldVerdict, shield_choice};
use crate::policy::{ACTIONS, Action, Done, OBS_LEN, Observation, QNetwork};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};

/// Errors of a training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The environment could not be built.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// A configuration value is out of range.
    #[error("training option {0}")]
    Option(String),
    /// A checkpoint could not be written or read.
    #[error("checkpoint {path}: {why}")]
    Checkpoint {
        /// The file.
        path: String,
        /// What went wrong.
        why: String,
    },
    /// The replay memory file.
    #[error(transparent)]
    Replay(#[from] ReplayError),
    /// Training diverged (a non-finite parameter).
    #[error("the network diverged: {0}")]
    Diverged(String),
}

/// D3QN or DQN.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// Dueling network, double-DQN targets (the paper's RELAX D3QN).
    D3qn,
    /// Plain network, plain DQN targets (the paper's RELAX DQN baseline).
    Dqn,
}

impl Algorithm {
    /// `"d3qn"` or `"dqn"`.
    pub fn name(self) -> &'static str {
        match self {
            Algorithm::D3qn => "d3qn",
            Algorithm::Dqn => "dqn",
        }
    }
}

/// The loss on the TD error.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Loss {
    /// Huber (smooth L1) with threshold `huber_delta`.
    Huber,
    /// Mean squared error.
    Mse,
}

/// One stage of training: a scenario and a number of episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage {
    /// Scenario name or path (as [`EnvConfig::scenario`]).
    pub scenario: String,
    /// Episodes in this stage (`>= 1`).
    pub episodes: u64,
}

/// Training settings. Defaults are the paper's Table III where it gives a value.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// D3QN or DQN. Default D3QN.
    pub algorithm: Algorithm,
    /// Seed of the whole run.
    pub seed: u64,
    /// Training, then fine-tuning. Default: 500 episodes (Table III) in `train`.
    pub stages: Vec<Stage>,
    /// The environment (its `scenario` is replaced by each stage's).
    pub env: EnvConfig,
    /// Network shape; `dueling` follows `algorithm`.
    pub net: NetConfig,
    /// Replay memory size. Table III: 10⁶.
    pub replay_capacity: usize,
    /// Minibatch size `B`. Table III: 96.
    pub batch: usize,
    /// Target network sync period `f_u`, steps. Table III: 1000.
    pub target_update_steps: u64,
    /// Discount `γ`. Table III: 0.99.
    pub gamma: f32,
    /// Learning rate `α_l` (Adam). Table III: 5e-4.
    pub learning_rate: f32,
    /// `ε_max`. Table III: 1.0.
    pub epsilon_max: f32,
    /// `ε_min`. Table III: 0.01.
    pub epsilon_min: f32,
    /// `ε_decay`, per step. Table III: 1e-4.
    pub epsilon_decay: f32,
    /// ε at the start of each later (fine-tuning) stage. Default 0.2.
    pub finetune_epsilon: f32,
    /// Loss on the TD error. Default Huber.
    pub loss: Loss,
    /// Huber threshold, in scaled reward units. Default 1.0.
    pub huber_delta: f32,
    /// Rewards are multiplied by this (`> 0`). Default 0.001.
    pub reward_scale: f32,
    /// Clip the gradient's global norm to this (`None`/absent: no clipping). Default 10.
    pub grad_clip: Option<f32>,
    /// Environments stepped in turn (`>= 1`). Default 8.
    pub envs: usize,
    /// Gradient steps per environment step (`> 0`, may be fractional: 0.5 = every other step).
    /// Default 1 (Algorithm 1).
    pub updates_per_step: f32,
    /// Write a checkpoint every this many episodes (0: only at the end). Default 500.
    pub checkpoint_every_episodes: u64,
    /// Train behind the navigator's safety shield (`env.navigator.shield_m`): an explored or
    /// greedy action into a sector closer than the shield is replaced by the best allowed
    /// action by the online network's Q-values, and the executed action is what the memory
    /// stores; a step where every move is excluded holds position and is not stored. *(ours:
    /// shielded RL; the flown policy is the shielded one.)* Default true.
    pub shield_in_training: bool,
    /// With the shield in training: a move the shield refused (replaced, or held for) is also
    /// stored, as a terminal transition with this reward (say the collision's -4000), so the
    /// network learns that the move it wanted ends like a collision while the vehicle flies
    /// the shield's. `None` (the default): only the flown move is stored. *(ours)*
    pub shield_override_reward: Option<f32>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            algorithm: Algorithm::D3qn,
            seed: 0,
            stages: vec![Stage {
                scenario: "train".into(),
                episodes: 500,
            }],
            env: EnvConfig::default(),
            net: NetConfig::default(),
            replay_capacity: 1_000_000,
            batch: 96,
            target_update_steps: 1000,
            gamma: 0.99,
            learning_rate: 5e-4,
            epsilon_max: 1.0,
            epsilon_min: 0.01,
            epsilon_decay: 1e-4,
            finetune_epsilon: 0.2,
            loss: Loss::Huber,
            huber_delta: 1.0,
            reward_scale: 1e-3,
            grad_clip: Some(10.0),
            envs: 8,
            updates_per_step: 1.0,
            checkpoint_every_episodes: 500,
            shield_in_training: true,
            shield_override_reward: None,
        }
    }
}

impl TrainConfig {
    fn check(&self) -> Result<(), TrainError> {
        let bad = |s: &str| Err(TrainError::Option(s.to_string()));
        if self.stages.is_empty() || self.stages.iter().any(|s| s.episodes == 0) {
            return bad("stages: at least one, each with episodes >= 1");
        }
        if self.batch == 0 || self.replay_capacity < self.batch {
            return bad("batch must be >= 1 and replay_capacity >= batch");
        }
        if self.target_update_steps == 0 {
            return bad("target_update_steps must be >= 1");
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad("gamma must be in [0, 1]");
        }
        if !(self.learning_rate > 0.0 && self.learning_rate.is_finite()) {
            return bad("learning_rate must be > 0");
        }
        let e = [
            self.epsilon_min,
            self.epsilon_max,
            self.finetune_epsilon,
            self.epsilon_decay,
        ];
        if e.iter().any(|v| !(0.0..=1.0).contains(v)) || self.epsilon_min > self.epsilon_max {
            return bad("epsilon values must be in [0, 1] with epsilon_min <= epsilon_max");
        }
        if !(self.reward_scale > 0.0 && self.reward_scale.is_finite()) {
            return bad("reward_scale must be > 0");
        }
        if self.huber_delta.is_nan() || self.huber_delta <= 0.0 {
            return bad("huber_delta must be > 0");
        }
        if self.envs == 0 {
            return bad("envs must be >= 1");
        }
        if !(self.updates_per_step > 0.0 && self.updates_per_step <= 16.0) {
            return bad("updates_per_step must be in (0, 16]");
        }
        if self.net.hidden.is_empty() || self.net.hidden.contains(&0) {
            return bad("net.hidden must list at least one width >= 1");
        }
        if self.shield_override_reward.is_some_and(|r| !r.is_finite()) {
            return bad("shield_override_reward must be a finite number");
        }
        Ok(())
    }

    /// What the network multiplies raw observations by.
    pub fn input_scale(&self) -> [f32; OBS_LEN] {
        let det = self.env.navigator.det_range_m as f32;
        std::array::from_fn(|i| if i < 3 { 0.1 } else { 1.0 / det })
    }
}

/// Outcome counts of recent episodes.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    /// Episodes counted.
    pub episodes: u64,
    /// Reached.
    pub reached: u64,
    /// Collision (Eq. 9 or contact).
    pub collisions: u64,
    /// Timeout or out of limits.
    pub timeouts: u64,
    /// Mean undiscounted episode return (paper units).
    pub mean_return: f64,
}

impl EpisodeStats {
    fn of(window: &VecDeque<(Done, f64)>) -> EpisodeStats {
        let n = window.len() as u64;
        let count = |d: &[Done]| window.iter().filter(|(x, _)| d.contains(x)).count() as u64;
        EpisodeStats {
            episodes: n,
            reached: count(&[Done::Reached]),
            collisions: count(&[Done::Collision]),
            timeouts: count(&[Done::Timeout, Done::OutOfLimits]),
            mean_return: if n == 0 {
                0.0
            } else {
                window.iter().map(|(_, r)| r).sum::<f64>() / n as f64
            },
        }
    }

    /// Share of episodes reached, `[0, 1]`.
    pub fn success_rate(&self) -> f64 {
        self.reached as f64 / self.episodes.max(1) as f64
    }
}

/// A progress report, handed to the caller's callback.
#[derive(Clone, Debug)]
pub struct Progress {
    /// Stage index.
    pub stage: usize,
    /// Episodes finished in all stages.
    pub episodes: u64,
    /// Total episodes of all stages.
    pub total_episodes: u64,
    /// Environment steps so far.
    pub steps: u64,
    /// Current ε.
    pub epsilon: f32,
    /// The last 100 episodes.
    pub recent: EpisodeStats,
    /// Mean loss of the last 1000 updates (scaled units).
    pub loss: f64,
}

/// The whole trainer state (what a checkpoint holds, with the replay memory beside it).
#[derive(Clone, Debug, Serialize, Deserialize)]
struct State {
    config: TrainConfig,
    online: QNet,
    target: QNet,
    adam: Adam,
    stage: usize,
    stage_episodes: u64,
    episodes: u64,
    steps: u64,
    updates: u64,
    update_credit: f32,
    epsilon: f32,
    rng_seed: [u8; 32],
    rng_word_pos: u128,
    recent: VecDeque<(Done, f64)>,
    elapsed_s: f64,
}

/// A finished run.
#[derive(Clone, Debug)]
pub struct Trained {
    /// The exported network (raw observations in).
    pub network: QNetwork,
    /// Environment steps taken.
    pub steps: u64,
    /// Gradient updates made.
    pub updates: u64,
    /// Episodes run.
    pub episodes: u64,
    /// The last 100 training episodes (with exploration).
    pub recent: EpisodeStats,
    /// Training time, seconds of this process's wall clock (summed over resumed runs).
    pub elapsed_s: f64,
}

/// Episode seed for the `k`-th episode of stage `stage` of a run.
fn episode_seed(run_seed: u64, stage: usize, k: u64) -> u64 {
    // SplitMix64 of the three, so neighbouring runs and episodes share nothing.
    let mut z = run_seed
        ^ (stage as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ k.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn scaled(obs: &Observation, scale: &[f32; OBS_LEN]) -> [f32; OBS_LEN] {
    let a = obs.to_array();
    std::array::from_fn(|i| a[i] * scale[i])
}

/// Index of the largest value (ties: the lowest index).
pub fn argmax(q: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in q.iter().enumerate() {
        if v > q[best] {
            best = i;
        }
    }
    best
}

/// A training run, resumable from its checkpoint directory.
pub struct Trainer {
    s: State,
    replay: Replay,
    rng: ChaCha8Rng,
    dir: Option<PathBuf>,
    started: std::time::Instant,
    elapsed_before: f64,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("episodes", &self.s.episodes)
            .field("steps", &self.s.steps)
            .finish()
    }
}

const CHECKPOINT: &str = "checkpoint.json";
const REPLAY: &str = "replay.bin";

impl Trainer {
    /// A fresh run. With `dir`, checkpoints go there (`checkpoint.json`, `replay.bin`).
    pub fn new(mut config: TrainConfig, dir: Option<PathBuf>) -> Result<Trainer, TrainError> {
        config.net.dueling = config.algorithm == Algorithm::D3qn;
        config.check()?;
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let online = QNet::new(&config.net, &mut rng);
        let target = online.clone();
        let adam = Adam::new(&online, config.learning_rate, config.grad_clip);
        let replay = Replay::new(config.replay_capacity);
        let epsilon = config.epsilon_max;
        Ok(Trainer {
            s: State {
                online,
                target,
                adam,
                stage: 0,
                stage_episodes: 0,
                episodes: 0,
                steps: 0,
                updates: 0,
                update_credit: 0.0,
                epsilon,
                rng_seed: rng.get_seed(),
                rng_word_pos: rng.get_word_pos(),
                recent: VecDeque::new(),
                elapsed_s: 0.0,
                config,
            },
            replay,
            rng,
            dir,
            started: std::time::Instant::now(),
            elapsed_before: 0.0,
        })
    }

    /// Resumes the run checkpointed in `dir`. Weights, optimiser, memory, counters and the
    /// random stream continue; episodes that were in flight restart as new episodes.
    pub fn resume(dir: &Path) -> Result<Trainer, TrainError> {
        let path = dir.join(CHECKPOINT);
        let ck = |why: String| TrainError::Checkpoint {
            path: path.display().to_string(),
            why,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| ck(e.to_string()))?;
        let s: State = serde_json::from_str(&text).map_err(|e| ck(e.to_string()))?;
        s.config.check()?;
        let replay = Replay::load(&dir.join(REPLAY))?;
        let mut rng = ChaCha8Rng::from_seed(s.rng_seed);
        rng.set_word_pos(s.rng_word_pos);
        Ok(Trainer {
            elapsed_before: s.elapsed_s,
            s,
            replay,
            rng,
            dir: Some(dir.to_path_buf()),
            started: std::time::Instant::now(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &TrainConfig {
        &self.s.config
    }

    /// Writes the checkpoint (if the run has a directory).
    pub fn checkpoint(&mut self) -> Result<(), TrainError> {
        let Some(dir) = self.dir.clone() else {
            return Ok(());
        };
        let path = dir.join(CHECKPOINT);
        let ck = |why: String| TrainError::Checkpoint {
            path: path.display().to_string(),
            why,
        };
        std::fs::create_dir_all(&dir).map_err(|e| ck(e.to_string()))?;
        self.s.rng_seed = self.rng.get_seed();
        self.s.rng_word_pos = self.rng.get_word_pos();
        self.s.elapsed_s = self.elapsed();
        let text = serde_json::to_string(&self.s).map_err(|e| ck(e.to_string()))?;
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, text).map_err(|e| ck(e.to_string()))?;
        self.replay.save(&dir.join(REPLAY))?;
        std::fs::rename(&tmp, &path).map_err(|e| ck(e.to_string()))
    }

    fn elapsed(&self) -> f64 {
        self.elapsed_before + self.started.elapsed().as_secs_f64()
    }

    fn total_episodes(&self) -> u64 {
        self.s.config.stages.iter().map(|s| s.episodes).sum()
    }

    /// Runs to the end of the last stage, calling `progress` after every episode.
    pub fn run(&mut self, mut progress: impl FnMut(&Progress)) -> Result<Trained, TrainError> {
        let mut losses: VecDeque<f32> = VecDeque::new();
        while self.s.stage < self.s.config.stages.len() {
            self.run_stage(&mut losses, &mut progress)?;
        }
        self.checkpoint()?;
        let network = self
            .s
            .online
            .to_qnetwork(&self.s.config.input_scale())
            .map_err(|e| TrainError::Diverged(e.to_string()))?;
        Ok(Trained {
            network,
            steps: self.s.steps,
            updates: self.s.updates,
            episodes: self.s.episodes,
            recent: EpisodeStats::of(&self.s.recent),
            elapsed_s: self.elapsed(),
        })
    }

    fn run_stage(
        &mut self,
        losses: &mut VecDeque<f32>,
        progress: &mut impl FnMut(&Progress),
    ) -> Result<(), TrainError> {
        let cfg = self.s.config.clone();
        let stage = &cfg.stages[self.s.stage];
        let env_cfg = EnvConfig {
            scenario: stage.scenario.clone(),
            ..cfg.env.clone()
        };
        let pool = WorldPool::new(&env_cfg)?;
        let scale = cfg.input_scale();
        let mut envs = Vec::with_capacity(cfg.envs);
        let mut obs = Vec::with_capacity(cfg.envs);
        let mut returns = vec![0.0f64; cfg.envs];
        // Episode indices are handed out in order; in-flight ones at a resume restart anew.
        let mut next_episode = self.s.stage_episodes;
        for _ in 0..cfg.envs {
            let mut env = Env::new(&env_cfg, pool.clone())?;
            obs.push(env.reset(episode_seed(cfg.seed, self.s.stage, next_episode))?);
            next_episode += 1;
            envs.push(env);
        }
        let mut acts = Activations::default();
        let mut upd = UpdateBuffers::default();
        let mut x = Vec::with_capacity(cfg.envs * OBS_LEN);
        while self.s.stage_episodes < stage.episodes {
            // Greedy Q-values of every environment's observation in one forward pass.
            x.clear();
            for o in &obs {
                x.extend_from_slice(&scaled(o, &scale));
            }
            let q = self.s.online.forward(&x, cfg.envs, &mut acts).to_vec();
            let shield_m = cfg.env.navigator.shield_m as f32;
            for i in 0..cfg.envs {
                let qi = &q[i * ACTIONS..(i + 1) * ACTIONS];
                let mut a = if self.rng.random::<f32>() < self.s.epsilon {
                    self.rng.random_range(0..ACTIONS)
                } else {
                    argmax(qi)
                };
                let mut verdict = ShieldVerdict::Off;
                let wanted = a;
                if cfg.shield_in_training && shield_m > 0.0 {
                    let p = envs[i].percept();
                    if p.guarded_distance(a) < shield_m {
                        let mut prefs = [0.0; ACTIONS];
                        prefs.copy_from_slice(qi);
                        match shield_choice(&prefs, p, shield_m) {
                            (Some(b), _) => {
                                a = b.index();
                                verdict = ShieldVerdict::Replaced;
                            }
                            (None, _) => verdict = ShieldVerdict::Held,
                        }
                    }
                }
                let before = scaled(&obs[i], &scale);
                let t = envs[i].step_shielded(Action::ALL[a], verdict);
                returns[i] += t.reward as f64;
                if let (Some(r), ShieldVerdict::Replaced | ShieldVerdict::Held) =
                    (cfg.shield_override_reward, verdict)
                {
                    // Terminal: the next state is never read.
                    self.replay
                        .push(&before, wanted, r * cfg.reward_scale, &before, true);
                }
                if verdict != ShieldVerdict::Held {
                    self.replay.push(
                        &before,
                        a,
                        t.reward * cfg.reward_scale,
                        &scaled(&t.observation, &scale),
                        t.done.is_done(),
                    );
                }
                self.s.steps += 1;
                self.s.epsilon = (self.s.epsilon - cfg.epsilon_decay).max(cfg.epsilon_min);
                if self.replay.len() >= cfg.batch {
                    self.s.update_credit += cfg.updates_per_step;
                    while self.s.update_credit >= 1.0 {
                        self.s.update_credit -= 1.0;
                        let l = self.update(&mut upd)?;
                        losses.push_back(l);
                        if losses.len() > 1000 {
                            losses.pop_front();
                        }
                    }
                }
                if self.s.steps.is_multiple_of(cfg.target_update_steps) {
                    self.s.target.copy_from(&self.s.online);
                }
                if t.done.is_done() {
                    self.s.recent.push_back((t.done, returns[i]));
                    if self.s.recent.len() > 100 {
                        self.s.recent.pop_front();
                    }
                    returns[i] = 0.0;
                    self.s.stage_episodes += 1;
                    self.s.episodes += 1;
                    progress(&Progress {
                        stage: self.s.stage,
                        episodes: self.s.episodes,
                        total_episodes: self.total_episodes(),
                        steps: self.s.steps,
                        epsilon: self.s.epsilon,
                        recent: EpisodeStats::of(&self.s.recent),
                        loss: losses.iter().map(|&l| l as f64).sum::<f64>()
                            / losses.len().max(1) as f64,
                    });
                    let every = cfg.checkpoint_every_episodes;
                    if every > 0 && self.s.episodes.is_multiple_of(every) {
                        self.checkpoint()?;
                    }
                    if self.s.stage_episodes >= stage.episodes {
                        break;
                    }
                    obs[i] = envs[i].reset(episode_seed(cfg.seed, self.s.stage, next_episode))?;
                    next_episode += 1;
                } else {
                    obs[i] = t.observation;
                }
            }
        }
        self.s.stage += 1;
        self.s.stage_episodes = 0;
        if self.s.stage < cfg.stages.len() {
            self.s.epsilon = cfg.finetune_epsilon.max(cfg.epsilon_min);
        }
        Ok(())
    }

    /// One gradient step on a sampled minibatch; returns the mean loss.
    fn update(&mut self, u: &mut UpdateBuffers) -> Result<f32, TrainError> {
        let cfg = &self.s.config;
        let b = cfg.batch;
        self.replay.sample(&mut self.rng, b, &mut u.mb);
        let q_next_t = self.s.target.forward(&u.mb.next_obs, b, &mut u.a_next_t);
        u.next_t.clear();
        u.next_t.extend_from_slice(q_next_t);
        if cfg.algorithm == Algorithm::D3qn {
            let q_next_o = self.s.online.forward(&u.mb.next_obs, b, &mut u.a_next_o);
            u.next_o.clear();
            u.next_o.extend_from_slice(q_next_o);
        }
        let q = self.s.online.forward(&u.mb.obs, b, &mut u.a_obs);
        u.dq.clear();
        u.dq.resize(b * ACTIONS, 0.0);
        let mut loss = 0.0;
        for k in 0..b {
            let row = k * ACTIONS..(k + 1) * ACTIONS;
            let next = match cfg.algorithm {
                Algorithm::D3qn => u.next_t[k * ACTIONS + argmax(&u.next_o[row.clone()])],
                Algorithm::Dqn => u.next_t[row.clone()]
                    .iter()
                    .fold(f32::NEG_INFINITY, |m, &v| m.max(v)),
            };
            let y = u.mb.reward[k] + cfg.gamma * (1.0 - u.mb.done[k]) * next;
            let a = u.mb.action[k];
            let err = q[k * ACTIONS + a] - y;
            let (l, dl) = match cfg.loss {
                Loss::Huber => huber(err, cfg.huber_delta),
                Loss::Mse => (0.5 * err * err, err),
            };
            loss += l;
            u.dq[k * ACTIONS + a] = dl / b as f32;
        }
        if !loss.is_finite() {
            return Err(TrainError::Diverged(format!(
                "loss {loss} at update {}",
                self.s.updates
            )));
        }
        if u.grads.is_none() {
            u.grads = Some(Grads::zeros(&self.s.online));
        }
        let grads = u.grads.as_mut().expect("set just above");
        self.s.online.backward(&u.a_obs, &u.dq, grads);
        self.s.adam.step(&mut self.s.online, grads);
        self.s.updates += 1;
        Ok(loss / b as f32)
    }
}

#[derive(Default)]
struct UpdateBuffers {
    mb: Minibatch,
    a_obs: Activations,
    a_next_t: Activations,
    a_next_o: Activations,
    next_t: Vec<f32>,
    next_o: Vec<f32>,
    dq: Vec<f32>,
    grads: Option<Grads>,
}

/// Greedy evaluation in the environment: `episodes` episodes of `cfg`'s scenario with the
/// network's argmax (no exploration), behind the shield when `shield` (at
/// `cfg.navigator.shield_m`), seeds from `seed`.
pub fn evaluate_in_env(
    net: &QNetwork,
    cfg: &EnvConfig,
    episodes: u64,
    seed: u64,
    shield: bool,
) -> Result<EpisodeStats, EnvError> {
    let pool = WorldPool::new(cfg)?;
    let mut env = Env::new(cfg, pool)?;
    let mut window = VecDeque::new();
    for k in 0..episodes {
        let mut obs = env.reset(episode_seed(seed, usize::MAX, k))?;
        let mut ret = 0.0;
        loop {
            let q = net.q_values(&obs.to_array());
            let shield_m = cfg.navigator.shield_m as f32;
            let t = if shield && shield_m > 0.0 {
                match shield_choice(&q, env.percept(), shield_m) {
                    (Some(a), _) => env.step_shielded(a, ShieldVerdict::Passed),
                    (None, first) => env.step_shielded(first, ShieldVerdict::Held),
                }
            } else {
                env.step(Action::ALL[argmax(&q)])
            };
            ret += t.reward as f64;
            obs = t.observation;
            if t.done.is_done() {
                window.push_back((t.done, ret));
                break;
            }
        }
    }
    Ok(EpisodeStats::of(&window))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quick(algorithm: Algorithm, episodes: u64) -> TrainConfig {
        TrainConfig {
            algorithm,
            seed: 7,
            stages: vec![Stage {
                scenario: "train".into(),
                episodes,
            }],
            env: EnvConfig {
                worlds: 8,
                ..EnvConfig::default()
            },
            replay_capacity: 50_000,
            epsilon_decay: 1.0 / 10_000.0,
            checkpoint_every_episodes: 0,
            ..TrainConfig::default()
        }
    }

    #[test]
    fn training_is_deterministic_from_its_seed() {
        let run = || {
            let mut t = Trainer::new(quick(Algorithm::D3qn, 6), None).unwrap();
            let r = t.run(|_| {}).unwrap();
            (r.network, r.steps, r.updates)
        };
        let (a, sa, ua) = run();
        let (b, sb, ub) = run();
        assert_eq!((sa, ua), (sb, ub));
        assert!(ua > 0, "some updates happened");
        assert_eq!(a, b);
    }

    #[test]
    fn checkpoint_and_resume_continue_the_run() {
        let dir = std::env::temp_dir().join(format!("relax-train-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut cfg = quick(Algorithm::Dqn, 4);
        cfg.stages.push(Stage {
            scenario: "finetune".into(),
            episodes: 3,
        });
        cfg.checkpoint_every_episodes = 4;
        let mut t = Trainer::new(cfg, Some(dir.clone())).unwrap();
        let full = t.run(|_| {}).unwrap();
        assert_eq!(full.episodes, 7);
        // WHEN resumed from the final checkpoint THEN nothing is left to do and the network is
        // the same
        let mut r = Trainer::resume(&dir).unwrap();
        let again = r.run(|_| {}).unwrap();
        assert_eq!(again.episodes, 7);
        assert_eq!(again.network, full.network);
        // AND a corrupt checkpoint is named
        std::fs::write(dir.join(CHECKPOINT), "{").unwrap();
        let e = Trainer::resume(&dir).unwrap_err().to_string();
        assert!(e.contains("checkpoint.json"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_move_the_shield_refused_is_remembered_as_a_failure() {
        let r = -1234.5;
        let refused = |cfg: TrainConfig| {
            let scale = cfg.reward_scale;
            let mut t = Trainer::new(cfg, None).unwrap();
            t.run(|_| {}).unwrap();
            let m = &t.replay;
            (0..m.len())
                .map(|i| m.get(i))
                .filter(|&(_, _, reward, _, _)| reward == r * scale)
                .inspect(|&(obs, _, _, next, done)| {
                    // Terminal, and its next state is its own (never read).
                    assert!(done);
                    assert_eq!(obs, next);
                })
                .count()
        };
        // GIVEN training behind the shield in the bar-strewn arena
        let mut cfg = quick(Algorithm::D3qn, 6);
        assert_eq!(refused(cfg.clone()), 0, "no such transition by default");
        // WHEN a refused move is to be remembered with its own reward
        cfg.shield_override_reward = Some(r);
        // THEN the memory holds it, once per refusal
        assert!(refused(cfg) > 0, "no refused move stored in six episodes");
    }

    #[test]
    fn a_short_seeded_run_beats_a_random_policy() {
        // GIVEN the open field (no obstacles: learning to steer for the target is the point)
        let env = EnvConfig {
            scenario: "empty".into(),
            worlds: 1,
            ..EnvConfig::default()
        };
        let cfg = TrainConfig {
            seed: 3,
            stages: vec![Stage {
                scenario: "empty".into(),
                episodes: 250,
            }],
            env: env.clone(),
            replay_capacity: 50_000,
            checkpoint_every_episodes: 0,
            ..TrainConfig::default()
        };
        let trained = Trainer::new(cfg, None).unwrap().run(|_| {}).unwrap();
        let learned = evaluate_in_env(&trained.network, &env, 40, 99, true).unwrap();
        // WHEN a uniformly random policy flies the same episodes
        let pool = WorldPool::new(&env).unwrap();
        let mut e = Env::new(&env, pool).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut random_reached = 0;
        for k in 0..40 {
            e.reset(episode_seed(99, usize::MAX, k)).unwrap();
            loop {
                let t = e.step(Action::ALL[rng.random_range(0..ACTIONS)]);
                if t.done.is_done() {
                    random_reached += (t.done == Done::Reached) as u64;
                    break;
                }
            }
        }
        // THEN the trained network reaches the target far more often
        assert!(
            learned.reached >= random_reached + 10,
            "trained {} vs random {random_reached} of 40",
            learned.reached
        );
    }

    #[test]
    fn bad_options_are_named() {
        let c = TrainConfig {
            batch: 0,
            ..Default::default()
        };
        assert!(
            Trainer::new(c, None)
                .unwrap_err()
                .to_string()
                .contains("batch")
        );
        let c = TrainConfig {
            gamma: 1.5,
            ..Default::default()
        };
        assert!(
            Trainer::new(c, None)
                .unwrap_err()
                .to_string()
                .contains("gamma")
        );
    }
}
