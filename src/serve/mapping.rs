//! Which observation keys feed which model input: cameras, proprio state and the prompt.
//!
//! openpi clients name their keys after the harness (`observation/image`,
//! `observation/wrist_image`, `observation/state`, `prompt` for LIBERO; nested `images/cam_high`
//! for ALOHA), while a checkpoint names its cameras after its dataset
//! (`observation.images.corner`). [`ObsMapping`] joins the two; [`ObsMapping::extract`] checks an
//! observation against it and says which key is missing or mis-shaped, and what it expected.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use super::codec::{DType, Item, NdArray, Observation};

/// A request that does not fit the mapping (sent to the client in the error frame).
#[derive(Debug, thiserror::Error)]
pub enum MappingError {
    /// A key the mapping needs is absent.
    #[error("the observation has no key `{key}` ({role}); it has: {present}. Send `{key}`, or map {role} onto one of the keys you send (see docs/serve.md)")]
    Missing {
        /// The observation key.
        key: String,
        /// What it feeds ("camera observation.images.corner", "state", "prompt").
        role: String,
        /// The keys the observation does have.
        present: String,
    },
    /// A key is there but has the wrong type, shape or dtype.
    #[error("`{key}` ({role}): expected {expected}, got {got}")]
    BadValue {
        /// The observation key.
        key: String,
        /// What it feeds.
        role: String,
        /// What was expected.
        expected: String,
        /// What was received.
        got: String,
    },
    /// The mapping itself is unusable (bad YAML, unknown camera, ...).
    #[error("serve mapping: {0}")]
    Config(String),
}

/// Where each model input comes from in an openpi observation.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObsMapping {
    /// Model camera key → observation key (e.g. `observation.images.corner` → `observation/image`).
    pub images: BTreeMap<String, String>,
    /// Observation keys whose values are concatenated, in this order, into the proprio state.
    #[serde(default = "default_state")]
    pub state: Vec<String>,
    /// The observation key of the language instruction.
    #[serde(default = "default_prompt_key")]
    pub prompt: String,
    /// Used when the observation has no prompt key; `None` makes a missing prompt an error.
    #[serde(default)]
    pub default_prompt: Option<String>,
}

fn default_state() -> Vec<String> {
    vec!["observation/state".into()]
}

fn default_prompt_key() -> String {
    "prompt".into()
}

/// The model inputs pulled out of one observation.
#[derive(Debug, Clone, PartialEq)]
pub struct MappedObs {
    /// Model camera key → RGB image (as sent; the policy does its own resizing).
    pub images: BTreeMap<String, image::RgbImage>,
    /// The proprio state, concatenated from the mapped keys, as f32.
    pub state: Vec<f32>,
    /// The language instruction.
    pub prompt: String,
}

/// The keys openpi's LIBERO client sends for its two cameras, in order.
pub const LIBERO_IMAGE_KEYS: [&str; 2] = ["observation/image", "observation/wrist_image"];

impl ObsMapping {
    /// openpi's LIBERO client: the model's first camera ← `observation/image`, the second ←
    /// `observation/wrist_image`; state ← `observation/state`; prompt ← `prompt`.
    pub fn libero(cameras: &[String]) -> Result<Self, MappingError> {
        if cameras.len() > LIBERO_IMAGE_KEYS.len() {
            return Err(MappingError::Config(format!(
                "the checkpoint has {} cameras ({}), LIBERO's client sends 2; map each with \
                 --image CAMERA=KEY or a --mapping file",
                cameras.len(),
                cameras.join(", ")
            )));
        }
        Ok(ObsMapping {
            images: cameras
                .iter()
                .zip(LIBERO_IMAGE_KEYS)
                .map(|(c, k)| (c.clone(), k.to_string()))
                .collect(),
            state: default_state(),
            prompt: default_prompt_key(),
            default_prompt: None,
        })
    }

    /// Read a mapping from YAML (the `ObsMapping` fields; see docs/serve.md).
    pub fn from_yaml_file(path: &Path) -> Result<Self, MappingError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| MappingError::Config(format!("reading {}: {e}", path.display())))?;
        serde_yaml::from_str(&text)
            .map_err(|e| MappingError::Config(format!("parsing {}: {e}", path.display())))
    }

    /// Check the mapping against the model: every model camera is mapped, no unknown camera.
    pub fn validate(&self, cameras: &[String]) -> Result<(), MappingError> {
        for cam in self.images.keys() {
            if !cameras.contains(cam) {
                return Err(MappingError::Config(format!(
                    "camera `{cam}` is not one of the checkpoint's cameras ({})",
                    cameras.join(", ")
                )));
            }
        }
        for cam in cameras {
            if !self.images.contains_key(cam) {
                return Err(MappingError::Config(format!(
                    "the checkpoint's camera `{cam}` has no observation key; add \
                     --image {cam}=KEY (or `images: {{{cam}: KEY}}` in the mapping file)"
                )));
            }
        }
        if self.state.is_empty() {
            return Err(MappingError::Config(
                "no state keys; give at least one (e.g. observation/state)".into(),
            ));
        }
        Ok(())
    }

    /// Pull the model inputs out of `obs`; `state_dim` is the length the model expects.
    pub fn extract(&self, obs: &Observation, state_dim: usize) -> Result<MappedObs, MappingError> {
        let mut images = BTreeMap::new();
        for (cam, key) in &self.images {
            let role = format!("camera {cam}");
            let item = lookup(obs, key).ok_or_else(|| missing(obs, key, &role))?;
            images.insert(cam.clone(), to_rgb(item, key, &role)?);
        }
        let mut state = Vec::new();
        for key in &self.state {
            let item = lookup(obs, key).ok_or_else(|| missing(obs, key, "state"))?;
            match item {
                // Not converted when it alone is longer than the state (it may be megabytes).
                Item::Array(a) if a.shape().len() <= 1 && a.len() > state_dim => {
                    return Err(bad(
                        key,
                        "state",
                        format!("at most {state_dim} values (the checkpoint's state dim)"),
                        format!("{} values", a.len()),
                    ))
                }
                Item::Array(a) if a.shape().len() <= 1 => state.extend(a.to_f32_vec()),
                Item::Plain(v) if v.as_f64().is_some() => state.push(v.as_f64().unwrap() as f32),
                other => {
                    return Err(bad(
                        key,
                        "state",
                        "a 1-d numeric array".into(),
                        other.describe(),
                    ))
                }
            }
        }
        if state.len() != state_dim {
            let keys = self.state.join(" + ");
            return Err(bad(
                &keys,
                "state",
                format!("{state_dim} values (the checkpoint's state dim)"),
                format!("{} values", state.len()),
            ));
        }
        let prompt = match lookup(obs, &self.prompt) {
            Some(item) => item
                .as_str()
                .ok_or_else(|| bad(&self.prompt, "prompt", "a str".into(), item.describe()))?
                .to_string(),
            None => match &self.default_prompt {
                Some(p) => p.clone(),
                None => return Err(missing(obs, &self.prompt, "prompt")),
            },
        };
        Ok(MappedObs {
            images,
            state,
            prompt,
        })
    }
}

/// Find `key` in `obs`: first as a literal top-level key (LIBERO's `observation/image`), then
/// as a `/`-separated path through nested maps (ALOHA's `images/cam_high`).
pub fn lookup<'a>(obs: &'a Observation, key: &str) -> Option<&'a Item> {
    if let Some(item) = obs.get(key) {
        return Some(item);
    }
    let mut parts = key.split('/');
    let mut cur = obs.get(parts.next()?)?;
    for p in parts {
        match cur {
            Item::Map(m) => cur = m.get(p)?,
            _ => return None,
        }
    }
    Some(cur)
}

fn missing(obs: &Observation, key: &str, role: &str) -> MappingError {
    let present = obs
        .keys()
        .map(|k| format!("`{k}`"))
        .collect::<Vec<_>>()
        .join(", ");
    MappingError::Missing {
        key: key.to_string(),
        role: role.to_string(),
        present: if present.is_empty() {
            "nothing".into()
        } else {
            present
        },
    }
}

fn bad(key: &str, role: &str, expected: String, got: String) -> MappingError {
    MappingError::BadValue {
        key: key.to_string(),
        role: role.to_string(),
        expected,
        got,
    }
}

const IMAGE_EXPECTED: &str =
    "an RGB image array [H, W, 3] (HWC) or [3, H, W] (CHW), uint8 or float in [0, 1]";

/// How far outside [0, 1] a float pixel may be (rounding of a resize or a normalisation).
const FLOAT_SLACK: f32 = 1e-3;

/// Convert an HWC or CHW, uint8 or float-in-[0, 1] array into an RGB image. Float images with
/// NaN/inf or values outside [0, 1] (beyond [`FLOAT_SLACK`]) are refused, not clamped.
fn to_rgb(item: &Item, key: &str, role: &str) -> Result<image::RgbImage, MappingError> {
    let err = |got: String| bad(key, role, IMAGE_EXPECTED.into(), got);
    let a: &NdArray = item.as_array().ok_or_else(|| err(item.describe()))?;
    let shape = a.shape();
    let (h, w, chw) = match *shape {
        [h, w, 3] => (h, w, false),
        [3, h, w] => (h, w, true),
        _ => return Err(err(item.describe())),
    };
    if h == 0 || w == 0 {
        return Err(err(item.describe()));
    }
    let bytes: Vec<u8> = match a.dtype() {
        DType::U8 => a.data().to_vec(),
        DType::F16 | DType::F32 | DType::F64 => {
            let vals = a.to_f32_vec();
            // refused, not clamped: NaN/inf pixels, and 0–255 values sent as floats
            if let Some(i) = vals.iter().position(|v| !v.is_finite()) {
                return Err(err(format!(
                    "{} holding {} at flat index {i}",
                    item.describe(),
                    vals[i]
                )));
            }
            let (lo, hi) = vals
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| {
                    (l.min(v), h.max(v))
                });
            if lo < -FLOAT_SLACK || hi > 1.0 + FLOAT_SLACK {
                return Err(err(format!(
                    "{} with values in [{lo}, {hi}] (0–255 pixels must be sent as uint8, or \
                     divided by 255)",
                    item.describe()
                )));
            }
            vals.into_iter()
                .map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8)
                .collect()
        }
        _ => return Err(err(item.describe())),
    };
    let hwc = if chw {
        let plane = h * w;
        let mut out = vec![0u8; plane * 3];
        for c in 0..3 {
            for i in 0..plane {
                out[i * 3 + c] = bytes[c * plane + i];
            }
        }
        out
    } else {
        bytes
    };
    image::RgbImage::from_raw(w as u32, h as u32, hwc).ok_or_else(|| err(item.describe()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cams() -> Vec<String> {
        vec![
            "observation.images.corner".into(),
            "observation.images.wrist".into(),
        ]
    }

    fn obs_with(image: NdArray) -> Observation {
        let mut obs = Observation::new();
        obs.insert("observation/image".into(), Item::Array(image.clone()));
        obs.insert("observation/wrist_image".into(), Item::Array(image));
        let state: Vec<u8> = [1.0f64, 2.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        obs.insert(
            "observation/state".into(),
            Item::Array(NdArray::new(DType::F64, vec![2], state).unwrap()),
        );
        obs.insert("prompt".into(), Item::Plain(rmpv::Value::from("pick")));
        obs
    }

    #[test]
    fn libero_default_maps_cameras_in_order_and_converts_hwc_and_chw() {
        let m = ObsMapping::libero(&cams()).unwrap();
        m.validate(&cams()).unwrap();
        assert_eq!(
            m.images["observation.images.wrist"],
            "observation/wrist_image"
        );
        // [2, 2, 3] HWC uint8: pixel (y, x) has channels (10y + x, 100, 200).
        let mut hwc = Vec::new();
        for y in 0..2u8 {
            for x in 0..2u8 {
                hwc.extend([10 * y + x, 100, 200]);
            }
        }
        let got = m
            .extract(
                &obs_with(NdArray::new(DType::U8, vec![2, 2, 3], hwc.clone()).unwrap()),
                2,
            )
            .unwrap();
        let img = &got.images["observation.images.corner"];
        assert_eq!(img.get_pixel(1, 1).0, [11, 100, 200]);
        assert_eq!(got.state, vec![1.0, 2.0]);
        assert_eq!(got.prompt, "pick");
        // The same image as CHW float in [0, 1].
        let mut chw = vec![0f32; 12];
        for (i, px) in hwc.chunks(3).enumerate() {
            for c in 0..3 {
                chw[c * 4 + i] = f32::from(px[c]) / 255.0;
            }
        }
        let got2 = m
            .extract(
                &obs_with(NdArray::from_f32(vec![3, 2, 2], &chw).unwrap()),
                2,
            )
            .unwrap();
        assert_eq!(got2.images, got.images);
    }

    #[test]
    fn float_images_with_nan_or_0_255_values_are_refused_not_clamped() {
        let m = ObsMapping::libero(&cams()).unwrap();
        let mut px = vec![0.5f32; 12];
        px[7] = f32::NAN;
        let err = m
            .extract(&obs_with(NdArray::from_f32(vec![2, 2, 3], &px).unwrap()), 2)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("`observation/image`") && err.contains("NaN at flat index 7"),
            "{err}"
        );
        let px: Vec<f32> = (0..12).map(|i| (i * 20) as f32).collect();
        let err = m
            .extract(&obs_with(NdArray::from_f32(vec![2, 2, 3], &px).unwrap()), 2)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("values in [0, 220]") && err.contains("sent as uint8"),
            "{err}"
        );
        // [0, 1] within the slack is accepted
        let px = vec![1.0005f32; 12];
        m.extract(&obs_with(NdArray::from_f32(vec![2, 2, 3], &px).unwrap()), 2)
            .unwrap();
    }

    #[test]
    fn errors_name_the_key_and_the_expected_shape() {
        let m = ObsMapping::libero(&cams()).unwrap();
        let gray = NdArray::new(DType::U8, vec![2, 2], vec![0; 4]).unwrap();
        let err = m.extract(&obs_with(gray), 2).unwrap_err().to_string();
        assert!(
            err.contains("`observation/image`")
                && err.contains("[H, W, 3]")
                && err.contains("[2, 2]"),
            "{err}"
        );
        let img = NdArray::new(DType::U8, vec![1, 1, 3], vec![0; 3]).unwrap();
        let err = m
            .extract(&obs_with(img.clone()), 8)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("8 values") && err.contains("got 2 values"),
            "{err}"
        );
        let mut obs = obs_with(img);
        obs.remove("prompt");
        let err = m.extract(&obs, 2).unwrap_err().to_string();
        assert!(
            err.contains("no key `prompt`") && err.contains("`observation/state`"),
            "{err}"
        );
    }

    #[test]
    fn nested_keys_and_yaml_and_validation() {
        let yaml = "images:\n  observation.images.corner: images/cam_high\n  observation.images.wrist: images/cam_wrist\nstate: [state]\ndefault_prompt: do it\n";
        let m: ObsMapping = serde_yaml::from_str(yaml).unwrap();
        m.validate(&cams()).unwrap();
        let img = Item::Array(NdArray::new(DType::U8, vec![3, 1, 1], vec![1, 2, 3]).unwrap());
        let mut nested = BTreeMap::new();
        nested.insert("cam_high".to_string(), img.clone());
        nested.insert("cam_wrist".to_string(), img);
        let mut obs = Observation::new();
        obs.insert("images".into(), Item::Map(nested));
        obs.insert(
            "state".into(),
            Item::Array(NdArray::from_f32(vec![1], &[0.5]).unwrap()),
        );
        let got = m.extract(&obs, 1).unwrap();
        assert_eq!(got.prompt, "do it");
        assert_eq!(
            got.images["observation.images.wrist"].get_pixel(0, 0).0,
            [1, 2, 3]
        );
        assert!(serde_yaml::from_str::<ObsMapping>("images: {}\nstat: [x]\n").is_err());
        let err = ObsMapping::libero(&cams()[..1])
            .unwrap()
            .validate(&cams())
            .unwrap_err();
        assert!(
            err.to_string()
                .contains("--image observation.images.wrist=KEY"),
            "{err}"
        );
        let three: Vec<String> = vec!["a".into(), "b".into(), "c".into()];
        assert!(ObsMapping::libero(&three).is_err());
    }
}
