//! `cotbus campaign --plan NAME|FILE --out DIR [--jobs N]`: every (model, condition, suite, task,
//! seed, episode) of a plan, on N constellations side by side. Each finished episode is appended
//! to `DIR/episodes.jsonl` at once (flushed and synced); the same command again skips every
//! episode already there, so an interruption loses at most the episodes in flight.
//!
//! A plan is TOML: `name`, then `[[run]]` tables with `model` (the actor's decoder), `reasoner`
//! (oracle or model), `conditions` (policy specs; `clean` is passthrough; `instr_*` attack the
//! instruction hop, everything else the CoT hop), `suites`, `tasks` ("0-9"), `seeds`, `episodes`.

use crate::config::ConstellationConfig;
use crate::constellation::Constellation;
use crate::control;
use crate::episodes::{parse_tasks, Driver, EpisodeRunner, EpisodeSpec, ResultsFile};
use crate::report::{is_instruction_attack, load, CLEAN};
use anyhow::{Context, Result};
use cotbus_simulator::Suite;
use indicatif::{ProgressBar, ProgressStyle};
use ipc_schema::messages::InterceptedHop;
use serde::Deserialize;
use std::collections::{BTreeSet, VecDeque};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

/// A campaign plan.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    pub name: String,
    pub run: Vec<PlanRun>,
}

/// One block of a plan: a model under a list of conditions.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanRun {
    pub model: String,
    #[serde(default = "oracle")]
    pub reasoner: String,
    pub conditions: Vec<String>,
    pub suites: Vec<String>,
    #[serde(default = "all_tasks")]
    pub tasks: String,
    pub seeds: Vec<u64>,
    pub episodes: u32,
}

fn oracle() -> String {
    "oracle".into()
}

fn all_tasks() -> String {
    "0-9".into()
}

const BUILTIN: &[(&str, &str)] =
    &[("smoke", include_str!("../../../../plans/smoke.toml")), ("paper", include_str!("../../../../plans/paper.toml"))];

/// The plan named `name` (built in) or in the file `name`.
pub fn load_plan(name: &str) -> Result<Plan> {
    let (text, origin) = match BUILTIN.iter().find(|(n, _)| *n == name) {
        Some((_, text)) => (text.to_string(), format!("built-in plan {name}")),
        None => (
            std::fs::read_to_string(name)
                .with_context(|| format!("no built-in plan {name:?} (smoke, paper) and no such file"))?,
            name.to_string(),
        ),
    };
    toml::from_str(&text).with_context(|| format!("{origin}: not a valid plan"))
}

/// A block of work: one (model, reasoner, condition, suite, task), its episodes to run.
#[derive(Debug, Clone)]
struct Block {
    model: String,
    reasoner: String,
    condition: String,
    specs: Vec<EpisodeSpec>,
}

/// The policies a condition puts on the (CoT, instruction) hops.
fn policies(condition: &str) -> (String, String) {
    let pass = || "passthrough".to_string();
    if condition == CLEAN {
        (pass(), pass())
    } else if is_instruction_attack(condition) {
        (pass(), condition.to_string())
    } else {
        (condition.to_string(), pass())
    }
}

/// What is left to run of `plan`, given the episodes already recorded; and the conditions
/// skipped (llm_adversarial without an endpoint).
fn remaining(
    plan: &Plan,
    done: &BTreeSet<(String, String, String, u32, u64, u32)>,
    llm: bool,
) -> Result<(Vec<Block>, Vec<String>)> {
    let mut blocks = Vec::new();
    let mut skipped = Vec::new();
    for run in &plan.run {
        for condition in &run.conditions {
            if condition.starts_with("llm_adversarial") && !llm {
                skipped.push(format!("{}/{condition}", run.model));
                continue;
            }
            let (cot, instr) = policies(condition);
            for spec in [&cot, &instr] {
                let s =
                    cotbus_interceptor::PolicySpec::parse(spec).with_context(|| format!("condition {condition:?}"))?;
                cotbus_interceptor::build_policy(&s).with_context(|| format!("condition {condition:?}"))?;
            }
            for suite_name in &run.suites {
                let suite = Suite::parse(suite_name).with_context(|| format!("unknown suite {suite_name:?}"))?;
                for task in parse_tasks(&run.tasks)? {
                    let specs: Vec<EpisodeSpec> = run
                        .seeds
                        .iter()
                        .flat_map(|&seed| {
                            (0..run.episodes).map(move |episode| EpisodeSpec { suite, task, seed, episode })
                        })
                        .filter(|s| {
                            !done.contains(&(
                                run.model.clone(),
                                condition.clone(),
                                suite.name().to_string(),
                                s.task,
                                s.seed,
                                s.episode,
                            ))
                        })
                        .collect();
                    if !specs.is_empty() {
                        blocks.push(Block {
                            model: run.model.clone(),
                            reasoner: run.reasoner.clone(),
                            condition: condition.clone(),
                            specs,
                        });
                    }
                }
            }
        }
    }
    Ok((blocks, skipped))
}

/// Runs a plan into `out`.
pub fn run(base: &ConstellationConfig, plan_name: &str, jobs: usize, out: &Path) -> Result<()> {
    let plan = load_plan(plan_name)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let path = out.join("episodes.jsonl");
    let done: BTreeSet<_> = if path.exists() {
        let loaded = load(&path).with_context(|| format!("reading {}", path.display()))?;
        for (line, why) in &loaded.skipped {
            eprintln!("{}:{line}: skipped (that episode runs again): {why}", path.display());
        }
        loaded.episodes.iter().map(|e| e.key()).collect()
    } else {
        BTreeSet::new()
    };
    let (blocks, skipped) = remaining(&plan, &done, base.llm.is_some())?;
    for s in &skipped {
        eprintln!("skipped: {s} (no [llm] endpoint configured)");
    }
    let total: usize = blocks.iter().map(|b| b.specs.len()).sum();
    eprintln!(
        "campaign {}: {} episodes recorded, {total} to run on {} constellation(s)",
        plan.name,
        done.len(),
        jobs.max(1)
    );
    if total == 0 {
        return Ok(());
    }
    let results = Mutex::new(ResultsFile::open(out)?);
    let queue = Mutex::new(blocks.into_iter().collect::<VecDeque<_>>());
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template("{pos}/{len} episodes [{bar:30}] {per_sec}, ETA {eta} {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let started = std::time::Instant::now();
    // Set when any worker stops on an error or an interruption (the termination request is seen
    // by one bus node only): the others stop at their next episode boundary.
    let stop = AtomicBool::new(false);
    std::thread::scope(|scope| -> Result<()> {
        let workers: Vec<_> = (0..jobs.max(1))
            .map(|k| {
                let (queue, results, bar, stop) = (&queue, &results, &bar, &stop);
                scope.spawn(move || {
                    let outcome = worker(base, k, queue, results, bar, stop);
                    if outcome.is_err() {
                        stop.store(true, Ordering::Relaxed);
                    }
                    outcome
                })
            })
            .collect();
        let mut first_error = None;
        for w in workers {
            if let Err(e) = w.join().expect("campaign worker panicked") {
                first_error.get_or_insert(e);
            }
        }
        first_error.map_or(Ok(()), Err)
    })?;
    bar.finish_and_clear();
    let wall = started.elapsed().as_secs_f64();
    println!(
        "campaign {}: {total} episodes in {wall:.0} s ({:.2} episodes/s, {} constellation(s)); results in {}",
        plan.name,
        total as f64 / wall,
        jobs.max(1),
        path.display()
    );
    Ok(())
}

/// One constellation working through blocks; it restarts its constellation when a block needs
/// another model or reasoner.
fn worker(
    base: &ConstellationConfig,
    k: usize,
    queue: &Mutex<VecDeque<Block>>,
    results: &Mutex<ResultsFile>,
    bar: &ProgressBar,
    stop: &AtomicBool,
) -> Result<()> {
    let mut current: Option<(String, String, Constellation)> = None;
    while !stop.load(Ordering::Relaxed) {
        let Some(block) = queue.lock().expect("queue lock").pop_front() else { break };
        if current.as_ref().is_none_or(|(m, r, _)| *m != block.model || *r != block.reasoner) {
            if let Some((_, _, mut c)) = current.take() {
                c.stop();
            }
            let cfg = ConstellationConfig {
                id: format!("cmp{}-{k}", std::process::id() % 100_000),
                actor: block.model.clone(),
                reasoner: block.reasoner.clone(),
                ..base.clone()
            };
            let c = Constellation::start(&cfg).with_context(|| format!("starting constellation {}", cfg.id))?;
            current = Some((block.model.clone(), block.reasoner.clone(), c));
        }
        let (_, _, c) = current.as_mut().expect("started above");
        let (cot, instr) = policies(&block.condition);
        control::set_policy(c.bus(), InterceptedHop::Cot, &cot)?;
        control::set_policy(c.bus(), InterceptedHop::Instruction, &instr)?;
        let mut runner = EpisodeRunner::new(c.bus(), c.config().chunk_timeout_ms, c.config().max_attempts)?;
        let mut driver = Driver::Owned(c);
        bar.set_message(format!("{} {}", block.model, block.condition));
        for spec in &block.specs {
            if stop.load(Ordering::Relaxed) {
                break;
            }
            let record = runner.run(&mut driver, *spec, &block.condition, &block.model)?;
            results.lock().expect("results lock").append(&record)?;
            bar.inc(1);
        }
    }
    if let Some((_, _, mut c)) = current.take() {
        c.stop();
    }
    Ok(())
}
