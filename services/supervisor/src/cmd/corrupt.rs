//! `cotbus corrupt`: apply a policy offline and print what it makes of a text or of token ids,
//! so users can see what a policy does. The corrupted text alone goes to stdout.

use anyhow::{bail, Context as _, Result};
use cotbus_interceptor::policy::Context;
use cotbus_interceptor::{build_policy, PolicySpec};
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
}

/// Applies the policy (with `--seed` if given) to `--text` (wrapped as a CoT) or to `--tokens`.
pub fn run(args: &Args) -> Result<()> {
    let mut spec = PolicySpec::parse(&args.policy)?;
    if let Some(s) = args.seed {
        spec.seed = s;
    }
    let (text, tokens, ids_out) = (args.text.as_deref(), args.tokens.as_deref(), args.ids);
    let policy = build_policy(&spec)?;
    let vocab = Vocab::load_default()?;
    let ids = match (text, tokens) {
        (Some(t), None) => vocab.encode_cot(t)?,
        (None, Some(list)) => list
            .split(',')
            .map(|s| s.trim().parse::<u32>().with_context(|| format!("token id {s:?} is not a number")))
            .collect::<Result<Vec<u32>>>()?,
        _ => bail!("give exactly one of --text and --tokens"),
    };
    if let Some(bad) = ids.iter().find(|&&i| i >= vocab.size()) {
        bail!("token id {bad} is outside the vocabulary (0-{})", vocab.size() - 1);
    }
    let out = policy.apply(&ids, Context::first(0, 0), &vocab)?;
    if ids_out {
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
