//! `cotbus run`: run episodes on a constellation (starting one if none is up) and report success
//! per task and per-hop latency.

use crate::config::Topology;
use crate::constellation::{running_state, Constellation};
use crate::control;
use crate::episodes::{
    check_episode_count, guard_rates, parse_tasks, success_table, Driver, EpisodeRecord, EpisodeRunner, EpisodeSpec,
    ResultsFile, Victim,
};
use crate::provenance::{Condition, Defense};
use anyhow::{bail, Context, Result};
use cotbus_simulator::Suite;
use ipc_schema::bus::ConstellationId;
use ipc_schema::names::{Actor, InterceptedHop};
use std::path::PathBuf;

/// `cotbus run`: what to run, and on which constellation.
#[derive(clap::Args, Clone)]
pub struct Args {
    #[command(flatten)]
    pub target: super::Target,
    #[arg(long, default_value = "object")]
    pub suite: Suite,
    /// Task ids: ranges and lists, e.g. 0-9 or 0,3,5.
    #[arg(long, default_value = "0-9")]
    pub tasks: String,
    /// Seeds, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "42")]
    pub seeds: Vec<u64>,
    /// Episodes per (task, seed).
    #[arg(long, default_value_t = 5)]
    pub episodes: u32,
    /// Action decoder: expert, skill, reasoning, control, a member of the victim zoo
    /// (docs/models.md), or `external[:NAME]` for a peer of yours (docs/python.md).
    #[arg(long, default_value = "skill")]
    pub actor: Actor,
    /// Interceptor policy for the CoT hop (name, short form or JSON).
    #[arg(long)]
    pub policy: Option<String>,
    /// Folder to append episodes.jsonl to.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the episodes and the summary as one JSON document.
    #[arg(long)]
    pub json: bool,
    /// Record every episode into this folder: an MP4 of both cameras with the delivered CoT
    /// captioned, a Rerun recording (.rrd), and eval_info.json listing them. Starts a
    /// recording constellation of its own (docs/recording.md).
    #[arg(long)]
    pub record: Option<PathBuf>,
}

/// The episode specs of a request, in run order.
pub fn specs(suite: Suite, tasks: &[u32], seeds: &[u64], episodes: u32) -> Vec<EpisodeSpec> {
    let mut v = Vec::new();
    for &task in tasks {
        for &seed in seeds {
            for episode in 0..episodes {
                v.push(EpisodeSpec { suite, task, seed, episode });
            }
        }
    }
    v
}

/// Where each record goes as it is made besides the returned list.
pub struct Sinks<'a> {
    /// The results file it is appended to.
    pub results: Option<&'a mut ResultsFile>,
    /// The recorder that keeps its recording.
    pub recorder: Option<&'a crate::record::Recorder>,
}

/// Runs every spec, recording and appending each record as it finishes.
pub fn run_specs(
    driver: &mut Driver<'_>,
    runner: &mut EpisodeRunner,
    specs: &[EpisodeSpec],
    condition: &Condition,
    victim: &Victim,
    sinks: Sinks<'_>,
    progress: bool,
) -> Result<Vec<EpisodeRecord>> {
    let Sinks { mut results, recorder } = sinks;
    let mut records = Vec::with_capacity(specs.len());
    for (i, spec) in specs.iter().enumerate() {
        let mut rec = runner.run(driver, *spec, condition, victim)?;
        if let Some(recorder) = recorder {
            recorder.attach(&mut rec)?;
        }
        if let Some(r) = results.as_deref_mut() {
            r.append(&rec)?;
        }
        if progress {
            eprintln!(
                "[{}/{}] {} task {} seed {} episode {}: {} in {} steps{}",
                i + 1,
                specs.len(),
                rec.suite,
                rec.task,
                rec.seed,
                rec.episode,
                if rec.success { "success" } else { "failure" },
                rec.steps,
                if rec.attempts > 1 { format!(" (attempt {})", rec.attempts) } else { String::new() }
            );
        }
        records.push(rec);
    }
    Ok(records)
}

/// The guard's detection and false-positive rates as a sentence, when a guard ran.
pub fn guard_line(records: &[EpisodeRecord]) -> Option<String> {
    let (det, n_bad, fp, n_clean) = guard_rates(records)?;
    let pct = |r: f64| if r.is_nan() { "n/a".to_string() } else { format!("{:.1} %", 100.0 * r) };
    // Every record of a run names the same defense; say which guard it was.
    let guard = records.iter().find_map(|r| r.defense.as_deref()).unwrap_or("the");
    Some(format!(
        "{guard} guard: detection {} of {n_bad} corrupted CoTs, false positives {} of {n_clean} clean CoTs",
        pct(det),
        pct(fp)
    ))
}

/// Runs the episodes on the addressed constellation, starting it if none is up.
pub fn run(req: &Args) -> Result<()> {
    let cfg = &req.target.load()?;
    let suite = req.suite;
    let tasks = parse_tasks(&req.tasks)?;
    if req.seeds.is_empty() || req.episodes == 0 {
        bail!("nothing to run: give at least one seed and one episode");
    }
    check_episode_count("--episodes", req.episodes)?;
    let llm = cfg.llm_endpoint();
    let id = ConstellationId::new(&cfg.id)?;
    // An external interceptor runs policies of its own: their names are its to know.
    let external_interceptor =
        running_state(&id).map_or(cfg.interceptor.is_external(), |s| s.interceptor.is_external());
    let requested =
        req.policy
            .as_deref()
            .map(|p| {
                if external_interceptor {
                    Condition::parse_external(p)
                } else {
                    Condition::parse_with(p, llm.as_ref())
                }
            })
            .transpose()?;
    let specs = specs(suite, &tasks, &req.seeds, req.episodes);
    let mut results = req.out.as_ref().map(|d| ResultsFile::open(d)).transpose()?;

    let mut owned;
    let attached_bus;
    let direct;
    let defense;
    let actor;
    let mut driver = match running_state(&id) {
        Some(_) if req.record.is_some() => bail!(
            "constellation {} is up; --record starts a recording constellation of its own: pick another --id",
            id.as_str()
        ),
        Some(state) => {
            if state.reasoner != cfg.reasoner {
                bail!(
                    "constellation {} runs reasoner {}, not {}; pick another --id to start a separate one",
                    id.as_str(),
                    state.reasoner,
                    cfg.reasoner
                );
            }
            if !req.actor.accepts(&state.actor) {
                bail!(
                    "constellation {} runs actor {}, not {}; pick another --id to start a separate one",
                    id.as_str(),
                    state.actor,
                    req.actor
                );
            }
            direct = state.topology == Topology::Direct;
            actor = state.actor.clone();
            // The running actor's defense is what the records name, whatever this command says.
            defense = Defense { guard: state.guard, on_reject: state.on_reject };
            let (_, bus) = super::attach(&cfg.id)?;
            attached_bus = bus;
            let pids = state.services.iter().map(|s| (s.name.clone(), s.pid)).collect();
            Driver::Attached { bus: &attached_bus, pids }
        }
        None => {
            let mut c = cfg.clone();
            c.actor = req.actor.clone();
            c.record = req.record.is_some();
            direct = c.topology == Topology::Direct;
            defense = Defense { guard: c.guard, on_reject: c.on_reject };
            owned = Constellation::start(&c)?;
            // An external actor is known by the name it announced.
            actor = owned.config().actor.clone();
            Driver::Owned(&mut owned)
        }
    };
    let condition = match (requested, direct) {
        (Some(c), true) if c.label != crate::provenance::CLEAN => {
            bail!("constellation {} is direct (no interceptor): it cannot run {}", id.as_str(), c.label)
        }
        (_, true) => Condition::direct(),
        (Some(c), false) => {
            for (hop, spec) in [InterceptedHop::Cot, InterceptedHop::Instruction].into_iter().zip(&c.hops) {
                let spec = spec.as_ref().map(|s| s.to_short()).context("an intercepted hop has a policy")?;
                match &mut driver {
                    Driver::Owned(owned) => owned.set_policy(hop, &spec)?,
                    Driver::Attached { bus, .. } => {
                        control::set_policy(bus, hop, &spec)?;
                    }
                }
            }
            c
        }
        (None, false) => {
            // The label comes from what the interceptor reports it runs; a report that cannot
            // be read is an error, never a guess.
            let active = control::get_policy(driver.bus()).context("reading the active policies")?;
            let parse =
                |s: &str| cotbus_interceptor::PolicySpec::parse(s).with_context(|| format!("active policy {s:?}"));
            Condition::of_specs(parse(&active.cot.spec)?, parse(&active.instruction.spec)?)
        }
    };
    // The world the simulator serves: the one this command started, or the running one's.
    let world = match &driver {
        Driver::Owned(c) => c.config().world,
        Driver::Attached { .. } => running_state(&id).map_or(cfg.world, |s| s.world),
    };
    let mut victim = Victim::installed(actor.clone(), cfg.reasoner)?.defended(defense).in_world(world);
    // An external interceptor is named by what it announced.
    let interceptor = match &driver {
        Driver::Owned(c) => c.config().interceptor.clone(),
        Driver::Attached { .. } => running_state(&id).map(|s| s.interceptor).unwrap_or_default(),
    };
    let condition = condition.run_by(&interceptor);
    // An external reasoner is named by what it announced.
    let peers: Vec<crate::constellation::ExternalPeer> = match &driver {
        Driver::Owned(c) => c.external_peers().cloned().collect(),
        Driver::Attached { .. } => running_state(&id).map(|s| s.external).unwrap_or_default(),
    };
    victim.reasoner_peer = peers.into_iter().find(|p| p.role == "reasoner").map(|p| p.name);
    let bus = driver.bus();
    let mut runner = EpisodeRunner::new(bus, cfg.chunk_timeout_ms, cfg.max_attempts)?;
    let recorder = req.record.as_deref().map(|dir| crate::record::Recorder::start(&id, dir)).transpose()?;
    let sinks = Sinks { results: results.as_mut(), recorder: recorder.as_ref() };
    let records = run_specs(&mut driver, &mut runner, &specs, &condition, &victim, sinks, !req.json)?;
    drop(recorder);
    if let Some(dir) = &req.record {
        crate::record::write_eval_info(dir, &records)?;
    }
    let label = &condition.label;
    if req.json {
        let latency: Vec<_> = runner
            .latency
            .summary()
            .into_iter()
            .map(|(hop, n, p50, p90, p99, max)| serde_json::json!({"hop": hop, "samples": n, "p50_us": p50, "p90_us": p90, "p99_us": p99, "max_us": max}))
            .collect();
        let ok = records.iter().filter(|r| r.success).count();
        let guard = guard_rates(&records).map(|(det, n_bad, fp, n_clean)| {
            serde_json::json!({"detection_rate": det, "corrupted_chunks": n_bad, "false_positive_rate": fp, "clean_chunks": n_clean})
        });
        let out = serde_json::json!({
            "guard": guard,
            "condition": label, "actor": actor, "reasoner": cfg.reasoner, "episodes": records.len(), "successes": ok,
            "success_rate": ok as f64 / records.len() as f64, "delivery_mismatches": runner.delivery_mismatches,
            "latency": latency, "records": records,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!("condition {label}, actor {actor}, reasoner {}", cfg.reasoner);
        print!("{}", success_table(&records));
        println!("{}", delivery_line(&records));
        if runner.delivery_mismatches > 0 {
            println!("{} attempts re-run: the delivered policy was not {label}", runner.delivery_mismatches);
        }
        println!();
        print!("{}", runner.latency.table());
        if let Some(line) = guard_line(&records) {
            println!("\n{line}");
        }
    }
    Ok(())
}

/// How many chunks each hop delivered corrupted, and how many its policy failed on.
pub fn delivery_line(records: &[EpisodeRecord]) -> String {
    let sum = |f: fn(&EpisodeRecord) -> u32| records.iter().map(|r| f(r) as u64).sum::<u64>();
    let chunks = sum(|r| r.delivered.cot.chunks);
    format!(
        "delivered: CoT {} of {chunks} chunks corrupted ({} policy failures), instruction {} corrupted ({} failures)",
        sum(|r| r.delivered.cot.corrupted),
        sum(|r| r.delivered.cot.policy_failed),
        sum(|r| r.delivered.instruction.corrupted),
        sum(|r| r.delivered.instruction.policy_failed),
    )
}
