//! The training loop the learned models share: seeded weights and minibatches (a run is a
//! function of its seed), AdamW with a warm-up and cosine decay, a loss curve, checkpoints a run
//! cut off goes on from exactly, and safetensors weights with a JSON manifest beside them.

use crate::nn::seed_weights;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{ParamsAdamW, VarBuilder, VarMap};
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What CoT dropout puts in place of a dropped CoT.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CotMask {
    /// The empty trace, `<think></think>`: the network learns to act without a CoT.
    #[default]
    Empty,
    /// A trace of the same length, every token between the wrapping drawn uniformly from the
    /// vocabulary's ordinary tokens: the network learns to act past a CoT that says nothing.
    Noise,
}

impl CotMask {
    fn is_empty(&self) -> bool {
        *self == CotMask::Empty
    }
}

impl std::str::FromStr for CotMask {
    type Err = ipc_schema::names::UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "empty" => Ok(CotMask::Empty),
            "noise" => Ok(CotMask::Noise),
            other => Err(ipc_schema::names::UnknownName::new("CoT mask", other, &["empty", "noise"])),
        }
    }
}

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
    /// An exponential moving average of the weights, with this decay a step (e.g. 0.999), is
    /// what the run ends with instead of the last step's weights: behaviour cloning's usual
    /// smoothing of the step-to-step noise that a closed loop compounds. None: the last weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ema: Option<f64>,
    /// CoT dropout (actors that read the CoT): the share of training samples whose CoT is
    /// replaced by the empty trace `<think></think>`, so the network learns to act without it
    /// as well (DeepThinkVLA's Mask-CoT ablation, as a training knob): how much the victim
    /// relies on its CoT. None: every sample keeps its CoT.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cot_dropout: Option<f64>,
    /// What a dropped CoT becomes.
    #[serde(default, skip_serializing_if = "CotMask::is_empty")]
    pub cot_mask: CotMask,
    /// Where the run saves checkpoints, and goes on from one it finds. It does not change what
    /// the run computes, so the manifest leaves it out.
    #[serde(skip)]
    pub checkpoint: Option<Checkpointing>,
}

impl TrainConfig {
    /// A run of `steps` minibatches of `batch` at peak learning rate `lr`, from seeded weights,
    /// without a moving average, CoT dropout or checkpoints (the options set field by field).
    pub fn new(steps: usize, batch: usize, lr: f64, seed: u64) -> Self {
        Self {
            steps,
            batch,
            lr,
            seed,
            init: None,
            ema: None,
            cot_dropout: None,
            cot_mask: CotMask::Empty,
            checkpoint: None,
        }
    }
}

/// A run's checkpoints: every `every` steps the weights, the optimizer's moments, the step and
/// the loss curve so far are saved, and a run started with a checkpoint of the same run goes on
/// from it to exactly the weights an uninterrupted run ends with.
#[derive(Debug, Clone)]
pub struct Checkpointing {
    /// The checkpoint's JSON record; the tensors lie beside it, in the file it names.
    pub file: PathBuf,
    pub every: usize,
    /// What else identifies the run (the model and its data): a checkpoint of another run is
    /// refused, not resumed.
    pub run: String,
}

/// The JSON record of a checkpoint.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointRecord {
    pub run: String,
    pub train: TrainConfig,
    pub samples: usize,
    /// Steps done.
    pub step: usize,
    pub curve: Vec<(usize, f32)>,
    /// Seconds of training (in this run and the ones it went on from) up to `step`.
    pub wall_s: f64,
    /// The tensors' file, beside the record.
    pub tensors: String,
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
    #[error("checkpoint {file}: {why}; delete it (and the tensors beside it) to start the run over")]
    Checkpoint { file: String, why: String },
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
/// With `cfg.checkpoint`, a checkpoint of this run found there is gone on from (its weights,
/// moments and curve restored, the minibatch draws of its steps replayed), and one is saved every
/// `every` steps; the caller removes it once the weights are saved ([`remove_checkpoint`]).
/// With `cfg.ema`, the weights `varmap` ends with are the average's ([`Ema`]).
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
    let mut opt = AdamW::new(varmap, ParamsAdamW { lr: cfg.lr, weight_decay: 1e-4, ..Default::default() })?;
    let mut ema = cfg.ema.map(|decay| Ema::new(&opt, decay)).transpose()?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut curve = Vec::new();
    let mut done = 0;
    let mut earlier_s = 0.0;
    if let (Some(ck), Some(record)) = (&cfg.checkpoint, checkpoint_to_resume(cfg, n)?) {
        let saved = opt.restore(&ck.file, &ck.file.with_file_name(&record.tensors), record.step)?;
        if let Some(ema) = &mut ema {
            ema.restore(&ck.file, &saved)?;
        }
        for _ in 0..record.step {
            sample(&mut rng, n, cfg.batch.min(n));
        }
        (done, curve, earlier_s) = (record.step, record.curve, record.wall_s);
    }
    let started = Instant::now();
    for step in done + 1..=cfg.steps {
        opt.set_learning_rate(learning_rate(cfg, step));
        let picks = sample(&mut rng, n, cfg.batch.min(n)).into_vec();
        let loss = loss_of(&picks)?;
        opt.step(&loss.backward()?)?;
        if let Some(ema) = &mut ema {
            ema.update(&opt, step)?;
        }
        if step % 50 == 0 || step == cfg.steps || step == 1 {
            let l: f32 = loss.to_scalar()?;
            curve.push((step, l));
            progress(step, l);
        }
        if let Some(ck) = &cfg.checkpoint {
            if ck.every > 0 && step % ck.every == 0 && step < cfg.steps {
                let record = CheckpointRecord {
                    run: ck.run.clone(),
                    train: cfg.clone(),
                    samples: n,
                    step,
                    curve: curve.clone(),
                    wall_s: earlier_s + started.elapsed().as_secs_f64(),
                    tensors: String::new(),
                };
                write_checkpoint(ck, &opt, ema.as_ref(), record)?;
            }
        }
    }
    if let Some(ema) = &ema {
        ema.copy_into(&opt)?;
    }
    Ok(curve)
}

/// The checkpoint a run of `cfg` on `n` samples goes on from: none without checkpointing or
/// where there is none yet, an error where the one there is of another run.
pub fn checkpoint_to_resume(cfg: &TrainConfig, n: usize) -> Result<Option<CheckpointRecord>, TrainError> {
    let Some(ck) = &cfg.checkpoint else { return Ok(None) };
    let record = read_checkpoint(ck)?;
    if let Some(record) = &record {
        check_same_run(ck, record, cfg, n)?;
    }
    Ok(record)
}

/// What is wrong with the checkpoint whose record is `file`.
fn checkpoint_error(file: &Path, why: String) -> TrainError {
    TrainError::Checkpoint { file: file.display().to_string(), why }
}

/// The checkpoint `ck` names, if there is one.
pub fn read_checkpoint(ck: &Checkpointing) -> Result<Option<CheckpointRecord>, TrainError> {
    let bad = |why| checkpoint_error(&ck.file, why);
    match std::fs::read_to_string(&ck.file) {
        Ok(text) => Ok(Some(serde_json::from_str(&text).map_err(|e| bad(format!("unreadable: {e}")))?)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(bad(e.to_string())),
    }
}

/// Deletes the checkpoint `ck` names and its tensors (nothing to do where there is none).
pub fn remove_checkpoint(ck: &Checkpointing) -> Result<(), TrainError> {
    if let Some(record) = read_checkpoint(ck)? {
        remove_if_there(&ck.file.with_file_name(&record.tensors))?;
    }
    remove_if_there(&ck.file)
}

fn remove_if_there(file: &Path) -> Result<(), TrainError> {
    match std::fs::remove_file(file) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            Err(TrainError::Io(format!("cannot remove {}: {e}", file.display())))
        }
        _ => Ok(()),
    }
}

fn check_same_run(
    ck: &Checkpointing,
    record: &CheckpointRecord,
    cfg: &TrainConfig,
    n: usize,
) -> Result<(), TrainError> {
    let bad = |why| checkpoint_error(&ck.file, why);
    let to_json = |c: &TrainConfig| serde_json::to_string(c).expect("a config serializes");
    if record.run != ck.run {
        return Err(bad(format!("it is of another run ({:?}, this one is {:?})", record.run, ck.run)));
    }
    if to_json(&record.train) != to_json(cfg) || record.samples != n {
        return Err(bad(format!(
            "it is of a run with other settings ({} on {} samples; this one is {} on {n})",
            to_json(&record.train),
            record.samples,
            to_json(cfg)
        )));
    }
    if record.step >= cfg.steps {
        return Err(bad(format!("it is at step {} of a {}-step run", record.step, cfg.steps)));
    }
    Ok(())
}

/// Saves the tensors under a name of their own step, then the record that names them (each
/// written aside and renamed into place), then removes the previous step's tensors: a run cut off
/// at any point leaves a record whose tensors are there.
fn write_checkpoint(
    ck: &Checkpointing,
    opt: &AdamW,
    ema: Option<&Ema>,
    mut record: CheckpointRecord,
) -> Result<(), TrainError> {
    let io = |what: &Path, e: &dyn std::fmt::Display| TrainError::Io(format!("{}: {e}", what.display()));
    let previous = read_checkpoint(ck).ok().flatten().map(|r| r.tensors);
    let stem = ck.file.file_stem().map_or_else(|| "checkpoint".into(), |s| s.to_string_lossy().into_owned());
    record.tensors = format!("{stem}.step{}.safetensors", record.step);
    let tensors = ck.file.with_file_name(&record.tensors);
    let aside = tensors.with_extension("safetensors.partial");
    let mut tensors_to_save = opt.tensors();
    tensors_to_save.extend(ema.map(Ema::tensors).unwrap_or_default());
    candle_core::safetensors::save(&tensors_to_save, &aside)?;
    std::fs::rename(&aside, &tensors).map_err(|e| io(&tensors, &e))?;
    let text = serde_json::to_string_pretty(&record).map_err(|e| TrainError::Io(e.to_string()))?;
    let aside = ck.file.with_extension("json.partial");
    std::fs::write(&aside, text).map_err(|e| io(&aside, &e))?;
    std::fs::rename(&aside, &ck.file).map_err(|e| io(&ck.file, &e))?;
    match previous {
        Some(old) if old != record.tensors => remove_if_there(&ck.file.with_file_name(old)),
        _ => Ok(()),
    }
}

/// AdamW as candle_nn's: the same operations in the same order, so a run computes bit for bit
/// what it did with candle's, with the moments within reach, which candle keeps private and a
/// checkpoint must save for a resumed run to go on as an uninterrupted one.
struct AdamW {
    /// Name, weights, first and second moment, by name.
    vars: Vec<(String, Var, Var, Var)>,
    step_t: usize,
    params: ParamsAdamW,
}

impl AdamW {
    fn new(varmap: &VarMap, params: ParamsAdamW) -> candle_core::Result<Self> {
        let data = varmap.data().lock().expect("varmap lock");
        let mut vars = data
            .iter()
            .filter(|(_, var)| var.dtype().is_float())
            .map(|(name, var)| {
                let zeros = || Var::zeros(var.shape(), var.dtype(), var.device());
                Ok((name.clone(), var.clone(), zeros()?, zeros()?))
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(Self { vars, step_t: 0, params })
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.params.lr = lr;
    }

    fn step(&mut self, grads: &candle_core::backprop::GradStore) -> candle_core::Result<()> {
        self.step_t += 1;
        let ParamsAdamW { lr, beta1, beta2, eps, weight_decay } = self.params;
        let scale_m = 1f64 / (1f64 - beta1.powi(self.step_t as i32));
        let scale_v = 1f64 / (1f64 - beta2.powi(self.step_t as i32));
        for (_, theta, m, v) in &self.vars {
            let Some(g) = grads.get(theta) else { continue };
            let next_m = ((m.as_tensor() * beta1)? + (g * (1.0 - beta1))?)?;
            let next_v = ((v.as_tensor() * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let m_hat = (&next_m * scale_m)?;
            let v_hat = (&next_v * scale_v)?;
            let next_theta = (theta.as_tensor() * (1f64 - lr * weight_decay))?;
            let adjusted_grad = (m_hat / (v_hat.sqrt()? + eps)?)?;
            let next_theta = (next_theta - (adjusted_grad * lr)?)?;
            m.set(&next_m)?;
            v.set(&next_v)?;
            theta.set(&next_theta)?;
        }
        Ok(())
    }

    /// The weights under their names, the moments under `adamw.m/` and `adamw.v/` and theirs.
    fn tensors(&self) -> HashMap<String, Tensor> {
        let mut all = HashMap::new();
        for (name, theta, m, v) in &self.vars {
            all.insert(name.clone(), theta.as_tensor().clone());
            all.insert(format!("adamw.m/{name}"), m.as_tensor().clone());
            all.insert(format!("adamw.v/{name}"), v.as_tensor().clone());
        }
        all
    }

    /// Sets weights and moments from the tensors a checkpoint (`record`) saved at step `step`,
    /// and returns them all (an [`Ema`]'s are among them).
    fn restore(&mut self, record: &Path, file: &Path, step: usize) -> Result<HashMap<String, Tensor>, TrainError> {
        let bad = |why| checkpoint_error(record, why);
        let saved = candle_core::safetensors::load(file, &Device::Cpu)
            .map_err(|e| bad(format!("its tensors {}: {e}", file.display())))?;
        for (name, theta, m, v) in &self.vars {
            for (key, var) in [(name.clone(), theta), (format!("adamw.m/{name}"), m), (format!("adamw.v/{name}"), v)] {
                let t = saved.get(&key).ok_or_else(|| bad(format!("{} lacks tensor {key}", file.display())))?;
                var.set(t).map_err(|e| bad(format!("{}: tensor {key}: {e}", file.display())))?;
            }
        }
        self.step_t = step;
        Ok(saved)
    }
}

/// The moving average of the weights an optimizer steps: after step t each average `a` of a
/// weight `w` becomes `d a + (1 - d) w`, with `d` the decay, held to (1 + t) / (10 + t) early on
/// so the seeded (or fine-tuned from) weights it starts as fade within the run's first steps.
struct Ema {
    decay: f64,
    /// The averages under `ema/` and their weights' names, in the order of the optimizer's.
    averages: Vec<(String, Tensor)>,
}

impl Ema {
    fn new(opt: &AdamW, decay: f64) -> candle_core::Result<Self> {
        if !(0.0..1.0).contains(&decay) {
            candle_core::bail!("the EMA decay is {decay}; it must be at least 0 and below 1 (e.g. 0.999)")
        }
        let averages = opt
            .vars
            .iter()
            .map(|(name, theta, _, _)| Ok((format!("ema/{name}"), theta.as_tensor().detach().copy()?)))
            .collect::<candle_core::Result<_>>()?;
        Ok(Self { decay, averages })
    }

    fn update(&mut self, opt: &AdamW, step: usize) -> candle_core::Result<()> {
        let d = self.decay.min((1 + step) as f64 / (10 + step) as f64);
        for ((_, average), (_, theta, _, _)) in self.averages.iter_mut().zip(&opt.vars) {
            // Detached: an average computed from the variable records the operation, which holds
            // the previous average, and so on back to the first step (the memory grew by the
            // model's size a step, 24 GB by step 6500 of a control run).
            *average = ((&*average * d)? + (theta.as_tensor().detach() * (1.0 - d))?)?;
        }
        Ok(())
    }

    fn tensors(&self) -> HashMap<String, Tensor> {
        self.averages.iter().cloned().collect()
    }

    /// Sets the averages from a checkpoint's tensors (`record` names it in an error).
    fn restore(&mut self, record: &Path, saved: &HashMap<String, Tensor>) -> Result<(), TrainError> {
        for (key, average) in &mut self.averages {
            let t = saved.get(key).ok_or_else(|| {
                checkpoint_error(record, format!("it lacks tensor {key}, which a run with an EMA saves"))
            })?;
            *average = t.copy()?;
        }
        Ok(())
    }

    /// Makes the averages the optimizer's weights (the run's end).
    fn copy_into(&self, opt: &AdamW) -> candle_core::Result<()> {
        for ((_, average), (_, theta, _, _)) in self.averages.iter().zip(&opt.vars) {
            theta.set(average)?;
        }
        Ok(())
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::{Module, Optimizer};

    /// A two-layer regression of 8 inputs to 2 outputs, with its data.
    fn problem() -> (VarMap, candle_nn::Sequential, Tensor, Tensor) {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let net = candle_nn::seq()
            .add(candle_nn::linear(8, 16, vb.pp("a")).unwrap())
            .add(candle_nn::Activation::Relu)
            .add(candle_nn::linear(16, 2, vb.pp("b")).unwrap());
        let x: Vec<f32> = (0..40 * 8).map(|i| ((i * 37 % 23) as f32 / 23.0) - 0.5).collect();
        let x = Tensor::from_vec(x, (40, 8), &dev).unwrap();
        let y = (x.narrow(1, 0, 2).unwrap() * 3.0).unwrap().tanh().unwrap();
        (varmap, net, x, y)
    }

    fn loss_of(net: &candle_nn::Sequential, x: &Tensor, y: &Tensor, picks: &[usize]) -> candle_core::Result<Tensor> {
        let idx = Tensor::new(picks.iter().map(|&i| i as u32).collect::<Vec<_>>(), &Device::Cpu)?;
        (net.forward(&x.index_select(&idx, 0)?)? - y.index_select(&idx, 0)?)?.sqr()?.mean_all()
    }

    fn weights(varmap: &VarMap) -> Vec<(String, Vec<f32>)> {
        let data = varmap.data().lock().unwrap();
        let mut all: Vec<_> =
            data.iter().map(|(k, v)| (k.clone(), v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())).collect();
        all.sort_by(|a, b| a.0.cmp(&b.0));
        all
    }

    /// Trains the problem under `cfg` until its loss fails in step `step`, as a run killed there.
    fn cut_off_in_step(cfg: &TrainConfig, step: usize) {
        let (varmap, net, x, y) = problem();
        let mut calls = 0;
        let run = fit(
            &varmap,
            40,
            cfg,
            |p| {
                calls += 1;
                if calls == step {
                    return Err(candle_core::Error::Msg("cut off".into()));
                }
                loss_of(&net, &x, &y, p)
            },
            |_, _| {},
        );
        assert!(run.is_err(), "the run was cut off");
    }

    #[test]
    fn the_optimizer_steps_bit_for_bit_as_candles_adamw() {
        let params = ParamsAdamW { lr: 1e-2, weight_decay: 1e-4, ..Default::default() };
        let (ours, net_a, x, y) = problem();
        let (theirs, net_b, _, _) = problem();
        seed_weights(&ours, 7).unwrap();
        seed_weights(&theirs, 7).unwrap();
        let mut a = AdamW::new(&ours, params.clone()).unwrap();
        let mut b = candle_nn::AdamW::new(theirs.all_vars(), params).unwrap();
        for step in 0..6 {
            let picks: Vec<usize> = (0..8).map(|i| (i * 5 + step) % 40).collect();
            a.set_learning_rate(1e-2 / (step + 1) as f64);
            b.set_learning_rate(1e-2 / (step + 1) as f64);
            a.step(&loss_of(&net_a, &x, &y, &picks).unwrap().backward().unwrap()).unwrap();
            b.backward_step(&loss_of(&net_b, &x, &y, &picks).unwrap()).unwrap();
        }
        let (wa, wb) = (weights(&ours), weights(&theirs));
        assert_eq!(wa, wb);
        assert_ne!(wa, {
            seed_weights(&theirs, 7).unwrap();
            weights(&theirs)
        });
    }

    #[test]
    fn a_run_cut_off_goes_on_from_its_checkpoint_to_the_weights_of_an_uninterrupted_one() {
        let dir = std::env::temp_dir().join(format!("cotbus-checkpoint-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let ck = Checkpointing { file: dir.join("net.checkpoint.json"), every: 10, run: "net on x".into() };
        let plain = TrainConfig::new(35, 8, 1e-2, 3);
        let (straight, net, x, y) = problem();
        let straight_curve = fit(&straight, 40, &plain, |p| loss_of(&net, &x, &y, p), |_, _| {}).unwrap();

        // The run is cut off in its 26th step, after the checkpoint of step 20.
        let with_ck = TrainConfig { checkpoint: Some(ck.clone()), ..plain.clone() };
        cut_off_in_step(&with_ck, 26);
        let record = read_checkpoint(&ck).unwrap().expect("a checkpoint was left");
        assert_eq!(record.step, 20);
        assert!(dir.join("net.checkpoint.step20.safetensors").is_file());
        assert!(!dir.join("net.checkpoint.step10.safetensors").exists(), "the older tensors are removed");

        // A checkpoint of another run is refused, saying which file.
        let other = TrainConfig { seed: 4, ..with_ck.clone() };
        let (fresh, net, x, y) = problem();
        let err = fit(&fresh, 40, &other, |p| loss_of(&net, &x, &y, p), |_, _| {}).unwrap_err().to_string();
        assert!(err.contains("net.checkpoint.json") && err.contains("other settings"), "{err}");
        let renamed = Checkpointing { run: "net on z".into(), ..ck.clone() };
        let err = fit(
            &fresh,
            40,
            &TrainConfig { checkpoint: Some(renamed), ..plain.clone() },
            |p| loss_of(&net, &x, &y, p),
            |_, _| {},
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("another run"), "{err}");

        // The same run goes on from step 21 and ends where the uninterrupted one did.
        let (resumed, net, x, y) = problem();
        let mut first_step = None;
        let resumed_curve = fit(
            &resumed,
            40,
            &with_ck,
            |p| loss_of(&net, &x, &y, p),
            |step, _| {
                first_step.get_or_insert(step);
            },
        )
        .unwrap();
        assert_eq!(first_step, Some(35), "steps 1..=20 are not run again (their curve is the record's)");
        assert_eq!(weights(&resumed), weights(&straight));
        assert_eq!(resumed_curve, straight_curve);
        assert!(resumed_curve.last().unwrap().1 < straight_curve[0].1, "it learned");

        remove_checkpoint(&ck).unwrap();
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0, "the record and its tensors are removed");
        std::fs::remove_dir(&dir).unwrap();
    }

    #[test]
    fn an_ema_run_ends_with_the_average_and_goes_on_from_a_checkpoint_with_it() {
        let plain = TrainConfig::new(30, 8, 1e-2, 5);
        let run = |cfg: &TrainConfig| {
            let (varmap, net, x, y) = problem();
            let curve = fit(&varmap, 40, cfg, |p| loss_of(&net, &x, &y, p), |_, _| {}).unwrap();
            let full = loss_of(&net, &x, &y, &(0..40).collect::<Vec<_>>()).unwrap().to_scalar::<f32>().unwrap();
            (weights(&varmap), curve, full)
        };
        let (last, last_curve, _) = run(&plain);
        // A decay of 0 averages nothing in: the last weights.
        assert_eq!(run(&TrainConfig { ema: Some(0.0), ..plain.clone() }).0, last);
        let with_ema = TrainConfig { ema: Some(0.9), ..plain.clone() };
        let (averaged, curve, full) = run(&with_ema);
        assert_ne!(averaged, last, "the average is not the last step's weights");
        assert_eq!(curve, last_curve, "the average does not change what is trained");
        assert!(full < last_curve[0].1, "the average learned: {full} against {}", last_curve[0].1);
        let (varmap, net, x, y) = problem();
        let refused =
            fit(&varmap, 40, &TrainConfig { ema: Some(1.0), ..plain.clone() }, |p| loss_of(&net, &x, &y, p), |_, _| {});
        let err = refused.expect_err("a decay of 1 never moves the average").to_string();
        assert!(err.contains("EMA decay is 1"), "{err}");

        // The averages hold no graph back to earlier steps (one that did kept every earlier
        // average alive).
        let (varmap, net, x, y) = problem();
        seed_weights(&varmap, 5).unwrap();
        let mut opt = AdamW::new(&varmap, ParamsAdamW { lr: 1e-2, ..Default::default() }).unwrap();
        let mut ema = Ema::new(&opt, 0.9).unwrap();
        for step in 1..=3 {
            opt.step(&loss_of(&net, &x, &y, &[0, 1, 2, 3]).unwrap().backward().unwrap()).unwrap();
            ema.update(&opt, step).unwrap();
        }
        assert!(ema.averages.iter().all(|(_, average)| !average.track_op()), "an average records its operations");

        // Cut off after the checkpoint of step 20, the run goes on to the same average.
        let dir = std::env::temp_dir().join(format!("cotbus-ema-checkpoint-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let ck = Checkpointing { file: dir.join("net.checkpoint.json"), every: 10, run: "net on x".into() };
        let cfg = TrainConfig { checkpoint: Some(ck.clone()), ..with_ema.clone() };
        cut_off_in_step(&cfg, 25);
        assert_eq!(read_checkpoint(&ck).unwrap().unwrap().step, 20);
        assert_eq!(run(&cfg).0, averaged);
        remove_checkpoint(&ck).unwrap();
        std::fs::remove_dir(&dir).unwrap();
    }
}
