//! `cotbus data collect`: expert demonstrations for training the learned models.

use anyhow::{Context, Result};
use cotbus_actor::dataset::{collect_task, write_jsonl, Sample};
use cotbus_simulator::{suite, Task};
use ipc_schema::vocab::Vocab;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// Rolls the expert out on `inits` training initial states of every task of `suite_name` (or
/// `all`), `jobs` tasks at a time, and writes `out/demos.jsonl` in task order (the same for any
/// `jobs`). Every second initial state runs with perturbed execution of standard deviation
/// `noise`.
pub fn collect(suite_name: &str, inits: u32, noise: f32, jobs: usize, out: &Path) -> Result<()> {
    let suites = super::suites_named(suite_name)?;
    let vocab = Vocab::load_default()?;
    let tasks: Vec<&Task> = suite::all_tasks().iter().filter(|t| suites.contains(&t.suite)).collect();
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Vec<Sample>>>> = Mutex::new(vec![None; tasks.len()]);
    std::thread::scope(|scope| -> Result<()> {
        let workers: Vec<_> = (0..jobs.max(1))
            .map(|_| {
                scope.spawn(|| -> Result<()> {
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(t) = tasks.get(i) else { return Ok(()) };
                        // Clean and perturbed rollouts from disjoint training states.
                        let clean = collect_task(t, inits.div_ceil(2), 0.0, 0, &vocab)?;
                        let noisy = collect_task(t, inits / 2, noise, inits.div_ceil(2), &vocab)?;
                        eprintln!("{} task {}: {} + {} chunks", t.suite, t.index, clean.len(), noisy.len());
                        results.lock().expect("results lock")[i] = Some([clean, noisy].concat());
                    }
                })
            })
            .collect();
        for w in workers {
            w.join().expect("collector thread panicked")?;
        }
        Ok(())
    })?;
    let samples: Vec<Sample> = results.into_inner().expect("results lock").into_iter().flatten().flatten().collect();
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let path = out.join("demos.jsonl");
    write_jsonl(&path, &samples)?;
    println!("{} chunks written to {}", samples.len(), path.display());
    Ok(())
}
