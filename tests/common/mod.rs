//! Helpers shared by the integration tests: each test file that needs them says `mod common;`
//! (Cargo builds every `tests/*.rs` as its own crate; this folder is not a test of its own).

// Each test crate uses a subset of these.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor};

/// `tests/fixtures/<topic>/<name>` in this checkout.
pub fn fixture(topic: &str, name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(topic)
        .join(name)
}

/// `max |a − b|` over all elements, compared in f32; the shapes must be equal.
pub fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    let f = |t: &Tensor| t.to_dtype(DType::F32).expect("cast to f32");
    (f(a) - f(b))
        .and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
        .expect("max |a − b|")
}

/// Copy the folder `from` to `to`, recursively (e.g. a fixture to break in a temp dir).
pub fn copy_dir(from: &Path, to: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(to)?;
    for entry in std::fs::read_dir(from)? {
        let entry = entry?;
        let (src, dst) = (entry.path(), to.join(entry.file_name()));
        if src.is_dir() {
            copy_dir(&src, &dst)?;
        } else {
            std::fs::copy(&src, &dst)?;
        }
    }
    Ok(())
}
