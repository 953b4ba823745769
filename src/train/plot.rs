//! `loss_curve.png`: the run's loss curves (total, video, action, λ-free align) from
//! `metrics.jsonl`, drawn with the `image` crate on a shared linear y axis.

use image::{Rgb, RgbImage};

use super::run::RunDir;
use super::TrainError;

const W: u32 = 800;
const H: u32 = 400;
const PAD: u32 = 30;

/// The curves drawn, with their colours: total (black), video (blue), action (red),
/// align (green).
pub const CURVES: &[(&str, [u8; 3])] = &[
    ("loss", [0, 0, 0]),
    ("loss_video", [30, 90, 220]),
    ("loss_action", [220, 40, 40]),
    ("loss_align", [20, 160, 60]),
    ("eval_action_mse", [230, 140, 0]),
];

/// Draw the curves of `metrics` (objects with `step` and the [`CURVES`] keys).
pub fn render(metrics: &[serde_json::Value]) -> RgbImage {
    let mut img = RgbImage::from_pixel(W, H, Rgb([255, 255, 255]));
    let pts: Vec<(f64, Vec<Option<f64>>)> = metrics
        .iter()
        .filter_map(|m| {
            let s = m["step"].as_f64()?;
            Some((s, CURVES.iter().map(|(k, _)| m[*k].as_f64()).collect()))
        })
        .collect();
    // axes
    for x in PAD..W - PAD {
        img.put_pixel(x, H - PAD, Rgb([120, 120, 120]));
    }
    for y in PAD..H - PAD {
        img.put_pixel(PAD, y, Rgb([120, 120, 120]));
    }
    if pts.is_empty() {
        return img;
    }
    let (smin, smax) = (pts[0].0, pts[pts.len() - 1].0.max(pts[0].0 + 1.0));
    let vals = pts.iter().flat_map(|(_, v)| v.iter().flatten().copied());
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in vals.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return img;
    }
    lo = lo.min(0.0);
    if hi <= lo {
        hi = lo + 1.0;
    }
    let px = |s: f64| PAD as f64 + (s - smin) / (smax - smin) * (W - 2 * PAD) as f64;
    let py = |v: f64| (H - PAD) as f64 - (v - lo) / (hi - lo) * (H - 2 * PAD) as f64;
    for (c, (_, rgb)) in CURVES.iter().enumerate() {
        let mut prev: Option<(f64, f64)> = None;
        for (s, v) in &pts {
            let Some(v) = v[c].filter(|v| v.is_finite()) else {
                continue;
            };
            let p = (px(*s), py(v));
            let a = prev.unwrap_or(p);
            let n = ((p.0 - a.0).abs().max((p.1 - a.1).abs()).ceil() as usize).max(1);
            for i in 0..=n {
                let t = i as f64 / n as f64;
                let (x, y) = (a.0 + (p.0 - a.0) * t, a.1 + (p.1 - a.1) * t);
                for dy in 0..2 {
                    let (xi, yi) = (x.round() as u32, y.round() as u32 + dy);
                    if xi < W && yi < H {
                        img.put_pixel(xi, yi, Rgb(*rgb));
                    }
                }
            }
            prev = Some(p);
        }
    }
    img
}

/// Write `RUN/loss_curve.png` from `RUN/metrics.jsonl` (atomically).
pub fn write_loss_curve(run: &RunDir) -> Result<(), TrainError> {
    let img = render(&run.read_metrics());
    let path = run.root().join("loss_curve.png");
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|e| TrainError::Data(format!("encoding {}: {e}", path.display())))?;
    crate::util::atomic_write(&path, &bytes).map_err(|source| TrainError::Io {
        path: path.display().to_string(),
        source,
    })
}
