//! Sinusoidal timestep embedding.

use candle_core::{DType, Device, Result, Tensor};

/// Wan's `sinusoidal_embedding_1d(dim, position)`: with `half = dim/2` and
/// `ω_j = 10000^(−j/half)`, returns `[cos(p·ω_0..), sin(p·ω_0..)]` (**cos first**), computed in
/// float64 and cast to `dtype`. Positions are real numbers (not rounded).
///
/// # Shapes
/// `positions [N]` → `[N, dim]`.
pub fn sinusoidal_embedding(
    dim: usize,
    positions: &[f64],
    dtype: DType,
    dev: &Device,
) -> Result<Tensor> {
    let half = dim / 2;
    let mut out = Vec::with_capacity(positions.len() * dim);
    for &p in positions {
        let theta: Vec<f64> = (0..half)
            .map(|j| p * 10000f64.powf(-(j as f64) / half as f64))
            .collect();
        out.extend(theta.iter().map(|t| t.cos()));
        out.extend(theta.iter().map(|t| t.sin()));
    }
    Tensor::from_vec(out, (positions.len(), 2 * half), dev)?.to_dtype(dtype)
}
