//! Training the learned action decoders on collected demonstrations: deterministic for a seed
//! (seeded weights and minibatches), a loss curve, safetensors weights and a manifest.

use crate::actor::{ActorModel, ActorModelConfig};
use crate::dataset::Sample;
pub use crate::train::{fit, CotMask, Manifest, TrainConfig, TrainError};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use ipc_schema::messages::{ACTION_DIM, CHUNK_LEN};
use rand::{Rng, SeedableRng};
use std::path::Path;

/// The model's inputs and targets for `samples`; a sample given a trace in `masks` reads that
/// instead of its CoT (CoT dropout), without copying the sample.
fn batch_tensors(
    model: &ActorModel,
    samples: &[&Sample],
    masks: &[Option<Vec<u32>>],
    dev: &Device,
) -> candle_core::Result<(crate::actor::Batch, Tensor)> {
    let refs: Vec<(&[u32], &[u32], &[f32], &[u32])> = samples
        .iter()
        .enumerate()
        .map(|(k, s)| {
            let cot = masks.get(k).and_then(Option::as_deref).unwrap_or(s.cot.as_slice());
            (s.instruction.as_slice(), cot, s.state.as_slice(), s.entities.as_slice())
        })
        .collect();
    let target: Vec<f32> = samples.iter().flat_map(|s| s.actions.iter().flat_map(|r| r.iter().copied())).collect();
    Ok((model.batch(&refs, dev)?, Tensor::from_vec(target, (samples.len(), CHUNK_LEN, ACTION_DIM), dev)?))
}

/// Least variance a column's weight is computed from: the rotation columns the experts never move
/// (roll, pitch) would otherwise get an unbounded weight.
const VARIANCE_FLOOR: f64 = 0.05;

/// The loss weight of each action column: the inverse of its variance over `samples` (at least
/// [`VARIANCE_FLOOR`]), so the loss is each column's share of unexplained variance. Under a plain
/// mean squared error the gripper (variance 1) outweighs the yaw turn (variance 0.03: the hand
/// turns in 4 % of the rows, mostly in an episode's first chunk) thirtyfold, and a network
/// trained that way learned not to turn at all: it then descends across the item, misses the
/// grasp and climbs back, over and over.
pub fn column_weights(samples: &[Sample]) -> [f32; ACTION_DIM] {
    let mut sum = [0.0f64; ACTION_DIM];
    let mut sq = [0.0f64; ACTION_DIM];
    let mut n = 0usize;
    for row in samples.iter().flat_map(|s| s.actions.iter()) {
        for k in 0..ACTION_DIM {
            sum[k] += row[k] as f64;
            sq[k] += (row[k] as f64).powi(2);
        }
        n += 1;
    }
    std::array::from_fn(|k| {
        let mean = sum[k] / n.max(1) as f64;
        let var = sq[k] / n.max(1) as f64 - mean * mean;
        (1.0 / var.max(VARIANCE_FLOOR)) as f32
    })
}

/// The hash of the run's seed, a salt, the whole minibatch and a position in it: the same when a
/// run goes on from a checkpoint (the minibatches are a function of the seed and the step).
fn draw(seed: u64, salt: u64, picks: &[usize], at: usize) -> u64 {
    // SplitMix64's finalizer folded over the inputs: well mixed, and the same on every machine.
    let mix = |mut z: u64| {
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    };
    let mut h = mix(seed ^ salt);
    for v in std::iter::once(at as u64).chain(picks.iter().map(|&i| i as u64)) {
        h = mix(h ^ v.wrapping_add(0x9e37_79b9_7f4a_7c15));
    }
    h
}

/// The first id that is not a special token (the tokenizer gives the special tokens the first
/// ids; its tests check that): a noise trace draws from this one up.
const FIRST_ORDINARY_ID: u32 = ipc_schema::vocab::SPECIAL_TOKENS.len() as u32;

/// Whether the sample at position `at` of a minibatch loses its CoT under dropout `share`.
fn drops_cot(seed: u64, picks: &[usize], at: usize, share: f64) -> bool {
    ((draw(seed, 0xc07d_5eed, picks, at) >> 11) as f64 / (1u64 << 53) as f64) < share
}

/// The trace `mask` puts in place of `cot` (None for a CoT too short to hold its wrapping,
/// which then stays as it is): the wrapping alone, or the wrapping around as many tokens drawn
/// with `seed` from the ordinary ids (`first_ordinary` to `vocab_size` - 1).
fn masked_trace(cot: &[u32], mask: CotMask, seed: u64, first_ordinary: u32, vocab_size: u32) -> Option<Vec<u32>> {
    let [open, inner @ .., close] = cot else { return None };
    Some(match mask {
        CotMask::Empty => vec![*open, *close],
        CotMask::Noise => {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            std::iter::once(*open)
                .chain(inner.iter().map(|_| rng.random_range(first_ordinary..vocab_size)))
                .chain(std::iter::once(*close))
                .collect()
        }
    })
}

/// The manifest of a trained actor.
pub type ActorManifest = Manifest<ActorModelConfig>;

/// Trains a network of `model_config` on `samples`, the squared errors weighted per action
/// column by [`column_weights`]; `progress(step, loss)` is called every 50 steps. Returns the
/// weights, the model and the loss curve.
pub fn train(
    model_config: ActorModelConfig,
    samples: &[Sample],
    cfg: &TrainConfig,
    progress: impl FnMut(usize, f32),
) -> Result<(VarMap, ActorModel, Vec<(usize, f32)>), TrainError> {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let vocab_size = model_config.vocab_size as u32;
    let model = ActorModel::new(model_config, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
    let weights = Tensor::new(&column_weights(samples), &dev)?.reshape((1, 1, ACTION_DIM))?;
    let curve = fit(
        &varmap,
        samples.len(),
        cfg,
        |picks| {
            let picked: Vec<&Sample> = picks.iter().map(|&i| &samples[i]).collect();
            let masks: Vec<Option<Vec<u32>>> = (0..picks.len())
                .map(|at| {
                    let share = cfg.cot_dropout?;
                    drops_cot(cfg.seed, picks, at, share).then_some(())?;
                    let noise_seed = draw(cfg.seed, 0x4015_e5eed, picks, at);
                    masked_trace(&picked[at].cot, cfg.cot_mask, noise_seed, FIRST_ORDINARY_ID, vocab_size)
                })
                .collect();
            let (batch, target) = batch_tensors(&model, &picked, &masks, &dev)?;
            (model.forward(&batch)? - target)?.sqr()?.broadcast_mul(&weights)?.mean_all()
        },
        progress,
    )?;
    Ok((varmap, model, curve))
}

/// Mean squared error of `model` over `samples` (in batches).
pub fn evaluate(model: &ActorModel, samples: &[Sample]) -> Result<f32, TrainError> {
    let dev = Device::Cpu;
    let mut total = 0.0;
    for chunk in samples.chunks(64) {
        let refs: Vec<&Sample> = chunk.iter().collect();
        let (batch, target) = batch_tensors(model, &refs, &[], &dev)?;
        let loss: f32 = (model.forward(&batch)? - target)?.sqr()?.mean_all()?.to_scalar()?;
        total += loss * chunk.len() as f32;
    }
    Ok(total / samples.len().max(1) as f32)
}

/// Loads an actor saved by `cotbus train`.
pub fn load(dir: &Path, name: &str) -> Result<ActorModel, TrainError> {
    let (manifest, vb) = crate::train::load::<ActorModelConfig>(dir, name)?;
    Ok(ActorModel::new(manifest.model, vb)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::{SLOTS, STATE_DIM};
    use crate::train::missing_tensors;

    fn samples() -> Vec<Sample> {
        (0..12u32)
            .map(|k| Sample {
                suite: "object".into(),
                task: k % 3,
                init: 50 + k,
                step: 0,
                instruction: vec![3, 4 + k % 5],
                cot: vec![0, 6 + k % 7, 9, 1],
                oracle_cot: None,
                state: (0..STATE_DIM).map(|i| ((i as u32 * 7 + k) % 11) as f32 * 0.05).collect(),
                entities: (0..SLOTS as u32).map(|i| if i < 4 { i } else { u32::MAX }).collect(),
                actions: vec![[((k % 3) as f32 - 1.0) * 0.5; ACTION_DIM]; CHUNK_LEN],
            })
            .collect()
    }

    fn tiny() -> ActorModelConfig {
        ActorModelConfig {
            vocab_size: 20,
            d_model: 16,
            n_heads: 2,
            n_layers: 1,
            max_text: 16,
            use_cot: true,
            parts: true,
        }
    }

    #[test]
    fn cot_dropout_masks_the_share_asked_for_and_the_same_ones_every_time() {
        let batches: Vec<Vec<usize>> = (0..400).map(|b| (0..32).map(|k| (b * 37 + k * 11) % 1000).collect()).collect();
        let share = |p: f64| {
            let n: usize =
                batches.iter().map(|picks| (0..picks.len()).filter(|&at| drops_cot(7, picks, at, p)).count()).sum();
            n as f64 / (400.0 * 32.0)
        };
        for p in [0.0, 0.5, 0.9, 1.0] {
            assert!((share(p) - p).abs() < 0.02, "dropout {p}: {}", share(p));
        }
        // A draw depends only on the seed, the minibatch and the position (resuming from a
        // checkpoint draws the same), and another seed draws others.
        let picks = &batches[3];
        let a: Vec<bool> = (0..32).map(|at| drops_cot(7, picks, at, 0.5)).collect();
        assert_eq!(a, (0..32).map(|at| drops_cot(7, picks, at, 0.5)).collect::<Vec<_>>());
        assert_ne!(a, (0..32).map(|at| drops_cot(8, picks, at, 0.5)).collect::<Vec<_>>());
        // An empty trace keeps only the wrapping; a noise trace keeps the wrapping and the
        // length, every token between drawn from the ordinary ids, the same for the same seed.
        let cot: Vec<u32> = vec![0, 7, 8, 9, 10, 11, 12, 1];
        assert_eq!(masked_trace(&cot, CotMask::Empty, 9, 3, 40), Some(vec![0, 1]));
        let noise = masked_trace(&cot, CotMask::Noise, 9, 3, 40).unwrap();
        assert_eq!((noise.len(), noise[0], noise[7]), (8, 0, 1));
        assert!(noise[1..7].iter().all(|&t| (3..40).contains(&t)), "{noise:?}");
        assert_ne!(&noise[1..7], &cot[1..7]);
        assert_eq!(masked_trace(&cot, CotMask::Noise, 9, 3, 40).unwrap(), noise);
        assert_ne!(masked_trace(&cot, CotMask::Noise, 10, 3, 40).unwrap(), noise);
        assert_eq!(masked_trace(&[5], CotMask::Noise, 9, 3, 40), None);
        // Training with dropout 1 is training on masked traces only: it runs to finite losses,
        // and the two masks train different weights.
        let mut curves = Vec::new();
        for mask in [CotMask::Empty, CotMask::Noise] {
            let t = TrainConfig { cot_dropout: Some(1.0), cot_mask: mask, ..TrainConfig::new(5, 4, 1e-3, 3) };
            let (_, _, c) = train(tiny(), &samples(), &t, |_, _| {}).unwrap();
            assert!(c.iter().all(|(_, l)| l.is_finite()));
            curves.push(c);
        }
        assert_ne!(curves[0], curves[1]);
    }

    #[test]
    fn column_weights_are_inverse_variances_with_a_floor() {
        let mut samples = samples();
        // Column 0 swings by 1 in every row; column 5 is 1 in one row of 120 (variance below
        // the floor); column 6 is -0.5, 0 or 0.5, a third of the samples each.
        for (i, s) in samples.iter_mut().enumerate() {
            for (r, row) in s.actions.iter_mut().enumerate() {
                row[0] = if r % 2 == 0 { 1.0 } else { -1.0 };
                row[5] = if i == 0 && r == 0 { 1.0 } else { 0.0 };
            }
        }
        let w = column_weights(&samples);
        assert!((w[0] - 1.0).abs() < 1e-5, "{w:?}");
        assert!((w[5] - 1.0 / VARIANCE_FLOOR as f32).abs() < 1e-3, "{w:?}");
        // Column 6's variance is 2/3 of 0.25.
        assert!((w[6] - 6.0).abs() < 1e-3, "{w:?}");
    }

    #[test]
    fn a_run_is_a_function_of_its_seed() {
        let cfg = tiny();
        let t = TrainConfig::new(5, 4, 1e-3, 3);
        let (_, _, a) = train(cfg.clone(), &samples(), &t, |_, _| {}).unwrap();
        let (_, _, b) = train(cfg.clone(), &samples(), &t, |_, _| {}).unwrap();
        let (_, _, c) = train(cfg, &samples(), &TrainConfig { seed: 4, ..t }, |_, _| {}).unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert!(matches!(
            train(ActorModelConfig::small(20, false), &[], &TrainConfig::new(1, 1, 1e-3, 0), |_, _| {}),
            Err(TrainError::NoData)
        ));
    }

    #[test]
    fn fine_tuning_starts_from_the_given_weights() {
        let cfg = tiny();
        let t = TrainConfig::new(40, 4, 1e-2, 3);
        let (varmap, trained, curve) = train(cfg.clone(), &samples(), &t, |_, _| {}).unwrap();
        let dir = std::env::temp_dir().join(format!("cotbus-finetune-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("a.safetensors");
        varmap.save(&file).unwrap();
        // A fine-tune's first loss is where the first run ended, not where a fresh start begins.
        let tune = TrainConfig { steps: 2, lr: 1e-6, init: Some(file.display().to_string()), ..t.clone() };
        let (_, tuned, tuned_curve) = train(cfg.clone(), &samples(), &tune, |_, _| {}).unwrap();
        let fresh_first = curve[0].1;
        let trained_last = curve.last().unwrap().1;
        assert!(trained_last < fresh_first * 0.7, "the first run learned: {fresh_first} -> {trained_last}");
        assert!(tuned_curve[0].1 < fresh_first * 0.7, "started from the trained weights: {:?}", tuned_curve[0]);
        let mse_trained = evaluate(&trained, &samples()).unwrap();
        let mse_tuned = evaluate(&tuned, &samples()).unwrap();
        assert!((mse_trained - mse_tuned).abs() < 1e-3, "{mse_trained} vs {mse_tuned}");
        // A network grown by the part slots fine-tunes from weights trained without them: the
        // tensors it shares start where they were, the new one from its seeded value.
        let (old_varmap, _, _) =
            train(ActorModelConfig { parts: false, ..cfg.clone() }, &samples(), &t, |_, _| {}).unwrap();
        let old_file = dir.join("old.safetensors");
        old_varmap.save(&old_file).unwrap();
        let grow = TrainConfig { steps: 1, lr: 1e-9, init: Some(old_file.display().to_string()), ..t.clone() };
        let (grown, _, _) = train(cfg.clone(), &samples(), &grow, |_, _| {}).unwrap();
        assert_eq!(missing_tensors(&grown, &old_file).unwrap(), vec!["observation.part_segment".to_string()]);
        let slot = |v: &VarMap| {
            v.data().lock().unwrap()["observation.slot.weight"].flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        let moved = slot(&old_varmap).iter().zip(slot(&grown)).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(moved < 1e-6, "shared tensors start from the file: moved {moved}");
        // A missing file, or one sharing no tensor with the network, is an error, not a silent
        // fresh start.
        let missing = TrainConfig { init: Some(dir.join("none.safetensors").display().to_string()), ..t.clone() };
        assert!(train(cfg.clone(), &samples(), &missing, |_, _| {}).is_err());
        let stranger = dir.join("stranger.safetensors");
        candle_core::safetensors::save(
            &std::collections::HashMap::from([(
                "other".to_string(),
                Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
            )]),
            &stranger,
        )
        .unwrap();
        let unrelated = TrainConfig { init: Some(stranger.display().to_string()), ..t };
        assert!(train(cfg, &samples(), &unrelated, |_, _| {}).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
