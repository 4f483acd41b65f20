//! Reinforcement learning: the trainer of the re-planner's Q-network.

pub mod net;
