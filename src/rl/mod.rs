//! Reinforcement learning: the trainer of the re-planner's Q-network.

pub mod env;
pub mod net;
pub mod replay;
pub mod trainer;
