//! `cotbus sim libero-expert`: the scripted real-world expert ([`RealExpert`]) on LIBERO's init
//! states, as a success table per task.

use super::libero_parity::{parse_indices, Indices};
use anyhow::Result;
use cotbus_libero::real;
use cotbus_simulator::real_env::RealEnv;
use cotbus_simulator::real_expert::RealExpert;
use cotbus_simulator::{suite, Suites};
use std::time::Instant;

/// Options of `cotbus sim libero-expert`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Suites (`all`, or one of spatial, object, goal, long).
    #[arg(long, default_value = "object")]
    pub suite: Suites,
    /// Task indices within each suite: a range `0-9` or a list `0,3`.
    #[arg(long, default_value = "0-9", value_parser = parse_indices)]
    pub tasks: Indices,
    /// Init states (episodes), 0-49.
    #[arg(long, default_value = "0-9", value_parser = parse_indices)]
    pub inits: Indices,
    /// Fixture-sampler seed (the scene file of that seed).
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Print the rows as one JSON document.
    #[arg(long)]
    pub json: bool,
    /// Print every step's phase, end effector and object box to stderr.
    #[arg(long)]
    pub trace: bool,
}

/// Runs the expert and prints its success per task.
pub fn run(args: &Args) -> Result<()> {
    let mut rows = Vec::new();
    for s in args.suite.to_vec() {
        for &index in &args.tasks.0 {
            let task = suite::task(s, index)?;
            let mut env = RealEnv::open(&real::export_dir(), task, args.seed)?;
            let started = Instant::now();
            let (mut successes, mut steps, mut unsupported) = (0u32, 0u64, None);
            for &init in &args.inits.0 {
                env.reset(init as usize)?;
                let mut expert = match RealExpert::new(&env) {
                    Ok(e) => e,
                    Err(e) => {
                        unsupported = Some(e.to_string());
                        break;
                    }
                };
                while env.step_count() < s.max_steps() && !env.goal_reached() {
                    if args.trace {
                        eprintln!("{} {} eef {:.3?}", env.step_count(), expert.describe(&env), env.eef_pos());
                    }
                    let a = expert.act(&env);
                    env.apply(&a);
                }
                successes += u32::from(env.goal_reached());
                steps += u64::from(env.step_count());
            }
            let n = args.inits.0.len() as u32;
            let row = serde_json::json!({
                "suite": s.name(), "task": index, "instruction": task.instruction,
                "episodes": if unsupported.is_some() { 0 } else { n }, "successes": successes,
                "mean_steps": steps as f64 / f64::from(n), "wall_s": started.elapsed().as_secs_f64(),
                "unsupported": unsupported,
            });
            if !args.json {
                match &unsupported {
                    Some(why) => println!("{:<8} task {index}: not scripted ({why})", s.name()),
                    None => println!(
                        "{:<8} task {index}: {successes}/{n} ({:.0} steps a episode) {}",
                        s.name(),
                        steps as f64 / f64::from(n),
                        task.instruction
                    ),
                }
            }
            rows.push(row);
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    }
    Ok(())
}
