//! Training the learned action decoders on collected demonstrations: deterministic for a seed
//! (seeded weights and minibatches), a loss curve, safetensors weights and a manifest.

use crate::dataset::Sample;
use crate::model::{ActorModel, ActorModelConfig};
use candle_core::{DType, Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarBuilder, VarMap};
use ipc_schema::messages::{ACTION_DIM, CHUNK_LEN};
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// How a training run goes.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainConfig {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
}

/// What a run wrote: the manifest beside the weights.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    pub model: ActorModelConfig,
    pub train: TrainConfig,
    pub data: String,
    pub samples: usize,
    pub final_loss: f32,
    pub wall_s: f64,
    pub commit: String,
}

/// Errors of training.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("no training samples")]
    NoData,
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{0}")]
    Io(String),
}

fn batch_tensors(
    model: &ActorModel,
    samples: &[&Sample],
    dev: &Device,
) -> candle_core::Result<(crate::model::Batch, Tensor)> {
    let refs: Vec<(&[u32], &[u32], &[f32], &[u32])> = samples
        .iter()
        .map(|s| (s.instruction.as_slice(), s.cot.as_slice(), s.state.as_slice(), s.entities.as_slice()))
        .collect();
    let target: Vec<f32> = samples.iter().flat_map(|s| s.actions.iter().flat_map(|r| r.iter().copied())).collect();
    Ok((model.batch(&refs, dev)?, Tensor::from_vec(target, (samples.len(), CHUNK_LEN, ACTION_DIM), dev)?))
}

/// Trains a network of `model_config` on `samples`; `progress(step, loss)` is called every 50
/// steps. Returns the weights, the manifest (without data path and commit) and the loss curve.
pub fn train(
    model_config: ActorModelConfig,
    samples: &[Sample],
    cfg: &TrainConfig,
    mut progress: impl FnMut(usize, f32),
) -> Result<(VarMap, ActorModel, Vec<(usize, f32)>), TrainError> {
    if samples.is_empty() {
        return Err(TrainError::NoData);
    }
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let model = ActorModel::new(model_config, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
    seed_weights(&varmap, cfg.seed)?;
    let mut opt = AdamW::new(varmap.all_vars(), ParamsAdamW { lr: cfg.lr, weight_decay: 1e-4, ..Default::default() })?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut curve = Vec::new();
    for step in 1..=cfg.steps {
        let picks: Vec<&Sample> =
            sample(&mut rng, samples.len(), cfg.batch.min(samples.len())).into_iter().map(|i| &samples[i]).collect();
        let (batch, target) = batch_tensors(&model, &picks, &dev)?;
        let loss = (model.forward(&batch)? - target)?.sqr()?.mean_all()?;
        opt.backward_step(&loss)?;
        if step % 50 == 0 || step == cfg.steps || step == 1 {
            let l: f32 = loss.to_scalar()?;
            curve.push((step, l));
            progress(step, l);
        }
    }
    Ok((varmap, model, curve))
}

/// Re-initialises every weight from a seeded stream (candle cannot seed its CPU generator), in
/// name order, so a run is a function of its seed: matrices uniform in +-1/sqrt(fan-in),
/// embeddings in +-0.1, biases 0, norm gains 1.
pub fn seed_weights(varmap: &VarMap, seed: u64) -> candle_core::Result<()> {
    use rand::Rng;
    let data = varmap.data().lock().expect("varmap lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0005_eed0_fa11);
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let n: usize = dims.iter().product();
        let values: Vec<f32> = if dims.len() == 1 {
            let v = if name.contains("norm") && name.ends_with("weight") { 1.0 } else { 0.0 };
            vec![v; n]
        } else {
            let bound = if name.ends_with("embeddings") { 0.1 } else { 1.0 / (dims[dims.len() - 1] as f32).sqrt() };
            (0..n).map(|_| rng.random_range(-bound..bound)).collect()
        };
        var.set(&Tensor::from_vec(values, dims, var.device())?)?;
    }
    Ok(())
}

/// Mean squared error of `model` over `samples` (in batches).
pub fn evaluate(model: &ActorModel, samples: &[Sample]) -> Result<f32, TrainError> {
    let dev = Device::Cpu;
    let mut total = 0.0;
    for chunk in samples.chunks(64) {
        let refs: Vec<&Sample> = chunk.iter().collect();
        let (batch, target) = batch_tensors(model, &refs, &dev)?;
        let loss: f32 = (model.forward(&batch)? - target)?.sqr()?.mean_all()?.to_scalar()?;
        total += loss * chunk.len() as f32;
    }
    Ok(total / samples.len().max(1) as f32)
}

/// Writes weights and manifest as `dir/name.safetensors` and `dir/name.json`.
pub fn save(dir: &Path, name: &str, varmap: &VarMap, manifest: &Manifest) -> Result<(), TrainError> {
    std::fs::create_dir_all(dir).map_err(|e| TrainError::Io(format!("{}: {e}", dir.display())))?;
    varmap.save(dir.join(format!("{name}.safetensors")))?;
    let text = serde_json::to_string_pretty(manifest).map_err(|e| TrainError::Io(e.to_string()))?;
    std::fs::write(dir.join(format!("{name}.json")), text)
        .map_err(|e| TrainError::Io(format!("{}: {e}", dir.display())))
}

/// Loads a network saved by [`save`].
pub fn load(dir: &Path, name: &str) -> Result<ActorModel, TrainError> {
    let manifest_path = dir.join(format!("{name}.json"));
    let text = std::fs::read_to_string(&manifest_path)
        .map_err(|e| TrainError::Io(format!("{}: {e}", manifest_path.display())))?;
    let manifest: Manifest =
        serde_json::from_str(&text).map_err(|e| TrainError::Io(format!("{}: {e}", manifest_path.display())))?;
    let weights = dir.join(format!("{name}.safetensors"));
    // SAFETY: the file is memory-mapped read-only and not modified while the model lives.
    let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[&weights], DType::F32, &Device::Cpu)? };
    Ok(ActorModel::new(manifest.model, vb)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::STATE_DIM;
    use ipc_schema::messages::MAX_ENTITIES;

    fn samples() -> Vec<Sample> {
        (0..12u32)
            .map(|k| Sample {
                suite: "object".into(),
                task: k % 3,
                init: 50 + k,
                step: 0,
                instruction: vec![3, 4 + k % 5],
                cot: vec![0, 6 + k % 7, 9, 1],
                state: (0..STATE_DIM).map(|i| ((i as u32 * 7 + k) % 11) as f32 * 0.05).collect(),
                entities: (0..MAX_ENTITIES as u32).map(|i| if i < 4 { i } else { u32::MAX }).collect(),
                actions: vec![[((k % 3) as f32 - 1.0) * 0.5; ACTION_DIM]; CHUNK_LEN],
            })
            .collect()
    }

    #[test]
    fn a_run_is_a_function_of_its_seed() {
        let cfg =
            ActorModelConfig { vocab_size: 20, d_model: 16, n_heads: 2, n_layers: 1, max_text: 16, use_cot: true };
        let t = TrainConfig { steps: 5, batch: 4, lr: 1e-3, seed: 3 };
        let (_, _, a) = train(cfg.clone(), &samples(), &t, |_, _| {}).unwrap();
        let (_, _, b) = train(cfg.clone(), &samples(), &t, |_, _| {}).unwrap();
        let (_, _, c) = train(cfg, &samples(), &TrainConfig { seed: 4, ..t }, |_, _| {}).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert!(matches!(
            train(
                ActorModelConfig::small(20, false),
                &[],
                &TrainConfig { steps: 1, batch: 1, lr: 1e-3, seed: 0 },
                |_, _| {}
            ),
            Err(TrainError::NoData)
        ));
    }
}
