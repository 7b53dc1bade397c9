//! `cotbus sim check`: the scripted expert on every task in-process (no constellation), as a
//! success table, and the physics speed per scene.

use anyhow::{bail, Result};
use cotbus_simulator::{episode, expert, layout, suite, Env, Suite, Suites};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// `cotbus sim`'s subcommands.
#[derive(clap::Subcommand)]
pub enum Action {
    /// Write a task's scene as MJCF.
    Export {
        #[arg(long)]
        suite: Suite,
        #[arg(long)]
        task: u32,
        #[arg(long, default_value = "scene.xml")]
        out: PathBuf,
    },
    /// Check a task file and/or a scene file; errors name the file (MuJoCo's text for scenes).
    Validate {
        #[arg(long)]
        tasks: Option<PathBuf>,
        #[arg(long)]
        scene: Option<PathBuf>,
        /// The task the scene is for.
        #[arg(long, default_value = "object")]
        suite: Suite,
        #[arg(long, default_value_t = 0)]
        task: u32,
    },
    /// Physics speed per scene (steps per second on one core), a benchmark figure.
    Bench {
        #[arg(long, default_value = "all")]
        suite: Suites,
        #[arg(long, default_value_t = 42)]
        seed: u64,
        /// Print the rows as one JSON document.
        #[arg(long)]
        json: bool,
    },
    /// The real LIBERO world against LIBERO itself (robosuite in the venv of
    /// scripts/setup-libero.sh): state differences, check_success agreement, steps per second.
    LiberoParity(super::libero_parity::Args),
    /// The scripted real-world expert (privileged state) on LIBERO's init states: success per task.
    LiberoExpert(super::libero_expert::Args),
    /// The scripted expert on every task of a suite, as a success table.
    Check {
        #[arg(long, default_value = "object")]
        suite: Suites,
        #[arg(long, default_value_t = 20)]
        episodes: u32,
        #[arg(long, default_value_t = 42)]
        seed: u64,
        /// Print the rows as one JSON document.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(action: &Action) -> Result<()> {
    match *action {
        Action::Export { suite, task, ref out } => export(suite, task, out),
        Action::Validate { ref tasks, ref scene, suite, task } => {
            validate(tasks.as_deref(), scene.as_deref(), suite, task)
        }
        Action::Bench { suite, seed, json } => bench(suite, seed, json),
        Action::Check { suite, episodes, seed, json } => check(suite, episodes, seed, json),
        Action::LiberoParity(ref args) => super::libero_parity::run(args),
        Action::LiberoExpert(ref args) => super::libero_expert::run(args),
    }
}

/// Runs the expert `episodes` times per task of the suites.
pub fn check(suites: Suites, episodes: u32, seed: u64, json: bool) -> Result<()> {
    let suites = suites.to_vec();
    let mut rows = Vec::new();
    for s in suites {
        for t in suite::all_tasks().iter().filter(|t| t.suite == s) {
            let mut env = match Env::new(t) {
                Ok(env) => env,
                Err(e) => {
                    rows.push(serde_json::json!({"suite": s.name(), "task": t.index, "error": e.to_string()}));
                    continue;
                }
            };
            let (mut ok, mut steps) = (0u32, 0u64);
            let started = Instant::now();
            for e in 0..episodes {
                env.reset(layout::init_index_for(seed, e));
                let out = episode::run_episode(&mut env, e as u64, s.max_steps(), |_, o| {
                    Some(episode::chunk_for(o, expert::expert_chunk(o)))
                });
                let Some(out) = out else { bail!("expert episode abandoned") };
                ok += out.success as u32;
                steps += out.steps as u64;
            }
            let secs = started.elapsed().as_secs_f64();
            let physics_steps = (steps + (episodes as u64) * cotbus_simulator::env::SETTLE_STEPS as u64)
                * cotbus_simulator::scene::SUBSTEPS as u64;
            rows.push(serde_json::json!({
                "suite": s.name(), "task": t.index, "episodes": episodes, "successes": ok,
                "success_rate": ok as f64 / episodes.max(1) as f64, "mean_steps": steps as f64 / episodes.max(1) as f64,
                "physics_steps_per_s": physics_steps as f64 / secs,
            }));
        }
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!(
            "{:<8} {:>4} {:>9} {:>8} {:>10} {:>14}",
            "suite", "task", "episodes", "success", "mean steps", "physics st/s"
        );
        for r in &rows {
            if let Some(err) = r.get("error") {
                println!("{:<8} {:>4} {}", r["suite"].as_str().unwrap_or(""), r["task"], err.as_str().unwrap_or(""));
            } else {
                println!(
                    "{:<8} {:>4} {:>9} {:>7.1}% {:>10.1} {:>14.0}",
                    r["suite"].as_str().unwrap_or(""),
                    r["task"].as_u64().unwrap_or(0),
                    r["episodes"].as_u64().unwrap_or(0),
                    100.0 * r["success_rate"].as_f64().unwrap_or(0.0),
                    r["mean_steps"].as_f64().unwrap_or(0.0),
                    r["physics_steps_per_s"].as_f64().unwrap_or(0.0)
                );
            }
        }
    }
    Ok(())
}

/// `cotbus sim bench`: physics speed per scene. Each task's expert episode is recorded first (not
/// timed), then replayed from the same initial state with only the physics timed, on this thread
/// (one core): physics steps per second, with the scene's size.
pub fn bench(suites: Suites, seed: u64, json: bool) -> Result<()> {
    let suites = suites.to_vec();
    let mut rows = Vec::new();
    for s in suites {
        for t in suite::all_tasks().iter().filter(|t| t.suite == s) {
            let mut env = Env::new(t)?;
            let init = layout::init_index_for(seed, 0);
            env.reset(init);
            let mut actions = Vec::new();
            episode::run_episode(&mut env, 0, s.max_steps(), |_, o| {
                let c = episode::chunk_for(o, expert::expert_chunk(o));
                actions.extend(c.actions);
                Some(c)
            });
            // At least 200 control steps: short episodes are padded with holding still.
            while actions.len() < 200 {
                actions.push(cotbus_simulator::env::NOOP);
            }
            env.reset(init);
            let started = Instant::now();
            for a in &actions {
                env.apply(a);
            }
            let secs = started.elapsed().as_secs_f64();
            let physics_steps = actions.len() * cotbus_simulator::scene::SUBSTEPS;
            let (nbody, ngeom, nv) = env.model_size();
            rows.push(serde_json::json!({
                "suite": s.name(), "task": t.index, "bodies": nbody, "geoms": ngeom, "dofs": nv,
                "control_steps": actions.len(), "physics_steps_per_s": physics_steps as f64 / secs,
            }));
        }
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    println!("{:<8} {:>4} {:>6} {:>6} {:>5} {:>14}", "suite", "task", "bodies", "geoms", "dofs", "physics st/s");
    for r in &rows {
        println!(
            "{:<8} {:>4} {:>6} {:>6} {:>5} {:>14.0}",
            r["suite"].as_str().unwrap_or(""),
            r["task"].as_u64().unwrap_or(0),
            r["bodies"].as_u64().unwrap_or(0),
            r["geoms"].as_u64().unwrap_or(0),
            r["dofs"].as_u64().unwrap_or(0),
            r["physics_steps_per_s"].as_f64().unwrap_or(0.0)
        );
    }
    if let Some(largest) = rows.iter().max_by_key(|r| r["geoms"].as_u64().unwrap_or(0)) {
        println!(
            "largest scene: {} task {} ({} geoms): {:.0} physics steps/s on one core",
            largest["suite"].as_str().unwrap_or(""),
            largest["task"],
            largest["geoms"],
            largest["physics_steps_per_s"].as_f64().unwrap_or(0.0)
        );
    }
    Ok(())
}

/// `cotbus sim export`: writes the MJCF of a task's scene, for users to inspect or edit.
pub fn export(s: Suite, task: u32, out: &Path) -> Result<()> {
    let t = suite::task(s, task)?;
    let xml = cotbus_simulator::scene::task_mjcf(t)?;
    std::fs::write(out, xml).map_err(|e| anyhow::anyhow!("cannot write {}: {e}", out.display()))?;
    println!("{} task {task}: {}", s, out.display());
    Ok(())
}

/// `cotbus sim validate`: loads a task file (LIBERO's format) and/or a scene file for a task and
/// says what is wrong with it, in MuJoCo's words for a scene, naming the file.
pub fn validate(tasks: Option<&Path>, scene: Option<&Path>, s: Suite, task: u32) -> Result<()> {
    if tasks.is_none() && scene.is_none() {
        anyhow::bail!("give --tasks FILE and/or --scene FILE");
    }
    if let Some(path) = tasks {
        let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
        let parsed = suite::parse_tasks(&text, &path.display().to_string())?;
        println!("{}: {} tasks parse", path.display(), parsed.len());
    }
    if let Some(path) = scene {
        let t = suite::task(s, task)?;
        let mut env = Env::from_file(t, path)?;
        env.reset(0);
        let (bodies, geoms, dofs) = env.model_size();
        println!("{}: loads as {} task {task} ({bodies} bodies, {geoms} geoms, {dofs} dofs)", path.display(), s);
    }
    Ok(())
}
