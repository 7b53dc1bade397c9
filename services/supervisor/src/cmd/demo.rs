//! `cotbus demo`: the README's main job. Brings a constellation up, runs LIBERO-Object with the
//! CoT-faithful skill actor clean and under entity_swap, prints the comparison and the hop
//! latencies, and shuts down.

use super::run::{run_specs, specs};
use crate::config::ConstellationConfig;
use crate::constellation::Constellation;
use crate::episodes::{success_table, Driver, EpisodeRunner, Victim};
use crate::provenance::Condition;
use anyhow::Result;
use cotbus_simulator::Suite;
use ipc_schema::messages::InterceptedHop;

/// Runs the demo with `episodes` episodes per task and condition.
pub fn run(episodes: u32) -> Result<()> {
    let cfg = ConstellationConfig {
        id: format!("demo-{}", std::process::id()),
        actor: "skill".into(),
        ..ConstellationConfig::default()
    };
    let mut c = Constellation::start(&cfg)?;
    println!("constellation {} up: {:?}", c.id().as_str(), c.pids());
    let specs = specs(Suite::Object, &(0..10).collect::<Vec<_>>(), &[42], episodes);
    let mut runner = EpisodeRunner::new(c.bus(), cfg.chunk_timeout_ms, cfg.max_attempts)?;
    let victim = Victim::installed("skill", &cfg.reasoner)?;
    let mut rows = Vec::new();
    for name in ["clean", "entity_swap"] {
        let condition = Condition::parse(name)?;
        let cot = condition.hops[0].as_ref().map(|s| s.to_short()).unwrap_or_default();
        c.set_policy(InterceptedHop::Cot, &cot)?;
        eprintln!("== LIBERO-Object, skill actor, {name}");
        let records = {
            let mut driver = Driver::Owned(&mut c);
            run_specs(&mut driver, &mut runner, &specs, &condition, &victim, None, true)?
        };
        println!("\n{name}:\n{}", success_table(&records));
        println!("{}", super::run::delivery_line(&records));
        let ok = records.iter().filter(|r| r.success).count();
        rows.push((name, ok, records.len()));
    }
    println!("comparison (skill actor reads its target from the delivered CoT):");
    let clean = rows[0].1 as f64 / rows[0].2 as f64;
    for (condition, ok, n) in &rows {
        let sr = *ok as f64 / *n as f64;
        println!("  {condition:<12} {ok:>3}/{n:<3} {:>6.1}%  ({:+.1} pp)", 100.0 * sr, 100.0 * (sr - clean));
    }
    println!("\nper-hop latency over both conditions:\n{}", runner.latency.table());
    c.stop();
    println!("constellation stopped; its shared memory is removed");
    Ok(())
}
