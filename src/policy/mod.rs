//! What the re-planner decides with: the observation (Eq. 3-5), the action (Eq. 6), and the
//! [`Policy`] trait that the classical [`ReactiveBaseline`], test scripts and (later) the learned
//! D3QN implement.
//!
//! The trainer and the daemon share these definitions; [`LAYOUT_VERSION`] changes whenever the
//! meaning or order of an observation value or of an action changes, so a model card can state
//! which layout its network was trained on.

pub mod action;
pub mod baseline;
pub mod dense;
pub mod observation;
pub mod onnx;
pub mod qnet;
pub mod reward;

pub use action::{ACTIONS, Action};
pub use baseline::{DirectPolicy, ReactiveBaseline, ReactiveBaselineOptions, ScriptedPolicy};
pub use dense::DenseKernel;
pub use observation::{OBS_LEN, Observation};
pub use onnx::{ModelMeta, OnnxEngine, OnnxError, OnnxPolicy, export_onnx, write_onnx};
pub use qnet::{DenseLayer, QNetError, QNetwork, QNetworkPolicy};
pub use reward::{Done, RewardConfig, StepFacts};

/// Version of the observation/action layout: observation `[x_d, y_d, z_d, d_0..d_7]` in the map
/// frame (metres), sectors and actions as in [`crate::perception::sectors`] and [`Action`].
pub const LAYOUT_VERSION: u32 = 1;

/// A decision rule: one observation in, one of the eight moves out.
///
/// `Send` so the daemon can own it in its decision task. Implementations may keep state (a
/// scripted sequence, a recurrent network); [`Policy::reset`] clears it between episodes.
pub trait Policy: Send {
    /// A short name for logs and evaluation tables (e.g. `"reactive-baseline"`).
    fn name(&self) -> &str;
    /// Chooses a move for this observation.
    fn act(&mut self, obs: &Observation) -> Action;
    /// A score per action, higher is better (Q-values for a learned policy), for the
    /// navigator's safety shield to pick the best action it allows. The default scores
    /// [`Policy::act`]'s choice 1 and every other action 0. Called instead of `act`, never both
    /// in one step.
    fn preferences(&mut self, obs: &Observation) -> [f32; ACTIONS] {
        let mut p = [0.0; ACTIONS];
        p[self.act(obs).index()] = 1.0;
        p
    }
    /// Forgets any per-episode state. The default does nothing.
    fn reset(&mut self) {}
    /// Whether [`Policy::preferences`] are Q-values (a learned policy's), worth recording; the
    /// default's scores only mark `act`'s choice.
    fn has_q_values(&self) -> bool {
        false
    }
}
