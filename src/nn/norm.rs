//! RMSNorm and LayerNorm in explicit (differentiable) math.

use candle_core::{DType, Result, Tensor, D};

/// `y = x / sqrt(mean(x²) + eps) · weight` over the last dim.
///
/// The normalisation runs in float32 and is cast back to the input dtype before the weight is
/// applied (Wan / FastWAM `RMSNorm`).
///
/// # Shapes
/// `xs [.., d]`, `weight [d]` → `[.., d]`.
pub fn rms_norm(xs: &Tensor, weight: Option<&Tensor>, eps: f64) -> Result<Tensor> {
    let dtype = xs.dtype();
    let x = xs.to_dtype(DType::F32)?;
    let ms = x.sqr()?.mean_keepdim(D::Minus1)?; // [.., 1]
    let ys = x.broadcast_div(&(ms + eps)?.sqrt()?)?.to_dtype(dtype)?;
    match weight {
        Some(w) => ys.broadcast_mul(w),
        None => Ok(ys),
    }
}

/// `y = (x − mean) / sqrt(var + eps) · weight + bias` over the last dim (biased variance), in
/// float32.
///
/// # Shapes
/// `xs [.., d]`, `weight [d]`, `bias [d]` → `[.., d]`.
pub fn layer_norm(
    xs: &Tensor,
    weight: Option<&Tensor>,
    bias: Option<&Tensor>,
    eps: f64,
) -> Result<Tensor> {
    let dtype = xs.dtype();
    let x = xs.to_dtype(DType::F32)?;
    let mean = x.mean_keepdim(D::Minus1)?; // [.., 1]
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    let mut ys = xc.broadcast_div(&(var + eps)?.sqrt()?)?.to_dtype(dtype)?;
    if let Some(w) = weight {
        ys = ys.broadcast_mul(w)?;
    }
    if let Some(b) = bias {
        ys = ys.broadcast_add(b)?;
    }
    Ok(ys)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn layer_norm_zero_mean_unit_var() -> Result<()> {
        let x = Tensor::new(&[[1f32, 2., 3., 4.], [0., 0., 1., -1.]], &Device::Cpu)?;
        let y = layer_norm(&x, None, None, 0.0)?;
        let m = y.mean_keepdim(1)?.abs()?.max_all()?.to_scalar::<f32>()?;
        let v = y.sqr()?.mean_keepdim(1)?.to_vec2::<f32>()?;
        assert!(m < 1e-6);
        assert!((v[0][0] - 1.0).abs() < 1e-5 && (v[1][0] - 1.0).abs() < 1e-5);
        Ok(())
    }

    #[test]
    fn rms_norm_matches_formula() -> Result<()> {
        let x = Tensor::new(&[[3f32, 4.]], &Device::Cpu)?;
        let w = Tensor::new(&[2f32, 1.], &Device::Cpu)?;
        let y = rms_norm(&x, Some(&w), 0.0)?.to_vec2::<f32>()?;
        let r = (12.5f32).sqrt();
        assert!((y[0][0] - 6.0 / r).abs() < 1e-6 && (y[0][1] - 4.0 / r).abs() < 1e-6);
        Ok(())
    }
}
