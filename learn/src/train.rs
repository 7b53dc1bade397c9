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
    /// Tensors a fine-tune's starting weights lacked, trained from seeded values (none for a
    /// run from scratch).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub grown: Vec<String>,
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

/// Sets the variables of `varmap` from the safetensors file `file`, and returns the names of
/// those the file lacks: they keep the values they have (a network grown by new inputs, such as
/// the part slots, fine-tunes from weights trained without them). A file sharing no tensor with
/// the network, or a misshapen tensor, is an error naming it.
pub fn load_into(varmap: &VarMap, file: &Path) -> Result<Vec<String>, TrainError> {
    let tensors = read_tensors(file)?;
    let vars = varmap.data().lock().expect("varmap lock");
    for (name, var) in vars.iter() {
        if let Some(t) = tensors.get(name) {
            var.set(t).map_err(|e| TrainError::Io(format!("{}: tensor {name}: {e}", file.display())))?;
        }
    }
    let missing = names_missing(&vars, &tensors);
    if missing.len() == vars.len() {
        return Err(TrainError::Io(format!("{}: none of the network's tensors is there", file.display())));
    }
    Ok(missing)
}

/// The variables of `varmap` that the safetensors file `file` lacks, sorted: what a fine-tune
/// from it grew (see [`load_into`]).
pub fn missing_tensors(varmap: &VarMap, file: &Path) -> Result<Vec<String>, TrainError> {
    Ok(names_missing(&varmap.data().lock().expect("varmap lock"), &read_tensors(file)?))
}

fn read_tensors(file: &Path) -> Result<std::collections::HashMap<String, Tensor>, TrainError> {
    candle_core::safetensors::load(file, &Device::Cpu).map_err(|e| TrainError::Io(format!("{}: {e}", file.display())))
}

fn names_missing(
    vars: &std::collections::HashMap<String, candle_core::Var>,
    tensors: &std::collections::HashMap<String, Tensor>,
) -> Vec<String> {
    let mut missing: Vec<String> = vars.keys().filter(|name| !tensors.contains_key(*name)).cloned().collect();
    missing.sort();
    missing
}

/// Trains the weights in `varmap` (drawn from `cfg.seed`, then read from `cfg.init` where that
/// file has them; see [`load_into`]) on `n` samples: each step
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
    seed_weights(varmap, cfg.seed)?;
    if let Some(file) = &cfg.init {
        load_into(varmap, Path::new(file))?;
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
