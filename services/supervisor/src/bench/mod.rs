//! Measuring the hop: latency histograms and their summaries, where the sweep's endpoints run,
//! and what the sweep writes (the orchestration is `cmd::bench`, an endpoint `cmd::bench_node`).

pub mod latency;
pub mod placement;
pub mod sweep;
pub mod work;

use serde::{Deserialize, Serialize};

/// How an endpoint waits for messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum WaitMode {
    /// Sleep on the iceoryx2 event (a WaitSet), as the constellation's services do.
    Event,
    /// Poll the subscriber in a busy loop: with a core of its own a node never gives it up; one
    /// that shares its core (see `--share-core`) yields it between polls.
    Spin,
}
