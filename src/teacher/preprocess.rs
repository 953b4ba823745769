//! DINOv3 image preprocessing, exactly as transformers' `DINOv3ViTImageProcessor` (5.27, the
//! torchvision backend) does it:
//!
//! 1. `x = f32(u8) * f32(rescale_factor)` (a multiply, not a division);
//! 2. resize the float image with torch's antialiased bilinear (`_upsample_bilinear2d_aa`): a
//!    separable PIL-style triangle filter with half-pixel centres, the width first, then the
//!    height, an unchanged axis skipped, nothing rounded or clamped, exact target size;
//! 3. `(x - mean) / std` per channel.
//!
//! Plain Rust over `image::RgbImage`, in parallel over the images.

use std::path::Path;

use candle_core::{Device, Tensor};
use image::RgbImage;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::error::TeacherError;

/// Target size of the resize.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Size {
    /// Output height.
    pub height: usize,
    /// Output width.
    pub width: usize,
}

fn d_true() -> bool {
    true
}
fn d_size() -> Size {
    Size {
        height: 224,
        width: 224,
    }
}
fn d_resample() -> u32 {
    2
}
fn d_rescale() -> f64 {
    1.0 / 255.0
}
fn d_mean() -> [f64; 3] {
    [0.485, 0.456, 0.406]
}
fn d_std() -> [f64; 3] {
    [0.229, 0.224, 0.225]
}

/// `preprocessor_config.json`, with HF's field names and `DINOv3ViTImageProcessor`'s defaults
/// (224×224, bilinear with antialias, rescale 1/255, ImageNet mean/std). Other fields HF
/// writes (`image_processor_type`, ...) are ignored: the class name is not a reliable signal
/// (hub files say `DINOv3ViTImageProcessorFast`, the same class).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PreprocessConfig {
    /// Resize to `size`.
    #[serde(default = "d_true")]
    pub do_resize: bool,
    /// Exact output size (no aspect-ratio keeping, no crop).
    #[serde(default = "d_size")]
    pub size: Size,
    /// PIL resample code; only 2 (bilinear, antialiased) is supported.
    #[serde(default = "d_resample")]
    pub resample: u32,
    /// Multiply by `rescale_factor`.
    #[serde(default = "d_true")]
    pub do_rescale: bool,
    /// Usually 1/255.
    #[serde(default = "d_rescale")]
    pub rescale_factor: f64,
    /// Normalise with `image_mean` / `image_std`.
    #[serde(default = "d_true")]
    pub do_normalize: bool,
    /// Per-channel mean (RGB).
    #[serde(default = "d_mean")]
    pub image_mean: [f64; 3],
    /// Per-channel std (RGB).
    #[serde(default = "d_std")]
    pub image_std: [f64; 3],
    /// Must not be true: DINOv3's processor does not crop.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub do_center_crop: Option<bool>,
}

impl Default for PreprocessConfig {
    fn default() -> Self {
        serde_json::from_str("{}").expect("all fields have defaults")
    }
}

impl PreprocessConfig {
    /// Read and validate `preprocessor_config.json`.
    pub fn from_file(path: &Path) -> Result<Self, TeacherError> {
        super::read_json_config(path, "preprocessor_config.json", Self::validate)
    }

    /// Check that the config describes something this implementation reproduces exactly.
    pub fn validate(&self) -> Result<(), String> {
        if self.do_resize && self.resample != 2 {
            let name = match self.resample {
                0 => "nearest",
                1 => "lanczos",
                3 => "bicubic",
                4 => "box",
                5 => "hamming",
                _ => "unknown",
            };
            return Err(format!(
                "resample {} ({name}) is not supported; only 2 (bilinear with antialias, the \
                 DINOv3 default) is implemented: set \"resample\": 2",
                self.resample
            ));
        }
        if self.do_center_crop == Some(true) {
            return Err(
                "do_center_crop is true, but the DINOv3 processor resizes to the exact \
                        size without cropping; set it to false"
                    .into(),
            );
        }
        if self.do_resize && (self.size.height == 0 || self.size.width == 0) {
            return Err(format!("size {:?} must be positive", self.size));
        }
        if self.do_normalize && self.image_std.contains(&0.0) {
            return Err(format!("image_std {:?} contains 0", self.image_std));
        }
        Ok(())
    }

    /// Preprocess one image.
    ///
    /// # Shapes
    /// `img`: H×W RGB -> CHW f32, [3, out_h, out_w] flattened
    pub fn apply_one(&self, img: &RgbImage) -> Vec<f32> {
        let (w, h) = (img.width() as usize, img.height() as usize);
        let r = if self.do_rescale {
            self.rescale_factor as f32
        } else {
            1.0
        };
        let raw = img.as_raw();
        let mut chw = vec![0f32; 3 * h * w];
        for c in 0..3 {
            for (i, px) in chw[c * h * w..(c + 1) * h * w].iter_mut().enumerate() {
                *px = raw[i * 3 + c] as f32 * r;
            }
        }
        let (mut x, mut cur_h, mut cur_w) = (chw, h, w);
        if self.do_resize {
            let (oh, ow) = (self.size.height, self.size.width);
            if ow != cur_w {
                x = resize_width(&x, 3 * cur_h, cur_w, ow);
                cur_w = ow;
            }
            if oh != cur_h {
                x = resize_height(&x, 3, cur_h, cur_w, oh);
                cur_h = oh;
            }
        }
        debug_assert_eq!(x.len(), 3 * cur_h * cur_w);
        if self.do_normalize {
            let plane = cur_h * cur_w;
            for c in 0..3 {
                let (m, s) = (self.image_mean[c] as f32, self.image_std[c] as f32);
                for v in &mut x[c * plane..(c + 1) * plane] {
                    *v = (*v - m) / s;
                }
            }
        }
        x
    }

    /// Preprocess a batch in parallel.
    ///
    /// # Shapes
    /// `images`: B × (H_i×W_i RGB, sizes may differ when resizing) -> [B, 3, H, W] f32 on CPU
    pub fn apply(&self, images: &[RgbImage]) -> Result<Tensor, TeacherError> {
        if images.is_empty() {
            return Err(TeacherError::Input("no images to preprocess".into()));
        }
        let (oh, ow) = if self.do_resize {
            (self.size.height, self.size.width)
        } else {
            let (w0, h0) = images[0].dimensions();
            if let Some((i, im)) = images
                .iter()
                .enumerate()
                .find(|(_, im)| im.dimensions() != (w0, h0))
            {
                return Err(TeacherError::Input(format!(
                    "do_resize is false, so all images must have the same size, but image 0 is \
                     {w0}x{h0} and image {i} is {}x{}",
                    im.width(),
                    im.height()
                )));
            }
            (h0 as usize, w0 as usize)
        };
        if let Some((i, _)) = images
            .iter()
            .enumerate()
            .find(|(_, im)| im.width() == 0 || im.height() == 0)
        {
            return Err(TeacherError::Input(format!(
                "image {i} is empty (0 pixels)"
            )));
        }
        let per: Vec<Vec<f32>> = images.par_iter().map(|im| self.apply_one(im)).collect();
        let data: Vec<f32> = per.concat();
        Ok(Tensor::from_vec(
            data,
            (images.len(), 3, oh, ow),
            &Device::Cpu,
        )?)
    }
}

/// Antialiased triangle-filter taps of one output position: first input index and the
/// normalised weights.
#[derive(Debug, Clone, PartialEq)]
pub struct Taps {
    /// First input index.
    pub start: usize,
    /// Weights of inputs `start..start + weights.len()`.
    pub weights: Vec<f32>,
}

/// torch's `_upsample_bilinear2d_aa` weights for one axis (align_corners=False), in f32 and in
/// torch's operation order.
pub fn aa_taps(in_size: usize, out_size: usize) -> Vec<Taps> {
    let scale = in_size as f32 / out_size as f32;
    let (support, invscale) = if scale >= 1.0 {
        (scale, 1.0 / scale)
    } else {
        (1.0f32, 1.0f32)
    };
    (0..out_size)
        .map(|i| {
            let center = scale * (i as f32 + 0.5);
            // trunc toward zero like a C cast; max/min clamp to the image
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64).max(0) as usize;
            let mut w: Vec<f32> = (xmin..xmax)
                .map(|j| (1.0 - ((j as f32 - center + 0.5) * invscale).abs()).max(0.0))
                .collect();
            let mut total = 0f32;
            for v in &w {
                total += *v;
            }
            if total != 0.0 {
                for v in &mut w {
                    *v /= total;
                }
            }
            Taps {
                start: xmin,
                weights: w,
            }
        })
        .collect()
}

/// Resize the last axis of `rows` rows of `in_w` values to `out_w`.
fn resize_width(x: &[f32], rows: usize, in_w: usize, out_w: usize) -> Vec<f32> {
    let taps = aa_taps(in_w, out_w);
    let mut out = vec![0f32; rows * out_w];
    for (src, dst) in x.chunks(in_w).zip(out.chunks_mut(out_w)) {
        for (o, t) in dst.iter_mut().zip(&taps) {
            let mut acc = 0f32;
            for (j, wj) in t.weights.iter().enumerate() {
                acc += src[t.start + j] * wj;
            }
            *o = acc;
        }
    }
    out
}

/// Resize the middle (height) axis of `[planes, in_h, w]` to `out_h`.
fn resize_height(x: &[f32], planes: usize, in_h: usize, w: usize, out_h: usize) -> Vec<f32> {
    let taps = aa_taps(in_h, out_h);
    let mut out = vec![0f32; planes * out_h * w];
    for (src, dst) in x.chunks(in_h * w).zip(out.chunks_mut(out_h * w)) {
        for (i, t) in taps.iter().enumerate() {
            let orow = &mut dst[i * w..(i + 1) * w];
            for (j, wj) in t.weights.iter().enumerate() {
                let srow = &src[(t.start + j) * w..(t.start + j + 1) * w];
                for (o, s) in orow.iter_mut().zip(srow) {
                    *o += s * wj;
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn taps_sum_to_one_and_identity_upscale_edges() {
        for (i, o) in [(37, 224), (400, 224), (128, 112), (53, 224), (3, 2)] {
            for t in aa_taps(i, o) {
                let s: f32 = t.weights.iter().sum();
                assert!((s - 1.0).abs() < 1e-5, "{i}->{o}: {s}");
                assert!(t.start + t.weights.len() <= i);
            }
        }
        // 2x upscale: first output sits at input 0.25 -> clamped to input 0 only
        let t = aa_taps(2, 4);
        assert_eq!(t[0].start, 0);
        assert_eq!(t[0].weights[0], 1.0);
    }

    #[test]
    fn rejects_unsupported_resample() {
        let cfg = PreprocessConfig {
            resample: 3,
            ..Default::default()
        };
        let e = cfg.validate().unwrap_err();
        assert!(e.contains("resample 3 (bicubic)"), "{e}");
    }

    #[test]
    fn defaults_match_transformers() {
        let c = PreprocessConfig::default();
        assert_eq!(
            c.size,
            Size {
                height: 224,
                width: 224
            }
        );
        assert_eq!(c.resample, 2);
        assert_eq!(c.image_mean, [0.485, 0.456, 0.406]);
        assert!((c.rescale_factor - 1.0 / 255.0).abs() < 1e-15);
    }
}
