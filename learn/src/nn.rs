//! Transformer building blocks in candle, every op with a backward pass: candle's fused softmax
//! and layer norm record none, so gradients would silently stop there. The attention softmax and
//! the layer norm are [`crate::fused`]'s ops, which carry their own.
//!
//! A vector added to (or multiplying) every row is tiled by [`tile_rows`], not broadcast:
//! candle's backward of a broadcast sums the gradient over the broadcast dimensions, and over
//! leading dimensions its CPU reduction takes a division per element on one thread. Profiled on
//! an actor training step (d_model 96, batch 32), those sums for the biases and norm gains were
//! 44 % of the main thread's time; a tiled vector's gradient is a matrix product instead.

pub use crate::features::{entity_index, slots_read};
use crate::features::{BASE_SLOTS, MAX_PARTS, PROPRIO_DIM, SLOT_DIM};
use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{linear, Linear, VarBuilder, VarMap};
use ipc_schema::entity::ENTITIES;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Additive attention masks are 0 where attention is allowed and this where it is not.
pub const MASKED: f64 = -1e9;

/// A layer norm built from differentiable ops.
pub struct Norm {
    weight: Tensor,
    bias: Tensor,
}

impl Norm {
    pub fn new(d: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(d, "weight", candle_nn::Init::Const(1.0))?,
            bias: vb.get_with_hints(d, "bias", candle_nn::Init::Const(0.0))?,
        })
    }

    /// The same norm for [`crate::fast`] inference.
    pub fn fast(&self) -> candle_core::Result<crate::fast::Norm> {
        Ok(crate::fast::Norm { weight: values(&self.weight)?, bias: values(&self.bias)? })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        crate::fused::layer_norm(x, &self.weight, &self.bias, 1e-5)
    }
}

/// `v` stacked `n` times: (n, *v's dims). Made as the product of a column of ones and `v` as
/// one row, so `v`'s gradient is a matrix product, not the slow sum of a broadcast's backward
/// (module docs). The values are `v`'s exactly (1 * x is exact).
pub fn tile_rows(v: &Tensor, n: usize) -> candle_core::Result<Tensor> {
    let ones = Tensor::ones((n, 1), v.dtype(), v.device())?;
    let tiled = ones.matmul(&v.flatten_all()?.unsqueeze(0)?)?;
    tiled.reshape([&[n], v.dims()].concat())
}

/// `x` plus `v` in every row of its last dimension (`v` holds as many values as a row), `v`'s
/// gradient summed by [`tile_rows`].
pub fn add_to_rows(x: &Tensor, v: &Tensor) -> candle_core::Result<Tensor> {
    let (rows, _) = flat_rows(x)?;
    x + tile_rows(v, rows)?.reshape(x.shape())?
}

/// `x` as rows of its last dimension: (rows, last).
fn flat_rows(x: &Tensor) -> candle_core::Result<(usize, usize)> {
    let d = x.dim(D::Minus1)?;
    Ok((x.elem_count() / d.max(1), d))
}

/// Log-softmax over the last dimension. The maximum subtracted for stability is detached: the
/// result does not depend on it, so its gradient is zero, and tracking it would cost a
/// comparison pass and a reduction in each backward pass.
pub fn log_softmax_last(x: &Tensor) -> candle_core::Result<Tensor> {
    let max = x.max_keepdim(D::Minus1)?.detach();
    let shifted = x.broadcast_sub(&max)?;
    shifted.broadcast_sub(&shifted.exp()?.sum_keepdim(D::Minus1)?.log()?)
}

/// A dense layer `y = x W^T + b` over the last dimension: candle's `Linear` weights (same names
/// and initialisation), its bias added by [`tile_rows`].
pub struct Dense {
    linear: Linear,
}

impl Dense {
    pub fn new(inputs: usize, outputs: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self { linear: linear(inputs, outputs, vb)? })
    }

    /// The same layer for [`crate::fast`] inference (a missing bias reads as zeros).
    pub fn fast(&self) -> candle_core::Result<crate::fast::Dense> {
        let l = &self.linear;
        let (outputs, inputs) = l.weight().dims2()?;
        let bias = match l.bias() {
            Some(b) => values(b)?,
            None => vec![0.0; outputs],
        };
        Ok(crate::fast::Dense { weight: values(l.weight())?, bias, inputs })
    }
}

impl Module for Dense {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (rows, inputs) = flat_rows(x)?;
        let weight = self.linear.weight();
        let y = x.reshape((rows, inputs))?.matmul(&weight.t()?)?;
        let y = match self.linear.bias() {
            Some(bias) => add_to_rows(&y, bias)?,
            None => y,
        };
        let mut dims = x.dims().to_vec();
        *dims.last_mut().expect("flat_rows checked the rank") = weight.dim(0)?;
        y.reshape(dims)
    }
}

/// Keys and values of the positions a block has already seen, for incremental decoding.
#[derive(Default)]
pub struct KvCache {
    kv: Option<(Tensor, Tensor)>,
}

impl KvCache {
    /// Positions cached so far.
    pub fn len(&self) -> usize {
        self.kv.as_ref().map_or(0, |(k, _)| k.dim(2).unwrap_or(0))
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// One pre-norm transformer block.
pub struct Block {
    norm1: Norm,
    qkv: Dense,
    out: Dense,
    norm2: Norm,
    up: Dense,
    down: Dense,
    heads: usize,
}

impl Block {
    pub fn new(d: usize, heads: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            norm1: Norm::new(d, vb.pp("norm1"))?,
            qkv: Dense::new(d, 3 * d, vb.pp("qkv"))?,
            out: Dense::new(d, d, vb.pp("out"))?,
            norm2: Norm::new(d, vb.pp("norm2"))?,
            up: Dense::new(d, 4 * d, vb.pp("up"))?,
            down: Dense::new(4 * d, d, vb.pp("down"))?,
            heads,
        })
    }

    /// The same block for [`crate::fast`] inference.
    pub fn fast(&self) -> candle_core::Result<crate::fast::Block> {
        Ok(crate::fast::Block {
            norm1: self.norm1.fast()?,
            qkv: self.qkv.fast()?,
            out: self.out.fast()?,
            norm2: self.norm2.fast()?,
            up: self.up.fast()?,
            down: self.down.fast()?,
            heads: self.heads,
        })
    }

    /// `n` blocks named `block0`, `block1`, ... under `vb`: the stack both model families use.
    pub fn stack(n: usize, d: usize, heads: usize, vb: &VarBuilder) -> candle_core::Result<Vec<Self>> {
        (0..n).map(|i| Self::new(d, heads, vb.pp(format!("block{i}")))).collect()
    }

    /// `x`: (batch, new positions, d). `mask`: additive, broadcastable to (batch, 1, new,
    /// cached + new); `None` lets every position attend to every other. With a `cache`, the new
    /// positions also attend to the cached ones, and their keys and values are appended.
    pub fn forward(
        &self,
        x: &Tensor,
        mask: Option<&Tensor>,
        cache: Option<&mut KvCache>,
    ) -> candle_core::Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let hd = d / self.heads;
        let scale = 1.0 / (hd as f64).sqrt();
        let h = self.norm1.forward(x)?;
        let packed = self.qkv.forward(&h)?;
        let ctx = match cache {
            // Training and whole-sequence passes: one fused op (crate::fused::attention).
            None => crate::fused::attention(&packed, mask, self.heads, scale)?,
            // Incremental decoding: the new positions' keys and values join the cached ones.
            Some(cache) => {
                let qkv = packed.reshape((b, t, 3, self.heads, hd))?.permute((2, 0, 3, 1, 4))?;
                let (q, mut k, mut v) =
                    (qkv.get(0)?.contiguous()?, qkv.get(1)?.contiguous()?, qkv.get(2)?.contiguous()?);
                if let Some((pk, pv)) = &cache.kv {
                    k = Tensor::cat(&[pk, &k], 2)?;
                    v = Tensor::cat(&[pv, &v], 2)?;
                }
                cache.kv = Some((k.clone(), v.clone()));
                let attn = crate::fused::masked_softmax(&q.matmul(&k.t()?)?, mask, scale)?;
                attn.matmul(&v)?.permute((0, 2, 1, 3))?.reshape((b, t, d))?
            }
        };
        let x = (x + self.out.forward(&ctx)?)?;
        let h = self.norm2.forward(&x)?;
        let mlp = self.down.forward(&self.up.forward(&h)?.relu()?)?;
        x + mlp
    }
}

/// The observation as tokens, as a VLA's image patches are: one for proprioception and one per
/// object or fixture slot (its entity's embedding plus its features), each marked with a
/// segment embedding; with `parts`, one more per part slot (a drawer handle: its cabinet's
/// embedding, its features and a part segment). The reasoner and the actors read an observation
/// the same way.
pub struct ObservationTokens {
    entity: candle_nn::Embedding,
    slot: Dense,
    proprio: Dense,
    proprio_segment: Tensor,
    slot_segment: Tensor,
    /// Present when the network reads the part slots.
    part_segment: Option<Tensor>,
}

impl ObservationTokens {
    pub fn new(d: usize, parts: bool, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            entity: candle_nn::embedding(ENTITIES.len() + 1, d, vb.pp("entity"))?,
            slot: Dense::new(SLOT_DIM, d, vb.pp("slot"))?,
            proprio: Dense::new(PROPRIO_DIM, d, vb.pp("proprio"))?,
            proprio_segment: vb.get_with_hints((1, 1, d), "proprio_segment", candle_nn::Init::Const(0.0))?,
            slot_segment: vb.get_with_hints((1, 1, d), "slot_segment", candle_nn::Init::Const(0.0))?,
            part_segment: if parts {
                Some(vb.get_with_hints((1, 1, d), "part_segment", candle_nn::Init::Const(0.0))?)
            } else {
                None
            },
        })
    }

    /// Tokens it makes of one observation: proprioception, then one per slot read.
    pub fn count(&self) -> usize {
        1 + slots_read(self.part_segment.is_some())
    }

    /// The same tokens for [`crate::fast`] inference.
    pub fn fast(&self) -> candle_core::Result<crate::fast::ObservationTokens> {
        Ok(crate::fast::ObservationTokens {
            entity: table(&self.entity)?,
            slot: self.slot.fast()?,
            proprio: self.proprio.fast()?,
            proprio_segment: values(&self.proprio_segment)?,
            slot_segment: values(&self.slot_segment)?,
            part_segment: self.part_segment.as_ref().map(values).transpose()?,
        })
    }

    /// `state`: (batch, STATE_DIM) feature vectors; `entities`: (batch, SLOTS) ids, already
    /// mapped by [`entity_index`]. Returns (batch, [`Self::count`], d).
    pub fn forward(&self, state: &Tensor, entities: &Tensor) -> candle_core::Result<Tensor> {
        let b = state.dim(0)?;
        let proprio = self.proprio.forward(&state.narrow(1, 0, PROPRIO_DIM)?)?.unsqueeze(1)?;
        let proprio = add_to_rows(&proprio, &self.proprio_segment)?;
        let slots = |first: usize, n: usize, segment: &Tensor| -> candle_core::Result<Tensor> {
            let features = state.narrow(1, PROPRIO_DIM + first * SLOT_DIM, n * SLOT_DIM)?.reshape((b, n, SLOT_DIM))?;
            add_to_rows(
                &(self.entity.forward(&entities.narrow(1, first, n)?)? + self.slot.forward(&features)?)?,
                segment,
            )
        };
        let base = slots(0, BASE_SLOTS, &self.slot_segment)?;
        match &self.part_segment {
            Some(part) => Tensor::cat(&[&proprio, &base, &slots(BASE_SLOTS, MAX_PARTS, part)?], 1),
            None => Tensor::cat(&[&proprio, &base], 1),
        }
    }
}

/// A tensor's values, flattened row-major.
fn values(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()
}

/// A candle `Embedding` as a [`crate::fast::Table`].
pub fn table(e: &candle_nn::Embedding) -> candle_core::Result<crate::fast::Table> {
    let (_, d) = e.embeddings().dims2()?;
    Ok(crate::fast::Table { rows: values(e.embeddings())?, d })
}

/// The additive mask of causal attention over `t` new positions after `past` cached ones:
/// (1, 1, t, past + t).
pub fn causal_mask(t: usize, past: usize, dev: &Device) -> candle_core::Result<Tensor> {
    let mask: Vec<f32> =
        (0..t).flat_map(|i| (0..past + t).map(move |j| if j > past + i { MASKED as f32 } else { 0.0 })).collect();
    Tensor::from_vec(mask, (1, 1, t, past + t), dev)
}

/// The additive mask that keeps every position from attending to padding: `keep` is (batch,
/// positions), 1 for real and 0 for padded ones; the result is (batch, 1, 1, positions).
pub fn padding_mask(keep: &Tensor) -> candle_core::Result<Tensor> {
    let (b, t) = keep.dims2()?;
    ((keep.to_dtype(DType::F32)? - 1.0)? * -MASKED)?.reshape((b, 1, 1, t))
}

/// Re-initialises every weight from a seeded stream (candle cannot seed its CPU generator), in
/// name order, so a training run is a function of its seed: matrices uniform in +-1/sqrt(fan-in),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::SLOTS;

    #[test]
    fn cached_decoding_matches_the_full_causal_pass() {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let block = Block::new(8, 2, vb).unwrap();
        seed_weights(&varmap, 1).unwrap();
        let x =
            Tensor::from_vec((0..5 * 8).map(|i| ((i * 7) % 11) as f32 * 0.1 - 0.5).collect(), (1, 5, 8), &Device::Cpu)
                .unwrap();
        let full = block.forward(&x, Some(&causal_mask(5, 0, &Device::Cpu).unwrap()), None).unwrap();
        let mut cache = KvCache::default();
        let head = block.forward(
            &x.narrow(1, 0, 3).unwrap(),
            Some(&causal_mask(3, 0, &Device::Cpu).unwrap()),
            Some(&mut cache),
        );
        let mut parts = vec![head.unwrap()];
        for i in 3..5 {
            parts.push(block.forward(&x.narrow(1, i, 1).unwrap(), None, Some(&mut cache)).unwrap());
        }
        assert_eq!(cache.len(), 5);
        let inc = Tensor::cat(&parts, 1).unwrap();
        let diff: f32 = (full - inc).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
        assert!(diff < 1e-5, "cached and full passes differ by {diff}");
    }

    #[test]
    fn fast_blocks_and_observation_tokens_compute_what_the_candle_ones_do() {
        let (d, t) = (16, 7);
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let blocks = Block::stack(2, d, 4, &vb).unwrap();
        let observations =
            [false, true].map(|parts| ObservationTokens::new(d, parts, vb.pp(format!("obs{parts}"))).unwrap());
        seed_weights(&varmap, 5).unwrap();
        let xs: Vec<f32> = (0..t * d).map(|i| ((i * 13) % 17) as f32 * 0.12 - 1.0).collect();
        let mut full = Tensor::from_vec(xs.clone(), (1, t, d), &Device::Cpu).unwrap();
        for b in &blocks {
            full = b.forward(&full, Some(&causal_mask(t, 0, &Device::Cpu).unwrap()), None).unwrap();
        }
        let full: Vec<f32> = full.flatten_all().unwrap().to_vec1().unwrap();
        let fast: Vec<crate::fast::Block> = blocks.iter().map(|b| b.fast().unwrap()).collect();
        let mut caches = vec![crate::fast::BlockCache::default(); fast.len()];
        for p in 0..t {
            let mut x = xs[p * d..(p + 1) * d].to_vec();
            for (b, c) in fast.iter().zip(caches.iter_mut()) {
                b.step(c, &mut x);
            }
            for (a, b) in x.iter().zip(&full[p * d..(p + 1) * d]) {
                assert!((a - b).abs() < 1e-4, "position {p}: {a} vs {b}");
            }
        }
        // Observation tokens, an empty slot and an unknown id included, with and without the
        // part slots.
        let state: Vec<f32> = (0..crate::features::STATE_DIM).map(|i| ((i * 5) % 9) as f32 * 0.2 - 0.8).collect();
        let ents: Vec<u32> =
            (0..SLOTS as u32).map(|i| if i < 3 || i >= BASE_SLOTS as u32 { i * 4 } else { u32::MAX }).collect();
        let mapped: Vec<u32> = ents.iter().map(|&e| entity_index(e)).collect();
        for obs in &observations {
            let want = obs
                .forward(
                    &Tensor::from_vec(state.clone(), (1, state.len()), &Device::Cpu).unwrap(),
                    &Tensor::from_vec(mapped.clone(), (1, SLOTS), &Device::Cpu).unwrap(),
                )
                .unwrap();
            assert_eq!(want.dims(), &[1, obs.count(), d]);
            let want: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
            let got: Vec<f32> = obs.fast().unwrap().tokens(&state, &ents).concat();
            assert_eq!(got.len(), want.len());
            assert!(got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-5));
        }
        assert_eq!(observations[1].count(), observations[0].count() + MAX_PARTS);
    }

    /// The largest element-wise difference of two tensors of one shape.
    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(a.dims(), b.dims());
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap()
    }

    #[test]
    fn tiled_rows_give_what_candles_broadcasts_give_in_values_and_gradients() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let dense = Dense::new(5, 3, vb.pp("dense")).unwrap();
        let norm = Norm::new(3, vb.pp("norm")).unwrap();
        seed_weights(&varmap, 3).unwrap();
        // Norm gains and biases away from 1 and 0, so their gradients are not trivial.
        for (name, var) in varmap.data().lock().unwrap().iter() {
            if name.starts_with("norm") || name.ends_with("bias") {
                let n = var.elem_count();
                var.set(&Tensor::from_vec((0..n).map(|i| 0.3 + 0.2 * i as f32).collect(), n, &dev).unwrap()).unwrap();
            }
        }
        let x =
            candle_core::Var::from_vec((0..40).map(|i| ((i * 7) % 13) as f32 * 0.2 - 1.1).collect(), (2, 4, 5), &dev)
                .unwrap();
        let weigh = Tensor::from_vec((0..24).map(|i| ((i * 5) % 7) as f32 - 3.0).collect(), (2, 4, 3), &dev).unwrap();
        // The reference: candle's Linear and a norm whose gain and bias are broadcast.
        let linear = Linear::new(dense.linear.weight().clone(), dense.linear.bias().cloned());
        let reference_norm = |y: &Tensor| {
            let mean = y.mean_keepdim(D::Minus1).unwrap();
            let centred = y.broadcast_sub(&mean).unwrap();
            let var = centred.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
            let normed = centred.broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap()).unwrap();
            normed.broadcast_mul(&norm.weight).unwrap().broadcast_add(&norm.bias).unwrap()
        };
        let ours = norm.forward(&dense.forward(&x).unwrap()).unwrap();
        let theirs = reference_norm(&linear.forward(&x).unwrap());
        assert!(max_diff(&ours, &theirs) < 1e-6);
        let g_ours = (ours * &weigh).unwrap().sum_all().unwrap().backward().unwrap();
        let g_theirs = (theirs * &weigh).unwrap().sum_all().unwrap().backward().unwrap();
        let vars = varmap.all_vars();
        for t in vars.iter().map(|v| v.as_tensor()).chain([x.as_tensor()]) {
            let (a, b) = (g_ours.get(t).unwrap(), g_theirs.get(t).unwrap());
            assert!(max_diff(a, b) < 1e-5, "a gradient differs by {}", max_diff(a, b));
            assert!(a.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
        }
        // The softmaxes: candle's values and gradients (the attention's fused one with no mask
        // and a scale of 1; crate::fused tests it against the written-out one).
        let x4 = x.as_tensor().unsqueeze(0).unwrap();
        for (ours, theirs) in [
            (
                crate::fused::masked_softmax(&x4, None, 1.0).unwrap().squeeze(0).unwrap(),
                candle_nn::ops::softmax(&x, D::Minus1).unwrap(),
            ),
            (log_softmax_last(&x).unwrap(), candle_nn::ops::log_softmax(&x, D::Minus1).unwrap()),
        ] {
            assert!(max_diff(&ours, &theirs) < 1e-6);
            let weigh =
                Tensor::from_vec((0..40).map(|i| ((i * 3) % 11) as f32 - 5.0).collect(), (2, 4, 5), &dev).unwrap();
            let a = (ours * &weigh).unwrap().sum_all().unwrap().backward().unwrap();
            let b = (theirs * &weigh).unwrap().sum_all().unwrap().backward().unwrap();
            assert!(max_diff(a.get(&x).unwrap(), b.get(&x).unwrap()) < 1e-5);
        }
    }

    #[test]
    fn padding_is_masked_and_causality_holds() {
        let keep = Tensor::new(&[[1u32, 1, 0]], &Device::Cpu).unwrap();
        let m: Vec<f32> = padding_mask(&keep).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(m, vec![0.0, 0.0, MASKED as f32]);
        let c: Vec<f32> = causal_mask(2, 1, &Device::Cpu).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(c, vec![0.0, 0.0, MASKED as f32, 0.0, 0.0, 0.0]);
    }
}
