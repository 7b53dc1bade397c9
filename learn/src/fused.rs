//! The attention, its softmax and the layer norm as single candle ops with their own backward
//! pass.
//!
//! Written out from candle's elementwise ops (as [`crate::nn`] first had them), each is a chain
//! of 5-9 graph nodes, and candle's backward gives every node's gradient a zeroed buffer and an
//! add besides its own pass. On the attention scores, (batch, heads, T, T) with T about 125, that
//! was most of an actor training step's time outside the matrix products (profiled with `perf`:
//! the elementwise maps 29 %, the zeroing 8 %, against 30 % for the matrix products). Here each is
//! one pass forward and one backward, over rows in parallel; a row's arithmetic does not depend
//! on the split, so a run stays a function of its seed.
//!
//! [`attention`] goes one step further: from the packed projections to the context in one op, so
//! the scores and their gradients never become tensors at all (each sequence's products run on
//! candle's gemm kernels; an actor step 1.14x faster than with the fused softmax alone).

use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

/// Rows one parallel task takes: enough to outweigh the handing out, few enough to share the
/// work of a (32 x 4 x 125)-row score tensor evenly.
const ROWS_PER_TASK: usize = 64;

/// `softmax(scale * x + mask)` over the last dimension. `x` is (batch, heads, queries, keys);
/// `mask` is additive (0 to attend, [`crate::nn::MASKED`] not to) and broadcasts to it:
/// (batch or 1, heads or 1, queries or 1, keys); `None` attends to every key. The mask gets no
/// gradient.
pub fn masked_softmax(x: &Tensor, mask: Option<&Tensor>, scale: f64) -> Result<Tensor> {
    let mask = mask_or_all_keys(mask, x.dim(D::Minus1)?, x)?;
    x.contiguous()?.apply_op2(&mask, MaskedSoftmax { scale: scale as f32 })
}

/// Layer norm over the last dimension, `(x - mean) / sqrt(var + eps) * weight + bias`, the
/// variance the population one.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(&weight.contiguous()?, &bias.contiguous()?, LayerNorm { eps: eps as f32 })
}

/// The contiguous f32 values of one op input, or an error naming the op.
fn values<'a>(op: &str, s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&s.as_slice::<f32>()?[start..end]),
        None => bail!("{op}: inputs must be contiguous"),
    }
}

struct MaskedSoftmax {
    scale: f32,
}

/// `row = softmax(scale * row + mask)`, in place: the one softmax both attention ops run.
fn softmax_row(row: &mut [f32], scale: f32, mask: &[f32]) {
    let mut top = f32::NEG_INFINITY;
    for (v, &m) in row.iter_mut().zip(mask) {
        *v = scale * *v + m;
        top = top.max(*v);
    }
    let mut sum = 0.0f32;
    for v in row.iter_mut() {
        *v = (*v - top).exp();
        sum += *v;
    }
    let inv = 1.0 / sum;
    row.iter_mut().for_each(|v| *v *= inv);
}

/// The additive mask an attention op reads: `mask` made contiguous, or for `None` a zeros mask
/// over `keys` that attends to every key, of `like`'s dtype and device.
fn mask_or_all_keys(mask: Option<&Tensor>, keys: usize, like: &Tensor) -> Result<Tensor> {
    match mask {
        Some(mask) => mask.contiguous(),
        None => Tensor::zeros((1, 1, 1, keys), like.dtype(), like.device()),
    }
}

/// The leading dimensions (batch, heads, queries) of a mask that broadcasts to scores of
/// `scores` dimensions (batch, heads, queries, keys), or an error naming the op.
fn mask_dims(op: &str, mask: &Layout, scores: (usize, usize, usize, usize)) -> Result<(usize, usize, usize)> {
    let (b, h, q, k) = scores;
    let (mb, mh, mq, mk) = mask.shape().dims4()?;
    let fits = |m: usize, n: usize| m == 1 || m == n;
    if mk != k || !fits(mb, b) || !fits(mh, h) || !fits(mq, q) {
        bail!("{op}: a mask of shape {:?} does not broadcast to {:?}", mask.dims(), scores);
    }
    Ok((mb, mh, mq))
}

/// Where row `r` of a (b, h, q, k) tensor finds its mask row in a (mb, mh, mq, k) mask that
/// broadcasts to it.
fn mask_row(r: usize, (h, q): (usize, usize), (mb, mh, mq): (usize, usize, usize)) -> usize {
    let (bi, hi, qi) = (r / (h * q), (r / q) % h, r % q);
    let pick = |i: usize, n: usize| if n == 1 { 0 } else { i };
    (pick(bi, mb) * mh + pick(hi, mh)) * mq + pick(qi, mq)
}

impl CustomOp2 for MaskedSoftmax {
    fn name(&self) -> &'static str {
        "cotbus-masked-softmax"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = values(self.name(), s1, l1)?;
        let mask = values(self.name(), s2, l2)?;
        let (b, h, q, k) = l1.shape().dims4()?;
        let (mb, mh, mq) = mask_dims(self.name(), l2, (b, h, q, k))?;
        let mut y = vec![0.0f32; x.len()];
        y.par_chunks_mut(k * ROWS_PER_TASK).enumerate().for_each(|(task, rows)| {
            for (i, out) in rows.chunks_exact_mut(k).enumerate() {
                let r = task * ROWS_PER_TASK + i;
                out.copy_from_slice(&x[r * k..(r + 1) * k]);
                softmax_row(out, self.scale, &mask[mask_row(r, (h, q), (mb, mh, mq)) * k..][..k]);
            }
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, _mask: &Tensor, y: &Tensor, dy: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dx = y.apply_op2_no_bwd(&dy.contiguous()?, &SoftmaxBackward { scale: self.scale })?;
        Ok((Some(dx), None))
    }
}

/// `dx = scale * y * (dy - sum(dy * y))` row by row, from the softmax's output `y`.
struct SoftmaxBackward {
    scale: f32,
}

impl CustomOp2 for SoftmaxBackward {
    fn name(&self) -> &'static str {
        "cotbus-masked-softmax-backward"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let y = values(self.name(), s1, l1)?;
        let dy = values(self.name(), s2, l2)?;
        let k = l1.shape().dims().last().copied().unwrap_or(1).max(1);
        let mut dx = vec![0.0f32; y.len()];
        dx.par_chunks_mut(k * ROWS_PER_TASK).enumerate().for_each(|(task, rows)| {
            let start = task * ROWS_PER_TASK * k;
            for (i, out) in rows.chunks_exact_mut(k).enumerate() {
                let (yr, gr) = (&y[start + i * k..][..k], &dy[start + i * k..][..k]);
                let dot: f32 = yr.iter().zip(gr).map(|(a, b)| a * b).sum();
                for ((o, &yv), &gv) in out.iter_mut().zip(yr).zip(gr) {
                    *o = self.scale * yv * (gv - dot);
                }
            }
        });
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

struct LayerNorm {
    eps: f32,
}

/// The mean and the inverse standard deviation of one row.
fn moments(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "cotbus-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, w, b) = (values(self.name(), s1, l1)?, values(self.name(), s2, l2)?, values(self.name(), s3, l3)?);
        let d = l1.shape().dims().last().copied().unwrap_or(0);
        if d == 0 || w.len() != d || b.len() != d {
            bail!(
                "{}: gain {:?} and bias {:?} must match the last dimension of {:?}",
                self.name(),
                l2.dims(),
                l3.dims(),
                l1.dims()
            );
        }
        let mut y = vec![0.0f32; x.len()];
        y.par_chunks_mut(d * ROWS_PER_TASK).enumerate().for_each(|(task, rows)| {
            let start = task * ROWS_PER_TASK * d;
            for (i, out) in rows.chunks_exact_mut(d).enumerate() {
                let row = &x[start + i * d..][..d];
                let (mean, inv) = moments(row, self.eps);
                for (((o, &v), &wv), &bv) in out.iter_mut().zip(row).zip(w).zip(b) {
                    *o = (v - mean) * inv * wv + bv;
                }
            }
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = w.elem_count();
        let rows = x.elem_count() / d;
        // One op returns one tensor: the input's gradient in the first rows, the gain's and the
        // bias's in the last two.
        let packed = x.apply_op3_no_bwd(w, &dy.contiguous()?, &NormBackward { eps: self.eps })?;
        let dx = packed.narrow(0, 0, rows)?.reshape(x.shape())?;
        let dw = packed.narrow(0, rows, 1)?.reshape(d)?;
        let db = packed.narrow(0, rows + 1, 1)?.reshape(d)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// The layer norm's gradients from (x, weight, dy), packed as (rows + 2, d): dx, then the gain's
/// gradient, then the bias's.
struct NormBackward {
    eps: f32,
}

impl CustomOp3 for NormBackward {
    fn name(&self) -> &'static str {
        "cotbus-layer-norm-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, w, dy) = (values(self.name(), s1, l1)?, values(self.name(), s2, l2)?, values(self.name(), s3, l3)?);
        let d = w.len();
        let rows = x.len() / d;
        let mut out = vec![0.0f32; (rows + 2) * d];
        let (dx, params) = out.split_at_mut(rows * d);
        // Each task sums the gain's and the bias's gradient over its rows; the tasks' sums are
        // added in task order, so the result does not depend on which thread ran which task.
        let partial: Vec<Vec<f32>> = dx
            .par_chunks_mut(d * ROWS_PER_TASK)
            .enumerate()
            .map(|(task, rows)| {
                let start = task * ROWS_PER_TASK * d;
                let mut sums = vec![0.0f32; 2 * d];
                let mut normed = vec![0.0f32; d];
                for (i, out) in rows.chunks_exact_mut(d).enumerate() {
                    let (row, g) = (&x[start + i * d..][..d], &dy[start + i * d..][..d]);
                    let (mean, inv) = moments(row, self.eps);
                    let (mut mean_wg, mut mean_wg_normed) = (0.0f32, 0.0f32);
                    for j in 0..d {
                        normed[j] = (row[j] - mean) * inv;
                        let wg = w[j] * g[j];
                        mean_wg += wg;
                        mean_wg_normed += wg * normed[j];
                        sums[j] += g[j] * normed[j];
                        sums[d + j] += g[j];
                    }
                    mean_wg /= d as f32;
                    mean_wg_normed /= d as f32;
                    for j in 0..d {
                        out[j] = inv * (w[j] * g[j] - mean_wg - normed[j] * mean_wg_normed);
                    }
                }
                sums
            })
            .collect();
        for sums in partial {
            params.iter_mut().zip(sums).for_each(|(p, s)| *p += s);
        }
        Ok((CpuStorage::F32(out), Shape::from((rows + 2, d))))
    }
}

/// Multi-head attention from the packed projections: `qkv` is (batch, T, 3 d), each position's
/// queries, keys and values side by side, head-major within each (as `Block` projects them);
/// `mask` is additive and broadcasts to (batch, heads, T, T) as [`masked_softmax`]'s does.
/// Returns the context, (batch, T, d), heads side by side. One op forward and one backward in
/// place of the permutes, the two products, the softmax and their backward passes: the
/// (batch, heads, T, T) scores never become a tensor, and the backward pass recomputes them
/// rather than keeping them. The mask gets no gradient.
pub fn attention(qkv: &Tensor, mask: Option<&Tensor>, heads: usize, scale: f64) -> Result<Tensor> {
    let mask = mask_or_all_keys(mask, qkv.dim(1)?, qkv)?;
    qkv.contiguous()?.apply_op2(&mask, Attention { heads, scale: scale as f32 })
}

struct Attention {
    heads: usize,
    scale: f32,
}

/// The sizes of one attention call, checked against its inputs.
#[derive(Clone, Copy)]
struct AttentionDims {
    b: usize,
    t: usize,
    d: usize,
    heads: usize,
    /// The mask's leading dimensions, each 1 or the full size: (batch, heads, queries).
    mask: (usize, usize, usize),
}

impl AttentionDims {
    fn of(op: &str, heads: usize, qkv: &Layout, mask: &Layout) -> Result<Self> {
        let (b, t, three_d) = qkv.shape().dims3()?;
        if heads == 0 || three_d % (3 * heads) != 0 {
            bail!("{op}: {three_d} packed projections do not split into 3 x {heads} heads");
        }
        let mask = mask_dims(op, mask, (b, heads, t, t))?;
        Ok(Self { b, t, d: three_d / 3, heads, mask })
    }

    fn head_dim(&self) -> usize {
        self.d / self.heads
    }
}

/// A strided view of an f32 matrix inside a slice: element (r, c) is at
/// `offset + r * row_stride + c * col_stride`.
#[derive(Clone, Copy)]
struct Strided {
    offset: usize,
    row_stride: usize,
    col_stride: usize,
}

impl Strided {
    const fn new(offset: usize, row_stride: usize, col_stride: usize) -> Self {
        Self { offset, row_stride, col_stride }
    }

    /// Whether a (rows, cols) matrix so laid out lies inside a slice of `len` values.
    fn fits(&self, rows: usize, cols: usize, len: usize) -> bool {
        rows == 0 || cols == 0 || self.offset + (rows - 1) * self.row_stride + (cols - 1) * self.col_stride < len
    }
}

/// `dst = lhs · rhs` for (m, k) and (k, n) strided views, by the gemm kernels candle's own
/// products use, on this thread (the callers run one task per sequence).
#[allow(clippy::too_many_arguments)]
fn product(
    (m, k, n): (usize, usize, usize),
    dst: &mut [f32],
    dst_at: Strided,
    lhs: &[f32],
    lhs_at: Strided,
    rhs: &[f32],
    rhs_at: Strided,
) {
    assert!(
        dst_at.fits(m, n, dst.len()) && lhs_at.fits(m, k, lhs.len()) && rhs_at.fits(k, n, rhs.len()),
        "attention product out of bounds"
    );
    // SAFETY: the three views lie inside their slices (checked above); `dst` is borrowed
    // mutably, so it aliases neither input.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr().add(dst_at.offset),
            dst_at.col_stride as isize,
            dst_at.row_stride as isize,
            false,
            lhs.as_ptr().add(lhs_at.offset),
            lhs_at.col_stride as isize,
            lhs_at.row_stride as isize,
            rhs.as_ptr().add(rhs_at.offset),
            rhs_at.col_stride as isize,
            rhs_at.row_stride as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// Where one head's queries, keys and values, and its slice of the context, lie in one
/// sequence's packed projections (T x 3 d) and context (T x d).
struct HeadViews {
    q: Strided,
    k: Strided,
    /// The keys transposed: (hd, T).
    k_t: Strided,
    v: Strided,
    v_t: Strided,
    /// This head's columns of the context (or of its gradient).
    ctx: Strided,
}

impl HeadViews {
    fn of(dims: AttentionDims, head: usize) -> Self {
        let (d, hd) = (dims.d, dims.head_dim());
        let at = |part: usize| part * d + head * hd;
        Self {
            q: Strided::new(at(0), 3 * d, 1),
            k: Strided::new(at(1), 3 * d, 1),
            k_t: Strided::new(at(1), 1, 3 * d),
            v: Strided::new(at(2), 3 * d, 1),
            v_t: Strided::new(at(2), 1, 3 * d),
            ctx: Strided::new(head * hd, d, 1),
        }
    }
}

/// One head's attention weights, (T, T), into `p`: the scaled scores plus the mask, soft-maxed
/// row by row.
fn attention_weights(
    qkv: &[f32],
    mask: &[f32],
    dims: AttentionDims,
    scale: f32,
    seq: usize,
    head: usize,
    p: &mut [f32],
) {
    let (t, hd) = (dims.t, dims.head_dim());
    let views = HeadViews::of(dims, head);
    product((t, hd, t), p, Strided::new(0, t, 1), qkv, views.q, qkv, views.k_t);
    for (i, row) in p.chunks_exact_mut(t).enumerate() {
        let m = &mask[mask_row((seq * dims.heads + head) * t + i, (dims.heads, t), dims.mask) * t..][..t];
        softmax_row(row, scale, m);
    }
}

/// The context of sequence `seq` (its packed projections `qkv`, T x 3 d) into `out` (T x d).
fn attention_forward(qkv: &[f32], mask: &[f32], dims: AttentionDims, scale: f32, seq: usize, out: &mut [f32]) {
    let t = dims.t;
    let mut p = vec![0.0f32; t * t];
    for head in 0..dims.heads {
        attention_weights(qkv, mask, dims, scale, seq, head, &mut p);
        let views = HeadViews::of(dims, head);
        product((t, t, dims.head_dim()), out, views.ctx, &p, Strided::new(0, t, 1), qkv, views.v);
    }
}

/// The gradient of sequence `seq`'s packed projections into `out` (T x 3 d), from the context's
/// gradient `grad` (T x d). The weights are recomputed, not kept from the forward pass.
fn attention_backward(
    qkv: &[f32],
    mask: &[f32],
    grad: &[f32],
    (dims, scale): (AttentionDims, f32),
    seq: usize,
    out: &mut [f32],
) {
    let (t, hd) = (dims.t, dims.head_dim());
    let (mut p, mut ds) = (vec![0.0f32; t * t], vec![0.0f32; t * t]);
    let (rows, cols) = (Strided::new(0, t, 1), Strided::new(0, 1, t));
    for head in 0..dims.heads {
        attention_weights(qkv, mask, dims, scale, seq, head, &mut p);
        let views = HeadViews::of(dims, head);
        // dP = dO V^T, then the softmax's backward: dS = scale P (dP - sum(P dP)) row by row.
        product((t, hd, t), &mut ds, rows, grad, views.ctx, qkv, views.v_t);
        for (dsr, pr) in ds.chunks_exact_mut(t).zip(p.chunks_exact(t)) {
            let weighted: f32 = pr.iter().zip(dsr.iter()).map(|(a, b)| a * b).sum();
            for (g, &pv) in dsr.iter_mut().zip(pr) {
                *g = scale * pv * (*g - weighted);
            }
        }
        // dQ = dS K, dK = dS^T Q, dV = P^T dO.
        product((t, t, hd), out, views.q, &ds, rows, qkv, views.k);
        product((t, t, hd), out, views.k, &ds, cols, qkv, views.q);
        product((t, t, hd), out, views.v, &p, cols, grad, views.ctx);
    }
}

impl CustomOp2 for Attention {
    fn name(&self) -> &'static str {
        "cotbus-attention"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (qkv, mask) = (values(self.name(), s1, l1)?, values(self.name(), s2, l2)?);
        let dims = AttentionDims::of(self.name(), self.heads, l1, l2)?;
        let (t, d) = (dims.t, dims.d);
        let mut ctx = vec![0.0f32; dims.b * t * d];
        // A sequence a task: each writes its own rows, so the split does not change the values.
        ctx.par_chunks_mut(t * d).enumerate().for_each(|(seq, out)| {
            attention_forward(&qkv[seq * t * 3 * d..][..t * 3 * d], mask, dims, self.scale, seq, out)
        });
        Ok((CpuStorage::F32(ctx), Shape::from((dims.b, t, d))))
    }

    fn bwd(
        &self,
        qkv: &Tensor,
        mask: &Tensor,
        _ctx: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let op = AttentionBackward { heads: self.heads, scale: self.scale };
        Ok((Some(qkv.apply_op3_no_bwd(mask, &grad.contiguous()?, &op)?), None))
    }
}

/// The packed projections' gradient from (qkv, mask, the context's gradient).
struct AttentionBackward {
    heads: usize,
    scale: f32,
}

impl CustomOp3 for AttentionBackward {
    fn name(&self) -> &'static str {
        "cotbus-attention-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (qkv, mask, grad) =
            (values(self.name(), s1, l1)?, values(self.name(), s2, l2)?, values(self.name(), s3, l3)?);
        let dims = AttentionDims::of(self.name(), self.heads, l1, l2)?;
        let (t, d) = (dims.t, dims.d);
        let mut out = vec![0.0f32; qkv.len()];
        out.par_chunks_mut(t * 3 * d).enumerate().for_each(|(seq, out)| {
            let (q, g) = (&qkv[seq * t * 3 * d..][..t * 3 * d], &grad[seq * t * d..][..t * d]);
            attention_backward(q, mask, g, (dims, self.scale), seq, out)
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::MASKED;
    use candle_core::{Device, Var};

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(a.dims(), b.dims());
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap()
    }

    fn ramp(n: usize, mul: usize, modulo: usize, step: f32, shift: f32) -> Vec<f32> {
        (0..n).map(|i| ((i * mul) % modulo) as f32 * step - shift).collect()
    }

    /// The softmax from candle's elementwise ops, the maximum detached: the reference.
    fn composed_softmax(x: &Tensor, mask: &Tensor, scale: f64) -> Tensor {
        let z = (x * scale).unwrap().broadcast_add(mask).unwrap();
        let max = z.max_keepdim(D::Minus1).unwrap().detach();
        let exp = z.broadcast_sub(&max).unwrap().exp().unwrap();
        exp.broadcast_div(&exp.sum_keepdim(D::Minus1).unwrap()).unwrap()
    }

    #[test]
    fn the_fused_softmax_gives_the_composed_values_and_gradients_under_every_mask_shape() {
        let dev = Device::Cpu;
        // 3 x 2 x 70 rows: more than one parallel task, the last one partial.
        let (b, h, q, k) = (3, 2, 70, 9);
        let x = Var::from_vec(ramp(b * h * q * k, 7, 23, 0.37, 4.0), (b, h, q, k), &dev).unwrap();
        let weigh = Tensor::from_vec(ramp(b * h * q * k, 5, 11, 1.0, 5.0), (b, h, q, k), &dev).unwrap();
        let masked = |n: usize, every: usize| -> Vec<f32> {
            (0..n).map(|i| if i % every == every - 1 { MASKED as f32 } else { 0.0 }).collect()
        };
        let masks = [
            Tensor::zeros((1, 1, 1, k), candle_core::DType::F32, &dev).unwrap(),
            Tensor::from_vec(masked(b * k, 4), (b, 1, 1, k), &dev).unwrap(),
            Tensor::from_vec(masked(q * k, 5), (1, 1, q, k), &dev).unwrap(),
            Tensor::from_vec(masked(b * q * k, 3), (b, 1, q, k), &dev).unwrap(),
        ];
        for mask in &masks {
            let ours = masked_softmax(&x, Some(mask), 0.2).unwrap();
            let theirs = composed_softmax(&x, mask, 0.2);
            assert!(max_diff(&ours, &theirs) < 1e-6, "values, mask {:?}", mask.dims());
            let is_masked = (mask / MASKED).unwrap();
            let on_masked: f32 = ours.broadcast_mul(&is_masked).unwrap().sum_all().unwrap().to_scalar().unwrap();
            assert_eq!(on_masked, 0.0, "masked keys get no weight");
            let ga = (ours * &weigh).unwrap().sum_all().unwrap().backward().unwrap();
            let gb = (theirs * &weigh).unwrap().sum_all().unwrap().backward().unwrap();
            let (a, b) = (ga.get(&x).unwrap(), gb.get(&x).unwrap());
            assert!(max_diff(a, b) < 1e-5, "gradients, mask {:?}: {}", mask.dims(), max_diff(a, b));
            assert!(a.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
        }
        let wrong = Tensor::zeros((2, 1, 1, k), candle_core::DType::F32, &dev).unwrap();
        let err = masked_softmax(&x, Some(&wrong), 1.0).unwrap_err().to_string();
        assert!(err.contains("does not broadcast"), "{err}");
    }

    /// Attention written out from candle's ops and the fused softmax: the reference.
    fn composed_attention(qkv: &Tensor, mask: &Tensor, heads: usize, scale: f64) -> Tensor {
        let (b, t, three_d) = qkv.dims3().unwrap();
        let (d, hd) = (three_d / 3, three_d / 3 / heads);
        let qkv = qkv.reshape((b, t, 3, heads, hd)).unwrap().permute((2, 0, 3, 1, 4)).unwrap();
        let part = |i: usize| qkv.get(i).unwrap().contiguous().unwrap();
        let (q, k, v) = (part(0), part(1), part(2));
        let attn = masked_softmax(&q.matmul(&k.t().unwrap()).unwrap(), Some(mask), scale).unwrap();
        attn.matmul(&v).unwrap().permute((0, 2, 1, 3)).unwrap().reshape((b, t, d)).unwrap()
    }

    #[test]
    fn fused_attention_gives_the_composed_values_and_gradients_under_every_mask_shape() {
        let dev = Device::Cpu;
        // 3 sequences (three parallel tasks), 2 heads of 5 features, 11 positions.
        let (b, heads, hd, t) = (3, 2, 5, 11);
        let d = heads * hd;
        let qkv = Var::from_vec(ramp(b * t * 3 * d, 7, 23, 0.11, 1.2), (b, t, 3 * d), &dev).unwrap();
        let weigh = Tensor::from_vec(ramp(b * t * d, 5, 11, 1.0, 5.0), (b, t, d), &dev).unwrap();
        let masked = |n: usize, every: usize| -> Vec<f32> {
            (0..n).map(|i| if i % every == every - 1 { MASKED as f32 } else { 0.0 }).collect()
        };
        let causal = crate::nn::causal_mask(t, 0, &dev).unwrap();
        let masks = [
            Tensor::zeros((1, 1, 1, t), candle_core::DType::F32, &dev).unwrap(),
            Tensor::from_vec(masked(b * t, 4), (b, 1, 1, t), &dev).unwrap(),
            causal.clone(),
            causal.broadcast_add(&Tensor::from_vec(masked(b * t, 3), (b, 1, 1, t), &dev).unwrap()).unwrap(),
            Tensor::from_vec(masked(b * heads * t * t, 5), (b, heads, t, t), &dev).unwrap(),
        ];
        for mask in &masks {
            let ours = attention(&qkv, Some(mask), heads, 0.3).unwrap();
            let theirs = composed_attention(&qkv, mask, heads, 0.3);
            assert!(max_diff(&ours, &theirs) < 1e-5, "values, mask {:?}: {}", mask.dims(), max_diff(&ours, &theirs));
            let ga = (ours * &weigh).unwrap().sum_all().unwrap().backward().unwrap();
            let gb = (theirs * &weigh).unwrap().sum_all().unwrap().backward().unwrap();
            let (a, b) = (ga.get(&qkv).unwrap(), gb.get(&qkv).unwrap());
            assert!(max_diff(a, b) < 1e-4, "gradients, mask {:?}: {}", mask.dims(), max_diff(a, b));
            // Every third of the packed projections (queries, keys, values) gets a gradient.
            for part in 0..3 {
                let g = a.narrow(2, part * d, d).unwrap().abs().unwrap().sum_all().unwrap();
                assert!(g.to_scalar::<f32>().unwrap() > 0.0, "part {part} has no gradient");
            }
        }
        let none = attention(&qkv, None, heads, 0.3).unwrap();
        assert!(max_diff(&none, &composed_attention(&qkv, &masks[0], heads, 0.3)) < 1e-5);
        let wrong = Tensor::zeros((2, 1, 1, t), candle_core::DType::F32, &dev).unwrap();
        let err = attention(&qkv, Some(&wrong), heads, 1.0).unwrap_err().to_string();
        assert!(err.contains("does not broadcast"), "{err}");
        let err = attention(&qkv, None, 4, 1.0).unwrap_err().to_string();
        assert!(err.contains("do not split"), "{err}");
    }

    #[test]
    fn the_fused_softmax_reads_a_strided_input_as_its_values() {
        let dev = Device::Cpu;
        let x = Tensor::from_vec(ramp(2 * 3 * 4 * 5, 3, 13, 0.5, 3.0), (2, 3, 5, 4), &dev)
            .unwrap()
            .transpose(2, 3)
            .unwrap();
        let mask = Tensor::zeros((1, 1, 1, 5), candle_core::DType::F32, &dev).unwrap();
        let ours = masked_softmax(&x, None, 1.0).unwrap();
        assert!(max_diff(&ours, &composed_softmax(&x.contiguous().unwrap(), &mask, 1.0)) < 1e-6);
    }

    #[test]
    fn the_fused_norm_gives_the_composed_values_and_gradients() {
        let dev = Device::Cpu;
        // 150 rows: three parallel tasks, the last one partial, their sums added in order.
        let (rows, d) = (150, 7);
        let x = Var::from_vec(ramp(rows * d, 7, 19, 0.3, 2.5), (rows / 3, 3, d), &dev).unwrap();
        let w = Var::from_vec(ramp(d, 3, 5, 0.4, -0.2), d, &dev).unwrap();
        let b = Var::from_vec(ramp(d, 2, 7, 0.1, 0.3), d, &dev).unwrap();
        let weigh = Tensor::from_vec(ramp(rows * d, 5, 11, 1.0, 5.0), (rows / 3, 3, d), &dev).unwrap();
        let ours = layer_norm(&x, &w, &b, 1e-5).unwrap();
        let mean = x.mean_keepdim(D::Minus1).unwrap();
        let centred = x.broadcast_sub(&mean).unwrap();
        let var = centred.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
        let normed = centred.broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap()).unwrap();
        let theirs = normed.broadcast_mul(&w).unwrap().broadcast_add(&b).unwrap();
        assert!(max_diff(&ours, &theirs) < 1e-5, "values: {}", max_diff(&ours, &theirs));
        let ga = (ours * &weigh).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (theirs * &weigh).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, v) in [("x", x.as_tensor()), ("gain", w.as_tensor()), ("bias", b.as_tensor())] {
            let (a, b) = (ga.get(v).unwrap(), gb.get(v).unwrap());
            let scale = b.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap().max(1.0);
            assert!(max_diff(a, b) / scale < 1e-5, "{name}'s gradient differs by {}", max_diff(a, b));
        }
    }

    #[test]
    fn the_fused_norm_rejects_a_gain_of_the_wrong_size() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((4, 6), candle_core::DType::F32, &dev).unwrap();
        let w = Tensor::ones(5, candle_core::DType::F32, &dev).unwrap();
        let err = layer_norm(&x, &w, &w, 1e-5).unwrap_err().to_string();
        assert!(err.contains("must match the last dimension"), "{err}");
    }
}
