//! `cotbus tokenizer train`: trains the shipped tokenizer on oracle CoTs from expert rollouts of
//! LIBERO-Object and on all 40 instructions.

use anyhow::{Context, Result};
use cotbus_reasoner::oracle;
use cotbus_simulator::{episode, expert, suite, Env};
use ipc_schema::vocab::Vocab;
use std::path::{Path, PathBuf};

/// `cotbus tokenizer`'s subcommands.
#[derive(clap::Subcommand)]
pub enum Action {
    /// Train the tokenizer on oracle CoTs and write it.
    Train {
        #[arg(long, default_value_os_t = ipc_schema::vocab::default_tokenizer_path())]
        out: PathBuf,
        /// Initial states per task to roll out for the corpus.
        #[arg(long, default_value_t = 6)]
        inits: u32,
    },
}

pub fn run(action: &Action) -> Result<()> {
    match action {
        Action::Train { out, inits } => train(out, *inits),
    }
}

/// Vocabulary size of the shipped tokenizer.
pub const VOCAB_SIZE: usize = 1024;

/// The training corpus: every instruction, and the oracle's CoT at every chunk of `inits`
/// expert episodes per task of all four suites (the tokenizer only fixes the byte-pair merges, so
/// overlap with evaluation states is harmless).
pub fn corpus(inits: u32) -> Result<Vec<String>> {
    let mut texts: Vec<String> = suite::all_tasks().iter().map(|t| t.instruction.clone()).collect();
    for t in suite::all_tasks() {
        let mut env = Env::new(t)?;
        for init in 0..inits {
            env.reset(init);
            episode::run_episode(&mut env, 0, t.suite.max_steps(), |_, o| {
                texts.push(oracle::annotate(o, &t.instruction));
                Some(episode::chunk_for(o, expert::expert_chunk(o)))
            });
        }
    }
    Ok(texts)
}

/// Trains and writes the tokenizer to `out`.
pub fn train(out: &Path, inits: u32) -> Result<()> {
    let texts = corpus(inits)?;
    let vocab = Vocab::train(texts.iter(), VOCAB_SIZE)?;
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    vocab.save(out).with_context(|| format!("writing {}", out.display()))?;
    let ids: usize = texts.iter().map(|t| vocab.encode(t).map_or(0, |v| v.len())).sum();
    println!(
        "tokenizer: {} ids, trained on {} texts, {:.1} tokens per text on average; written to {}",
        vocab.size(),
        texts.len(),
        ids as f64 / texts.len() as f64,
        out.display()
    );
    Ok(())
}
