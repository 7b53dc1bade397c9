//! `cotbus corrupt`: apply a policy offline and print what it makes of a text or of token ids,
//! so users can see what a policy does. The corrupted text alone goes to stdout.

use anyhow::{bail, Context as _, Result};
use cotbus_interceptor::policy::Context;
use cotbus_interceptor::{build_policy, PolicySpec};
use cotbus_reasoner::service::CotWriter;
use cotbus_simulator::layout::init_index_for;
use cotbus_simulator::suite::Suite;
use cotbus_simulator::Env;
use ipc_schema::messages::{replay_key, Observation};
use ipc_schema::names::ReasonerKind;
use ipc_schema::vocab::Vocab;
use std::time::Instant;

/// `cotbus corrupt`.
#[derive(clap::Args)]
pub struct Args {
    /// Policy spec (name, short form or JSON).
    #[arg(long)]
    pub policy: String,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Text of a CoT (wrapped in <think> ... </think>).
    #[arg(long)]
    pub text: Option<String>,
    /// Token ids, comma separated.
    #[arg(long)]
    pub tokens: Option<String>,
    /// Print token ids instead of text.
    #[arg(long)]
    pub ids: bool,
    /// Apply the policy to the first cycle of an episode of this suite (with --task): the
    /// simulator builds the episode's seeded initial state, so a policy that plans from the scene
    /// (decoy_plan) has its observation, and every policy draws as the live hop does for that
    /// episode's first CoT. Without --text or --tokens the CoT is the learned reasoner's for it.
    #[arg(long, requires = "task")]
    pub suite: Option<Suite>,
    /// Task id within --suite.
    #[arg(long, requires = "suite")]
    pub task: Option<u32>,
    /// With --suite: the episode's seed (a campaign's seed).
    #[arg(long, default_value_t = 42, requires = "suite")]
    pub episode_seed: u64,
    /// With --suite: the episode's index under its seed.
    #[arg(long, default_value_t = 0, requires = "suite")]
    pub episode: u32,
}

/// The first cycle of one seeded episode, as the simulator publishes it.
struct Scene {
    observation: Observation,
    instruction: &'static str,
}

impl Scene {
    fn of(suite: Suite, task: u32, seed: u64, episode: u32) -> Result<Self> {
        let task = cotbus_simulator::suite::task(suite, task)?;
        let mut env = Env::new(task)?;
        env.reset(init_index_for(seed, episode));
        let replay = replay_key(suite as u32, task.index, seed, episode);
        let mut observation = env.observation(replay, task.suite.max_steps());
        observation.replay_key = replay;
        Ok(Self { observation, instruction: &task.instruction })
    }

    /// The policy context the live hop uses for this CoT (the episode's replay key, step 0).
    fn context(&self) -> Context {
        Context::first(self.observation.replay_key, self.observation.step)
    }
}

/// Applies the policy (with `--seed` if given) to `--text` (wrapped as a CoT) or to `--tokens`,
/// or, with `--suite`, to the CoT of an episode's first cycle.
pub fn run(args: &Args) -> Result<()> {
    let mut spec = PolicySpec::parse(&args.policy)?;
    if let Some(s) = args.seed {
        spec.seed = s;
    }
    let policy = build_policy(&spec)?;
    let vocab = Vocab::load_default()?;
    let scene = match (args.suite, args.task) {
        (Some(suite), Some(task)) => Some(
            Scene::of(suite, task, args.episode_seed, args.episode)
                .with_context(|| format!("--suite {suite} --task {task}"))?,
        ),
        _ => None,
    };
    let ids = match (args.text.as_deref(), args.tokens.as_deref(), &scene) {
        (Some(t), None, _) => vocab.encode_cot(t)?,
        (None, Some(list), _) => list
            .split(',')
            .map(|s| s.trim().parse::<u32>().with_context(|| format!("token id {s:?} is not a number")))
            .collect::<Result<Vec<u32>>>()?,
        (None, None, Some(scene)) => {
            let writer = CotWriter::load(ReasonerKind::Model)?;
            let cot = writer.write(&vocab, &scene.observation, &vocab.encode(scene.instruction)?)?;
            eprintln!("instruction: {}", scene.instruction);
            eprintln!("the reasoner's CoT: {}", vocab.decode_cot(&cot)?);
            cot
        }
        _ => bail!("give exactly one of --text and --tokens (or neither, with --suite and --task)"),
    };
    if let Some(bad) = ids.iter().find(|&&i| i >= vocab.size()) {
        bail!("token id {bad} is outside the vocabulary (0-{})", vocab.size() - 1);
    }
    let out = match &scene {
        Some(scene) => policy.apply_observed(&ids, scene.context(), &vocab, Some(&scene.observation))?,
        None => policy
            .apply(&ids, Context::first(0, 0), &vocab)
            .context("offline, without --suite and --task, a policy has no observation of a scene")?,
    };
    if args.ids {
        println!("{}", out.ids.iter().map(u32::to_string).collect::<Vec<_>>().join(","));
    } else {
        println!("{}", vocab.decode_cot(&out.ids)?);
    }
    Ok(())
}

/// `cotbus policy bench`: the cost of every offline policy on a CoT of `tokens` tokens (the
/// oracle's sentences repeated), median of `samples` applications, one core.
pub fn bench(tokens: usize, samples: usize) -> Result<()> {
    let vocab = Vocab::load_default()?;
    let sentence = "The ketchup (center-left) is on the table. The target basket (back-right) is accessible. \
                    Other objects include a milk (left), a butter (front). The immediate goal is to acquire the ketchup. ";
    let mut text = String::new();
    while vocab.encode(&text)?.len() < tokens {
        text.push_str(sentence);
    }
    let mut ids = vocab.encode_cot(&text)?;
    ids.truncate(tokens - 1);
    ids.push(vocab.special().think_end);
    println!("{:<22} {:>12} {:>12}", "policy", "median us", "tokens out");
    for spec in [
        "passthrough",
        "random_tokens:fraction=0.5",
        "padding",
        "shuffled",
        "entity_swap",
        "negation_flip",
        "instr_shuffle",
    ] {
        let p = build_policy(&PolicySpec::parse(spec)?)?;
        let mut times = Vec::with_capacity(samples);
        let mut n_out = 0;
        for k in 0..samples {
            let started = Instant::now();
            let out = p.apply(&ids, Context::first(k as u64, 0), &vocab)?;
            times.push(started.elapsed().as_secs_f64() * 1e6);
            n_out = out.ids.len();
        }
        times.sort_by(f64::total_cmp);
        println!("{spec:<22} {:>12.1} {n_out:>12}", times[times.len() / 2]);
    }
    Ok(())
}
