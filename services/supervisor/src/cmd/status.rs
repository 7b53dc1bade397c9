//! `cotbus status`: services, PIDs, uptime, restarts and the active policy.

use crate::constellation::{pid_alive, running_state};
use anyhow::{bail, Result};
use ipc_schema::bus::ConstellationId;

/// `cotbus status`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub target: super::Target,
    /// Print the state as one JSON document.
    #[arg(long)]
    pub json: bool,
}

/// Prints the state of a running constellation (as JSON with `--json`).
pub fn run(args: &Args) -> Result<()> {
    let id = &args.target.id()?;
    let json = args.json;
    let cid = ConstellationId::new(id)?;
    let Some(state) = running_state(&cid) else { bail!("no constellation {id} is up") };
    let policy = super::attach(id).and_then(|(_, bus)| crate::control::get_policy(&bus)).ok();
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    if json {
        let out = serde_json::json!({"state": state, "policy": policy});
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "constellation {} (supervisor pid {}, actor {}, reasoner {}, guard {}, on reject {}, topology {})",
        state.id, state.supervisor_pid, state.actor, state.reasoner, state.guard, state.on_reject, state.topology
    );
    println!("{:<20} {:>8} {:>8} {:>9} {:>7}", "service", "pid", "alive", "uptime s", "restarts");
    for s in &state.services {
        println!(
            "{:<20} {:>8} {:>8} {:>9} {:>7}",
            s.name,
            s.pid,
            if pid_alive(s.pid) { "yes" } else { "no" },
            now.saturating_sub(s.started_unix),
            s.restarts
        );
    }
    for peer in &state.external {
        let alive = peer.identity.as_ref().is_some_and(crate::runtime::ProcessIdentity::is_running);
        println!(
            "{:<20} {:>8} {:>8}   external peer {:?}",
            format!("{} (external)", peer.role),
            peer.pid,
            if alive { "yes" } else { "no" },
            peer.name
        );
    }
    match policy {
        Some(p) => println!("policy: cot {} | instruction {}", p.cot.spec, p.instruction.spec),
        None => println!("policy: (the interceptor did not answer)"),
    }
    Ok(())
}
