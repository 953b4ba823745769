//! The one place that chooses between the CPU fast kernels and the device-generic paths.
//!
//! A few hot paths have hand-written kernels that only run on CPU f32 (they read the tensor's
//! host slice and parallelise with rayon):
//! - [`super::gelu::gelu_tanh`]: fused tanh-GELU forward and backward (FastWAM's FFNs);
//! - the video VAEs' im2col + GEMM `conv3d` / `conv2d` (`super::conv`, used by the Wan2.2
//!   VAE in `wam::fastwam::vae` and the LTX-Video VAE in `wam::geact::vae`);
//! - the DINOv3 teacher's fused LayerNorm, attention, bias + activation and LayerScale
//!   residual kernels (`teacher::cpu`).
//!
//! Each has a device-generic path built only from candle tensor ops (runs on CUDA, Metal and
//! the CPU, in every float dtype; differentiable wherever training needs a gradient). Every
//! such call site asks [`use_fast_cpu`] which one to take: the fast kernel only for a CPU f32
//! tensor, and only while the generic path is not forced. Everything else (image
//! preprocessing, batch assembly, RoPE tables) is host code that builds its tensors directly
//! on the target device, and the umT5 encoder has no fast kernel at all.
//!
//! Force the generic path on the CPU (to check it, or to rule the fast kernels out of a
//! discrepancy):
//! - process-wide: the environment variable [`GENERIC_KERNELS_ENV`]
//!   (`ROBUST_WAM_GENERIC_KERNELS=1`; `0` or unset = fast kernels where possible), read once;
//! - on the current thread, for the duration of a closure: [`with_generic_kernels`] (what the
//!   fast-vs-generic tests use, so tests running in parallel do not see each other's choice).

use std::cell::Cell;
use std::sync::OnceLock;

use candle_core::{DType, Device};

/// Environment variable that forces the device-generic kernels everywhere (`1`, `true`,
/// `yes`, `on`) or leaves the choice automatic (`0`, `false`, `no`, `off`, empty, unset).
pub const GENERIC_KERNELS_ENV: &str = "ROBUST_WAM_GENERIC_KERNELS";

/// Which implementation a model runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernels {
    /// The CPU fast kernels for CPU f32 tensors, the generic path otherwise.
    Auto,
    /// Candle tensor ops only (every device and dtype).
    Generic,
}

thread_local! {
    static THREAD_GENERIC: Cell<bool> = const { Cell::new(false) };
}

/// Parse a [`GENERIC_KERNELS_ENV`] value: `Ok(true)` forces the generic kernels.
pub fn parse_generic_env(value: &str) -> Result<bool, String> {
    match value.trim().to_ascii_lowercase().as_str() {
        "1" | "true" | "yes" | "on" => Ok(true),
        "" | "0" | "false" | "no" | "off" => Ok(false),
        other => Err(format!(
            "{GENERIC_KERNELS_ENV}={other:?} is not understood; set it to 1 (device-generic \
             kernels everywhere) or 0 / unset (CPU fast kernels where possible)"
        )),
    }
}

/// The environment's choice, checked: an error names the variable and the values it takes.
/// The CLI calls this at start so a typo is refused rather than ignored.
pub fn generic_from_env() -> Result<bool, String> {
    match std::env::var(GENERIC_KERNELS_ENV) {
        Ok(v) => parse_generic_env(&v),
        Err(std::env::VarError::NotPresent) => Ok(false),
        Err(std::env::VarError::NotUnicode(_)) => Err(format!(
            "{GENERIC_KERNELS_ENV} is not valid UTF-8; set it to 1 or 0"
        )),
    }
}

/// Whether the generic path is forced (environment, read once, or [`with_generic_kernels`]
/// on this thread). An unparsable environment value counts as unset here; the CLI refuses it
/// at start through [`generic_from_env`].
pub fn generic_forced() -> bool {
    static ENV: OnceLock<bool> = OnceLock::new();
    THREAD_GENERIC.with(|c| c.get()) || *ENV.get_or_init(|| generic_from_env().unwrap_or(false))
}

/// Whether a CPU fast kernel may run for a tensor on `device` in `dtype`: CPU, f32 and the
/// generic path not forced. Every fast-kernel call site branches on this and nothing else.
pub fn use_fast_cpu(device: &Device, dtype: DType) -> bool {
    device.is_cpu() && dtype == DType::F32 && !generic_forced()
}

/// A one-line description of the kernel choice for `device` (f32), for command output.
pub fn describe(device: &Device) -> String {
    if !device.is_cpu() {
        "device-generic (candle ops; the CPU fast kernels run only on CPU f32)".into()
    } else if generic_forced() {
        format!("device-generic, forced ({GENERIC_KERNELS_ENV}=1)")
    } else {
        format!("CPU fast kernels for f32 (set {GENERIC_KERNELS_ENV}=1 for the generic path)")
    }
}

/// Run `f` with the generic path forced on the current thread (restored afterwards, also on
/// panic). Work that `f` hands to other threads which themselves choose a kernel (a data
/// prefetch thread encoding with the VAE, say) is not covered; use [`GENERIC_KERNELS_ENV`]
/// for whole-process runs.
pub fn with_generic_kernels<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            THREAD_GENERIC.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(THREAD_GENERIC.with(|c| c.replace(true)));
    f()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn env_values() {
        for v in ["1", "true", "YES", " on "] {
            assert_eq!(parse_generic_env(v), Ok(true), "{v}");
        }
        for v in ["", "0", "false", "No", "off"] {
            assert_eq!(parse_generic_env(v), Ok(false), "{v}");
        }
        let e = parse_generic_env("generic").unwrap_err();
        assert!(
            e.contains(GENERIC_KERNELS_ENV) && e.contains("set it to 1"),
            "{e}"
        );
    }

    #[test]
    fn scope_forces_and_restores() {
        let cpu = Device::Cpu;
        let before = use_fast_cpu(&cpu, DType::F32);
        assert!(!use_fast_cpu(&cpu, DType::BF16));
        with_generic_kernels(|| {
            assert!(!use_fast_cpu(&cpu, DType::F32));
            with_generic_kernels(|| assert!(generic_forced()));
            assert!(generic_forced(), "nested scope restored the outer one");
        });
        assert_eq!(use_fast_cpu(&cpu, DType::F32), before);
        let r = std::panic::catch_unwind(|| with_generic_kernels(|| panic!("inside")));
        assert!(r.is_err());
        assert_eq!(use_fast_cpu(&cpu, DType::F32), before);
    }
}
