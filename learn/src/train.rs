//! The training loop the learned models share: seeded weights and minibatches (a run is a
//! function of its seed), AdamW with a warm-up and cosine decay, a loss curve, and safetensors
//! weights with a JSON manifest beside them.

use crate::nn::seed_weights;
use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// How a training run goes.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainConfig {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    /// Fine-tuning: the safetensors file the weights start from, instead of seeded random
    /// ones (the minibatches are still drawn from `seed`).
    #[serde(default)]
    pub init: Option<String>,
}

/// What a run wrote: the manifest beside the weights, `C` being the model's configuration.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest<C> {
    pub model: C,
    pub train: TrainConfig,
    pub data: String,
    pub samples: usize,
    pub final_loss: f32,
    pub validation_loss: f32,
    pub wall_s: f64,
    pub commit: String,
}

/// Errors of training, saving and loading.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("no training samples")]
    NoData,
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{0}")]
    Io(String),
}

/// The rate at `step`: a linear warm-up over the first 5 % of the steps, then a cosine decay to a
/// tenth of `cfg.lr`, which settles the fine moves the grasps need.
pub fn learning_rate(cfg: &TrainConfig, step: usize) -> f64 {
    let warm = (cfg.steps / 20).max(1);
    if step < warm {
        return cfg.lr * step as f64 / warm as f64;
    }
    let progress = (step - warm) as f64 / (cfg.steps - warm).max(1) as f64;
    cfg.lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()))
}

/// Sets every variable of `varmap` from the safetensors file `file` (a missing or misshapen
/// tensor is an error naming it).
pub fn load_into(varmap: &VarMap, file: &Path) -> Result<(), TrainError> {
    let tensors = candle_core::safetensors::load(file, &Device::Cpu)
        .map_err(|e| TrainError::Io(format!("{}: {e}", file.display())))?;
    let vars = varmap.data().lock().expect("varmap lock");
    for (name, var) in vars.iter() {
        let t = tensors.get(name).ok_or_else(|| TrainError::Io(format!("{}: no tensor {name}", file.display())))?;
        var.set(t).map_err(|e| TrainError::Io(format!("{}: tensor {name}: {e}", file.display())))?;
    }
    Ok(())
}

/// Trains the weights in `varmap` (re-drawn from `cfg.seed` first, or read from `cfg.init`) on `n` samples: each step
/// `loss_of` gets a seeded minibatch of sample indices and returns its loss. `progress(step,
/// loss)` is called at step 1, every 50 steps and at the end; the same points make the curve.
pub fn fit(
    varmap: &VarMap,
    n: usize,
    cfg: &TrainConfig,
    mut loss_of: impl FnMut(&[usize]) -> candle_core::Result<Tensor>,
    mut progress: impl FnMut(usize, f32),
) -> Result<Vec<(usize, f32)>, TrainError> {
    if n == 0 {
        return Err(TrainError::NoData);
    }
    crate::keep_tensors_on_the_heap();
    match &cfg.init {
        Some(file) => load_into(varmap, Path::new(file))?,
        None => seed_weights(varmap, cfg.seed)?,
    }
    let mut opt = AdamW::new(varmap.all_vars(), ParamsAdamW { lr: cfg.lr, weight_decay: 1e-4, ..Default::default() })?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut curve = Vec::new();
    for step in 1..=cfg.steps {
        opt.set_learning_rate(learning_rate(cfg, step));
        let picks = sample(&mut rng, n, cfg.batch.min(n)).into_vec();
        let loss = loss_of(&picks)?;
        opt.backward_step(&loss)?;
        if step % 50 == 0 || step == cfg.steps || step == 1 {
            let l: f32 = loss.to_scalar()?;
            curve.push((step, l));
            progress(step, l);
        }
    }
    Ok(curve)
}

/// Writes weights and manifest as `dir/name.safetensors` and `dir/name.json`.
pub fn save<C: Serialize>(dir: &Path, name: &str, varmap: &VarMap, manifest: &Manifest<C>) -> Result<(), TrainError> {
    std::fs::create_dir_all(dir).map_err(|e| TrainError::Io(format!("{}: {e}", dir.display())))?;
    varmap.save(dir.join(format!("{name}.safetensors")))?;
    let text = serde_json::to_string_pretty(manifest).map_err(|e| TrainError::Io(e.to_string()))?;
    std::fs::write(dir.join(format!("{name}.json")), text)
        .map_err(|e| TrainError::Io(format!("{}: {e}", dir.display())))
}

/// Reads what [`save`] wrote: the manifest and the weights, ready to build the model from.
pub fn load<C: DeserializeOwned>(dir: &Path, name: &str) -> Result<(Manifest<C>, VarBuilder<'static>), TrainError> {
    let manifest_path = dir.join(format!("{name}.json"));
    let text = std::fs::read_to_string(&manifest_path)
        .map_err(|e| TrainError::Io(format!("{}: {e}", manifest_path.display())))?;
    let manifest: Manifest<C> =
        serde_json::from_str(&text).map_err(|e| TrainError::Io(format!("{}: {e}", manifest_path.display())))?;
    let weights = dir.join(format!("{name}.safetensors"));
    if !weights.exists() {
        return Err(TrainError::Io(format!("{}: no such file", weights.display())));
    }
    // SAFETY: the file is memory-mapped read-only and not modified while the model lives.
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[&weights], DType::F32, &Device::Cpu)? };
    Ok((manifest, vb))
}

/// The commit the working tree is at, for manifests ("unknown" outside a git checkout).
pub fn commit() -> String {
    std::process::Command::new("git")
        .args(["rev-parse", "--short", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map_or_else(|| "unknown".into(), |o| String::from_utf8_lossy(&o.stdout).trim().to_string())
}
