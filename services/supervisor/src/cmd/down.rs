//! `cotbus down`: stop a constellation started by `cotbus up`.

use crate::constellation::{pid_alive, running_state};
use anyhow::{bail, Result};
use ipc_schema::bus::ConstellationId;
use std::time::{Duration, Instant};

/// Sends SIGTERM to the constellation's supervisor and waits until it has cleaned up.
pub fn run(id: &str) -> Result<()> {
    let id = ConstellationId::new(id)?;
    let Some(state) = running_state(&id) else { bail!("no constellation {} is up", id.as_str()) };
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(state.supervisor_pid as i32), nix::sys::signal::Signal::SIGTERM)?;
    let deadline = Instant::now() + Duration::from_secs(15);
    while pid_alive(state.supervisor_pid) {
        if Instant::now() > deadline {
            bail!("supervisor {} did not stop within 15 s", state.supervisor_pid);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    println!("constellation {} stopped", id.as_str());
    Ok(())
}
