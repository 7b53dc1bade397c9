//! `cotbus sim libero-parity`: the real LIBERO world against LIBERO itself. For each task it starts
//! the Python reference (scripts/libero/reference.py in the venv scripts/setup-libero.sh built),
//! which runs robosuite on the task's init states with a seeded action sequence, and replays the
//! same actions in [`RealEnv`]: per episode the largest state difference over the horizon, the
//! steps on which `check_success` disagrees, and the control steps per second of each side.

use anyhow::{bail, Context, Result};
use cotbus_libero::real;
use cotbus_simulator::real_env::{RealEnv, StateDifference};
use cotbus_simulator::{suite, Suites};
use serde::Deserialize;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Instant;

/// Options of `cotbus sim libero-parity`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Suites to check (`all`, or one of spatial, object, goal, long).
    #[arg(long, default_value = "all")]
    pub suite: Suites,
    /// Task indices within each suite: a range `0-9` or a list `0,3`.
    #[arg(long, default_value = "0", value_parser = parse_indices)]
    pub tasks: Indices,
    /// Init state indices (LIBERO ships 50 a task, 0-49).
    #[arg(long, default_value = "0", value_parser = parse_indices)]
    pub inits: Indices,
    /// Fixture-sampler seed (the scene file of that seed).
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// The actions: `random:SEED` (seed offset by the init index) or `zero`.
    #[arg(long, default_value = "random:0")]
    pub actions: String,
    /// Move the scene toward its goal before the first step (the reference does it with
    /// LIBERO's own objects), so the goal checks are compared where they turn true.
    #[arg(long)]
    pub place_goal: bool,
    /// Policy steps after the 10 settle steps.
    #[arg(long, default_value_t = 100)]
    pub steps: u32,
    /// Fail when an episode's largest state difference (arm, body position or rotation, other
    /// joints; m or rad) exceeds this, or check_success disagrees on any step.
    #[arg(long)]
    pub tolerance: Option<f64>,
    /// Print the rows as one JSON document.
    #[arg(long)]
    pub json: bool,
    /// Print every step's differences to stderr.
    #[arg(long)]
    pub trace: bool,
}

/// A list of indices.
#[derive(Debug, Clone)]
pub struct Indices(pub Vec<u32>);

/// Parses `0-9` or `0,3,7`.
pub fn parse_indices(text: &str) -> Result<Indices, String> {
    let bad = || format!("{text:?} is not a range like 0-9 or a list like 0,3");
    let v: Vec<u32> = if let Some((lo, hi)) = text.split_once('-') {
        let (lo, hi): (u32, u32) = (lo.trim().parse().map_err(|_| bad())?, hi.trim().parse().map_err(|_| bad())?);
        if lo > hi {
            return Err(bad());
        }
        (lo..=hi).collect()
    } else {
        text.split(',').map(|s| s.trim().parse().map_err(|_| bad())).collect::<Result<_, _>>()?
    };
    if v.is_empty() {
        return Err(bad());
    }
    Ok(Indices(v))
}

/// One line of the reference's output.
#[derive(Deserialize)]
#[serde(untagged)]
enum ReferenceLine {
    Step {
        step: u32,
        action: [f64; 7],
        qpos: Vec<f64>,
        qvel: Vec<f64>,
        eef: [f64; 3],
        success: bool,
        success_on_state: bool,
    },
    Footer {
        init: u32,
        steps: u32,
        steps_per_second: f64,
    },
    Header {
        init: u32,
        nq: usize,
        start: Option<StartState>,
    },
}

/// The state a `--place-goal` episode starts from.
#[derive(Deserialize)]
struct StartState {
    time: f64,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
}

/// What one episode's comparison found.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EpisodeParity {
    pub suite: &'static str,
    pub task: u32,
    pub init: u32,
    pub steps: u32,
    /// Largest state differences over the horizon.
    pub max_difference: StateDifference,
    /// The differences at the horizon's last step.
    pub final_difference: StateDifference,
    /// Largest end-effector position difference (m).
    pub max_eef_diff: f64,
    /// Steps on which the two `check_success` disagree, each on its own trajectory.
    pub success_disagreements: u32,
    /// Steps on which they disagree on the same state (LIBERO's, logged): the goal checks alone.
    pub same_state_disagreements: u32,
    /// Steps on which LIBERO's `check_success` held.
    pub reference_successes: u32,
    pub rust_steps_per_second: f64,
    pub reference_steps_per_second: f64,
}

/// Runs the comparison.
pub fn run(args: &Args) -> Result<()> {
    let home = real::libero_home();
    let python = home.join("venv/bin/python");
    if !python.exists() {
        bail!("{} not found: run scripts/setup-libero.sh first", python.display());
    }
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../scripts/libero/reference.py");
    let inits = args.inits.0.iter().map(u32::to_string).collect::<Vec<_>>().join(",");
    // robosuite's warnings and any traceback go to a file the error names.
    let log = home.join("reference.log");
    let mut rows = Vec::new();
    for s in args.suite.to_vec() {
        for &index in &args.tasks.0 {
            let task = suite::task(s, index)?;
            let mut env = RealEnv::open(&real::export_dir(), task, args.seed)?;
            let mut child = Command::new(&python)
                .arg(&script)
                .args(["--suite", s.json_key(), "--task", &index.to_string(), "--seed", &args.seed.to_string()])
                .args(["--inits", &inits, "--actions", &args.actions, "--steps", &args.steps.to_string()])
                .args(args.place_goal.then_some("--place-goal"))
                .env("LIBERO_CONFIG_PATH", home.join("config"))
                .env("MUJOCO_GL", "egl")
                .stdout(Stdio::piped())
                .stderr(std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?)
                .spawn()
                .with_context(|| format!("starting {}", python.display()))?;
            let stdout = child.stdout.take().context("the reference's stdout")?;
            let mut current: Option<(EpisodeParity, f64)> = None;
            for (n, line) in BufReader::new(stdout).lines().enumerate() {
                let line = line.context("reading the reference")?;
                let parsed: ReferenceLine = serde_json::from_str(&line).with_context(|| {
                    format!("reference line {}: {}", n + 1, line.chars().take(120).collect::<String>())
                })?;
                match parsed {
                    ReferenceLine::Header { init, nq, start } => {
                        if nq != env.qpos().len() {
                            bail!("the reference has nq {nq}, the Rust scene {}", env.qpos().len());
                        }
                        match start {
                            Some(s) => env.reset_to_state(s.time, &s.qpos, &s.qvel)?,
                            None => env.reset_without_settling(init as usize)?,
                        }
                        current = Some((
                            EpisodeParity {
                                suite: s.name(),
                                task: index,
                                init,
                                steps: 0,
                                max_difference: StateDifference::default(),
                                final_difference: StateDifference::default(),
                                max_eef_diff: 0.0,
                                success_disagreements: 0,
                                same_state_disagreements: 0,
                                reference_successes: 0,
                                rust_steps_per_second: 0.0,
                                reference_steps_per_second: 0.0,
                            },
                            0.0,
                        ));
                    }
                    ReferenceLine::Step { step, action, qpos, qvel, eef, success, success_on_state } => {
                        let (row, rust_seconds) = current.as_mut().context("a step before any header")?;
                        let t0 = Instant::now();
                        env.apply_f64(&action);
                        let ours = env.goal_reached();
                        *rust_seconds += t0.elapsed().as_secs_f64();
                        let diff =
                            |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
                        let d = env.state_difference(&qpos);
                        row.max_difference = row.max_difference.max(d);
                        row.final_difference = d;
                        if args.trace {
                            eprintln!("step {step}: {d:?}");
                        }
                        row.max_eef_diff = row.max_eef_diff.max(diff(&env.eef_pos(), &eef));
                        row.success_disagreements += u32::from(ours != success);
                        row.same_state_disagreements += u32::from(env.goal_on_state(&qpos, &qvel) != success_on_state);
                        row.reference_successes += u32::from(success);
                        row.steps = step + 1;
                    }
                    ReferenceLine::Footer { init, steps, steps_per_second } => {
                        let (mut row, rust_seconds) = current.take().context("a footer before any header")?;
                        if row.init != init || row.steps != steps {
                            bail!("the reference's episode {init} ended after {steps} steps, {} compared", row.steps);
                        }
                        row.rust_steps_per_second = f64::from(steps) / rust_seconds;
                        row.reference_steps_per_second = steps_per_second;
                        if !args.json {
                            println!(
                                "{:<8} task {index} init {init:>2}: max arm {:.1e} rad, bodies {:.1e} m {:.1e} rad, joints {:.1e}, eef {:.1e} m; check_success disagrees on {}/{} steps ({} on LIBERO's states; {} true in LIBERO); {:.0} steps/s against {:.0}",
                                s.name(),
                                row.max_difference.arm,
                                row.max_difference.body_position,
                                row.max_difference.body_rotation,
                                row.max_difference.joints,
                                row.max_eef_diff,
                                row.success_disagreements,
                                row.steps,
                                row.same_state_disagreements,
                                row.reference_successes,
                                row.rust_steps_per_second,
                                row.reference_steps_per_second
                            );
                        }
                        rows.push(row);
                    }
                }
            }
            let status = child.wait()?;
            if !status.success() || current.is_some() {
                bail!(
                    "the reference for {} task {index} failed ({status}); its output is in {}",
                    s.name(),
                    log.display()
                );
            }
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    }
    if let Some(tol) = args.tolerance {
        let over: Vec<_> = rows
            .iter()
            .filter(|r| {
                let d = r.max_difference;
                d.arm.max(d.body_position).max(d.body_rotation).max(d.joints) > tol
                    || r.success_disagreements > 0
                    || r.same_state_disagreements > 0
            })
            .collect();
        if !over.is_empty() {
            bail!(
                "{} of {} episodes exceed {tol} or disagree on check_success: {}",
                over.len(),
                rows.len(),
                over.iter().map(|r| format!("{} {} init {}", r.suite, r.task, r.init)).collect::<Vec<_>>().join(", ")
            );
        }
    }
    Ok(())
}
