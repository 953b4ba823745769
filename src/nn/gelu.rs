//! The tanh-approximation GELU (`torch.nn.GELU(approximate="tanh")`) as one fused pass forward
//! and one fused pass backward on CPU f32.
//!
//! `Tensor::gelu` computes the same forward, but its backward builds the derivative from eight
//! tensor ops (two `powf`, a second `tanh`, scalar affines, each a full pass with its own
//! allocation): in the FastWAM training step that was the largest elementwise cost. Here the
//! forward is candle's own f32 formula element for element (bit-identical), and the backward is
//! candle's derivative formula evaluated once per element:
//!
//! ```text
//! y  = 0.5·x·(1 + tanh(√(2/π)·x·(1 + 0.044715·x²)))
//! y' = 0.5·tanh(u) + (0.0535161·x³ + 0.398942·x)·(1 − tanh²(u)) + 0.5,  u = 0.0356774·x³ + 0.797885·x
//! ```
//!
//! Other dtypes and devices, and every call while the generic path is forced
//! ([`super::kernels`]), use `Tensor::gelu` (same formula, candle's own backward).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// √(2/π) as candle's `Gelu` op uses it.
const SQRT_TWO_OVER_PI_F32: f32 = 0.797_884_6;
/// Elements per rayon task.
const CHUNK: usize = 16 * 1024;

#[inline(always)]
fn gelu_f32(v: f32) -> f32 {
    0.5 * v * (1.0 + f32::tanh(SQRT_TWO_OVER_PI_F32 * v * (1.0 + 0.044715 * v * v)))
}

#[inline(always)]
fn gelu_grad_f32(x: f32) -> f32 {
    let cube = x * x * x;
    let t = f32::tanh(0.035_677_4 * cube + 0.797_885 * x);
    0.5 * t + (0.053_516_1 * cube + 0.398_942 * x) * (1.0 - t * t) + 0.5
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let v = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("gelu_tanh: {what} must be contiguous"),
    }
}

struct GeluTanh;

impl CustomOp1 for GeluTanh {
    fn name(&self) -> &'static str {
        "gelu-tanh"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "input")?;
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .for_each(|(y, x)| {
                for (y, &x) in y.iter_mut().zip(x) {
                    *y = gelu_f32(x);
                }
            });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let g = arg
            .contiguous()?
            .apply_op2_no_bwd(&grad_res.contiguous()?, &GeluTanhGrad)?;
        Ok(Some(g))
    }
}

/// `grad · gelu'(x)` (the backward of [`GeluTanh`]).
struct GeluTanhGrad;

impl CustomOp2 for GeluTanhGrad {
    fn name(&self) -> &'static str {
        "gelu-tanh-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s1, l1, "input")?;
        let g = contiguous_f32(s2, l2, "gradient")?;
        if x.len() != g.len() {
            candle_core::bail!(
                "gelu_tanh backward: {} inputs, {} gradients",
                x.len(),
                g.len()
            );
        }
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK).zip(g.par_chunks(CHUNK)))
            .for_each(|(o, (x, g))| {
                for ((o, &x), &g) in o.iter_mut().zip(x).zip(g) {
                    *o = g * gelu_grad_f32(x);
                }
            });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Tanh-approximation GELU with a fused backward on CPU f32 (any other dtype or device, or the
/// generic path forced: `Tensor::gelu`, same formula, differentiable).
///
/// # Shapes
/// any → same.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    if !super::kernels::use_fast_cpu(x.device(), x.dtype()) {
        return x.gelu();
    }
    x.contiguous()?.apply_op1(GeluTanh)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    #[test]
    fn matches_candle_gelu_forward_and_backward() {
        let dev = Device::Cpu;
        let vals: Vec<f32> = (0..5000).map(|i| (i as f32 - 2500.0) * 0.004).collect();
        let x = Var::from_tensor(&Tensor::from_vec(vals, (50, 100), &dev).unwrap()).unwrap();
        let w = Tensor::from_vec(
            (0..5000)
                .map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0)
                .collect::<Vec<_>>(),
            (50, 100),
            &dev,
        )
        .unwrap();
        let ours = gelu_tanh(x.as_tensor()).unwrap();
        let theirs = x.as_tensor().gelu().unwrap();
        // forward: bit-identical
        let a = ours.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = theirs.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(a, b);
        // backward: the same derivative formula, evaluated in one pass
        let ga = (ours * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (theirs * &w)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let ga = ga.get(x.as_tensor()).unwrap();
        let gb = gb.get(x.as_tensor()).unwrap();
        let d = (ga - gb)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-6, "max gradient difference {d}");
        // non-contiguous input
        let t = x.as_tensor().t().unwrap();
        let e = (gelu_tanh(&t).unwrap() - t.gelu().unwrap())
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(e, 0.0);
    }

    /// The generic path (every non-CPU device, bf16, or forced) is differentiable: the forced
    /// f32 path gives the fused path's gradient, and bf16 gets one too.
    #[test]
    fn generic_path_has_a_backward() {
        let dev = Device::Cpu;
        let vals: Vec<f32> = (0..512).map(|i| (i as f32 - 256.0) * 0.02).collect();
        let grad_of = |x: &Var| {
            let g = gelu_tanh(x.as_tensor())
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            g.get(x.as_tensor())
                .expect("a gradient")
                .to_dtype(DType::F32)
                .unwrap()
        };
        let x = Var::from_tensor(&Tensor::new(vals.as_slice(), &dev).unwrap()).unwrap();
        let fused = grad_of(&x);
        let generic = crate::nn::kernels::with_generic_kernels(|| grad_of(&x));
        let d = (&fused - &generic)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-6, "fused vs generic gradient {d}");
        let xb = Var::from_tensor(&x.as_tensor().to_dtype(DType::BF16).unwrap()).unwrap();
        let gb = grad_of(&xb);
        let d = (&fused - &gb)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 2e-2, "bf16 gradient off by {d}");
    }
}
