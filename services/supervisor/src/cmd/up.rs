//! `cotbus up`: start a constellation and keep it running until SIGINT/SIGTERM.

use crate::config::ConstellationConfig;
use crate::constellation::Constellation;
use crate::episodes::terminate_requested;
use anyhow::Result;
use std::time::Duration;

/// Runs in the foreground: restarts crashed services, and on SIGINT/SIGTERM stops them all and
/// removes the constellation's shared memory.
pub fn run(cfg: &ConstellationConfig) -> Result<()> {
    let mut c = Constellation::start(cfg)?;
    println!("constellation {} up:", c.id().as_str());
    for (name, pid) in c.pids() {
        println!("  {name:<20} pid {pid}");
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
