//! Convolutions for the frozen video VAEs (Wan2.2 in `wam::fastwam::vae`, LTX-Video in
//! `wam::geact::vae`): a 3-D convolution over an already time-padded input, as an im2col + GEMM
//! kernel on the CPU in f32 ([`conv3d_gemm`]) and as per-time-tap `Tensor::conv2d` calls on
//! every other device and dtype ([`conv3d_per_tap`]); [`super::kernels::use_fast_cpu`] chooses.
//! Inference only (no backward pass is needed or provided for the fast kernel).

use candle_core::{Result, Tensor};

use crate::nn::kernels;

/// `y[t] = Σ_dt conv2d(x[stride·t + dt], W[:, :, dt]) + b` over a time-padded input:
/// [`conv3d_gemm`] on the CPU in f32, [`conv3d_per_tap`] elsewhere (and whenever the generic
/// path is forced, [`crate::nn::kernels`]).
///
/// # Shapes
/// `xs [B, I, T, H, W]`, `weight [O, I, kt, kh, kw]` → `[B, O, (T−kt)/stride+1, H', W']`.
pub(crate) fn time_taps_conv(
    xs: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    t_stride: usize,
    pad: usize,
    stride: usize,
) -> Result<Tensor> {
    let o = weight.dim(0)?;
    let y = if kernels::use_fast_cpu(xs.device(), xs.dtype()) {
        conv3d_gemm(xs, weight, t_stride, pad, stride)?
    } else {
        conv3d_per_tap(xs, weight, t_stride, pad, stride)?
    };
    y.broadcast_add(&bias.reshape((1, o, 1, 1, 1))?)
}

/// 3-D convolution (no bias) as a sum over the time taps of per-frame `Tensor::conv2d` calls
/// (any device and dtype).
///
/// # Shapes
/// `xs [B, I, T, H, W]`, `weight [O, I, kt, kh, kw]` → `[B, O, (T−kt)/ts+1, H', W']`.
pub(crate) fn conv3d_per_tap(
    xs: &Tensor,
    weight: &Tensor,
    t_stride: usize,
    pad: usize,
    stride: usize,
) -> Result<Tensor> {
    let (b, c, t, h, w) = xs.dims5()?;
    let (o, _, kt, _, _) = weight.dims5()?;
    let t_out = (t - kt) / t_stride + 1;
    let mut acc: Option<Tensor> = None;
    for dt in 0..kt {
        // frames dt, dt+s, ..., as a batch of images
        let idx: Vec<u32> = (0..t_out).map(|i| (i * t_stride + dt) as u32).collect();
        let idx = Tensor::new(idx.as_slice(), xs.device())?;
        let frames = xs.index_select(&idx, 2)?; // [B, C, t_out, H, W]
        let frames = frames
            .permute((0, 2, 1, 3, 4))?
            .reshape((b * t_out, c, h, w))?;
        let k = weight.narrow(2, dt, 1)?.squeeze(2)?.contiguous()?; // [O, I, kh, kw]
        let y = frames.conv2d(&k, pad, stride, 1, 1)?;
        acc = Some(match acc {
            None => y,
            Some(a) => (a + y)?,
        });
    }
    let y = acc.expect("kt >= 1");
    let (_, _, ho, wo) = y.dims4()?;
    y.reshape((b, t_out, o, ho, wo))?
        .permute((0, 2, 1, 3, 4))?
        .contiguous()
}

/// Elements of one im2col chunk (256 MB of f32): bounds the memory of [`conv2d_gemm`].
const IM2COL_CHUNK: usize = 64 << 20;

/// 2-D convolution (no bias, dilation 1): [`conv3d_gemm`] with one time tap on the CPU in f32,
/// `Tensor::conv2d` elsewhere (and whenever the generic path is forced).
///
/// # Shapes
/// `xs [N, C, H, W]`, `k [O, C, kh, kw]` → `[N, O, (H + 2p − kh)/s + 1, (W + 2p − kw)/s + 1]`.
pub(crate) fn conv2d_gemm(xs: &Tensor, k: &Tensor, pad: usize, stride: usize) -> Result<Tensor> {
    if !kernels::use_fast_cpu(xs.device(), xs.dtype()) {
        return xs.conv2d(k, pad, stride, 1, 1);
    }
    conv3d_gemm(&xs.unsqueeze(2)?, &k.unsqueeze(2)?, 1, pad, stride)?.squeeze(2)
}

/// 3-D convolution without time padding (the caller pads time causally), spatial zero padding
/// `pad`, time stride `ts`, spatial stride `s`, no bias, on the CPU in f32: im2col + one GEMM
/// per chunk of output frames. The input is moved to NTHWC once; the columns
/// `[B·To·Ho·Wo, kt·kh·kw·C]` are gathered as contiguous channel runs (spatial padding by index,
/// never materialised) and multiplied by the kernel `[kt·kh·kw·C, O]`. Several times faster
/// than per-tap candle conv2d calls at VAE shapes; the same numbers up to summation order.
///
/// # Shapes
/// `xs [B, C, T, H, W]`, `k [O, C, kt, kh, kw]` →
/// `[B, O, (T − kt)/ts + 1, (H + 2p − kh)/s + 1, (W + 2p − kw)/s + 1]`.
pub(crate) fn conv3d_gemm(
    xs: &Tensor,
    k: &Tensor,
    ts: usize,
    pad: usize,
    s: usize,
) -> Result<Tensor> {
    use rayon::prelude::*;
    let (b, c, t, h, w) = xs.dims5()?;
    let (o, ci, kt, kh, kw) = k.dims5()?;
    if ci != c || t < kt {
        candle_core::bail!(
            "conv3d_gemm: input [{b}, {c}, {t}, {h}, {w}] does not fit kernel {:?}",
            k.dims()
        );
    }
    let to = (t - kt) / ts + 1;
    let (ho, wo) = ((h + 2 * pad - kh) / s + 1, (w + 2 * pad - kw) / s + 1);
    let x: Vec<f32> = xs.permute((0, 2, 3, 4, 1))?.flatten_all()?.to_vec1()?; // [B, T, H, W, C]
    let kmat = k
        .permute((0, 2, 3, 4, 1))?
        .reshape((o, kt * kh * kw * c))?
        .t()?
        .contiguous()?; // [kt·kh·kw·C, O]
    let row = kt * kh * kw * c;
    let frames = b * to;
    let chunk = (IM2COL_CHUNK / (ho * wo * row).max(1)).clamp(1, frames);
    let mut outs = vec![];
    for start in (0..frames).step_by(chunk) {
        let m = chunk.min(frames - start);
        let mut cols = vec![0f32; m * ho * wo * row];
        cols.par_chunks_mut(wo * row)
            .enumerate()
            .for_each(|(r, out_row)| {
                let f = start + r / ho; // output frame b·To + t_o
                let (bi, t0, y) = (f / to, (f % to) * ts, r % ho);
                for xo in 0..wo {
                    let dst = &mut out_row[xo * row..(xo + 1) * row];
                    for dt in 0..kt {
                        for dh in 0..kh {
                            let iy = (y * s + dh) as isize - pad as isize;
                            if iy < 0 || iy >= h as isize {
                                continue;
                            }
                            for dw in 0..kw {
                                let ix = (xo * s + dw) as isize - pad as isize;
                                if ix < 0 || ix >= w as isize {
                                    continue;
                                }
                                let src =
                                    (((bi * t + t0 + dt) * h + iy as usize) * w + ix as usize) * c;
                                let d = ((dt * kh + dh) * kw + dw) * c;
                                dst[d..d + c].copy_from_slice(&x[src..src + c]);
                            }
                        }
                    }
                }
            });
        let cols = Tensor::from_vec(cols, (m * ho * wo, row), xs.device())?;
        outs.push(cols.matmul(&kmat)?); // [m·Ho·Wo, O]
    }
    let y = if outs.len() == 1 {
        outs.remove(0)
    } else {
        Tensor::cat(&outs, 0)?
    };
    y.reshape((b, to, ho, wo, o))?
        .permute((0, 4, 1, 2, 3))?
        .contiguous() // [B, O, To, Ho, Wo]
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Seeded N(0, 1) tensors.
    fn randn(rng: &mut rand::rngs::StdRng, dims: &[usize]) -> Tensor {
        let n: usize = dims.iter().product();
        let v: Vec<f32> = (0..n).map(|_| crate::wam::fastwam::normal(rng)).collect();
        Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
    }

    /// `max |a − b|`, shapes equal.
    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(a.dims(), b.dims());
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn conv2d_gemm_matches_candle_conv2d() {
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(7);
        for (n, c, h, w, o, k, p, s) in [
            (3, 5, 7, 9, 4, 3, 1, 1),
            (2, 4, 8, 6, 3, 3, 0, 2),
            (1, 3, 9, 9, 2, 3, 0, 2),
            (2, 6, 5, 5, 7, 1, 0, 1),
        ] {
            let x = randn(&mut rng, &[n, c, h, w]);
            let kk = randn(&mut rng, &[o, c, k, k]);
            let want = x.conv2d(&kk, p, s, 1, 1).unwrap();
            let got = conv2d_gemm(&x, &kk, p, s).unwrap();
            let d = max_diff(&want, &got);
            assert!(d < 1e-4, "{n} {c} {h} {w} {o} {k} {p} {s}: {d}");
        }
    }

    /// The CPU GEMM conv3d against the per-tap candle conv2d path (the other devices' path).
    #[test]
    fn conv3d_gemm_matches_per_tap_conv2d() {
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(9);
        for (b, c, t, h, w, o, kt, k, ts, p, s) in [
            (2, 3, 5, 6, 7, 4, 3, 3, 1, 1, 1),
            (1, 4, 7, 5, 5, 3, 3, 1, 2, 0, 1),
            (2, 2, 3, 8, 8, 2, 1, 3, 1, 0, 2),
        ] {
            let x = randn(&mut rng, &[b, c, t, h, w]);
            let kk = randn(&mut rng, &[o, c, kt, k, k]);
            let got = conv3d_gemm(&x, &kk, ts, p, s).unwrap();
            let want = conv3d_per_tap(&x, &kk, ts, p, s).unwrap();
            let d = max_diff(&want, &got);
            assert!(d < 1e-4, "{d}");
        }
    }
}
