//! The reasoner model: a small causal transformer in candle that writes the CoT token by token
//! from the delivered instruction and the observation, trained to imitate the oracle annotator.
//!
//! The sequence is [instruction; observation tokens; `<think>` CoT `</think>`]. Every position
//! attends to the positions before it. Generation is greedy with a KV cache per block: the prompt
//! is run once, then each new token costs one single-position pass, until `</think>` or the
//! configured maximum. Instructions are left-padded in a batch and positions count real tokens
//! only, so a padded training example and an unpadded generation see the same positions.

use crate::features::{SLOTS, STATE_DIM};
use crate::nn::{
    causal_mask, entity_index, log_softmax_last, padding_mask, Block, Dense, KvCache, Norm, ObservationTokens,
};
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{embedding, Embedding, VarBuilder};
use ipc_schema::messages::MAX_COT_TOKENS;

/// Size and limits of a reasoner model.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReasonerModelConfig {
    pub vocab_size: usize,
    pub d_model: usize,
    pub n_heads: usize,
    pub n_layers: usize,
    /// Longest sequence (instruction + observation + CoT), in positions.
    pub max_len: usize,
    /// Id of `<think>`, which starts every CoT.
    pub think: u32,
    /// Id of `</think>`, which ends generation.
    pub think_end: u32,
}

impl ReasonerModelConfig {
    /// The shipped size: small enough to train on two CPU cores.
    pub fn small(vocab_size: usize, think: u32, think_end: u32) -> Self {
        Self { vocab_size, d_model: 96, n_heads: 4, n_layers: 2, max_len: 224, think, think_end }
    }
}

/// One training example: what the reasoner sees and the CoT it should write (with `<think>` and
/// `</think>`).
#[derive(Debug, Clone, Copy)]
pub struct CotExample<'a> {
    pub instruction: &'a [u32],
    pub state: &'a [f32],
    pub entities: &'a [u32],
    pub cot: &'a [u32],
}

/// The reasoner network.
pub struct ReasonerModel {
    pub config: ReasonerModelConfig,
    token: Embedding,
    position: Embedding,
    observation: ObservationTokens,
    blocks: Vec<Block>,
    norm: Norm,
    head: Dense,
}

impl ReasonerModel {
    pub fn new(config: ReasonerModelConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let d = config.d_model;
        let blocks = Block::stack(config.n_layers, d, config.n_heads, &vb)?;
        Ok(Self {
            token: embedding(config.vocab_size, d, vb.pp("token"))?,
            position: embedding(config.max_len, d, vb.pp("position"))?,
            // The reasoner names what to do, not where a handle is: it reads no part slots.
            observation: ObservationTokens::new(d, false, vb.pp("observation"))?,
            blocks,
            norm: Norm::new(d, vb.pp("norm"))?,
            head: Dense::new(d, config.vocab_size, vb.pp("head"))?,
            config,
        })
    }

    fn ids(&self, ids: &[u32]) -> Vec<u32> {
        ids.iter().map(|&i| i.min(self.config.vocab_size as u32 - 1)).collect()
    }

    fn positions(&self, from: usize, n: usize, dev: &Device) -> candle_core::Result<Tensor> {
        let last = self.config.max_len as u32 - 1;
        Tensor::from_vec((from..from + n).map(|p| (p as u32).min(last)).collect::<Vec<_>>(), n, dev)
    }

    /// Mean cross-entropy of the next CoT token over a batch (teacher forcing).
    pub fn loss(&self, examples: &[CotExample<'_>], dev: &Device) -> candle_core::Result<Tensor> {
        let b = examples.len();
        let ti = examples.iter().map(|e| e.instruction.len()).max().unwrap_or(0);
        let budget = self.config.max_len.saturating_sub(ti + self.observation.count()).max(2);
        let cots: Vec<&[u32]> = examples.iter().map(|e| &e.cot[..e.cot.len().min(budget)]).collect();
        let tc = cots.iter().map(|c| c.len()).max().unwrap_or(2).max(2) - 1;
        let (mut text_ids, mut cot_ids, mut targets, mut keep, mut tkeep, mut pos) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (e, cot) in examples.iter().zip(&cots) {
            let pad = ti - e.instruction.len();
            // Left padding; positions count real tokens, as in generation.
            text_ids.extend(std::iter::repeat_n(0, pad).chain(self.ids(e.instruction)));
            keep.extend((0..ti).map(|k| f32::from(u8::from(k >= pad))));
            let n_real = e.instruction.len() + self.observation.count();
            let last = self.config.max_len as u32 - 1;
            pos.extend((0..ti).map(|k| k.saturating_sub(pad) as u32));
            pos.extend((e.instruction.len()..n_real).map(|p| p as u32));
            keep.extend(std::iter::repeat_n(1.0, self.observation.count()));
            let cot = self.ids(cot);
            for k in 0..tc {
                let real = k + 1 < cot.len();
                cot_ids.push(if real { cot[k] } else { 0 });
                targets.push(if real { cot[k + 1] } else { 0 });
                keep.push(f32::from(u8::from(real)));
                tkeep.push(f32::from(u8::from(real)));
                pos.push(((n_real + k) as u32).min(last));
            }
        }
        let states: Vec<f32> = examples.iter().flat_map(|e| e.state.iter().copied()).collect();
        let ents: Vec<u32> = examples.iter().flat_map(|e| e.entities.iter().map(|&i| entity_index(i))).collect();
        let instr = self.token.forward(&Tensor::from_vec(text_ids, (b, ti), dev)?)?;
        let obs = self
            .observation
            .forward(&Tensor::from_vec(states, (b, STATE_DIM), dev)?, &Tensor::from_vec(ents, (b, SLOTS), dev)?)?;
        let cot = self.token.forward(&Tensor::from_vec(cot_ids, (b, tc), dev)?)?;
        let t = ti + self.observation.count() + tc;
        let pos = self.position.forward(&Tensor::from_vec(pos, (b, t), dev)?)?;
        let mut x = (Tensor::cat(&[&instr, &obs, &cot], 1)? + pos)?;
        let mask = causal_mask(t, 0, dev)?.broadcast_add(&padding_mask(&Tensor::from_vec(keep, (b, t), dev)?)?)?;
        for block in &self.blocks {
            x = block.forward(&x, Some(&mask), None)?;
        }
        let logits = self.head.forward(&self.norm.forward(&x.narrow(1, ti + self.observation.count(), tc)?)?)?;
        let logp = log_softmax_last(&logits)?;
        let targets = Tensor::from_vec(targets, (b, tc, 1), dev)?;
        let picked = logp.gather(&targets, D::Minus1)?.squeeze(D::Minus1)?;
        let tkeep = Tensor::from_vec(tkeep, (b, tc), dev)?;
        let n = tkeep.sum_all()?;
        (picked * &tkeep)?.sum_all()?.neg()?.broadcast_div(&n)
    }

    /// The decoder the service runs: this model's weights on [`crate::fast`].
    pub fn fast(&self) -> candle_core::Result<FastReasoner> {
        Ok(FastReasoner {
            config: self.config.clone(),
            token: crate::nn::table(&self.token)?,
            position: crate::nn::table(&self.position)?,
            observation: self.observation.fast()?,
            blocks: self.blocks.iter().map(|b| b.fast()).collect::<candle_core::Result<_>>()?,
            norm: self.norm.fast()?,
            head: self.head.fast()?,
        })
    }

    /// Writes the CoT for one observation, greedily: `<think>`, tokens, `</think>`, at most
    /// `max_tokens` ids in all (a cut-off CoT still ends with `</think>`). The candle graph's
    /// own decoding: the reference [`FastReasoner::generate`] is held to.
    pub fn generate(
        &self,
        instruction: &[u32],
        state: &[f32],
        entities: &[u32],
        max_tokens: usize,
    ) -> candle_core::Result<Vec<u32>> {
        let dev = Device::Cpu;
        let max_tokens = max_tokens.max(2);
        let instruction = &instruction[..instruction.len().min(self.config.max_len / 2)];
        let ti = instruction.len();
        let instr = self.token.forward(&Tensor::from_vec(self.ids(instruction), (1, ti), &dev)?)?;
        let ents: Vec<u32> = entities.iter().map(|&i| entity_index(i)).collect();
        let obs = self.observation.forward(
            &Tensor::from_vec(state.to_vec(), (1, STATE_DIM), &dev)?,
            &Tensor::from_vec(ents, (1, SLOTS), &dev)?,
        )?;
        let think = self.token.forward(&Tensor::new(&[[self.config.think]], &dev)?)?;
        let t = ti + self.observation.count() + 1;
        let pos = self.position.forward(&self.positions(0, t, &dev)?)?.unsqueeze(0)?;
        let mut x = (Tensor::cat(&[&instr, &obs, &think], 1)? + pos)?;
        let mut caches: Vec<KvCache> = self.blocks.iter().map(|_| KvCache::default()).collect();
        let mask = causal_mask(t, 0, &dev)?;
        let mut out = vec![self.config.think];
        let mut at = t;
        loop {
            for (block, cache) in self.blocks.iter().zip(caches.iter_mut()) {
                x = block.forward(&x, if x.dim(1)? > 1 { Some(&mask) } else { None }, Some(cache))?;
            }
            let last = x.narrow(1, x.dim(1)? - 1, 1)?;
            let logits = self.head.forward(&self.norm.forward(&last)?)?;
            let next = logits.flatten_all()?.argmax(0)?.to_scalar::<u32>()?;
            if next == self.config.think_end || out.len() + 1 >= max_tokens || at >= self.config.max_len {
                out.push(self.config.think_end);
                return Ok(out);
            }
            out.push(next);
            let pos = self.position.forward(&self.positions(at, 1, &dev)?)?.unsqueeze(0)?;
            x = (self.token.forward(&Tensor::new(&[[next]], &dev)?)? + pos)?;
            at += 1;
        }
    }
}

/// The reasoner's greedy decoder without candle: the same weights and the same decisions as
/// [`ReasonerModel::generate`], one position at a time through plain f32 loops (6-8x faster on
/// the shipped model: candle's per-op overhead dominates a model this small).
pub struct FastReasoner {
    config: ReasonerModelConfig,
    token: crate::fast::Table,
    position: crate::fast::Table,
    observation: crate::fast::ObservationTokens,
    blocks: Vec<crate::fast::Block>,
    norm: crate::fast::Norm,
    head: crate::fast::Dense,
}

impl FastReasoner {
    /// As [`ReasonerModel::generate`].
    pub fn generate(&self, instruction: &[u32], state: &[f32], entities: &[u32], max_tokens: usize) -> Vec<u32> {
        let d = self.config.d_model;
        let max_tokens = max_tokens.max(2);
        let instruction = &instruction[..instruction.len().min(self.config.max_len / 2)];
        let mut caches = vec![crate::fast::BlockCache::default(); self.blocks.len()];
        let mut at = 0usize;
        // One position through the stack: its embedding plus its position's, left in `x`.
        let mut x = vec![0.0f32; d];
        let mut run = |embedding: &[f32], at: &mut usize, x: &mut Vec<f32>| {
            let pos = self.position.row((*at).min(self.config.max_len - 1));
            for ((o, e), p) in x.iter_mut().zip(embedding).zip(pos) {
                *o = e + p;
            }
            for (b, c) in self.blocks.iter().zip(caches.iter_mut()) {
                b.step(c, x);
            }
            *at += 1;
        };
        for &id in instruction {
            run(self.token.row(id as usize), &mut at, &mut x);
        }
        for t in self.observation.tokens(state, entities) {
            run(&t, &mut at, &mut x);
        }
        run(self.token.row(self.config.think as usize), &mut at, &mut x);
        let mut normed = vec![0.0f32; d];
        let mut logits = vec![0.0f32; self.head.outputs()];
        let mut out = vec![self.config.think];
        loop {
            self.norm.apply(&x, &mut normed);
            self.head.apply(&normed, &mut logits);
            let next = crate::fast::argmax(&logits) as u32;
            if next == self.config.think_end || out.len() + 1 >= max_tokens || at >= self.config.max_len {
                out.push(self.config.think_end);
                return out;
            }
            out.push(next);
            run(self.token.row(next as usize), &mut at, &mut x);
        }
    }
}

/// Exact-match rate and token accuracy of written CoTs against reference ones: a CoT matches
/// exactly when every id agrees; token accuracy is the share of reference positions whose id the
/// written CoT has at the same position.
pub fn cot_agreement(pairs: &[(Vec<u32>, Vec<u32>)]) -> (f64, f64) {
    let exact = pairs.iter().filter(|(a, b)| a == b).count();
    let (hit, total) = pairs.iter().fold((0usize, 0usize), |(h, t), (written, reference)| {
        let hits = reference.iter().zip(written).filter(|(r, w)| r == w).count();
        (h + hits, t + reference.len())
    });
    (exact as f64 / pairs.len().max(1) as f64, hit as f64 / total.max(1) as f64)
}

/// Mean cross-entropy over `examples`, in batches of 32.
pub fn mean_loss(model: &ReasonerModel, examples: &[CotExample<'_>]) -> candle_core::Result<f32> {
    let mut total = 0.0;
    for chunk in examples.chunks(32) {
        total += model.loss(chunk, &Device::Cpu)?.to_scalar::<f32>()? * chunk.len() as f32;
    }
    Ok(total / examples.len().max(1) as f32)
}

/// How the written CoTs compare with the reference ones.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Agreement {
    pub cots: usize,
    pub exact_match: f64,
    pub token_accuracy: f64,
    /// Generation speed, ids written per second (one CoT at a time).
    pub tokens_per_s: f64,
}

/// Writes the CoT of up to `n` of `examples` (spread evenly, with the fast decoder the service
/// runs) and compares them with theirs.
pub fn agreement(model: &ReasonerModel, examples: &[CotExample<'_>], n: usize) -> candle_core::Result<Agreement> {
    let fast = model.fast()?;
    let started = std::time::Instant::now();
    let stride = (examples.len() / n.max(1)).max(1);
    let pairs: Vec<(Vec<u32>, Vec<u32>)> = examples
        .iter()
        .step_by(stride)
        .take(n)
        .map(|e| (fast.generate(e.instruction, e.state, e.entities, MAX_COT_TOKENS), e.cot.to_vec()))
        .collect();
    let written: usize = pairs.iter().map(|p| p.0.len()).sum();
    let (exact_match, token_accuracy) = cot_agreement(&pairs);
    Ok(Agreement {
        cots: pairs.len(),
        exact_match,
        token_accuracy,
        tokens_per_s: written as f64 / started.elapsed().as_secs_f64().max(1e-9),
    })
}

/// Trains a reasoner of `config` on `examples`.
pub fn train(
    config: ReasonerModelConfig,
    examples: &[CotExample<'_>],
    cfg: &crate::train::TrainConfig,
    progress: impl FnMut(usize, f32),
) -> Result<(candle_nn::VarMap, ReasonerModel, Vec<(usize, f32)>), crate::train::TrainError> {
    let dev = Device::Cpu;
    let varmap = candle_nn::VarMap::new();
    let model = ReasonerModel::new(config, VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
    let curve = crate::train::fit(
        &varmap,
        examples.len(),
        cfg,
        |picks| {
            let batch: Vec<CotExample<'_>> = picks.iter().map(|&i| examples[i]).collect();
            model.loss(&batch, &dev)
        },
        progress,
    )?;
    Ok((varmap, model, curve))
}

/// Where the shipped reasoner lives: `assets/models/reasoner.{safetensors,json}`.
pub const REASONER_FILE: &str = "reasoner";

/// Loads a reasoner saved by `cotbus train reasoner`.
pub fn load(dir: &std::path::Path) -> Result<ReasonerModel, crate::train::TrainError> {
    let (manifest, vb) = crate::train::load::<ReasonerModelConfig>(dir, REASONER_FILE)?;
    Ok(ReasonerModel::new(manifest.model, vb)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::TrainConfig;
    use candle_nn::VarMap;

    fn data() -> Vec<(Vec<u32>, Vec<f32>, Vec<u32>, Vec<u32>)> {
        // The CoT's middle token depends on the observation, its length on the instruction.
        (0..8u32)
            .map(|k| {
                let instr: Vec<u32> = (0..(2 + k % 3)).map(|i| 3 + i).collect();
                let state: Vec<f32> = (0..STATE_DIM).map(|i| if i == 0 { k as f32 * 0.3 } else { 0.1 }).collect();
                let ents: Vec<u32> = (0..SLOTS as u32).map(|i| if i < 3 { i } else { u32::MAX }).collect();
                let mut cot = vec![0, 10 + k % 4];
                cot.extend(std::iter::repeat_n(7, (k % 3) as usize));
                cot.push(1);
                (instr, state, ents, cot)
            })
            .collect()
    }

    fn examples(d: &[(Vec<u32>, Vec<f32>, Vec<u32>, Vec<u32>)]) -> Vec<CotExample<'_>> {
        d.iter().map(|(i, s, e, c)| CotExample { instruction: i, state: s, entities: e, cot: c }).collect()
    }

    fn tiny() -> ReasonerModelConfig {
        ReasonerModelConfig {
            vocab_size: 20,
            d_model: 16,
            n_heads: 2,
            n_layers: 2,
            max_len: 48,
            think: 0,
            think_end: 1,
        }
    }

    #[test]
    fn every_parameter_gets_a_gradient() {
        let varmap = VarMap::new();
        let m = ReasonerModel::new(tiny(), VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu)).unwrap();
        let d = data();
        let loss = m.loss(&examples(&d), &Device::Cpu).unwrap();
        let grads = loss.backward().unwrap();
        for (name, var) in varmap.data().lock().unwrap().iter() {
            let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name} has no gradient"));
            let n: f32 = g.abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
            assert!(n > 0.0, "{name} has a zero gradient");
        }
    }

    #[test]
    fn training_teaches_it_to_write_the_cots_and_save_and_load_agree() {
        let d = data();
        let ex = examples(&d);
        let cfg = TrainConfig::new(300, 8, 1e-2, 1);
        let (varmap, m, curve) = train(tiny(), &ex, &cfg, |_, _| {}).unwrap();
        assert!(curve.last().unwrap().1 < curve[0].1 * 0.2, "{curve:?}");
        let written: Vec<(Vec<u32>, Vec<u32>)> =
            ex.iter().map(|e| (m.generate(e.instruction, e.state, e.entities, 16).unwrap(), e.cot.to_vec())).collect();
        let (exact, tokens) = cot_agreement(&written);
        assert!(exact >= 0.75 && tokens >= 0.9, "exact {exact}, tokens {tokens}: {written:?}");
        // A cap cuts generation, which still ends with </think>.
        let cut = m.generate(ex[0].instruction, ex[0].state, ex[0].entities, 2).unwrap();
        assert_eq!(cut, vec![0, 1]);
        // The fast decoder writes what the candle graph writes, caps included; also for an
        // untrained model, whose logits are close together.
        let fast = m.fast().unwrap();
        for e in &ex {
            for cap in [2, 5, 16, MAX_COT_TOKENS] {
                let want = m.generate(e.instruction, e.state, e.entities, cap).unwrap();
                assert_eq!(fast.generate(e.instruction, e.state, e.entities, cap), want, "cap {cap}");
            }
        }
        let raw_map = VarMap::new();
        let raw = ReasonerModel::new(tiny(), VarBuilder::from_varmap(&raw_map, DType::F32, &Device::Cpu)).unwrap();
        crate::nn::seed_weights(&raw_map, 9).unwrap();
        let raw_fast = raw.fast().unwrap();
        for e in &ex {
            let want = raw.generate(e.instruction, e.state, e.entities, 40).unwrap();
            assert_eq!(raw_fast.generate(e.instruction, e.state, e.entities, 40), want);
        }
        let dir = std::env::temp_dir().join(format!("cotbus-reasoner-{}", std::process::id()));
        let manifest = crate::train::Manifest {
            model: tiny(),
            train: cfg,
            data: "memory".into(),
            samples: ex.len(),
            final_loss: 0.0,
            validation_loss: 0.0,
            wall_s: 0.0,
            commit: "test".into(),
            grown: vec![],
        };
        crate::train::save(&dir, REASONER_FILE, &varmap, &manifest).unwrap();
        let loaded = load(&dir).unwrap();
        for e in &ex {
            assert_eq!(
                loaded.generate(e.instruction, e.state, e.entities, 16).unwrap(),
                m.generate(e.instruction, e.state, e.entities, 16).unwrap()
            );
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn agreement_counts_exact_and_positional_matches() {
        let pairs = vec![(vec![0, 5, 6, 1], vec![0, 5, 6, 1]), (vec![0, 5, 1], vec![0, 7, 6, 1])];
        let (exact, tokens) = cot_agreement(&pairs);
        assert_eq!(exact, 0.5);
        assert_eq!(tokens, 5.0 / 8.0);
    }
}
