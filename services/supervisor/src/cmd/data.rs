//! `cotbus data collect`: expert demonstrations for training the learned models.

use anyhow::{Context, Result};
use cotbus_actor::dataset::{collect_task, write_jsonl};
use cotbus_simulator::suite;
use ipc_schema::vocab::Vocab;
use std::path::Path;

/// Rolls the expert out on `inits` training initial states of every task of `suite_name` (or
/// `all`) and writes `out/demos.jsonl`.
pub fn collect(suite_name: &str, inits: u32, out: &Path) -> Result<()> {
    let suites = super::suites_named(suite_name)?;
    let vocab = Vocab::load_default()?;
    let mut samples = Vec::new();
    for t in suite::all_tasks().iter().filter(|t| suites.contains(&t.suite)) {
        let got = collect_task(t, inits, &vocab)?;
        eprintln!("{} task {}: {} chunks", t.suite, t.index, got.len());
        samples.extend(got);
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let path = out.join("demos.jsonl");
    write_jsonl(&path, &samples)?;
    println!("{} chunks written to {}", samples.len(), path.display());
    Ok(())
}
