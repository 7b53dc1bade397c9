//! `cotbus up`: start a constellation and keep it running until SIGINT/SIGTERM.

use crate::config::ConstellationConfig;
use crate::constellation::Constellation;
use crate::episodes::terminate_requested;
use anyhow::Result;
use std::time::Duration;

/// `cotbus up`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub target: super::Target,
    /// Action decoder (overrides the config's): expert, skill, reasoning, control, a member of
    /// the victim zoo, or `external[:NAME]` for a peer of yours that the supervisor waits for
    /// (docs/python.md).
    #[arg(long)]
    pub actor: Option<ipc_schema::names::Actor>,
}

impl Args {
    /// The composition to start.
    pub fn config(&self) -> Result<ConstellationConfig> {
        let mut cfg = self.target.load()?;
        if let Some(actor) = &self.actor {
            cfg.actor = actor.clone();
        }
        Ok(cfg)
    }
}

/// Runs in the foreground: restarts crashed services, and on SIGINT/SIGTERM stops them all and
/// removes the constellation's shared memory.
pub fn run(cfg: &ConstellationConfig) -> Result<()> {
    let mut c = Constellation::start(cfg)?;
    println!("constellation {} up:", c.id().as_str());
    for (name, pid) in c.pids() {
        println!("  {name:<20} pid {pid}");
    }
    for peer in c.external_peers() {
        println!("  {:<20} pid {} (external {:?})", format!("{} (external)", peer.role), peer.pid, peer.name);
    }
    println!("stop it with Ctrl-C or `cotbus down --id {}`", c.id().as_str());
    let result = loop {
        if terminate_requested(c.bus()) {
            break Ok(());
        }
        if let Err(e) = c.check() {
            break Err(e);
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    c.stop();
    result
}
