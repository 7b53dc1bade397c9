//! Analysing a campaign's records: the paper's statistics, the report's tables and its figures.

pub mod plot;
pub mod report;
pub mod stats;
