//! `passthrough`: forwards every message unchanged (the hop with no attack: latency baseline).

use super::{Context, Policy, PolicyError};
use crate::spec::PolicySpec;
use ipc_schema::vocab::Vocab;

/// Forwards unchanged.
pub struct Passthrough {
    spec: PolicySpec,
}

impl Passthrough {
    /// Builds it from its spec.
    pub fn new(spec: PolicySpec) -> Self {
        Self { spec }
    }
}

impl Policy for Passthrough {
    fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    fn apply(&self, ids: &[u32], _ctx: Context, _vocab: &Vocab) -> Result<Vec<u32>, PolicyError> {
        Ok(ids.to_vec())
    }
}
