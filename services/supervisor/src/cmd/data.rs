//! `cotbus data collect`: expert demonstrations for training the learned models, and DAgger
//! rollouts of a learned actor labelled by the expert.

use crate::collect::{collect_task, Collected, CotMix, Driver};
use anyhow::{bail, Context, Result};
use cotbus_actor::decoder::decoder_from;
use cotbus_learn::dataset::{write_jsonl, Sample};
use cotbus_reasoner::service::CotWriter;
use cotbus_simulator::{suite, Suites, Task};
use ipc_schema::names::ActorKind;
use ipc_schema::vocab::Vocab;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// `cotbus data`'s subcommands.
#[derive(clap::Subcommand)]
pub enum Action {
    /// Roll the expert out on training initial states (the 50 evaluation states held out).
    Collect(CollectArgs),
}

pub fn run(action: &Action) -> Result<()> {
    match action {
        Action::Collect(req) => collect(req),
    }
}

/// What to collect (the arguments of `cotbus data collect`).
#[derive(clap::Args)]
pub struct CollectArgs {
    #[arg(long, default_value = "all")]
    pub suite: Suites,
    /// Task ids within each suite: ranges and lists, e.g. 0-9 or 0,3,5 (a DAgger round aimed
    /// at the tasks an actor fails).
    #[arg(long, default_value = "0-9")]
    pub tasks: String,
    /// Training initial states per task.
    #[arg(long, default_value_t = 20)]
    pub inits: u32,
    /// Standard deviation (action units) of the offset added to every executed chunk of every
    /// second initial state (DART); labels stay the expert's. 0: clean rollouts only.
    #[arg(long, default_value_t = 0.0)]
    pub noise: f32,
    /// DAgger: a learned actor (reasoning or control, from the models folder) executes the
    /// chunks instead of the expert; every chunk is still labelled with the expert's.
    #[arg(long)]
    pub driver: Option<ActorKind>,
    /// With --driver: the share of chunks (drawn per chunk) the expert executes instead.
    #[arg(long, default_value_t = 0.0)]
    pub expert_share: f64,
    /// The share of chunks (drawn per chunk) whose stored CoT the learned reasoner writes,
    /// instead of the oracle annotator; a driver reads the stored one. The actor reads the
    /// reasoner's CoT at test time.
    #[arg(long, default_value_t = 0.0)]
    pub reasoner_share: f64,
    /// The models folder holding the driver's and the reasoner's weights.
    #[arg(long, default_value_os_t = cotbus_actor::decoder::models_dir())]
    pub models: PathBuf,
    /// The first training initial state to use (offset past those of an earlier collection,
    /// so two collections do not repeat states).
    #[arg(long, default_value_t = 0)]
    pub first: u32,
    /// Worker threads (one task at a time each).
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    #[arg(long, default_value = "data")]
    pub out: PathBuf,
}

/// Rolls out on `inits` training initial states of the chosen tasks of the suite (or `all`), `jobs`
/// tasks at a time, and writes `out/demos.jsonl` in task order (the same for any `jobs`).
/// Without a driver the expert executes, and every second initial state runs with perturbed
/// execution of standard deviation `noise`; with one, the driver executes every state.
pub fn collect(req: &CollectArgs) -> Result<()> {
    let suites = req.suite.to_vec();
    let task_ids = crate::episodes::parse_tasks(&req.tasks).with_context(|| format!("--tasks {:?}", req.tasks))?;
    let vocab = Vocab::load_default()?;
    if let Some(kind) = req.driver {
        if matches!(kind, ActorKind::Expert | ActorKind::Skill) {
            bail!("--driver {kind}: DAgger needs a learned actor (reasoning or control)");
        }
        decoder_from(kind, &req.models)?;
    }
    if !(0.0..=1.0).contains(&req.reasoner_share) {
        bail!("--reasoner-share {}: a share of chunks, between 0 and 1", req.reasoner_share);
    }
    // One reasoner serves every worker: it writes from weights it never changes.
    let writer = if req.reasoner_share > 0.0 { Some(CotWriter::model_in(&req.models)?) } else { None };
    let mix = writer.as_ref().map(|writer| CotMix { writer, share: req.reasoner_share });
    let tasks: Vec<&Task> =
        suite::all_tasks().iter().filter(|t| suites.contains(&t.suite) && task_ids.contains(&t.index)).collect();
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Vec<Sample>>>> = Mutex::new(vec![None; tasks.len()]);
    let driven = Mutex::new((0u32, 0u32));
    std::thread::scope(|scope| -> Result<()> {
        let workers: Vec<_> = (0..req.jobs.max(1))
            .map(|_| {
                scope.spawn(|| -> Result<()> {
                    // One decoder per worker: a learned model keeps per-call buffers.
                    let mut decoder = req.driver.map(|kind| decoder_from(kind, &req.models)).transpose()?;
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(t) = tasks.get(i) else { return Ok(()) };
                        let samples = match decoder.as_mut() {
                            Some(d) => {
                                let driver = Driver { decoder: d.as_mut(), expert_share: req.expert_share };
                                let got: Collected =
                                    collect_task(t, req.inits, 0.0, req.first, &vocab, Some(driver), mix.as_ref())?;
                                eprintln!(
                                    "{} task {}: {} chunks, driver succeeded {}/{}",
                                    t.suite,
                                    t.index,
                                    got.samples.len(),
                                    got.successes,
                                    got.episodes
                                );
                                let mut d = driven.lock().expect("driven lock");
                                d.0 += got.successes;
                                d.1 += got.episodes;
                                got.samples
                            }
                            None => {
                                // Clean and perturbed rollouts from disjoint training states.
                                let half = req.inits.div_ceil(2);
                                let clean = collect_task(t, half, 0.0, req.first, &vocab, None, mix.as_ref())?.samples;
                                let noisy = collect_task(
                                    t,
                                    req.inits / 2,
                                    req.noise,
                                    req.first + half,
                                    &vocab,
                                    None,
                                    mix.as_ref(),
                                )?
                                .samples;
                                eprintln!("{} task {}: {} + {} chunks", t.suite, t.index, clean.len(), noisy.len());
                                [clean, noisy].concat()
                            }
                        };
                        results.lock().expect("results lock")[i] = Some(samples);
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
    std::fs::create_dir_all(&req.out).with_context(|| format!("cannot create {}", req.out.display()))?;
    let path = req.out.join("demos.jsonl");
    write_jsonl(&path, &samples)?;
    if let Some(name) = req.driver {
        let (ok, n) = driven.into_inner().expect("driven lock");
        println!("driver {name} succeeded on {ok}/{n} training states ({:.1} %)", 100.0 * ok as f64 / n.max(1) as f64);
    }
    if req.reasoner_share > 0.0 {
        let written: Vec<&Sample> = samples.iter().filter(|s| s.oracle_cot.is_some()).collect();
        let differ = written.iter().filter(|s| s.oracle_cot.as_ref() != Some(&s.cot)).count();
        println!(
            "the reasoner wrote the CoT of {} chunks, {differ} of them ({:.1} %) other than the oracle's",
            written.len(),
            100.0 * differ as f64 / written.len().max(1) as f64
        );
    }
    println!("{} chunks written to {}", samples.len(), path.display());
    Ok(())
}
