//! The reasoner service: writes a chain of thought for each observation and publishes it as token
//! ids, once per 10-step chunk.

pub mod model;
pub mod oracle;
pub mod service;
