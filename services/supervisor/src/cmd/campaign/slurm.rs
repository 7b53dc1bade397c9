//! `cotbus campaign --backend slurm`: the plan as a Slurm job array, one shard a task.
//!
//! The command records the plan in DIR, counts each shard's remaining episodes, writes
//! `DIR/slurm/campaign.sbatch` for an array of the shards that have episodes left, submits it
//! with `sbatch`, follows it with `squeue` (a progress bar over the episodes recorded so far),
//! asks `sacct` how each task ended where accounting is on, and merges the shards' files. Run
//! again, it follows an array it submitted that still runs, and otherwise resubmits only the
//! shards with episodes left: a cancelled or failed task loses at most its episodes in flight.
//!
//! Every task runs `cotbus campaign --plan DIR/plan.toml --out DIR --shard I/N`, on this
//! `cotbus` binary and its service binaries, by absolute path: DIR and the binaries must be on a
//! filesystem every node sees.

use super::{lock_dir, record_plan, recorded_keys, remaining, Args, LockKind, Plan, Shard, PLAN_FILE};
use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// The Slurm options of `cotbus campaign --backend slurm`.
#[derive(clap::Args, Debug, Clone)]
pub struct SlurmArgs {
    /// Shards of a Slurm campaign: one array task each.
    #[arg(long, default_value_t = 4)]
    pub shards: u32,
    /// The partition the array runs in (default: the cluster's default partition).
    #[arg(long)]
    pub partition: Option<String>,
    /// Each task's time limit, as sbatch takes it (`30`, `2:00:00`, `1-00:00:00`).
    #[arg(long)]
    pub time: Option<String>,
    /// CPUs each task asks for; `--jobs` constellations run in each (about one CPU each).
    #[arg(long, default_value_t = 1)]
    pub cpus_per_task: u32,
    /// Seconds between two looks at the array (squeue).
    #[arg(long, default_value_t = 5)]
    pub poll_s: u64,
}

/// The folder of the array's script, its job id and the tasks' output.
fn slurm_dir(out: &Path) -> PathBuf {
    out.join("slurm")
}

/// Runs `plan` as a Slurm job array into `args.out`.
pub fn run(args: &Args, plan: &Plan) -> Result<()> {
    let s = &args.slurm;
    if s.shards == 0 || s.shards > super::shard::MAX_SHARDS {
        bail!("--shards {}: give 1 to {}", s.shards, super::shard::MAX_SHARDS);
    }
    if s.cpus_per_task == 0 {
        bail!("--cpus-per-task 0: a task needs a CPU");
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let out = args.out.canonicalize().with_context(|| format!("resolving {}", args.out.display()))?;
    let _lock = lock_dir(&out, LockKind::Follow)?;
    std::fs::create_dir_all(slurm_dir(&out))?;
    record_plan(plan, &out)?;
    let base = args.target.load()?;

    let left = left_per_shard(plan, &out, &base, s.shards)?;
    let total: usize = left.values().sum();
    let job = match running_job(&out)? {
        Some(job) => {
            eprintln!("job array {job} of this folder still runs; following it");
            job
        }
        None => {
            if left.is_empty() {
                let m = super::merge(&out)?;
                eprintln!("campaign {}: every episode is recorded ({} in {})", plan.name, m.episodes, out.display());
                return Ok(());
            }
            let script = write_script(args, &out, &left)?;
            let job = submit(&script)?;
            std::fs::write(slurm_dir(&out).join("job"), format!("{job}\n"))?;
            let shards: Vec<String> = left.keys().map(|i| i.to_string()).collect();
            eprintln!(
                "submitted job array {job}: shards {} of {}, {} episodes (script {})",
                shards.join(","),
                s.shards,
                total,
                script.display()
            );
            job
        }
    };
    follow(&job, &out, total as u64, s.poll_s)?;
    report_tasks(&job, &out);
    let m = super::merge(&out)?;
    let left = left_per_shard(plan, &out, &base, s.shards)?;
    if !left.is_empty() {
        let which: Vec<String> = left.iter().map(|(i, n)| format!("shard {i}: {n}")).collect();
        bail!(
            "campaign {}: {} episodes are left ({}); their tasks failed or were cancelled (their output is in {}). \
             Run the same command again to resubmit those shards",
            plan.name,
            left.values().sum::<usize>(),
            which.join(", "),
            slurm_dir(&out).display()
        );
    }
    println!("campaign {}: done through Slurm job {job}; {} episodes in {}", plan.name, m.episodes, out.display());
    Ok(())
}

/// Each shard's remaining episodes (only shards that have some), by what the folder records.
fn left_per_shard(
    plan: &Plan,
    out: &Path,
    base: &crate::config::ConstellationConfig,
    shards: u32,
) -> Result<BTreeMap<u32, usize>> {
    let done = recorded_keys(out)?;
    let (blocks, skipped) = remaining(plan, &done, base.llm_endpoint(), None)?;
    for s in &skipped {
        eprintln!("skipped: {s} (no [llm] endpoint configured)");
    }
    let mut left = BTreeMap::new();
    for b in &blocks {
        for spec in &b.specs {
            let key = super::key_of(&b.victim, &b.condition, spec);
            *left.entry(Shard::of(&key, shards).index).or_default() += 1;
        }
    }
    Ok(left)
}

/// Quotes `s` for bash (single quotes; a single quote inside becomes '\'').
fn quoted(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// Writes the array's sbatch script for the shards in `left`.
fn write_script(args: &Args, out: &Path, left: &BTreeMap<u32, usize>) -> Result<PathBuf> {
    let s = &args.slurm;
    let exe = std::env::current_exe().context("finding this cotbus binary")?;
    let bins = crate::constellation::bin_dir()?;
    let dir = slurm_dir(out);
    let array: Vec<String> = left.keys().map(|i| i.to_string()).collect();
    let plan_name = args.plan.rsplit('/').next().unwrap_or("plan").trim_end_matches(".toml");
    let mut text = String::from("#!/bin/bash\n");
    text += "# Written by `cotbus campaign --backend slurm`: one shard of the plan a task.\n";
    text += &format!("#SBATCH --job-name=cotbus-{}\n", plan_name.replace(|c: char| !c.is_ascii_alphanumeric(), "-"));
    text += &format!("#SBATCH --array={}\n", array.join(","));
    text += "#SBATCH --ntasks=1\n";
    text += &format!("#SBATCH --cpus-per-task={}\n", s.cpus_per_task);
    text += &format!("#SBATCH --output={}/task-%a.out\n", dir.display());
    if let Some(p) = &s.partition {
        text += &format!("#SBATCH --partition={p}\n");
    }
    if let Some(t) = &s.time {
        text += &format!("#SBATCH --time={t}\n");
    }
    text += "set -euo pipefail\n";
    text += &format!("export COTBUS_BIN_DIR={}\n", quoted(&bins.to_string_lossy()));
    if let Some(logs) = std::env::var_os("COTBUS_LOG_DIR") {
        text += &format!("export COTBUS_LOG_DIR={}\n", quoted(&logs.to_string_lossy()));
    }
    let mut cmd = format!(
        "exec {} campaign --plan {} --out {} --jobs {} --shard \"${{SLURM_ARRAY_TASK_ID}}/{}\"",
        quoted(&exe.to_string_lossy()),
        quoted(&out.join(PLAN_FILE).to_string_lossy()),
        quoted(&out.to_string_lossy()),
        args.jobs.max(1),
        s.shards
    );
    if let Some(config) = &args.target.config {
        let config = config.canonicalize().with_context(|| format!("resolving {}", config.display()))?;
        cmd += &format!(" --config {}", quoted(&config.to_string_lossy()));
    }
    text += &cmd;
    text += "\n";
    let path = dir.join("campaign.sbatch");
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

/// Runs a Slurm command, saying what to do when Slurm is not there.
fn slurm(program: &str, args: &[&str]) -> Result<std::process::Output> {
    Command::new(program).args(args).output().map_err(|e| {
        anyhow::anyhow!(
            "cannot run {program} ({e}): is Slurm installed and on PATH? (scripts/slurm-up.sh makes a \
             one-node cluster of this machine)"
        )
    })
}

/// Submits `script`; returns the array's job id.
fn submit(script: &Path) -> Result<String> {
    let out = slurm("sbatch", &["--parsable", &script.to_string_lossy()])?;
    if !out.status.success() {
        bail!("sbatch {} failed: {}", script.display(), String::from_utf8_lossy(&out.stderr).trim());
    }
    // `--parsable` prints `jobid` or `jobid;cluster`.
    let text = String::from_utf8_lossy(&out.stdout);
    let job = text.trim().split(';').next().unwrap_or("").to_string();
    if job.is_empty() || !job.bytes().all(|b| b.is_ascii_digit()) {
        bail!("sbatch printed {text:?}, not a job id");
    }
    Ok(job)
}

/// The states squeue lists for the tasks of `job` still queued or running.
fn queued(job: &str) -> Result<Vec<String>> {
    let out = slurm("squeue", &["-h", "-j", job, "-o", "%T"])?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        // A job squeue has forgotten is done.
        if err.contains("Invalid job id") {
            return Ok(Vec::new());
        }
        bail!("squeue -j {job} failed: {}", err.trim());
    }
    Ok(String::from_utf8_lossy(&out.stdout).lines().map(|l| l.trim().to_string()).filter(|l| !l.is_empty()).collect())
}

/// The job array this folder submitted, if it is still queued or running.
fn running_job(out: &Path) -> Result<Option<String>> {
    let Ok(text) = std::fs::read_to_string(slurm_dir(out).join("job")) else { return Ok(None) };
    let job = text.trim().to_string();
    if job.is_empty() {
        return Ok(None);
    }
    Ok((!queued(&job)?.is_empty()).then_some(job))
}

/// Lines in the folder's shard files: what the progress bar counts (the tasks append only
/// there; episodes.jsonl changes only at the merge).
fn recorded_lines(out: &Path) -> u64 {
    crate::report::episode_files(out)
        .unwrap_or_default()
        .iter()
        .filter(|p| !p.ends_with(crate::report::EPISODES_FILE))
        .filter_map(|p| std::fs::read(p).ok())
        .map(|b| b.iter().filter(|&&c| c == b'\n').count() as u64)
        .sum()
}

/// Waits until no task of `job` is queued or running, with a progress bar over the lines the
/// tasks append against the `total` episodes that were left.
fn follow(job: &str, out: &Path, total: u64, poll_s: u64) -> Result<()> {
    let start = recorded_lines(out);
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "job {prefix}: {pos}/{len} episodes [{bar:30}] {per_sec}, ETA {eta} {msg}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_prefix(job.to_string());
    loop {
        let states = queued(job)?;
        bar.set_position(recorded_lines(out).saturating_sub(start));
        if states.is_empty() {
            break;
        }
        let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
        for s in &states {
            *counts.entry(s.as_str()).or_default() += 1;
        }
        bar.set_message(counts.iter().map(|(s, n)| format!("{n} {}", s.to_lowercase())).collect::<Vec<_>>().join(", "));
        std::thread::sleep(Duration::from_secs(poll_s.max(1)));
    }
    bar.finish_and_clear();
    eprintln!("job {job}: {} episodes recorded by its tasks", recorded_lines(out).saturating_sub(start));
    Ok(())
}

/// Says how each task of `job` ended, where Slurm keeps accounting (sacct); a cluster without
/// it says so, and the episodes left tell the rest.
fn report_tasks(job: &str, out: &Path) {
    match slurm("sacct", &["-j", job, "-n", "-P", "-X", "-o", "JobID,State,ExitCode"]) {
        Ok(o) if o.status.success() && !o.stdout.is_empty() => {
            for line in String::from_utf8_lossy(&o.stdout).lines() {
                let f: Vec<&str> = line.split('|').collect();
                if f.len() == 3 && f[1] != "COMPLETED" {
                    eprintln!(
                        "task {}: {} (exit {}); its output: {}/task-*.out",
                        f[0],
                        f[1],
                        f[2],
                        slurm_dir(out).display()
                    );
                }
            }
        }
        _ => eprintln!(
            "sacct has no record of job {job} (accounting is off); the episodes left say which shards to rerun"
        ),
    }
}
