//! `cotbus down`: stop a constellation started by `cotbus up`.

use crate::constellation::{reap_stale, running_state, stale_ids};
use anyhow::{bail, Result};
use ipc_schema::bus::ConstellationId;
use std::time::{Duration, Instant};

/// `cotbus down`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub target: super::Target,
    /// Remove every constellation whose supervisor is dead (services, shared memory, state).
    #[arg(long)]
    pub stale: bool,
}

/// Stops the addressed constellation, or with `--stale` removes every dead one.
pub fn run(args: &Args) -> Result<()> {
    if args.stale {
        stale()
    } else {
        stop(&args.target.id()?)
    }
}

/// Removes every constellation whose supervisor is dead: its services that still run, its shared
/// memory and its state.
pub fn stale() -> Result<()> {
    let ids = stale_ids();
    for id in &ids {
        reap_stale(id);
        println!("removed stale constellation {}", id.as_str());
    }
    if ids.is_empty() {
        println!("no stale constellation");
    }
    Ok(())
}

/// Sends SIGTERM to the constellation's supervisor and waits until it has cleaned up. A
/// constellation whose supervisor died is cleaned up here instead.
pub fn stop(id: &str) -> Result<()> {
    let id = ConstellationId::new(id)?;
    let Some(state) = running_state(&id) else {
        if reap_stale(&id) {
            println!("constellation {} had no live supervisor; its leftovers are removed", id.as_str());
            return Ok(());
        }
        bail!("no constellation {} is up", id.as_str())
    };
    let Some(supervisor) = state.signallable_supervisor() else {
        bail!(
            "constellation {} is supervised by pid {}, which is not a `cotbus` process; stop it from there",
            id.as_str(),
            state.supervisor_pid
        )
    };
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(supervisor as i32), nix::sys::signal::Signal::SIGTERM)?;
    let deadline = Instant::now() + Duration::from_secs(15);
    while state.supervisor_runs() {
        if Instant::now() > deadline {
            bail!("supervisor {supervisor} did not stop within 15 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    println!("constellation {} stopped", id.as_str());
    Ok(())
}
