//! `cotbus train reasoning|control`: trains a learned action decoder on collected
//! demonstrations and writes its weights, manifest and loss curve.

use anyhow::{bail, Context, Result};
use cotbus_actor::dataset::read_jsonl;
use cotbus_actor::model::ActorModelConfig;
use cotbus_actor::train::{evaluate, save, train, Manifest, TrainConfig};
use ipc_schema::vocab::Vocab;
use std::io::Write;
use std::path::Path;
use std::time::Instant;

fn commit() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map_or_else(|| "unknown".into(), |o| String::from_utf8_lossy(&o.stdout).trim().to_string())
}

/// Trains `which` (reasoning or control) on `data/demos.jsonl`; the samples of every tenth
/// training initial state are held out for validation.
pub fn run(which: &str, data: &Path, steps: usize, seed: u64, out: &Path) -> Result<()> {
    let use_cot = match which {
        "reasoning" => true,
        "control" => false,
        other => bail!("unknown model {other:?}: train reasoning or control"),
    };
    let path = data.join("demos.jsonl");
    let samples = read_jsonl(&path)
        .with_context(|| format!("reading {} (collect it with `cotbus data collect`)", path.display()))?;
    let (val, tr): (Vec<_>, Vec<_>) = samples.into_iter().partition(|s| s.init % 10 == 0);
    let vocab = Vocab::load_default()?;
    let model_cfg = ActorModelConfig::small(vocab.size() as usize, use_cot);
    let cfg = TrainConfig { steps, batch: 32, lr: 1e-3, seed };
    eprintln!("training the {which} actor on {} chunks ({} held out), {steps} steps", tr.len(), val.len());
    let started = Instant::now();
    let mut curve_file = std::fs::File::create(out.join(format!("actor_{which}_loss.csv")))
        .or_else(|_| {
            std::fs::create_dir_all(out)
                .and_then(|_| std::fs::File::create(out.join(format!("actor_{which}_loss.csv"))))
        })
        .with_context(|| format!("cannot write into {}", out.display()))?;
    writeln!(curve_file, "step,loss")?;
    let (varmap, model, curve) = train(model_cfg.clone(), &tr, &cfg, |step, loss| {
        eprintln!("  step {step:>6}  loss {loss:.5}  ({:.0} s)", started.elapsed().as_secs_f64());
    })?;
    for (step, loss) in &curve {
        writeln!(curve_file, "{step},{loss}")?;
    }
    let val_loss = if val.is_empty() { f32::NAN } else { evaluate(&model, &val)? };
    let manifest = Manifest {
        model: model_cfg,
        train: cfg,
        data: path.display().to_string(),
        samples: tr.len(),
        final_loss: curve.last().map_or(f32::NAN, |c| c.1),
        wall_s: started.elapsed().as_secs_f64(),
        commit: commit(),
    };
    save(out, &format!("actor_{which}"), &varmap, &manifest)?;
    println!(
        "{which} actor: final training loss {:.5}, validation loss {val_loss:.5}, {:.0} s; weights in {}",
        manifest.final_loss,
        manifest.wall_s,
        out.display()
    );
    Ok(())
}
