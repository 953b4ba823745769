//! Fused f32 CPU kernels for the frozen teacher's forward (no autograd: inference only).
//!
//! candle's CPU element-wise ops run on one thread and each makes a pass over memory; these
//! kernels fuse the bias adds, activations, LayerScale and residuals into single parallel
//! passes, and run attention per (image, head) in parallel with the `gemm` crate (the same
//! GEMM candle uses), so neither q/k/v nor the output is ever permuted through memory.
//! Every kernel takes and returns contiguous row-major CPU f32 tensors. `Dinov3Vit` runs them
//! only where [`crate::nn::kernels::use_fast_cpu`] allows (CPU, f32, generic path not forced);
//! its `layer_generic` is the candle-ops path every other device and dtype takes.

use candle_core::{bail, CpuStorage, Device, Result, Storage, Tensor};
use rayon::prelude::*;

use super::dinov3::Act;

/// Run `f` on the contiguous f32 data of a CPU tensor.
fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        bail!(
            "fused teacher kernels need a CPU tensor, got {:?}",
            t.device()
        )
    };
    let CpuStorage::F32(data) = cpu else {
        bail!("fused teacher kernels need f32, got {:?}", t.dtype())
    };
    let Some((a, b)) = layout.contiguous_offsets() else {
        bail!("tensor is not contiguous")
    };
    Ok(f(&data[a..b]))
}

fn opt_vec(t: Option<&Tensor>) -> Result<Option<Vec<f32>>> {
    t.map(|t| t.flatten_all()?.to_vec1::<f32>()).transpose()
}

fn vec1(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

/// Rows per rayon task: enough work per task to amortise scheduling.
fn rows_per_task(row_len: usize) -> usize {
    (16384 / row_len.max(1)).max(1)
}

/// Exact (erf) GELU as torch computes it: `x/2 · (1 + erf(x/√2))`.
#[inline]
fn gelu_erf(x: f32) -> f32 {
    x * 0.5 * (1.0 + candle_core::cpu::erf::erf_f32(x * std::f32::consts::FRAC_1_SQRT_2))
}

#[inline]
fn act_f(act: Act, x: f32) -> f32 {
    match act {
        Act::GeluErf => gelu_erf(x),
        Act::GeluTanh => {
            let c = (2.0f32 / std::f32::consts::PI).sqrt();
            0.5 * x * (1.0 + (c * (x + 0.044715 * x * x * x)).tanh())
        }
        Act::Silu => x / (1.0 + (-x).exp()),
        Act::Relu => x.max(0.0),
    }
}

/// LayerNorm over the last dim, two-pass (mean, then centred variance) like torch.
///
/// # Shapes
/// `xs`: [.., D]; `w`, `b`: [D] -> [.., D]
pub fn layer_norm(xs: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> Result<Tensor> {
    let d = xs.dim(candle_core::D::Minus1)?;
    let (w, b) = (vec1(w)?, vec1(b)?);
    let out = with_f32(xs, |src| {
        let mut dst = vec![0f32; src.len()];
        dst.par_chunks_mut(d * rows_per_task(d))
            .zip(src.par_chunks(d * rows_per_task(d)))
            .for_each(|(dst, src)| {
                for (o, x) in dst.chunks_mut(d).zip(src.chunks(d)) {
                    let mean = x.iter().sum::<f32>() / d as f32;
                    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
                    let rstd = 1.0 / (var + eps).sqrt();
                    for j in 0..d {
                        o[j] = (x[j] - mean) * rstd * w[j] + b[j];
                    }
                }
            });
        dst
    })?;
    Tensor::from_vec(out, xs.shape(), &Device::Cpu)
}

/// `res + ls ⊙ (x + bias)`, the LayerScale'd residual update.
///
/// # Shapes
/// `res`, `x`: [n, D]; `bias`, `ls`: [D] -> [n, D]
pub fn residual(res: &Tensor, x: &Tensor, bias: Option<&Tensor>, ls: &Tensor) -> Result<Tensor> {
    let d = x.dim(1)?;
    let bias = opt_vec(bias)?.unwrap_or_else(|| vec![0f32; d]);
    let ls = vec1(ls)?;
    let x = x.contiguous()?;
    let out = with_f32(res, |r| {
        with_f32(&x, |x| {
            let mut dst = vec![0f32; r.len()];
            let c = d * rows_per_task(d);
            dst.par_chunks_mut(c)
                .zip(r.par_chunks(c).zip(x.par_chunks(c)))
                .for_each(|(o, (r, x))| {
                    for ((o, r), x) in o.chunks_mut(d).zip(r.chunks(d)).zip(x.chunks(d)) {
                        for j in 0..d {
                            o[j] = r[j] + ls[j] * (x[j] + bias[j]);
                        }
                    }
                });
            dst
        })
    })??;
    Tensor::from_vec(out, res.shape(), &Device::Cpu)
}

/// `act(x + bias)`.
///
/// # Shapes
/// `x`: [n, I]; `bias`: [I] -> [n, I]
pub fn bias_act(x: &Tensor, bias: Option<&Tensor>, act: Act) -> Result<Tensor> {
    let i = x.dim(1)?;
    let bias = opt_vec(bias)?.unwrap_or_else(|| vec![0f32; i]);
    let out = with_f32(x, |x| {
        let mut dst = vec![0f32; x.len()];
        let c = i * rows_per_task(i);
        dst.par_chunks_mut(c)
            .zip(x.par_chunks(c))
            .for_each(|(o, x)| {
                for (o, x) in o.chunks_mut(i).zip(x.chunks(i)) {
                    for j in 0..i {
                        o[j] = act_f(act, x[j] + bias[j]);
                    }
                }
            });
        dst
    })?;
    Tensor::from_vec(out, x.shape(), &Device::Cpu)
}

/// `act(g + bg) ⊙ (u + bu)` for the gated MLP, where each row of `x` is `[g | u]`.
///
/// # Shapes
/// `x`: [n, 2I]; `bias`: [2I] -> [n, I]
pub fn gated_act(x: &Tensor, bias: Option<&Tensor>, act: Act) -> Result<Tensor> {
    let (n, i2) = x.dims2()?;
    let i = i2 / 2;
    let bias = opt_vec(bias)?.unwrap_or_else(|| vec![0f32; i2]);
    let out = with_f32(x, |x| {
        let mut dst = vec![0f32; n * i];
        let r = rows_per_task(i2);
        dst.par_chunks_mut(i * r)
            .zip(x.par_chunks(i2 * r))
            .for_each(|(o, x)| {
                for (o, x) in o.chunks_mut(i).zip(x.chunks(i2)) {
                    for j in 0..i {
                        o[j] = act_f(act, x[j] + bias[j]) * (x[i + j] + bias[i + j]);
                    }
                }
            });
        dst
    })?;
    Tensor::from_vec(out, (n, i), &Device::Cpu)
}

/// Multi-head self-attention with DINOv3's RoPE, from the fused q/k/v projection output:
/// adds the q/k/v bias, rotates the patch tokens of q and k (`x·cos + rotate_half(x)·sin`,
/// CLS and registers untouched), then `softmax(q kᵀ / √hd) v` per (image, head), written
/// straight back in token-major layout for `o_proj`.
///
/// # Shapes
/// `qkv`: [B·T, 3D] rows `[q | k | v]`; `bias`: [3D]; `cos`, `sin`: [N, hd] flat for the N
/// patch tokens (the last N of the T tokens) -> [B·T, D]
pub fn attention(
    qkv: &Tensor,
    bias: Option<&Tensor>,
    (b, t, nh): (usize, usize, usize),
    cos: &[f32],
    sin: &[f32],
) -> Result<Tensor> {
    let d3 = qkv.dim(1)?;
    let d = d3 / 3;
    let hd = d / nh;
    let half = hd / 2;
    let n = cos.len() / hd;
    if qkv.dim(0)? != b * t || d3 != 3 * d || d != nh * hd || n > t || sin.len() != cos.len() {
        bail!(
            "attention: inconsistent shapes qkv {:?}, b={b} t={t} heads={nh} rope {}",
            qkv.dims(),
            cos.len()
        )
    }
    let prefix = t - n;
    let bias = opt_vec(bias)?.unwrap_or_else(|| vec![0f32; d3]);
    let scale = 1.0 / (hd as f32).sqrt();
    let heads: Vec<Vec<f32>> = with_f32(qkv, |src| {
        (0..b * nh)
            .into_par_iter()
            .map(|bh| {
                let (bi, h) = (bh / nh, bh % nh);
                let mut q = vec![0f32; t * hd];
                let mut k = vec![0f32; t * hd];
                let mut v = vec![0f32; t * hd];
                for tok in 0..t {
                    let row = &src[(bi * t + tok) * d3..(bi * t + tok + 1) * d3];
                    let off = h * hd;
                    let dst = tok * hd..(tok + 1) * hd;
                    for (which, buf) in [(0usize, &mut q), (1, &mut k), (2, &mut v)] {
                        let o = which * d + off;
                        for (j, x) in buf[dst.clone()].iter_mut().enumerate() {
                            *x = row[o + j] + bias[o + j];
                        }
                    }
                    if tok >= prefix {
                        let p = tok - prefix;
                        let (c, s) = (&cos[p * hd..(p + 1) * hd], &sin[p * hd..(p + 1) * hd]);
                        for buf in [&mut q, &mut k] {
                            let x = &mut buf[dst.clone()];
                            for j in 0..half {
                                let (x1, x2) = (x[j], x[j + half]);
                                x[j] = x1 * c[j] - x2 * s[j];
                                x[j + half] = x2 * c[j + half] + x1 * s[j + half];
                            }
                        }
                    }
                }
                let mut att = vec![0f32; t * t];
                // SAFETY: all pointers address live buffers of the stated shapes/strides.
                unsafe {
                    gemm::gemm(
                        t,
                        t,
                        hd,
                        att.as_mut_ptr(),
                        1,
                        t as isize,
                        false,
                        q.as_ptr(),
                        1,
                        hd as isize,
                        k.as_ptr(),
                        hd as isize,
                        1,
                        0.0,
                        scale,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
                for row in att.chunks_mut(t) {
                    let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let mut sum = 0f32;
                    for x in row.iter_mut() {
                        *x = (*x - m).exp();
                        sum += *x;
                    }
                    let inv = 1.0 / sum;
                    for x in row.iter_mut() {
                        *x *= inv;
                    }
                }
                let mut out = vec![0f32; t * hd];
                // SAFETY: as above.
                unsafe {
                    gemm::gemm(
                        t,
                        hd,
                        t,
                        out.as_mut_ptr(),
                        1,
                        hd as isize,
                        false,
                        att.as_ptr(),
                        1,
                        t as isize,
                        v.as_ptr(),
                        1,
                        hd as isize,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        gemm::Parallelism::None,
                    );
                }
                out
            })
            .collect()
    })?;
    let mut out = vec![0f32; b * t * d];
    out.par_chunks_mut(t * d).enumerate().for_each(|(bi, o)| {
        for h in 0..nh {
            let src = &heads[bi * nh + h];
            for tok in 0..t {
                o[tok * d + h * hd..tok * d + (h + 1) * hd]
                    .copy_from_slice(&src[tok * hd..(tok + 1) * hd]);
            }
        }
    });
    Tensor::from_vec(out, (b * t, d), &Device::Cpu)
}
