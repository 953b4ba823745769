//! Comparing our tensors with a reference's stored numbers (every family's fixtures).

use candle_core::{DType, Tensor};

use crate::wam::{Result, WamError};

/// One compared output.
#[derive(Debug, Clone)]
pub struct Comparison {
    /// Fixture tensor name.
    pub name: String,
    /// Number of elements.
    pub numel: usize,
    /// `max |ours − ref|`.
    pub max_abs: f64,
    /// `max |ours − ref| / max |ref|`.
    pub max_rel: f64,
    /// `|ours − ref| ≤ tol + tol·|ref|` everywhere (torch.allclose with atol = rtol = tol).
    pub pass: bool,
}

/// Compare two tensors of the same shape (as float64), atol = rtol = `tol`.
pub fn compare(name: &str, ours: &Tensor, reference: &Tensor, tol: f64) -> Result<Comparison> {
    compare_with(name, ours, reference, tol, tol)
}

/// Compare two tensors of the same shape (as float64): pass where
/// `|ours − ref| ≤ atol + rtol·|ref|` everywhere (`torch.allclose`).
pub fn compare_with(
    name: &str,
    ours: &Tensor,
    reference: &Tensor,
    atol: f64,
    rtol: f64,
) -> Result<Comparison> {
    if ours.dims() != reference.dims() {
        return Err(WamError::Input(format!(
            "{name}: shape {:?}, reference {:?}",
            ours.dims(),
            reference.dims()
        )));
    }
    let a = ours.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()?;
    let b = reference
        .to_dtype(DType::F64)?
        .flatten_all()?
        .to_vec1::<f64>()?;
    let mut max_abs = 0f64;
    let mut max_ref = 0f64;
    let mut pass = true;
    for (x, y) in a.iter().zip(&b) {
        let d = (x - y).abs();
        if d.is_nan() || d > atol + rtol * y.abs() {
            pass = false;
        }
        max_abs = max_abs.max(if d.is_nan() { f64::INFINITY } else { d });
        max_ref = max_ref.max(y.abs());
    }
    Ok(Comparison {
        name: name.to_string(),
        numel: a.len(),
        max_abs,
        max_rel: max_abs / max_ref.max(1e-30),
        pass,
    })
}
