//! Operating a constellation: its config, starting, watching and stopping its processes, the
//! interceptor's control plane and desired policies, running episodes and what their records
//! say about where they came from.

pub mod config;
pub mod constellation;
pub mod control;
pub mod episodes;
pub mod provenance;
pub mod runtime;
