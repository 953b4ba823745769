//! A dense layer `y = x Wᵀ + b` that runs as one 2-D GEMM over all leading dims.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

/// `y = x Wᵀ + b` with PyTorch's `nn.Linear` key names (`weight [out, in]`, `bias [out]`).
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    /// Read `weight [out_dim, in_dim]` (and `bias [out_dim]` when `bias`) under `vb`.
    pub fn new(vb: VarBuilder, in_dim: usize, out_dim: usize, bias: bool) -> Result<Self> {
        let weight = vb.get((out_dim, in_dim), "weight")?;
        let bias = if bias {
            Some(vb.get(out_dim, "bias")?)
        } else {
            None
        };
        Ok(Self { weight, bias })
    }

    /// Build from explicit tensors: `weight [out, in]`, `bias [out]`.
    pub fn from_tensors(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
    }

    /// The weight `[out, in]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// # Shapes
    /// `xs [.., in]` → `[.., out]`.
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let dims = xs.dims().to_vec();
        let in_dim = *dims.last().unwrap_or(&0);
        let rows: usize = dims[..dims.len().saturating_sub(1)].iter().product();
        let x2 = xs.reshape((rows, in_dim))?; // [rows, in]
        let mut ys = x2.matmul(&self.weight.t()?)?; // [rows, out]
        if let Some(b) = &self.bias {
            ys = ys.broadcast_add(b)?;
        }
        let mut out = dims;
        let last = out.len() - 1;
        out[last] = self.weight.dim(0)?;
        ys.reshape(out)
    }
}
