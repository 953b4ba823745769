//! DINOv3 ViT-B/16 teacher throughput on CPU: `cargo bench --bench teacher`.
//!
//! Random weights (seeded `StdRng`) in the ViT-B/16 config (tests/fixtures/dinov3/
//! vitb16_config.json), f32, batch 8 at 224×224: 1 warm-up + `TEACHER_BENCH_RUNS` (default 4)
//! timed forwards; prints images/s, ms/image and peak RSS (VmHWM). When python3 can import
//! torch + transformers it runs scripts/bench_dinov3_torch.py with the same thread count and
//! prints the throughput ratio (ours / torch) and both peak memories.
//! `TEACHER_BENCH_GENERIC=1` also times the candle-ops-only forward.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use robust_wam::teacher::dinov3::{Dinov3Vit, Kernels};
use robust_wam::teacher::{Dinov3Config, PreprocessConfig};

const BATCH: usize = 8;
const SIZE: usize = 224;

fn vm_hwm_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

/// Random weights with O(1) activations: uniform with std 1/sqrt(fan_in) for matrices.
fn random_weights(cfg: &Dinov3Config, rng: &mut StdRng) -> BTreeMap<String, Tensor> {
    cfg.expected_tensors()
        .into_iter()
        .map(|(name, shape)| {
            let n: usize = shape.iter().product();
            let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
            let a = (3.0 / fan_in as f32).sqrt();
            let data: Vec<f32> = if name.ends_with("lambda1") {
                (0..n).map(|_| rng.gen_range(0.1..1.0)).collect()
            } else if name.contains("norm") && name.ends_with(".weight") {
                (0..n).map(|_| 1.0 + rng.gen_range(-0.2..0.2)).collect()
            } else if name.ends_with(".bias") {
                (0..n).map(|_| rng.gen_range(-0.1..0.1)).collect()
            } else if name.contains("token") {
                (0..n).map(|_| rng.gen_range(-1.7..1.7)).collect()
            } else {
                (0..n).map(|_| rng.gen_range(-a..a)).collect()
            };
            let t = Tensor::from_vec(data, shape, &Device::Cpu).expect("tensor");
            (name, t)
        })
        .collect()
}

fn time_forward(model: &Dinov3Vit, pv: &Tensor, runs: usize) -> Vec<f64> {
    let (_, p) = model.forward(pv).expect("warm-up forward");
    assert!(p
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .all(|v| v.is_finite()));
    (0..runs)
        .map(|_| {
            let t0 = Instant::now();
            let (_, p) = model.forward(pv).expect("forward");
            let _ = p.dims();
            t0.elapsed().as_secs_f64()
        })
        .collect()
}

fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn uptime() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let cfg_path = root.join("tests/fixtures/dinov3/vitb16_config.json");
    let cfg = Dinov3Config::from_file(&cfg_path).expect("vitb16 config");
    let runs: usize = std::env::var("TEACHER_BENCH_RUNS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(4);
    let threads = candle_core::utils::get_num_threads();
    println!(
        "DINOv3 ViT-B/16 (random weights), f32 CPU, batch {BATCH} of 3x{SIZE}x{SIZE}, \
         {threads} threads, load avg before: {}",
        uptime()
    );

    let mut rng = StdRng::seed_from_u64(0);
    let weights = random_weights(&cfg, &mut rng);
    let mut model = Dinov3Vit::new(
        cfg,
        weights,
        Path::new("<random>"),
        &Device::Cpu,
        DType::F32,
    )
    .expect("model");
    let pv_data: Vec<f32> = (0..BATCH * 3 * SIZE * SIZE)
        .map(|_| rng.gen_range(-2.0..2.0))
        .collect();
    let pv = Tensor::from_vec(pv_data, (BATCH, 3, SIZE, SIZE), &Device::Cpu).unwrap();

    // preprocessing of 8 VGA frames (what extract-targets does per batch)
    let imgs: Vec<image::RgbImage> = (0..BATCH)
        .map(|_| image::RgbImage::from_fn(640, 480, |_, _| image::Rgb(rng.gen())))
        .collect();
    let pre = PreprocessConfig::default();
    let _ = pre.apply(&imgs).unwrap();
    let t0 = Instant::now();
    let _ = pre.apply(&imgs).unwrap();
    let pre_ms = t0.elapsed().as_secs_f64() * 1000.0;

    let times = time_forward(&model, &pv, runs);
    let med = median(&times);
    let ours_ips = BATCH as f64 / med;
    let ours_mb = vm_hwm_mb();
    println!(
        "ours   : batch_s {:?} -> median {:.3} s = {:.2} img/s = {:.0} ms/image; peak RSS {:.0} MB",
        times
            .iter()
            .map(|t| (t * 1000.0).round() / 1000.0)
            .collect::<Vec<_>>(),
        med,
        ours_ips,
        1000.0 * med / BATCH as f64,
        ours_mb
    );
    println!("preprocess 8 x 640x480 -> 224x224: {pre_ms:.1} ms");

    if std::env::var("TEACHER_BENCH_GENERIC").as_deref() == Ok("1") {
        model.set_kernels(Kernels::Generic);
        let t = time_forward(&model, &pv, runs.min(2));
        println!(
            "generic candle ops: median {:.3} s = {:.2} img/s",
            median(&t),
            BATCH as f64 / median(&t)
        );
        model.set_kernels(Kernels::Auto);
    }
    drop(model);

    let script = root.join("scripts/bench_dinov3_torch.py");
    let out = Command::new("python3")
        .arg(&script)
        .args(["--config", cfg_path.to_str().unwrap()])
        .args(["--batch", &BATCH.to_string(), "--size", &SIZE.to_string()])
        .args([
            "--runs",
            &runs.to_string(),
            "--threads",
            &threads.to_string(),
        ])
        .output();
    let line = match out {
        Ok(o) => String::from_utf8_lossy(&o.stdout).trim().to_string(),
        Err(e) => {
            println!("torch  : not run (python3 unavailable: {e}); only our numbers above");
            return;
        }
    };
    let v: serde_json::Value = match serde_json::from_str(line.lines().last().unwrap_or("")) {
        Ok(v) => v,
        Err(_) => {
            println!("torch  : no result from {} ({line:?})", script.display());
            return;
        }
    };
    if let Some(err) = v.get("error") {
        println!("torch  : not installed ({err}); only our numbers above");
        return;
    }
    let t_ips = v["imgs_per_s"].as_f64().unwrap_or(f64::NAN);
    let t_mb = v["peak_rss_mb"].as_f64().unwrap_or(f64::NAN);
    println!(
        "torch  : {} (torch {}, transformers {}, {} threads, {}): {:.2} img/s = {:.0} ms/image; peak RSS {:.0} MB",
        v["batch_s"],
        v["torch"].as_str().unwrap_or("?"),
        v["transformers"].as_str().unwrap_or("?"),
        v["threads"],
        v["attn_implementation"].as_str().unwrap_or("?"),
        t_ips,
        1000.0 / t_ips,
        t_mb
    );
    println!(
        "ratio  : ours/torch throughput {:.2}x; peak RSS ours {:.0} MB vs torch {:.0} MB; load avg after: {}",
        ours_ips / t_ips,
        ours_mb,
        t_mb,
        uptime()
    );
}
