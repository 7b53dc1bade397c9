//! LIBERO's world knowledge, free of any physics engine: the four suites and their 40 tasks, the
//! scenes' objects and fixtures, seeded initial layouts, the goal predicates over a view of the
//! world, the scripted expert's planning and skills, the rotations they share, and the grammar of the CoT the oracle writes
//! (which the skill actor and the learned features read back).
//!
//! The simulator implements [`predicate::WorldView`] for its MuJoCo world; the reasoner, the
//! actors and the feature code read observations with the same definitions, without linking
//! MuJoCo.

pub mod action;
pub mod cot;
pub mod expert;
pub mod layout;
pub mod predicate;
pub mod real;
pub mod rotation;
pub mod scene;
pub mod suite;

pub use suite::{Suite, Suites, Task};
