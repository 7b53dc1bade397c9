//! The attention softmax and the layer norm as single candle ops with their own backward pass.
//!
//! Written out from candle's elementwise ops (as [`crate::nn`] first had them), each is a chain
//! of 5-9 graph nodes, and candle's backward gives every node's gradient a zeroed buffer and an
//! add besides its own pass. On the attention scores, (batch, heads, T, T) with T about 125, that
//! was most of an actor training step's time outside the matrix products (profiled with `perf`:
//! the elementwise maps 29 %, the zeroing 8 %, against 30 % for the matrix products). Here each is
//! one pass forward and one backward, over rows in parallel; a row's arithmetic does not depend
//! on the split, so a run stays a function of its seed.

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
    let mask = match mask {
        Some(mask) => mask.contiguous()?,
        None => Tensor::zeros((1, 1, 1, x.dim(D::Minus1)?), x.dtype(), x.device())?,
    };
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
        let (mb, mh, mq, mk) = l2.shape().dims4()?;
        let fits = |m: usize, n: usize| m == 1 || m == n;
        if mk != k || !fits(mb, b) || !fits(mh, h) || !fits(mq, q) {
            bail!("{}: a mask of shape {:?} does not broadcast to {:?}", self.name(), l2.dims(), l1.dims());
        }
        let mut y = vec![0.0f32; x.len()];
        y.par_chunks_mut(k * ROWS_PER_TASK).enumerate().for_each(|(task, rows)| {
            for (i, out) in rows.chunks_exact_mut(k).enumerate() {
                let r = task * ROWS_PER_TASK + i;
                let m = &mask[mask_row(r, (h, q), (mb, mh, mq)) * k..][..k];
                let mut top = f32::NEG_INFINITY;
                for ((o, &xv), &mv) in out.iter_mut().zip(&x[r * k..(r + 1) * k]).zip(m) {
                    *o = self.scale * xv + mv;
                    top = top.max(*o);
                }
                let mut sum = 0.0f32;
                for o in out.iter_mut() {
                    *o = (*o - top).exp();
                    sum += *o;
                }
                let inv = 1.0 / sum;
                out.iter_mut().for_each(|o| *o *= inv);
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
