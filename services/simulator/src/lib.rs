//! The simulator service: MuJoCo scenes of LIBERO tasks, their goal predicates, seeded initial
//! states, scripted experts, and the episode loop that talks to the rest of the constellation.

pub mod env;
pub mod episode;
pub mod expert;
pub mod layout;
pub mod predicate;
pub mod render;
pub mod rotation;
pub mod scene;
pub mod service;
pub mod suite;

pub use env::Env;
pub use suite::{Suite, Task};
