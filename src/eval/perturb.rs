//! Offline perturbations of decoded camera frames (u8 RGB, before the policy's own resize and
//! normalisation) and of the task instruction, each with severity levels 1..=5.
//!
//! Every image perturbation is a small pure function of the image and its strength
//! ([`brightness`], [`gamma`], [`color_temperature`], [`colored_light`], [`gaussian_noise`],
//! [`salt_and_pepper`], [`blur`], [`jpeg`], [`shift`], [`rotate`], [`zoom`], [`hue`],
//! [`saturation`]); [`Perturbation`] maps a suite entry and a severity to a strength and draws
//! what is random (noise, the direction of a shift) from a `StdRng` seeded by
//! [`perturbation_seed`] `(seed, episode, frame, camera, kind)`, so the same cell of a suite
//! gives the same pixels for every checkpoint and on every run. Strength per level (`s` =
//! severity, `k` = the entry's `scale`, default 1):
//!
//! | kind | what it does at level s |
//! |---|---|
//! | `brightness` | adds `20·s·k` to every channel (clamped to 0..255) |
//! | `gamma` | `255·(x/255)^γ`, γ = `1 + 0.25·s·k` (darker mid-tones; k < 0 brightens) |
//! | `color_temperature` | R × (1 + 0.06·s·k), B × (1 − 0.06·s·k) (warmer; k < 0 cooler) |
//! | `colored_light` | channel × (1 − α + α·c/255), α = 0.15·s·k, c = `color` (purple, cyan, [r, g, b]) |
//! | `gaussian_noise` | adds N(0, (6·s·k)²) per channel and pixel |
//! | `salt_and_pepper` | sets exactly round(0.02·s·k·N) of the N pixels to black or white (½ each) |
//! | `blur` | Gaussian blur, σ = 0.6·s·k pixels |
//! | `jpeg` | JPEG round trip at quality 100 − 18·s·k (82, 64, 46, 28, 10), clamped to 1..100 |
//! | `shift` | translates by round(0.03·s·k·side) pixels in a random direction, edges replicated |
//! | `rotate` | rotates by ±2·s·k degrees about the centre (random sign), bilinear, edges replicated |
//! | `zoom` | zooms in by 1 + 0.05·s·k about the centre (crop and bilinear resize back) |
//! | `hue` | rotates the hue by 12·s·k degrees |
//! | `saturation` | moves each pixel towards (k > 0) its luma by 0.18·s·k (s = 5, k = 1: 90 %) |
//! | `paraphrase` | replaces the instruction by paraphrase s of its task in `file` (the last one when there are fewer) |

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};
use rand::rngs::StdRng;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Severity levels.
pub const SEVERITIES: std::ops::RangeInclusive<u8> = 1..=5;

fn clamp_u8(v: f32) -> u8 {
    v.round().clamp(0.0, 255.0) as u8
}

fn map_channels(img: &RgbImage, f: impl Fn([f32; 3]) -> [f32; 3]) -> RgbImage {
    let mut out = img.clone();
    for p in out.pixels_mut() {
        let v = f(p.0.map(f32::from));
        p.0 = v.map(clamp_u8);
    }
    out
}

/// Adds `delta` (0..255 units) to every channel, clamped.
pub fn brightness(img: &RgbImage, delta: f32) -> RgbImage {
    map_channels(img, |c| c.map(|x| x + delta))
}

/// `255·(x/255)^γ` per channel: γ > 1 darkens the mid-tones, γ < 1 brightens them.
pub fn gamma(img: &RgbImage, g: f32) -> RgbImage {
    map_channels(img, |c| c.map(|x| 255.0 * (x / 255.0).powf(g)))
}

/// Colour temperature: red × (1 + t), blue × (1 − t) (t > 0 warmer, t < 0 cooler).
pub fn color_temperature(img: &RgbImage, t: f32) -> RgbImage {
    map_channels(img, |[r, g, b]| [r * (1.0 + t), g, b * (1.0 - t)])
}

/// Coloured illumination of strength `alpha` ∈ [0, 1]: each channel is scaled by
/// `1 − α + α·c/255`, the light's colour `c` (purple light removes green, cyan light removes red).
pub fn colored_light(img: &RgbImage, color: [u8; 3], alpha: f32) -> RgbImage {
    let a = alpha.clamp(0.0, 1.0);
    let gain = color.map(|c| 1.0 - a + a * f32::from(c) / 255.0);
    map_channels(img, |c| [c[0] * gain[0], c[1] * gain[1], c[2] * gain[2]])
}

/// Adds `N(0, σ²)` (0..255 units) to every channel of every pixel, drawn from `rng`.
pub fn gaussian_noise(img: &RgbImage, sigma: f32, rng: &mut StdRng) -> RgbImage {
    let mut out = img.clone();
    for p in out.pixels_mut() {
        for ch in p.0.iter_mut() {
            let n = crate::wam::fastwam::normal(rng);
            *ch = clamp_u8(f32::from(*ch) + sigma * n);
        }
    }
    out
}

/// Sets exactly `round(fraction · N)` of the N pixels (chosen by `rng`) to black or white, each
/// with probability ½.
pub fn salt_and_pepper(img: &RgbImage, fraction: f32, rng: &mut StdRng) -> RgbImage {
    let mut out = img.clone();
    let n = (img.width() * img.height()) as usize;
    let k = ((fraction.clamp(0.0, 1.0) * n as f32).round() as usize).min(n);
    let w = img.width() as usize;
    for i in rand::seq::index::sample(rng, n, k) {
        let v = if rng.gen::<bool>() { 255 } else { 0 };
        out.put_pixel((i % w) as u32, (i / w) as u32, Rgb([v; 3]));
    }
    out
}

/// Gaussian blur with standard deviation `sigma` pixels (`image::imageops::blur`).
pub fn blur(img: &RgbImage, sigma: f32) -> RgbImage {
    if sigma <= 0.0 {
        return img.clone();
    }
    image::imageops::blur(img, sigma)
}

/// A JPEG encode–decode round trip at `quality` (1..=100).
pub fn jpeg(img: &RgbImage, quality: u8) -> RgbImage {
    let mut bytes = Vec::new();
    let q = quality.clamp(1, 100);
    let enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, q);
    // encoding an in-memory RGB8 image into a Vec cannot fail for valid dimensions
    if img.write_with_encoder(enc).is_err() {
        return img.clone();
    }
    image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg)
        .map(|d| d.to_rgb8())
        .unwrap_or_else(|_| img.clone())
}

/// Bilinear sample at `(x, y)` with the edges replicated.
fn sample(img: &RgbImage, x: f32, y: f32) -> [f32; 3] {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (x, y) = (x.clamp(0.0, (w - 1) as f32), y.clamp(0.0, (h - 1) as f32));
    let (x0, y0) = (x.floor() as i64, y.floor() as i64);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    let px = |x: i64, y: i64| img.get_pixel(x as u32, y as u32).0.map(f32::from);
    let (a, b, c, d) = (px(x0, y0), px(x1, y0), px(x0, y1), px(x1, y1));
    let mut o = [0f32; 3];
    for i in 0..3 {
        o[i] = (a[i] * (1.0 - fx) + b[i] * fx) * (1.0 - fy) + (c[i] * (1.0 - fx) + d[i] * fx) * fy;
    }
    o
}

/// Out pixel `(x, y)` = input at `f(x, y)` (bilinear, edges replicated).
fn warp(img: &RgbImage, f: impl Fn(f32, f32) -> (f32, f32)) -> RgbImage {
    let mut out = img.clone();
    for (x, y, p) in out.enumerate_pixels_mut() {
        let (sx, sy) = f(x as f32, y as f32);
        p.0 = sample(img, sx, sy).map(clamp_u8);
    }
    out
}

/// Translates by `(dx, dy)` whole pixels (content moves right/down for positive values), the
/// uncovered border filled by replicating the edge.
pub fn shift(img: &RgbImage, dx: i32, dy: i32) -> RgbImage {
    warp(img, |x, y| (x - dx as f32, y - dy as f32))
}

/// Rotates by `degrees` (counter-clockwise on screen, y pointing down) about the image centre,
/// bilinear, the corners filled by replicating the edge.
pub fn rotate(img: &RgbImage, degrees: f32) -> RgbImage {
    let (cx, cy) = (
        (img.width() as f32 - 1.0) / 2.0,
        (img.height() as f32 - 1.0) / 2.0,
    );
    let (s, c) = degrees.to_radians().sin_cos();
    // inverse map: rotate the output coordinate back by −θ (screen counter-clockwise = −y up)
    warp(img, |x, y| {
        let (u, v) = (x - cx, y - cy);
        (cx + c * u - s * v, cy + s * u + c * v)
    })
}

/// Zooms in by `factor` ≥ 1 about the centre: the central `1/factor` of the image, resized back
/// to the full size (bilinear).
pub fn zoom(img: &RgbImage, factor: f32) -> RgbImage {
    let f = factor.max(1e-3);
    let (cx, cy) = (
        (img.width() as f32 - 1.0) / 2.0,
        (img.height() as f32 - 1.0) / 2.0,
    );
    warp(img, |x, y| (cx + (x - cx) / f, cy + (y - cy) / f))
}

fn rgb_to_hsv([r, g, b]: [f32; 3]) -> [f32; 3] {
    let (r, g, b) = (r / 255.0, g / 255.0, b / 255.0);
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let d = max - min;
    let h = if d == 0.0 {
        0.0
    } else if max == r {
        60.0 * ((g - b) / d).rem_euclid(6.0)
    } else if max == g {
        60.0 * ((b - r) / d + 2.0)
    } else {
        60.0 * ((r - g) / d + 4.0)
    };
    let s = if max == 0.0 { 0.0 } else { d / max };
    [h, s, max]
}

fn hsv_to_rgb([h, s, v]: [f32; 3]) -> [f32; 3] {
    let c = v * s;
    let hp = h.rem_euclid(360.0) / 60.0;
    let x = c * (1.0 - (hp.rem_euclid(2.0) - 1.0).abs());
    let (r, g, b) = match hp as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [(r + m) * 255.0, (g + m) * 255.0, (b + m) * 255.0]
}

/// Rotates every pixel's hue by `degrees` (HSV; saturation and value kept).
pub fn hue(img: &RgbImage, degrees: f32) -> RgbImage {
    map_channels(img, |c| {
        let [h, s, v] = rgb_to_hsv(c);
        hsv_to_rgb([h + degrees, s, v])
    })
}

/// Moves every pixel towards its luma `0.299 R + 0.587 G + 0.114 B` by `amount` (1: grey,
/// 0: unchanged, < 0: more saturated).
pub fn saturation(img: &RgbImage, amount: f32) -> RgbImage {
    map_channels(img, |[r, g, b]| {
        let l = 0.299 * r + 0.587 * g + 0.114 * b;
        [r, g, b].map(|x| x + (l - x) * amount)
    })
}

/// The light colour of a `colored_light` entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum LightColor {
    /// `purple` (160, 32, 240) or `cyan` (0, 255, 255).
    Named(String),
    /// `[r, g, b]`.
    Rgb([u8; 3]),
}

impl LightColor {
    /// The RGB colour, or an error naming the value.
    pub fn rgb(&self) -> Result<[u8; 3], String> {
        match self {
            Self::Rgb(c) => Ok(*c),
            Self::Named(n) => match n.as_str() {
                "purple" => Ok([160, 32, 240]),
                "cyan" => Ok([0, 255, 255]),
                o => Err(format!(
                    "color `{o}`: use purple, cyan or an [r, g, b] list"
                )),
            },
        }
    }
}

fn d_scale() -> f32 {
    1.0
}

/// One perturbation of a suite (the YAML entry, `kind` plus its parameters).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Perturbation {
    /// [`brightness`] by `20·s·scale`.
    Brightness {
        /// Strength multiplier (negative darkens).
        #[serde(default = "d_scale")]
        scale: f32,
    },
    /// [`gamma`] γ = `1 + 0.25·s·scale`.
    Gamma {
        /// Strength multiplier.
        #[serde(default = "d_scale")]
        scale: f32,
    },
    /// [`color_temperature`] t = `0.06·s·scale`.
    ColorTemperature {
        /// Strength multiplier (negative: cooler).
        #[serde(default = "d_scale")]
        scale: f32,
    },
    /// [`colored_light`] of `color`, α = `0.15·s·scale`.
    ColoredLight {
        /// `purple`, `cyan` or `[r, g, b]`.
        color: LightColor,
        /// Strength multiplier.
        #[serde(default = "d_scale")]
        scale: f32,
    },
    /// [`gaussian_noise`] σ = `6·s·scale`.
    GaussianNoise {
        /// Strength multiplier.
        #[serde(default = "d_scale")]
        scale: f32,
    },
    /// [`salt_and_pepper`] fraction `0.02·s·scale`.
    SaltAndPepper {
        /// Strength multiplier.
        #[serde(default = "d_scale")]
        scale: f32,
    },
    /// [`blur`] σ = `0.6·s·scale` px.
    Blur {
        /// Strength multiplier.
        #[serde(default = "d_scale")]
        scale: f32,
    },
    /// [`jpeg`] quality `100 − 18·s·scale`.
    Jpeg {
        /// Strength multiplier.
        #[serde(default = "d_scale")]
        scale: f32,
    },
    /// [`shift`] by `round(0.03·s·scale·side)` px in a random direction.
    Shift {
        /// Strength multiplier.
        #[serde(default = "d_scale")]
        scale: f32,
    },
    /// [`rotate`] by `±2·s·scale` degrees.
    Rotate {
        /// Strength multiplier.
        #[serde(default = "d_scale")]
        scale: f32,
    },
    /// [`zoom`] by `1 + 0.05·s·scale`.
    Zoom {
        /// Strength multiplier.
        #[serde(default = "d_scale")]
        scale: f32,
    },
    /// [`hue`] rotation by `12·s·scale` degrees.
    Hue {
        /// Strength multiplier.
        #[serde(default = "d_scale")]
        scale: f32,
    },
    /// [`saturation`] towards grey by `0.18·s·scale`.
    Saturation {
        /// Strength multiplier (negative: more saturated).
        #[serde(default = "d_scale")]
        scale: f32,
    },
    /// The instruction replaced by a paraphrase of its task from `file` (YAML or JSON: task
    /// string → list of paraphrases, mildest first; level s takes entry s, or the last).
    Paraphrase {
        /// The paraphrase file (relative paths: to the suite file).
        file: PathBuf,
    },
}

/// `StdRng` seed of one perturbed frame: the first 8 bytes of
/// `SHA-256("seed/episode/frame/camera/kind")`. The severity is not part of it, so the levels
/// of one cell share their random draws and differ only in strength.
pub fn perturbation_seed(seed: u64, episode: usize, frame: usize, camera: &str, kind: &str) -> u64 {
    let h =
        crate::util::sha256_bytes(format!("{seed}/{episode}/{frame}/{camera}/{kind}").as_bytes());
    u64::from_str_radix(&h[..16], 16).expect("hex")
}

impl Perturbation {
    /// A short name: the kind, plus the colour of a coloured light.
    pub fn name(&self) -> String {
        match self {
            Self::ColoredLight { color, .. } => match color {
                LightColor::Named(n) => format!("colored_light_{n}"),
                LightColor::Rgb([r, g, b]) => format!("colored_light_{r}_{g}_{b}"),
            },
            o => {
                let v = serde_json::to_value(o).expect("serialises");
                v["kind"].as_str().unwrap_or("?").to_string()
            }
        }
    }

    /// Whether it changes the instruction (and leaves the images alone).
    pub fn is_language(&self) -> bool {
        matches!(self, Self::Paraphrase { .. })
    }

    /// Checks of the parameters (`key` names the entry in errors).
    pub fn validate(&self, key: &str) -> Result<(), String> {
        if let Self::ColoredLight { color, .. } = self {
            color.rgb().map_err(|e| format!("{key}: {e}"))?;
        }
        let scale = match self {
            Self::Paraphrase { .. } => 1.0,
            Self::Brightness { scale }
            | Self::Gamma { scale }
            | Self::ColorTemperature { scale }
            | Self::ColoredLight { scale, .. }
            | Self::GaussianNoise { scale }
            | Self::SaltAndPepper { scale }
            | Self::Blur { scale }
            | Self::Jpeg { scale }
            | Self::Shift { scale }
            | Self::Rotate { scale }
            | Self::Zoom { scale }
            | Self::Hue { scale }
            | Self::Saturation { scale } => *scale,
        };
        if !scale.is_finite() {
            return Err(format!("{key}.scale: {scale} is not a finite number"));
        }
        Ok(())
    }

    /// The image at `severity` (1..=5). `rng` must be seeded with [`perturbation_seed`] of
    /// the frame; a language perturbation returns the image unchanged.
    pub fn apply_image(&self, img: &RgbImage, severity: u8, rng: &mut StdRng) -> RgbImage {
        let s = f32::from(severity);
        let side = img.width().min(img.height()) as f32;
        match self {
            Self::Brightness { scale } => brightness(img, 20.0 * s * scale),
            Self::Gamma { scale } => gamma(img, (1.0 + 0.25 * s * scale).max(0.05)),
            Self::ColorTemperature { scale } => color_temperature(img, 0.06 * s * scale),
            Self::ColoredLight { color, scale } => colored_light(
                img,
                color.rgb().unwrap_or([255, 255, 255]),
                0.15 * s * scale,
            ),
            Self::GaussianNoise { scale } => gaussian_noise(img, 6.0 * s * scale, rng),
            Self::SaltAndPepper { scale } => salt_and_pepper(img, 0.02 * s * scale, rng),
            Self::Blur { scale } => blur(img, 0.6 * s * scale),
            Self::Jpeg { scale } => jpeg(img, (100.0 - 18.0 * s * scale).clamp(1.0, 100.0) as u8),
            Self::Shift { scale } => {
                let d = (0.03 * s * scale * side).round();
                let a = rng.gen::<f32>() * std::f32::consts::TAU;
                shift(
                    img,
                    (d * a.cos()).round() as i32,
                    (d * a.sin()).round() as i32,
                )
            }
            Self::Rotate { scale } => {
                let sign = if rng.gen::<bool>() { 1.0 } else { -1.0 };
                rotate(img, sign * 2.0 * s * scale)
            }
            Self::Zoom { scale } => zoom(img, 1.0 + 0.05 * s * scale),
            Self::Hue { scale } => hue(img, 12.0 * s * scale),
            Self::Saturation { scale } => saturation(img, 0.18 * s * scale),
            Self::Paraphrase { .. } => img.clone(),
        }
    }
}

/// Paraphrases of task strings (a [`Perturbation::Paraphrase`] file): task → list, mildest
/// first.
#[derive(Debug, Clone, Default)]
pub struct Paraphrases {
    file: PathBuf,
    map: BTreeMap<String, Vec<String>>,
}

impl Paraphrases {
    /// Read a YAML (or JSON) mapping `task: [paraphrase, ...]`.
    pub fn read(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let map: BTreeMap<String, Vec<String>> = serde_yaml::from_str(&text).map_err(|e| {
            format!(
                "{}: {e} (expected a mapping `task string: [paraphrase, ...]`)",
                path.display()
            )
        })?;
        if let Some((t, _)) = map.iter().find(|(_, v)| v.is_empty()) {
            return Err(format!("{}: task {t:?} has no paraphrases", path.display()));
        }
        Ok(Self {
            file: path.to_path_buf(),
            map,
        })
    }

    /// Paraphrase `severity` (1-based; the last one past the end) of `task`, or an error
    /// naming the task and the file.
    pub fn get(&self, task: &str, severity: u8) -> Result<&str, String> {
        let v = self.map.get(task).ok_or_else(|| {
            format!(
                "{}: no paraphrases of the task {task:?}; add `{task:?}: [...]` (tasks listed: {:?})",
                self.file.display(),
                self.map.keys().collect::<Vec<_>>()
            )
        })?;
        let i = (usize::from(severity.max(1)) - 1).min(v.len() - 1);
        Ok(&v[i])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn grey(v: u8) -> RgbImage {
        RgbImage::from_pixel(32, 32, Rgb([v; 3]))
    }

    fn mean(img: &RgbImage) -> f64 {
        let s: u64 = img.as_raw().iter().map(|&v| u64::from(v)).sum();
        s as f64 / img.as_raw().len() as f64
    }

    fn gradient() -> RgbImage {
        RgbImage::from_fn(32, 24, |x, y| Rgb([(x * 8) as u8, (y * 10) as u8, 128]))
    }

    fn rng() -> StdRng {
        StdRng::seed_from_u64(perturbation_seed(0, 1, 2, "cam", "test"))
    }

    #[test]
    fn brightness_raises_the_mean_by_the_stated_amount() {
        let img = grey(100);
        assert_eq!(mean(&brightness(&img, 40.0)), 140.0);
        assert_eq!(mean(&brightness(&img, -30.0)), 70.0);
        assert_eq!(mean(&brightness(&grey(250), 20.0)), 255.0); // clamped
                                                                // the suite's level s adds 20·s
        let p = Perturbation::Brightness { scale: 1.0 };
        assert_eq!(mean(&p.apply_image(&img, 3, &mut rng())), 160.0);
    }

    #[test]
    fn gamma_follows_the_power_law() {
        let out = gamma(&grey(128), 2.0);
        let want = (255.0 * (128.0f32 / 255.0).powi(2)).round() as u8;
        assert_eq!(out.get_pixel(0, 0).0, [want; 3]); // 64
        assert_eq!(gamma(&grey(255), 2.0).get_pixel(0, 0).0, [255; 3]);
        assert_eq!(gamma(&grey(0), 2.0).get_pixel(0, 0).0, [0; 3]);
    }

    #[test]
    fn color_temperature_warms_red_and_cools_blue() {
        let out = color_temperature(&grey(100), 0.2);
        assert_eq!(out.get_pixel(3, 3).0, [120, 100, 80]);
        let out = color_temperature(&grey(100), -0.2);
        assert_eq!(out.get_pixel(3, 3).0, [80, 100, 120]);
    }

    #[test]
    fn purple_and_cyan_light_remove_the_stated_channel() {
        let white = grey(200);
        let purple = LightColor::Named("purple".into()).rgb().unwrap();
        let cyan = LightColor::Named("cyan".into()).rgb().unwrap();
        // full strength: channel × c/255
        let p = colored_light(&white, purple, 1.0).get_pixel(0, 0).0;
        assert_eq!(p, [125, 25, 188]); // 200·160/255, 200·32/255, 200·240/255
        let c = colored_light(&white, cyan, 1.0).get_pixel(0, 0).0;
        assert_eq!(c, [0, 200, 200]);
        // half strength: 1 − α + α·c/255
        let c = colored_light(&white, cyan, 0.5).get_pixel(0, 0).0;
        assert_eq!(c, [100, 200, 200]);
        assert!(LightColor::Named("pink".into())
            .rgb()
            .unwrap_err()
            .contains("pink"));
    }

    #[test]
    fn gaussian_noise_has_the_stated_sigma_and_is_seeded() {
        let img = RgbImage::from_pixel(64, 64, Rgb([128; 3]));
        let out = gaussian_noise(&img, 10.0, &mut rng());
        let d: Vec<f64> = out.as_raw().iter().map(|&v| f64::from(v) - 128.0).collect();
        let m = d.iter().sum::<f64>() / d.len() as f64;
        let sd = (d.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / d.len() as f64).sqrt();
        assert!(m.abs() < 0.6, "mean {m}");
        assert!((sd - 10.0).abs() < 0.5, "sd {sd}");
        // same seed → same pixels; another frame → other pixels
        assert_eq!(out, gaussian_noise(&img, 10.0, &mut rng()));
        let mut r2 = StdRng::seed_from_u64(perturbation_seed(0, 1, 3, "cam", "test"));
        assert_ne!(out, gaussian_noise(&img, 10.0, &mut r2));
    }

    #[test]
    fn salt_and_pepper_sets_the_stated_fraction() {
        let img = grey(128);
        let out = salt_and_pepper(&img, 0.1, &mut rng());
        let n = 32 * 32;
        let changed = out.pixels().filter(|p| p.0 != [128; 3]).count();
        assert_eq!(changed, (0.1f32 * n as f32).round() as usize); // 102
        assert!(out
            .pixels()
            .all(|p| p.0 == [128; 3] || p.0 == [0; 3] || p.0 == [255; 3]));
        let white = out.pixels().filter(|p| p.0 == [255; 3]).count();
        assert!(white > 25 && white < 77, "{white} white of {changed}");
    }

    #[test]
    fn blur_spreads_a_point_and_keeps_flat_areas() {
        let mut img = grey(0);
        img.put_pixel(16, 16, Rgb([255; 3]));
        let out = blur(&img, 1.0);
        assert!(out.get_pixel(16, 16).0[0] < 255);
        assert!(out.get_pixel(17, 16).0[0] > 0 && out.get_pixel(16, 15).0[0] > 0);
        assert_eq!(blur(&grey(90), 2.0).get_pixel(5, 5).0, [90; 3]);
        assert_eq!(blur(&img, 0.0), img);
    }

    #[test]
    fn jpeg_artefacts_grow_as_quality_falls() {
        let img = gradient();
        let err = |q: u8| {
            let out = jpeg(&img, q);
            assert_eq!(out.dimensions(), img.dimensions());
            img.as_raw()
                .iter()
                .zip(out.as_raw())
                .map(|(&a, &b)| (f64::from(a) - f64::from(b)).abs())
                .sum::<f64>()
                / img.as_raw().len() as f64
        };
        let (e90, e10) = (err(90), err(10));
        assert!(e90 > 0.0, "a JPEG round trip changes pixels");
        assert!(e10 > e90 * 2.0, "quality 10: {e10}, quality 90: {e90}");
    }

    #[test]
    fn shift_moves_a_known_pixel() {
        let mut img = grey(0);
        img.put_pixel(10, 12, Rgb([255, 0, 0]));
        let out = shift(&img, 3, -2);
        assert_eq!(out.get_pixel(13, 10).0, [255, 0, 0]);
        assert_eq!(out.get_pixel(10, 12).0, [0, 0, 0]);
        // the suite's level: round(0.03·s·side) pixels in some direction, same for the same seed
        let p = Perturbation::Shift { scale: 1.0 };
        let a = p.apply_image(&img, 5, &mut rng());
        assert_eq!(a, p.apply_image(&img, 5, &mut rng()));
        let (x, y) = a
            .enumerate_pixels()
            .find(|(_, _, q)| q.0 == [255, 0, 0])
            .map(|(x, y, _)| (x as f32, y as f32))
            .unwrap();
        let d = ((x - 10.0).powi(2) + (y - 12.0).powi(2)).sqrt();
        assert!(
            (d - 5.0).abs() < 1.0,
            "moved {d} px, stated round(0.15·32) = 5"
        );
    }

    #[test]
    fn rotate_turns_a_known_pixel_about_the_centre() {
        // 31×31: centre (15, 15); a pixel 10 to the right goes 10 up at +90° (counter-clockwise)
        let mut img = RgbImage::from_pixel(31, 31, Rgb([0; 3]));
        img.put_pixel(25, 15, Rgb([0, 255, 0]));
        let out = rotate(&img, 90.0);
        assert_eq!(out.get_pixel(15, 5).0, [0, 255, 0]);
        assert_eq!(out.get_pixel(25, 15).0, [0, 0, 0]);
        assert_eq!(rotate(&img, 0.0), img);
    }

    #[test]
    fn zoom_keeps_the_centre_and_pushes_pixels_outwards() {
        let mut img = RgbImage::from_pixel(33, 33, Rgb([0; 3]));
        img.put_pixel(16, 16, Rgb([9, 9, 9]));
        img.put_pixel(20, 16, Rgb([200, 0, 0])); // 4 right of the centre
        let out = zoom(&img, 2.0);
        assert_eq!(out.get_pixel(16, 16).0, [9, 9, 9]);
        assert_eq!(out.get_pixel(24, 16).0, [200, 0, 0]); // 8 right
        assert_eq!(zoom(&img, 1.0), img);
    }

    #[test]
    fn hue_rotates_red_to_green_and_saturation_greys() {
        let red = RgbImage::from_pixel(4, 4, Rgb([255, 0, 0]));
        assert_eq!(hue(&red, 120.0).get_pixel(0, 0).0, [0, 255, 0]);
        assert_eq!(hue(&red, 240.0).get_pixel(0, 0).0, [0, 0, 255]);
        assert_eq!(hue(&grey(77), 90.0).get_pixel(0, 0).0, [77; 3]);
        let l = (0.299f32 * 255.0).round() as u8; // luma of pure red: 76
        assert_eq!(saturation(&red, 1.0).get_pixel(0, 0).0, [l; 3]);
        assert_eq!(saturation(&red, 0.5).get_pixel(0, 0).0, [166, 38, 38]);
        assert_eq!(saturation(&grey(77), 0.9).get_pixel(0, 0).0, [77; 3]);
    }

    #[test]
    fn severities_are_monotone_in_strength() {
        let img = gradient();
        let dist = |a: &RgbImage| -> f64 {
            img.as_raw()
                .iter()
                .zip(a.as_raw())
                .map(|(&x, &y)| (f64::from(x) - f64::from(y)).abs())
                .sum()
        };
        for p in [
            Perturbation::Brightness { scale: 1.0 },
            Perturbation::Gamma { scale: 1.0 },
            Perturbation::ColorTemperature { scale: 1.0 },
            Perturbation::ColoredLight {
                color: LightColor::Named("purple".into()),
                scale: 1.0,
            },
            Perturbation::GaussianNoise { scale: 1.0 },
            Perturbation::SaltAndPepper { scale: 1.0 },
            Perturbation::Saturation { scale: 1.0 },
            Perturbation::Jpeg { scale: 1.0 },
        ] {
            let d: Vec<f64> = SEVERITIES
                .map(|s| dist(&p.apply_image(&img, s, &mut rng())))
                .collect();
            assert!(d[0] > 0.0, "{}: level 1 changes nothing", p.name());
            assert!(d[4] > d[0], "{}: {d:?}", p.name());
        }
    }

    #[test]
    fn paraphrases_by_level_and_missing_tasks_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("p.yaml");
        std::fs::write(
            &f,
            "push the puck: [shove the puck, move the hockey disc]\n",
        )
        .unwrap();
        let p = Paraphrases::read(&f).unwrap();
        assert_eq!(p.get("push the puck", 1).unwrap(), "shove the puck");
        assert_eq!(p.get("push the puck", 5).unwrap(), "move the hockey disc");
        let e = p.get("open the door", 1).unwrap_err();
        assert!(
            e.contains("\"open the door\"") && e.contains("p.yaml"),
            "{e}"
        );
        assert_eq!(
            Perturbation::ColoredLight {
                color: LightColor::Named("cyan".into()),
                scale: 1.0
            }
            .name(),
            "colored_light_cyan"
        );
        assert_eq!(Perturbation::Jpeg { scale: 1.0 }.name(), "jpeg");
    }
}
