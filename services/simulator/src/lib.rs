//! The simulator service: the MuJoCo world of a LIBERO task (built from `cotbus-libero`'s scene
//! descriptions), its rendering, and the episode loop that talks to the rest of the
//! constellation.

pub mod env;
pub mod episode;
pub mod osc;
pub mod real_env;
pub mod real_expert;
pub mod render;
pub mod service;
pub mod world;
mod world_view;

pub use cotbus_libero::{action, expert, layout, predicate, rotation, scene, suite};
pub use env::Env;
pub use suite::{Suite, Suites, Task};
