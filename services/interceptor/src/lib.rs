//! The interceptor: the compromised middleware hop. A pure library of corruption policies, and the
//! service that applies the active policy to every CoT and instruction crossing it.

pub mod policy;
pub mod service;
pub mod spec;

pub use policy::llm_adversarial::LlmEndpoint;
pub use policy::{build_policy, build_policy_with, Context, Policy, PolicyError};
pub use spec::{PolicySpec, SpecError};
