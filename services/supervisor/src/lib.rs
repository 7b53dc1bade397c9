//! The `cotbus` supervisor and user CLI: starts and watches constellations, injects interceptor
//! policies, runs episodes and reports their success and hop latencies.

pub mod cmd;
pub mod collect;
pub mod config;
pub mod constellation;
pub mod control;
pub mod episodes;
pub mod latency;
pub mod plot;
pub mod provenance;
pub mod report;
pub mod stats;
