//! The interceptor: the compromised middleware hop. A pure library of corruption policies, and the
//! service that applies the active policy to every CoT and instruction crossing it.

pub mod policy;
pub mod service;
pub mod spec;

pub use policy::{build_policy, Context, Policy, PolicyError};
pub use spec::{PolicySpec, SpecError};
