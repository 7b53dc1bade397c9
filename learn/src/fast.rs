//! Inference without candle, for one sequence at a time: the same blocks as [`crate::nn`],
//! read from a trained model's tensors and run as plain f32 loops over a key-value cache.
//!
//! Why a second forward pass: a model this small (d = 96, two blocks) does ~0.35 M
//! multiply-adds per generated token, and candle spends far longer dispatching and allocating
//! its ~100 tensor ops per token than computing them (the shipped reasoner: 23 ms per CoT). The
//! candle graph stays the one that trains; this one only decodes, position by position (a
//! causal prompt run one position at a time is the same computation as the masked batch). Tests
//! hold the two to the same outputs.

/// A dense layer `y = W x + b`, `W` row-major (out, in) as candle's `Linear` stores it.
#[derive(Debug, Clone)]
pub struct Dense {
    pub(crate) weight: Vec<f32>,
    pub(crate) bias: Vec<f32>,
    pub(crate) inputs: usize,
}

impl Dense {
    pub fn outputs(&self) -> usize {
        self.bias.len()
    }

    /// Writes `W x + b` into `y` (length `outputs`).
    pub fn apply(&self, x: &[f32], y: &mut [f32]) {
        debug_assert_eq!(x.len(), self.inputs);
        for ((yo, row), b) in y.iter_mut().zip(self.weight.chunks_exact(self.inputs)).zip(&self.bias) {
            *yo = b + dot(row, x);
        }
    }
}

/// A dot product in eight independent lanes, which the compiler turns into SIMD.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            lanes[k] += x[k] * y[k];
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    lanes.iter().sum::<f32>() + tail
}

/// Layer norm over one vector, as [`crate::nn::Norm`] computes it.
#[derive(Debug, Clone)]
pub struct Norm {
    pub(crate) weight: Vec<f32>,
    pub(crate) bias: Vec<f32>,
}

impl Norm {
    pub fn apply(&self, x: &[f32], y: &mut [f32]) {
        let n = x.len() as f32;
        let mean = x.iter().sum::<f32>() / n;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        let inv = 1.0 / (var + 1e-5).sqrt();
        for (((yo, &v), w), b) in y.iter_mut().zip(x).zip(&self.weight).zip(&self.bias) {
            *yo = (v - mean) * inv * w + b;
        }
    }
}

/// One pre-norm block's weights; what it has seen lives in a [`BlockCache`], so one set of
/// weights serves any number of sequences.
#[derive(Debug, Clone)]
pub struct Block {
    pub(crate) norm1: Norm,
    pub(crate) qkv: Dense,
    pub(crate) out: Dense,
    pub(crate) norm2: Norm,
    pub(crate) up: Dense,
    pub(crate) down: Dense,
    pub(crate) heads: usize,
}

/// The keys and values of the positions a block has run for one sequence, and scratch space
/// (kept to spare an allocation per position).
#[derive(Debug, Clone, Default)]
pub struct BlockCache {
    keys: Vec<f32>,
    values: Vec<f32>,
    h: Vec<f32>,
    qkv_out: Vec<f32>,
    ctx: Vec<f32>,
    scores: Vec<f32>,
    wide: Vec<f32>,
}

impl BlockCache {
    /// Forgets every cached position.
    pub fn clear(&mut self) {
        self.keys.clear();
        self.values.clear();
    }
}

impl Block {
    /// Runs one new position `x` (updated in place): it attends to every position in `cache`
    /// and to itself, and its key and value join the cache.
    pub fn step(&self, cache: &mut BlockCache, x: &mut [f32]) {
        let d = x.len();
        let hd = d / self.heads;
        let c = cache;
        c.h.resize(d, 0.0);
        c.ctx.resize(d, 0.0);
        c.qkv_out.resize(self.qkv.outputs(), 0.0);
        c.wide.resize(self.up.outputs(), 0.0);
        self.norm1.apply(x, &mut c.h);
        self.qkv.apply(&c.h, &mut c.qkv_out);
        // candle's layout: (3, heads, head_dim) along the output features.
        c.keys.extend_from_slice(&c.qkv_out[d..2 * d]);
        c.values.extend_from_slice(&c.qkv_out[2 * d..3 * d]);
        let positions = c.keys.len() / d;
        let scale = 1.0 / (hd as f32).sqrt();
        c.scores.resize(positions, 0.0);
        for head in 0..self.heads {
            let span = head * hd..(head + 1) * hd;
            let q = &c.qkv_out[span.clone()];
            let mut max = f32::NEG_INFINITY;
            for (p, s) in c.scores.iter_mut().enumerate() {
                *s = dot(q, &c.keys[p * d + span.start..p * d + span.end]) * scale;
                max = max.max(*s);
            }
            let mut total = 0.0;
            for s in c.scores.iter_mut() {
                *s = (*s - max).exp();
                total += *s;
            }
            let ctx = &mut c.ctx[span.clone()];
            ctx.fill(0.0);
            for (p, s) in c.scores.iter().enumerate() {
                let w = s / total;
                for (o, v) in ctx.iter_mut().zip(&c.values[p * d + span.start..p * d + span.end]) {
                    *o += w * v;
                }
            }
        }
        self.out.apply(&c.ctx, &mut c.h);
        for (xo, a) in x.iter_mut().zip(&c.h) {
            *xo += a;
        }
        self.norm2.apply(x, &mut c.h);
        self.up.apply(&c.h, &mut c.wide);
        for w in c.wide.iter_mut() {
            *w = w.max(0.0);
        }
        self.down.apply(&c.wide, &mut c.h);
        for (xo, m) in x.iter_mut().zip(&c.h) {
            *xo += m;
        }
    }
}

/// An embedding table, row-major (rows, d).
#[derive(Debug, Clone)]
pub struct Table {
    pub(crate) rows: Vec<f32>,
    pub(crate) d: usize,
}

impl Table {
    /// Row `i`, clamped to the last row.
    pub fn row(&self, i: usize) -> &[f32] {
        let last = self.rows.len() / self.d - 1;
        let i = i.min(last);
        &self.rows[i * self.d..(i + 1) * self.d]
    }
}

/// [`crate::nn::ObservationTokens`] for one observation.
#[derive(Debug, Clone)]
pub struct ObservationTokens {
    pub(crate) entity: Table,
    pub(crate) slot: Dense,
    pub(crate) proprio: Dense,
    pub(crate) proprio_segment: Vec<f32>,
    pub(crate) slot_segment: Vec<f32>,
    pub(crate) part_segment: Option<Vec<f32>>,
}

impl ObservationTokens {
    /// The observation's tokens, one row of `d` per token (proprioception first, then the
    /// slots read); `entities` are raw ids (mapped by [`crate::features::entity_index`] here).
    pub fn tokens(&self, state: &[f32], entities: &[u32]) -> Vec<Vec<f32>> {
        use crate::features::{BASE_SLOTS, PROPRIO_DIM, SLOT_DIM};
        let d = self.proprio.outputs();
        let slots = crate::features::slots_read(self.part_segment.is_some());
        let mut out = Vec::with_capacity(1 + slots);
        let mut p = vec![0.0; d];
        self.proprio.apply(&state[..PROPRIO_DIM], &mut p);
        for (v, s) in p.iter_mut().zip(&self.proprio_segment) {
            *v += s;
        }
        out.push(p);
        for k in 0..slots {
            let features = &state[PROPRIO_DIM + k * SLOT_DIM..PROPRIO_DIM + (k + 1) * SLOT_DIM];
            let mut t = vec![0.0; d];
            self.slot.apply(features, &mut t);
            let e = self.entity.row(crate::features::entity_index(entities[k]) as usize);
            let segment = match &self.part_segment {
                Some(part) if k >= BASE_SLOTS => part,
                _ => &self.slot_segment,
            };
            for ((v, e), s) in t.iter_mut().zip(e).zip(segment) {
                *v += e + s;
            }
            out.push(t);
        }
        out
    }
}

/// The index of the largest value (the first of equal ones), as greedy decoding picks.
pub fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dot_products_agree_with_the_plain_sum_at_every_length() {
        for n in [0usize, 1, 7, 8, 9, 23, 96, 384] {
            let a: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
            let b: Vec<f32> = (0..n).map(|i| (i as f32 * 0.11).cos()).collect();
            let plain: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            assert!((dot(&a, &b) - plain).abs() < 1e-4, "n = {n}");
        }
    }

    #[test]
    fn argmax_takes_the_first_of_equal_maxima() {
        assert_eq!(argmax(&[0.0, 3.0, 1.0, 3.0]), 1);
        assert_eq!(argmax(&[-1.0]), 0);
    }
}
