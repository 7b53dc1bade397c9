//! The reasoner service: writes a chain of thought for each observation and publishes it as token
//! ids, once per 10-step chunk.

/// The reasoner network, in `cotbus-learn` with the other models.
pub use cotbus_learn::reasoner as model;
/// The oracle annotator: the CoT grammar, in `cotbus-libero` (the skill actor reads it too).
pub use cotbus_libero::cot as oracle;
pub mod service;
