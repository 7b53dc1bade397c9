//! `cotbus train reasoner|actor|control`: trains a learned model on collected demonstrations and
//! writes its weights, manifest and loss curve. `actor` is the reasoning actor (it reads the
//! CoT); `control` the same network without the CoT.

use anyhow::{bail, Context, Result};
use candle_nn::VarMap;
use cotbus_learn::actor::ActorModelConfig;
use cotbus_learn::dataset::{read_jsonl, Sample};
use cotbus_learn::reasoner::{self as reasoner, CotExample, ReasonerModelConfig};
use cotbus_learn::train::{
    checkpoint_to_resume, commit, missing_tensors, remove_checkpoint, save, Checkpointing, Manifest, TrainConfig,
};
use indicatif::{ProgressBar, ProgressStyle};
use ipc_schema::vocab::Vocab;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The models `cotbus train` knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum TrainedModel {
    Reasoner,
    #[value(alias = "reasoning")]
    Actor,
    Control,
}

impl TrainedModel {
    /// The name the command line gives it.
    fn name(self) -> &'static str {
        match self {
            Self::Reasoner => "reasoner",
            Self::Actor => "actor",
            Self::Control => "control",
        }
    }

    /// The file (in the models folder) it is saved as.
    fn file(self) -> &'static str {
        match self {
            Self::Reasoner => cotbus_learn::reasoner::REASONER_FILE,
            Self::Actor => "actor_reasoning",
            Self::Control => "actor_control",
        }
    }
}

/// Held-out CoTs the reasoner writes after training, for its exact-match and token accuracy.
const REASONER_EVAL: usize = 400;

fn progress_bar(steps: usize) -> ProgressBar {
    let bar = ProgressBar::new(steps as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:30}] {pos}/{len} steps, {elapsed} elapsed, ETA {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar
}

/// What to train (the arguments of `cotbus train`).
#[derive(clap::Args)]
pub struct Args {
    /// reasoner (writes the CoT), actor (the reasoning actor; alias reasoning) or control.
    #[arg(value_enum)]
    pub model: TrainedModel,
    /// Folders holding demos.jsonl (comma-separated: their samples are pooled).
    #[arg(long, value_delimiter = ',', default_value = "data")]
    pub data: Vec<PathBuf>,
    #[arg(long, default_value_t = 3000)]
    pub steps: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Peak learning rate (after warm-up; cosine decay to the end).
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Fine-tune: start from the weights of this model in this models folder (for example
    /// assets/models) instead of seeded random ones.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Save an exponential moving average of the weights, with this decay a step (e.g. 0.999),
    /// instead of the last step's weights.
    #[arg(long)]
    pub ema: Option<f64>,
    /// Actors that read the CoT: train with this share (0-1) of the samples' CoTs replaced by
    /// a masked trace (--cot-mask), so the actor relies less on its CoT (0: none; the zoo's
    /// members use 0.5 and 0.9).
    #[arg(long)]
    pub cot_dropout: Option<f64>,
    /// With --cot-dropout: what a dropped CoT becomes. empty: the empty trace (the network
    /// learns to act without a CoT); noise: a trace of the same length of random ordinary tokens
    /// (it learns to act past a CoT that says nothing).
    #[arg(long, default_value = "empty", requires = "cot_dropout")]
    pub cot_mask: cotbus_learn::actor_training::CotMask,
    #[arg(long, default_value_os_t = cotbus_actor::decoder::models_dir())]
    pub out: PathBuf,
    /// Save a checkpoint in --out every this many steps (0: none). Started again with the
    /// same settings, a run cut off goes on from its last checkpoint, to the weights an
    /// uninterrupted run ends with.
    #[arg(long, default_value_t = 250)]
    pub checkpoint_every: usize,
}

/// Trains `req.model` on the pooled `demos.jsonl` of its data folders; the samples of every
/// tenth training initial state are held out for validation.
pub fn run(req: &Args) -> Result<()> {
    let (which, file) = (req.model.name(), req.model.file());
    let (steps, seed, out) = (req.steps, req.seed, req.out.as_path());
    let mut samples = Vec::new();
    let mut names = Vec::new();
    for dir in &req.data {
        let path = dir.join("demos.jsonl");
        samples.extend(
            read_jsonl(&path)
                .with_context(|| format!("reading {} (collect it with `cotbus data collect`)", path.display()))?,
        );
        names.push(path.display().to_string());
    }
    let (val, tr): (Vec<_>, Vec<_>) = samples.into_iter().partition(|s| s.init % 10 == 0);
    let vocab = Vocab::load_default()?;
    let init = match &req.init {
        Some(dir) => {
            let weights = dir.join(format!("{file}.safetensors"));
            if !weights.is_file() {
                bail!("--init {}: no {} there to fine-tune from", dir.display(), weights.display());
            }
            Some(weights.display().to_string())
        }
        None => None,
    };
    let data_name = names.join(",");
    // The model's configuration follows from its name and the vocabulary; the rest of what makes
    // the run is in `TrainConfig` and the sample count, which the checkpoint records too.
    let checkpoint = Checkpointing {
        file: out.join(format!("{file}.checkpoint.json")),
        every: req.checkpoint_every,
        run: format!("{which} (vocabulary of {}) on {data_name}", vocab.size()),
    };
    if let Some(share) = req.cot_dropout {
        if !(0.0..=1.0).contains(&share) {
            bail!("--cot-dropout {share}: give a share from 0 to 1");
        }
        if req.model != TrainedModel::Actor {
            bail!("--cot-dropout applies to the actor that reads the CoT, not the {which}");
        }
    }
    let cfg = TrainConfig {
        init,
        ema: req.ema,
        cot_dropout: req.cot_dropout.filter(|&p| p > 0.0),
        cot_mask: req.cot_mask,
        checkpoint: Some(checkpoint.clone()),
        ..TrainConfig::new(steps, 32, req.lr, seed)
    };
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    eprintln!("training the {which} on {} chunks ({} held out), {steps} steps", tr.len(), val.len());
    let earlier = checkpoint_to_resume(&cfg, tr.len())?;
    if let Some(record) = &earlier {
        eprintln!(
            "going on from step {} of the checkpoint {} ({:.0} s of training before)",
            record.step,
            checkpoint.file.display(),
            record.wall_s
        );
    }
    let earlier_s = earlier.as_ref().map_or(0.0, |r| r.wall_s);
    let started = Instant::now();
    // What the run took, with the training that the checkpoint it went on from had done.
    let wall_s = || earlier_s + started.elapsed().as_secs_f64();
    let bar = progress_bar(steps);
    bar.set_position(earlier.as_ref().map_or(0, |r| r.step as u64));
    bar.set_message(which.to_string());
    let progress = |step: usize, loss: f32| {
        bar.set_position(step as u64);
        bar.set_message(format!("loss {loss:.4}"));
        // Without a terminal the bar is hidden; a log still shows where the run is.
        if bar.is_hidden() && (step.is_multiple_of(500) || step == steps) {
            eprintln!("  step {step:>6}  loss {loss:.5}  ({:.0} s)", started.elapsed().as_secs_f64());
        }
    };
    let (curve, summary) = if req.model == TrainedModel::Reasoner {
        let special = vocab.special();
        let model_cfg = ReasonerModelConfig::small(vocab.size() as usize, special.think, special.think_end);
        let (varmap, model, curve) = reasoner::train(model_cfg.clone(), &examples(&tr), &cfg, progress)?;
        bar.finish_and_clear();
        let val_ex = examples(&val);
        let val_loss = if val_ex.is_empty() { f32::NAN } else { reasoner::mean_loss(&model, &val_ex)? };
        let agreed = reasoner::agreement(&model, &val_ex, REASONER_EVAL)?;
        let manifest = manifest(model_cfg, &cfg, &varmap, &data_name, tr.len(), &curve, val_loss, wall_s())?;
        save(out, file, &varmap, &manifest)?;
        let summary = format!(
            "reasoner: final training loss {:.4}, validation loss {val_loss:.4}; on {} held-out CoTs exact match \
             {:.1} %, token accuracy {:.1} % ({:.0} tokens/s written); {:.0} s",
            manifest.final_loss,
            agreed.cots,
            agreed.exact_match * 100.0,
            agreed.token_accuracy * 100.0,
            agreed.tokens_per_s,
            manifest.wall_s
        );
        (curve, summary)
    } else {
        let use_cot = req.model != TrainedModel::Control;
        let model_cfg = ActorModelConfig::small(vocab.size() as usize, use_cot);
        let (varmap, model, curve) = cotbus_learn::actor_training::train(model_cfg.clone(), &tr, &cfg, progress)?;
        bar.finish_and_clear();
        let val_loss = if val.is_empty() { f32::NAN } else { cotbus_learn::actor_training::evaluate(&model, &val)? };
        let manifest = manifest(model_cfg, &cfg, &varmap, &data_name, tr.len(), &curve, val_loss, wall_s())?;
        save(out, file, &varmap, &manifest)?;
        let grown = if manifest.grown.is_empty() {
            String::new()
        } else {
            format!(" (grown from the starting weights: {})", manifest.grown.join(", "))
        };
        let summary = format!(
            "{which}: final training loss {:.5}, validation loss {val_loss:.5}, {:.0} s{grown}",
            manifest.final_loss, manifest.wall_s
        );
        (curve, summary)
    };
    remove_checkpoint(&checkpoint)?;
    let curve_path = out.join(format!("{file}_loss.csv"));
    let mut curve_file =
        std::fs::File::create(&curve_path).with_context(|| format!("cannot write {}", curve_path.display()))?;
    writeln!(curve_file, "step,loss")?;
    for (step, loss) in &curve {
        writeln!(curve_file, "{step},{loss}")?;
    }
    println!("{summary}; weights in {}", out.display());
    Ok(())
}

/// The reasoner imitates the oracle: where the stored CoT is the learned reasoner's own, its
/// target is the oracle's kept beside it.
fn examples(samples: &[Sample]) -> Vec<CotExample<'_>> {
    samples
        .iter()
        .map(|s| CotExample {
            instruction: &s.instruction,
            state: &s.state,
            entities: &s.entities,
            cot: s.oracle_cot.as_deref().unwrap_or(&s.cot),
        })
        .collect()
}

#[allow(clippy::too_many_arguments)]
fn manifest<C>(
    model: C,
    cfg: &TrainConfig,
    varmap: &VarMap,
    data: &str,
    samples: usize,
    curve: &[(usize, f32)],
    validation_loss: f32,
    wall_s: f64,
) -> Result<Manifest<C>> {
    let grown = match &cfg.init {
        Some(file) => missing_tensors(varmap, Path::new(file))?,
        None => Vec::new(),
    };
    Ok(Manifest {
        model,
        train: cfg.clone(),
        data: data.to_string(),
        samples,
        final_loss: curve.last().map_or(f32::NAN, |c| c.1),
        validation_loss,
        wall_s,
        commit: commit(),
        grown,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reasoner_learns_the_oracles_cot_where_the_stored_one_is_its_own() {
        let sample = |cot: Vec<u32>, oracle_cot: Option<Vec<u32>>| Sample {
            suite: "goal".into(),
            task: 0,
            init: 50,
            step: 0,
            instruction: vec![3],
            cot,
            oracle_cot,
            state: vec![0.0; cotbus_learn::dataset::STATE_DIM],
            entities: vec![u32::MAX; cotbus_learn::dataset::SLOTS],
            actions: Vec::new(),
        };
        let samples = [sample(vec![0, 7, 1], None), sample(vec![0, 8, 1], Some(vec![0, 9, 1]))];
        let cots: Vec<&[u32]> = examples(&samples).iter().map(|e| e.cot).collect();
        assert_eq!(cots, [&[0, 7, 1][..], &[0, 9, 1][..]]);
    }
}
