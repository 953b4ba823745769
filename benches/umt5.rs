//! umT5-XXL encoder throughput and memory on this machine, at the real width with random
//! weights: d_model 4096, 64 heads × 64, d_ff 10240, 32 buckets, L = 128 (FastWAM's shape).
//!
//! The real encoder (24 layers, 5.68 B parameters) does not fit this 24 GiB, 2-core box in f32
//! and takes minutes per batch, so the bench runs `UMT5_BENCH_LAYERS` (default 2) real-width
//! blocks with a reduced embedding table (`UMT5_BENCH_VOCAB`, default 32128 rows: a lookup costs
//! the same at any vocab size) and extrapolates per-layer time to 24 layers. The weights are
//! written to a temporary safetensors file in bf16 (the real checkpoint's dtype) and loaded
//! through the same path `encode-text` uses, so load-time memory is measured too.
//!
//! Run: `cargo bench --bench umt5` (env: UMT5_BENCH_LAYERS, UMT5_BENCH_VOCAB,
//! UMT5_BENCH_BATCHES="1,8" or "none", UMT5_BENCH_DTYPES="f32,bf16", UMT5_BENCH_REPS=2).

use std::collections::HashMap;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use robust_wam::text::{expected_tensors, Umt5Config, Umt5Weights};

fn env_or(name: &str, default: &str) -> String {
    std::env::var(name).unwrap_or_else(|_| default.to_string())
}

/// (VmRSS, VmHWM) in bytes, from /proc/self/status.
fn rss() -> (u64, u64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |key: &str| {
        status
            .lines()
            .find(|l| l.starts_with(key))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(0)
            * 1024
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// Reset the peak-RSS counter (Linux: writing 5 to clear_refs resets VmHWM).
fn reset_peak() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn gib(b: u64) -> f64 {
    b as f64 / (1u64 << 30) as f64
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let layers: usize = env_or("UMT5_BENCH_LAYERS", "2").parse()?;
    let vocab: usize = env_or("UMT5_BENCH_VOCAB", "32128").parse()?;
    let reps: usize = env_or("UMT5_BENCH_REPS", "2").parse()?;
    // "none" measures loading only.
    let batches: Vec<usize> = env_or("UMT5_BENCH_BATCHES", "1,8")
        .split(',')
        .filter(|s| s.trim() != "none")
        .map(|s| s.trim().parse())
        .collect::<Result<_, _>>()?;
    let dtypes: Vec<String> = env_or("UMT5_BENCH_DTYPES", "f32,bf16")
        .split(',')
        .map(|s| s.trim().to_string())
        .collect();
    let real = Umt5Config::xxl();
    let cfg = Umt5Config {
        vocab,
        num_layers: layers,
        ..real.clone()
    };
    let threads = rayon::current_num_threads();
    println!(
        "umT5 bench: {layers} real-width layers (of {}), vocab rows {vocab} (real {}), L = 128, \
         {threads} threads",
        real.num_layers, real.vocab
    );

    // Random weights in bf16 on disk, as the real checkpoint is stored.
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("umt5_bench.safetensors");
    {
        let mut rng = rand::rngs::StdRng::seed_from_u64(20240607);
        let mut tensors = HashMap::new();
        for (name, shape) in expected_tensors(&cfg) {
            let n: usize = shape.iter().product();
            let fan_in = *shape.last().unwrap_or(&1) as f32;
            let vals: Vec<half::bf16> = if name.contains("norm") {
                (0..n)
                    .map(|_| half::bf16::from_f32(rng.gen_range(0.8..1.2)))
                    .collect()
            } else {
                let s = 1.7 / fan_in.sqrt();
                (0..n)
                    .map(|_| half::bf16::from_f32(rng.gen_range(-s..s)))
                    .collect()
            };
            tensors.insert(name, Tensor::from_vec(vals, shape, &Device::Cpu)?);
        }
        candle_core::safetensors::save(&tensors, &path)?;
    }
    let file_bytes = std::fs::metadata(&path)?.len();
    let per_layer_params = (cfg.num_params() - cfg.vocab * cfg.dim - cfg.dim) / layers;
    println!(
        "weights file {:.2} GiB (bf16); per layer {:.1} M params",
        gib(file_bytes),
        per_layer_params as f64 / 1e6
    );

    for dt in &dtypes {
        let dtype = match dt.as_str() {
            "f32" => DType::F32,
            "bf16" => DType::BF16,
            other => return Err(format!("unknown dtype {other}").into()),
        };
        let (rss0, _) = rss();
        reset_peak();
        let t = Instant::now();
        let weights = Umt5Weights::open(&path)?;
        let enc = weights.load(dtype, &Device::Cpu)?;
        let load_s = t.elapsed().as_secs_f64();
        let (rss_loaded, peak_load) = rss();
        let weight_bytes = (cfg.num_params() * dtype.size_in_bytes()) as u64;
        println!(
            "[{dt}] load {load_s:.1}s: resident +{:.2} GiB (weights {:.2} GiB), load peak +{:.2} GiB",
            gib(rss_loaded.saturating_sub(rss0)),
            gib(weight_bytes),
            gib(peak_load.saturating_sub(rss0))
        );
        for &b in &batches {
            let mut rng = rand::rngs::StdRng::seed_from_u64(b as u64);
            let ids: Vec<u32> = (0..b * 128)
                .map(|_| rng.gen_range(2..vocab as u32))
                .collect();
            // Valid lengths spread like LIBERO prompts (~20-60 tokens), rest padding.
            let mask: Vec<u32> = (0..b * 128)
                .map(|i| u32::from(i % 128 < 20 + (i / 128 * 13) % 40))
                .collect();
            let ids = Tensor::from_vec(ids, (b, 128), &Device::Cpu)?;
            let mask = Tensor::from_vec(mask, (b, 128), &Device::Cpu)?;
            reset_peak();
            let (rss_before, _) = rss();
            let _ = enc.forward(&ids, Some(&mask))?; // warm-up
            let t = Instant::now();
            for _ in 0..reps {
                let out = enc.forward(&ids, Some(&mask))?;
                let _ = out.sum_all()?.to_dtype(DType::F32)?.to_scalar::<f32>()?;
            }
            let per_fwd = t.elapsed().as_secs_f64() / reps as f64;
            let (_, peak) = rss();
            let per_layer = per_fwd / layers as f64;
            let full = per_layer * real.num_layers as f64;
            let act = peak.saturating_sub(rss_before);
            let flops = 2.0 * (b * 128) as f64 * per_layer_params as f64;
            println!(
                "[{dt}] batch {b:2}: {:.3}s per layer ({:.1} GFLOP/s) -> 24 layers {:.1}s per batch = \
                 {:.3} prompts/s; activation peak +{:.2} GiB",
                per_layer,
                flops / per_layer / 1e9,
                full,
                b as f64 / full,
                gib(act)
            );
        }
        let real_weights = (real.num_params() * dtype.size_in_bytes()) as u64;
        println!(
            "[{dt}] real encoder: weights {:.2} GiB resident ({} params)",
            gib(real_weights),
            real.num_params()
        );
        drop(enc);
    }
    let (_, hwm) = rss();
    println!("process peak RSS (since last reset) {:.2} GiB", gib(hwm));
    Ok(())
}
