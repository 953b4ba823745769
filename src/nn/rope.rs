//! Rotary position embedding from explicit angles, applied to interleaved pairs.
//!
//! Angles are computed on the host in float64 (as the Wan / FastWAM reference does) and stored as
//! `cos`/`sin` tables in the activation dtype. A model decides the positions (1-D, 3-D, fractional,
//! "no position" = identity rotation); this module only turns angles into rotations.

use candle_core::{DType, Device, Result, Tensor};

/// Inverse frequencies `f_j = theta^(−2j/dim)` for `j = 0..dim/2` (PyTorch
/// `1 / theta ** (arange(0, dim, 2)[: dim // 2] / dim)`, float64).
pub fn inv_freqs(dim: usize, theta: f64) -> Vec<f64> {
    (0..dim / 2)
        .map(|j| 1.0 / theta.powf((2 * j) as f64 / dim as f64))
        .collect()
}

/// Per-token rotation factors `cos θ`, `sin θ` for `n` complex pairs.
#[derive(Debug, Clone)]
pub struct RopeFactors {
    /// `[S, n]`
    cos: Tensor,
    /// `[S, n]`
    sin: Tensor,
}

impl RopeFactors {
    /// Build from row-major float64 angles `[s, n]`.
    pub fn from_angles(
        angles: &[f64],
        s: usize,
        n: usize,
        dtype: DType,
        dev: &Device,
    ) -> Result<Self> {
        if angles.len() != s * n {
            candle_core::bail!("rope: {} angles for [{s}, {n}]", angles.len());
        }
        let cos: Vec<f64> = angles.iter().map(|a| a.cos()).collect();
        let sin: Vec<f64> = angles.iter().map(|a| a.sin()).collect();
        let cos = Tensor::from_vec(cos, (s, n), dev)?.to_dtype(dtype)?;
        let sin = Tensor::from_vec(sin, (s, n), dev)?.to_dtype(dtype)?;
        Ok(Self { cos, sin })
    }

    /// 1-D RoPE over the full head dim: token `i` rotates by `positions[i] · f_j`; `None` is the
    /// identity rotation (no positional encoding).
    pub fn from_positions_1d(
        positions: &[Option<f64>],
        head_dim: usize,
        theta: f64,
        dtype: DType,
        dev: &Device,
    ) -> Result<Self> {
        let f = inv_freqs(head_dim, theta);
        let n = f.len();
        let mut angles = Vec::with_capacity(positions.len() * n);
        for p in positions {
            let p = p.unwrap_or(0.0);
            angles.extend(f.iter().map(|fj| p * fj));
        }
        Self::from_angles(&angles, positions.len(), n, dtype, dev)
    }

    /// Concatenate along the token axis.
    pub fn cat(parts: &[&RopeFactors]) -> Result<Self> {
        let cos: Vec<&Tensor> = parts.iter().map(|p| &p.cos).collect();
        let sin: Vec<&Tensor> = parts.iter().map(|p| &p.sin).collect();
        Ok(Self {
            cos: Tensor::cat(&cos, 0)?,
            sin: Tensor::cat(&sin, 0)?,
        })
    }

    /// Number of tokens `S`.
    pub fn len(&self) -> usize {
        self.cos.dims()[0]
    }

    /// True when there are no tokens.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// `(cos, sin)`, each `[S, n]`.
    pub fn tables(&self) -> (&Tensor, &Tensor) {
        (&self.cos, &self.sin)
    }

    /// Rotate adjacent pairs `(x[2k], x[2k+1])` of every head by factor `k` (all heads share the
    /// factors).
    ///
    /// # Shapes
    /// `xs [B, S, nh·dh]` with `dh = 2n` → `[B, S, nh·dh]`.
    pub fn apply(&self, xs: &Tensor, num_heads: usize) -> Result<Tensor> {
        let (b, s, a) = xs.dims3()?;
        let n = self.cos.dim(1)?;
        if s != self.len() || a != num_heads * 2 * n {
            candle_core::bail!(
                "rope: input [{b}, {s}, {a}] does not fit {} tokens × {num_heads} heads × {} pairs",
                self.len(),
                n
            );
        }
        let x = xs.reshape((b, s, num_heads, n, 2))?;
        let re = x.narrow(4, 0, 1)?; // [B, S, nh, n, 1]
        let im = x.narrow(4, 1, 1)?;
        let cos = self.cos.reshape((1, s, 1, n, 1))?.to_dtype(xs.dtype())?;
        let sin = self.sin.reshape((1, s, 1, n, 1))?.to_dtype(xs.dtype())?;
        let out_re = (re.broadcast_mul(&cos)? - im.broadcast_mul(&sin)?)?;
        let out_im = (re.broadcast_mul(&sin)? + im.broadcast_mul(&cos)?)?;
        Tensor::cat(&[out_re, out_im], 4)?.reshape((b, s, a))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn none_is_identity_and_rotation_preserves_norm() -> Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::arange(0f32, 16., &dev)?.reshape((1, 2, 8))?;
        let r = RopeFactors::from_positions_1d(&[None, Some(3.0)], 4, 1e4, DType::F32, &dev)?;
        let y = r.apply(&x, 2)?;
        let x0 = x.narrow(1, 0, 1)?.flatten_all()?.to_vec1::<f32>()?;
        let y0 = y.narrow(1, 0, 1)?.flatten_all()?.to_vec1::<f32>()?;
        assert_eq!(x0, y0);
        let nx = x.narrow(1, 1, 1)?.sqr()?.sum_all()?.to_scalar::<f32>()?;
        let ny = y.narrow(1, 1, 1)?.sqr()?.sum_all()?.to_scalar::<f32>()?;
        assert!((nx - ny).abs() / nx < 1e-6);
        // pair 0 of position 3 rotates by 3 rad
        let yv = y.narrow(1, 1, 1)?.flatten_all()?.to_vec1::<f32>()?;
        let (c, s) = (3f32.cos(), 3f32.sin());
        assert!((yv[0] - (8. * c - 9. * s)).abs() < 1e-5);
        assert!((yv[1] - (8. * s + 9. * c)).abs() < 1e-5);
        Ok(())
    }
}
