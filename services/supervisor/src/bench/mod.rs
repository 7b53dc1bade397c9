//! Measuring the hop: latency histograms and their summaries (the sweep itself is `cmd::bench`).

pub mod latency;
