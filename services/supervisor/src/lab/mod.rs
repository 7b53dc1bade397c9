//! Lab tools that run the world in process: demonstration rollouts for training.

pub mod collect;
