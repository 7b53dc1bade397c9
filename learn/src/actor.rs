//! The learned action decoders in candle: DeepThinkVLA's decoding scheme in miniature. A
//! transformer reads [instruction; `<think>` CoT `</think>`; proprioception; the 16 entity slots]
//! and 10 action queries; every position attends bidirectionally to every other, and the 10 query
//! outputs are the 10x7 chunk, in one forward pass. The control actor is the same network without
//! the CoT (OpenVLA-OFT has none).
//!
//! The blocks are `crate::nn`'s, built from differentiable ops only.

use crate::features::{SLOTS, STATE_DIM};
use crate::nn::{add_to_rows, entity_index, padding_mask, tile_rows, Block, Dense, Norm, ObservationTokens};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{embedding, Embedding, VarBuilder};
use ipc_schema::messages::{ACTION_DIM, CHUNK_LEN};

/// Size and inputs of an actor network.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ActorModelConfig {
    pub vocab_size: usize,
    pub d_model: usize,
    pub n_heads: usize,
    pub n_layers: usize,
    /// Longest instruction + CoT, in tokens.
    pub max_text: usize,
    /// Whether the network reads the CoT (the reasoning actor) or not (the control actor).
    pub use_cot: bool,
    /// Whether it reads the part slots (drawer handles) after the object and fixture slots;
    /// networks trained before they existed do not.
    #[serde(default)]
    pub parts: bool,
}

impl ActorModelConfig {
    /// The shipped size: small enough to train on two CPU cores.
    pub fn small(vocab_size: usize, use_cot: bool) -> Self {
        Self { vocab_size, d_model: 96, n_heads: 4, n_layers: 2, max_text: 192, use_cot, parts: true }
    }
}

/// The actor network.
pub struct ActorModel {
    pub config: ActorModelConfig,
    token: Embedding,
    position: Embedding,
    observation: ObservationTokens,
    queries: Embedding,
    segment: Embedding,
    blocks: Vec<Block>,
    norm: Norm,
    head: Dense,
}

/// One batch of inputs, already tensors.
pub struct Batch {
    /// (batch, text) token ids, padded.
    pub text: Tensor,
    /// (batch, text) 1 for real tokens, 0 for padding.
    pub text_mask: Tensor,
    /// (batch, STATE_DIM) state vectors.
    pub state: Tensor,
    /// (batch, SLOTS) entity ids (the last id for empty slots).
    pub entities: Tensor,
}

impl ActorModel {
    /// Builds the network, its weights from `vb` (fresh ones from a `VarMap`, or loaded ones).
    pub fn new(config: ActorModelConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let d = config.d_model;
        let blocks = Block::stack(config.n_layers, d, config.n_heads, &vb)?;
        Ok(Self {
            token: embedding(config.vocab_size, d, vb.pp("token"))?,
            position: embedding(config.max_text, d, vb.pp("position"))?,
            observation: ObservationTokens::new(d, config.parts, vb.pp("observation"))?,
            queries: embedding(CHUNK_LEN, d, vb.pp("queries"))?,
            // Segments: text, action queries (the observation tokens carry their own).
            segment: embedding(2, d, vb.pp("segment"))?,
            blocks,
            norm: Norm::new(d, vb.pp("norm"))?,
            head: Dense::new(d, ACTION_DIM, vb.pp("head"))?,
            config,
        })
    }

    /// The (batch, 10, 7) action chunks, each in [-1, 1].
    pub fn forward(&self, batch: &Batch) -> candle_core::Result<Tensor> {
        let dev = batch.state.device();
        let (b, t) = batch.text.dims2()?;
        // Vectors shared by the batch are tiled, not broadcast or repeated, so their gradients
        // are matrix products (crate::nn's docs).
        let segment = |i: u32| self.segment.forward(&Tensor::new(&[i], dev)?);
        let positions = self.position.forward(&Tensor::arange(0u32, t as u32, dev)?)?;
        let text = (self.token.forward(&batch.text)? + tile_rows(&positions, b)?)?;
        let text = add_to_rows(&text, &segment(0)?)?;
        let observation = self.observation.forward(&batch.state, &batch.entities)?;
        let queries = tile_rows(&self.queries.forward(&Tensor::arange(0u32, CHUNK_LEN as u32, dev)?)?, b)?;
        let queries = add_to_rows(&queries, &segment(1)?)?;
        let mut x = Tensor::cat(&[&text, &observation, &queries], 1)?;
        // Padding in the text is masked out of every position's attention.
        let observed = self.observation.count();
        let ones = Tensor::ones((b, observed + CHUNK_LEN), DType::F32, dev)?;
        let keep = Tensor::cat(&[&batch.text_mask.to_dtype(DType::F32)?, &ones], 1)?;
        let mask = padding_mask(&keep)?;
        for block in &self.blocks {
            x = block.forward(&x, Some(&mask), None)?;
        }
        let out = self.norm.forward(&x.narrow(1, t + observed, CHUNK_LEN)?)?;
        self.head.forward(&out)?.tanh()
    }

    /// Builds a batch from (instruction, cot, state, entities) examples; the CoT is left out for
    /// the control actor, and text longer than `max_text` is cut.
    pub fn batch(&self, examples: &[(&[u32], &[u32], &[f32], &[u32])], dev: &Device) -> candle_core::Result<Batch> {
        let texts: Vec<Vec<u32>> = examples
            .iter()
            .map(|(instr, cot, _, _)| {
                let mut t = instr.to_vec();
                if self.config.use_cot {
                    t.extend_from_slice(cot);
                }
                t.truncate(self.config.max_text);
                t
            })
            .collect();
        let t = texts.iter().map(Vec::len).max().unwrap_or(1).max(1);
        let mut ids = Vec::with_capacity(examples.len() * t);
        let mut mask = Vec::with_capacity(examples.len() * t);
        for text in &texts {
            for k in 0..t {
                ids.push(text.get(k).copied().unwrap_or(0).min(self.config.vocab_size as u32 - 1));
                mask.push(u32::from(k < text.len()));
            }
        }
        let states: Vec<f32> = examples.iter().flat_map(|e| e.2.iter().copied()).collect();
        let ents: Vec<u32> = examples.iter().flat_map(|e| e.3.iter().map(|&id| entity_index(id))).collect();
        let b = examples.len();
        Ok(Batch {
            text: Tensor::from_vec(ids, (b, t), dev)?,
            text_mask: Tensor::from_vec(mask, (b, t), dev)?,
            state: Tensor::from_vec(states, (b, STATE_DIM), dev)?,
            entities: Tensor::from_vec(ents, (b, SLOTS), dev)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};

    fn tiny(use_cot: bool) -> (VarMap, ActorModel) {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let cfg = ActorModelConfig {
            vocab_size: 40,
            d_model: 16,
            n_heads: 2,
            n_layers: 2,
            max_text: 32,
            use_cot,
            parts: true,
        };
        let m = ActorModel::new(cfg, vb).unwrap();
        (varmap, m)
    }

    fn examples() -> Vec<(Vec<u32>, Vec<u32>, Vec<f32>, Vec<u32>, Vec<f32>)> {
        (0..6u32)
            .map(|k| {
                let instr = vec![3 + k, 4, 5];
                let cot: Vec<u32> = (0..(4 + k)).map(|i| 6 + (i * k) % 30).collect();
                let state: Vec<f32> = (0..STATE_DIM).map(|i| ((i as u32 + k) % 7) as f32 * 0.1).collect();
                let ents: Vec<u32> = (0..SLOTS as u32).map(|i| if i < 5 { i + k } else { u32::MAX }).collect();
                // The target depends on the CoT, so the reasoning actor can fit it.
                let target: Vec<f32> =
                    (0..CHUNK_LEN * ACTION_DIM).map(|i| (((i as u32 + cot[0]) % 5) as f32 - 2.0) * 0.3).collect();
                (instr, cot, state, ents, target)
            })
            .collect()
    }

    fn batch_of(m: &ActorModel) -> (Batch, Tensor) {
        let ex = examples();
        let refs: Vec<(&[u32], &[u32], &[f32], &[u32])> =
            ex.iter().map(|e| (e.0.as_slice(), e.1.as_slice(), e.2.as_slice(), e.3.as_slice())).collect();
        let target: Vec<f32> = ex.iter().flat_map(|e| e.4.iter().copied()).collect();
        (
            m.batch(&refs, &Device::Cpu).unwrap(),
            Tensor::from_vec(target, (ex.len(), CHUNK_LEN, ACTION_DIM), &Device::Cpu).unwrap(),
        )
    }

    #[test]
    fn shapes_and_range_of_the_chunk() {
        for use_cot in [true, false] {
            let (_, m) = tiny(use_cot);
            let (b, _) = batch_of(&m);
            let out = m.forward(&b).unwrap();
            assert_eq!(out.dims(), &[6, CHUNK_LEN, ACTION_DIM]);
            let v: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
            assert!(v.iter().all(|x| x.abs() <= 1.0));
        }
    }

    #[test]
    fn every_parameter_gets_a_gradient_and_training_lowers_the_loss() {
        let (varmap, m) = tiny(true);
        let (b, target) = batch_of(&m);
        let loss = (m.forward(&b).unwrap() - &target).unwrap().sqr().unwrap().mean_all().unwrap();
        let grads = loss.backward().unwrap();
        for (name, var) in varmap.data().lock().unwrap().iter() {
            let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name} has no gradient"));
            let n: f32 = g.abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
            assert!(n > 0.0, "{name} has a zero gradient");
        }
        let first: f32 = loss.to_scalar().unwrap();
        let mut opt = AdamW::new(varmap.all_vars(), ParamsAdamW { lr: 3e-3, ..Default::default() }).unwrap();
        let mut last = first;
        for _ in 0..40 {
            let loss = (m.forward(&b).unwrap() - &target).unwrap().sqr().unwrap().mean_all().unwrap();
            opt.backward_step(&loss).unwrap();
            last = loss.to_scalar().unwrap();
        }
        assert!(last < first * 0.7, "loss {first} -> {last}");
    }

    #[test]
    fn save_and_load_give_identical_outputs() {
        let (varmap, m) = tiny(false);
        let (b, _) = batch_of(&m);
        let out = m.forward(&b).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let dir = std::env::temp_dir().join(format!("cotbus-model-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("actor.safetensors");
        varmap.save(&path).unwrap();
        let vb = unsafe { VarBuilder::from_mmaped_safetensors(&[&path], DType::F32, &Device::Cpu).unwrap() };
        let loaded = ActorModel::new(m.config.clone(), vb).unwrap();
        let again = loaded.forward(&b).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(out, again);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
