//! `cotbus run`: run episodes on a constellation (starting one if none is up) and report success
//! per task and per-hop latency.

use crate::config::ConstellationConfig;
use crate::constellation::{running_state, Constellation};
use crate::control;
use crate::episodes::{
    guard_rates, parse_tasks, success_table, Driver, EpisodeRecord, EpisodeRunner, EpisodeSpec, ResultsFile,
};
use anyhow::{bail, Context, Result};
use cotbus_simulator::Suite;
use ipc_schema::bus::ConstellationId;
use ipc_schema::messages::InterceptedHop;
use std::path::PathBuf;

/// What to run.
#[derive(Debug, Clone)]
pub struct RunRequest {
    pub suite: String,
    pub tasks: String,
    pub seeds: Vec<u64>,
    pub episodes: u32,
    pub actor: String,
    pub policy: Option<String>,
    pub out: Option<PathBuf>,
    pub json: bool,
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

/// The condition label of a policy spec: `clean` for passthrough.
pub fn condition_of(spec: &str) -> String {
    match cotbus_interceptor::PolicySpec::parse(spec) {
        Ok(s) if s.name == "passthrough" => "clean".into(),
        Ok(s) => s.to_short(),
        Err(_) => spec.to_string(),
    }
}

/// Runs every spec, appending each record to `results` as it finishes.
pub fn run_specs(
    driver: &mut Driver<'_>,
    runner: &mut EpisodeRunner,
    specs: &[EpisodeSpec],
    condition: &str,
    actor: &str,
    mut results: Option<&mut ResultsFile>,
    progress: bool,
) -> Result<Vec<EpisodeRecord>> {
    let mut records = Vec::with_capacity(specs.len());
    for (i, spec) in specs.iter().enumerate() {
        let rec = runner.run(driver, *spec, condition, actor)?;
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
    Some(format!(
        "entity guard: detection {} of {n_bad} corrupted CoTs, false positives {} of {n_clean} clean CoTs",
        pct(det),
        pct(fp)
    ))
}

/// Runs the request on constellation `cfg.id`.
pub fn run(cfg: &ConstellationConfig, req: &RunRequest) -> Result<()> {
    let suite = Suite::parse(&req.suite)
        .with_context(|| format!("unknown suite {:?}: use spatial, object, goal or long", req.suite))?;
    let tasks = parse_tasks(&req.tasks)?;
    if req.seeds.is_empty() || req.episodes == 0 {
        bail!("nothing to run: give at least one seed and one episode");
    }
    if let Some(p) = &req.policy {
        let spec = cotbus_interceptor::PolicySpec::parse(p)?;
        cotbus_interceptor::build_policy(&spec)?;
    }
    let id = ConstellationId::new(&cfg.id)?;
    let specs = specs(suite, &tasks, &req.seeds, req.episodes);
    let mut results = req.out.as_ref().map(|d| ResultsFile::open(d)).transpose()?;

    let mut owned;
    let attached_bus;
    let mut driver = match running_state(&id) {
        Some(state) => {
            if state.reasoner != cfg.reasoner {
                bail!(
                    "constellation {} runs reasoner {:?}, not {:?}; pick another --id to start a separate one",
                    id.as_str(),
                    state.reasoner,
                    cfg.reasoner
                );
            }
            if state.actor != req.actor {
                bail!(
                    "constellation {} runs actor {:?}, not {:?}; pick another --id to start a separate one",
                    id.as_str(),
                    state.actor,
                    req.actor
                );
            }
            let (_, bus) = super::attach(&cfg.id)?;
            attached_bus = bus;
            let pids = state.services.iter().map(|s| (s.name.clone(), s.pid)).collect();
            Driver::Attached { bus: &attached_bus, pids }
        }
        None => {
            let mut c = cfg.clone();
            c.actor = req.actor.clone();
            owned = Constellation::start(&c)?;
            Driver::Owned(&mut owned)
        }
    };
    let bus = driver.bus();
    let condition = match &req.policy {
        Some(p) => {
            control::set_policy(bus, InterceptedHop::Cot, p)?;
            condition_of(p)
        }
        None => match control::get_policy(bus) {
            Ok(active) => condition_of(active["cot"]["spec"].as_str().unwrap_or("passthrough")),
            // The direct topology has no interceptor to ask.
            Err(_) => "clean".into(),
        },
    };
    let mut runner = EpisodeRunner::new(bus, cfg.chunk_timeout_ms, cfg.max_attempts)?;
    let records = run_specs(&mut driver, &mut runner, &specs, &condition, &req.actor, results.as_mut(), !req.json)?;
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
            "condition": condition, "actor": req.actor, "episodes": records.len(), "successes": ok,
            "success_rate": ok as f64 / records.len() as f64, "latency": latency, "records": records,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!("condition {condition}, actor {}", req.actor);
        print!("{}", success_table(&records));
        println!();
        print!("{}", runner.latency.table());
        if let Some(line) = guard_line(&records) {
            println!("\n{line}");
        }
    }
    Ok(())
}
