//! One module per subcommand.

pub mod bench;
pub mod bench_node;
pub mod campaign;
pub mod corrupt;
pub mod data;
pub mod demo;
pub mod down;
pub mod fidelity;
pub mod policy;
pub mod render;
pub mod report;
pub mod run;
pub mod sim;
pub mod status;
pub mod tokenizer;
pub mod train;
pub mod up;

use anyhow::Result;
use ipc_schema::bus::{Bus, ConstellationId};

/// The suites a `--suite` argument names: one suite, or `all`.
pub fn suites_named(name: &str) -> Result<Vec<cotbus_simulator::Suite>> {
    use cotbus_simulator::Suite;
    if name == "all" {
        return Ok(Suite::ALL.to_vec());
    }
    Suite::parse(name)
        .map(|s| vec![s])
        .ok_or_else(|| anyhow::anyhow!("unknown suite {name:?}: use spatial, object, goal, long or all"))
}

/// Opens a client node on a running constellation (for status, policy and attached runs).
pub fn attach(id: &str) -> Result<(ConstellationId, Bus)> {
    let id = ConstellationId::new(id)?;
    if crate::constellation::running_state(&id).is_none() {
        anyhow::bail!("no constellation {} is up; start one with `cotbus up --id {}`", id.as_str(), id.as_str());
    }
    let bus = Bus::open(&id, &format!("cli-{}", std::process::id()))?;
    Ok((id, bus))
}
