//! FastWAM checkpoints: the reference's `torch.save` payload (`FastWAM.save_checkpoint`: a dict
//! with `"mot"` = `MoT.state_dict()`, `"proprio_encoder"`, `"step"`, `"torch_dtype"`) and a
//! safetensors form with the same tensors under `mot.<key>` / `proprio_encoder.<key>`.
//!
//! Unlike the reference (`strict=False`), loading is strict: every missing, unexpected or
//! mis-shaped tensor is an error naming it.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::Path;

use candle_core::pickle::{read_pth_tensor_info, Object, Stack, TensorInfo};
use candle_core::{Device, Tensor};

use crate::wam::{Result, WamError};

/// A loaded checkpoint.
#[derive(Debug)]
pub struct Checkpoint {
    /// Tensors under `mot.<MoT key>` and `proprio_encoder.<key>`.
    pub tensors: HashMap<String, Tensor>,
    /// Training step, when the payload has one.
    pub step: Option<i64>,
    /// The payload's `torch_dtype` string (e.g. `"torch.bfloat16"`), when present.
    pub torch_dtype: Option<String>,
}

fn ck_err(path: &Path, msg: impl Into<String>) -> WamError {
    WamError::Checkpoint {
        path: path.display().to_string(),
        msg: msg.into(),
    }
}

/// Compare tensors against the expected key → shape list; every difference is one line of the
/// error (missing, unexpected, mis-shaped).
pub fn check_strict(
    expected: &BTreeMap<String, Vec<usize>>,
    got: &HashMap<String, Tensor>,
    source: &str,
) -> Result<()> {
    let mut lines = vec![];
    for (k, shape) in expected {
        match got.get(k) {
            None => lines.push(format!("  missing: {k} {shape:?}")),
            Some(t) if t.dims() != shape.as_slice() => lines.push(format!(
                "  mis-shaped: {k} is {:?}, the config expects {shape:?}",
                t.dims()
            )),
            _ => {}
        }
    }
    let mut unexpected: Vec<&String> = got.keys().filter(|k| !expected.contains_key(*k)).collect();
    unexpected.sort();
    for k in unexpected {
        lines.push(format!("  unexpected: {k} {:?}", got[k].dims()));
    }
    if lines.is_empty() {
        return Ok(());
    }
    lines.push(
        "  (check that the model config matches the checkpoint: widths, heads, head dim, layers)"
            .into(),
    );
    Err(WamError::CheckpointMismatch {
        path: source.to_string(),
        details: lines.join("\n"),
    })
}

/// Read a checkpoint: `.pt`/`.pth`/`.bin` as the torch payload, `.safetensors` as named tensors
/// (keys `mot.*`, `proprio_encoder.*`; extra non-model keys are kept and rejected by the strict
/// check).
pub fn read_checkpoint(path: &Path) -> Result<Checkpoint> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    match ext {
        "safetensors" => {
            let tensors = candle_core::safetensors::load(path, &Device::Cpu)
                .map_err(|e| ck_err(path, e.to_string()))?;
            Ok(Checkpoint {
                tensors,
                step: None,
                torch_dtype: None,
            })
        }
        "pt" | "pth" | "bin" => read_payload(path),
        _ => Err(ck_err(
            path,
            "unknown checkpoint extension; use .pt (the reference payload) or .safetensors",
        )),
    }
}

/// Read the reference's `.pt` payload.
pub fn read_payload(path: &Path) -> Result<Checkpoint> {
    let (step, torch_dtype, top_keys) = read_payload_scalars(path)?;
    for need in ["mot", "proprio_encoder"] {
        if !top_keys.iter().any(|k| k == need) {
            return Err(ck_err(
                path,
                format!(
                    "payload has no `{need}` entry (keys: {top_keys:?}); expected FastWAM.save_checkpoint's dict"
                ),
            ));
        }
    }
    let file = std::fs::File::open(path).map_err(|source| WamError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| ck_err(path, format!("not a torch zip archive: {e}")))?;
    let mut tensors = HashMap::new();
    for (key, prefix) in [("mot", "mot."), ("proprio_encoder", "proprio_encoder.")] {
        let infos = read_pth_tensor_info(path, false, Some(key))
            .map_err(|e| ck_err(path, format!("{key}: {e}")))?;
        for info in infos {
            let t = read_storage_tensor(&mut zip, &info)
                .map_err(|e| ck_err(path, format!("{key}.{}: {e}", info.name)))?;
            tensors.insert(format!("{prefix}{}", info.name), t);
        }
    }
    Ok(Checkpoint {
        tensors,
        step,
        torch_dtype,
    })
}

/// One tensor from its storage record, honouring the storage offset and rejecting non-contiguous
/// layouts. All tensors come from one open archive. (candle's `TensorInfo` layout carries the
/// storage offset already converted to bytes.)
fn read_storage_tensor<R: std::io::Read + std::io::Seek>(
    zip: &mut zip::ZipArchive<R>,
    info: &TensorInfo,
) -> std::result::Result<Tensor, String> {
    if !info.layout.is_contiguous() {
        return Err(format!(
            "non-contiguous layout {:?} is not supported",
            info.layout
        ));
    }
    let mut buf = vec![];
    zip.by_name(&info.path)
        .map_err(|e| format!("storage {}: {e}", info.path))?
        .read_to_end(&mut buf)
        .map_err(|e| format!("storage {}: {e}", info.path))?;
    let es = info.dtype.size_in_bytes();
    let start = info.layout.start_offset();
    let end = start + info.layout.shape().elem_count() * es;
    if end > buf.len() {
        return Err(format!(
            "storage {} has {} bytes, the tensor needs bytes {start}..{end}",
            info.path,
            buf.len()
        ));
    }
    Tensor::from_raw_buffer(
        &buf[start..end],
        info.dtype,
        info.layout.dims(),
        &Device::Cpu,
    )
    .map_err(|e| e.to_string())
}

/// `(step, torch_dtype, top-level keys)` from the payload's `data.pkl`.
fn read_payload_scalars(path: &Path) -> Result<(Option<i64>, Option<String>, Vec<String>)> {
    let file = std::fs::File::open(path).map_err(|source| WamError::Io {
        path: path.display().to_string(),
        source,
    })?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| ck_err(path, format!("not a torch zip archive: {e}")))?;
    let name = zip
        .file_names()
        .filter_map(|f| f.ok().map(|f| f.into_owned()))
        .find(|n| n.ends_with("data.pkl"))
        .ok_or_else(|| ck_err(path, "no data.pkl in the archive"))?;
    let mut buf = vec![];
    zip.by_name(&name)
        .map_err(|e| ck_err(path, e.to_string()))?
        .read_to_end(&mut buf)
        .map_err(|e| ck_err(path, e.to_string()))?;
    let mut stack = Stack::empty();
    stack
        .read_loop(&mut std::io::BufReader::new(buf.as_slice()))
        .map_err(|e| ck_err(path, format!("pickle: {e}")))?;
    let obj = stack.finalize().map_err(|e| ck_err(path, e.to_string()))?;
    let Object::Dict(kv) = obj else {
        return Err(ck_err(path, "payload is not a dict"));
    };
    let (mut step, mut dtype, mut keys) = (None, None, vec![]);
    for (k, v) in kv {
        let Object::Unicode(k) = k else { continue };
        match (k.as_str(), v) {
            ("step", Object::Int(i)) => step = Some(i as i64),
            ("step", Object::Long(i)) => step = Some(i),
            ("torch_dtype", Object::Unicode(s)) => dtype = Some(s),
            _ => {}
        }
        keys.push(k);
    }
    Ok((step, dtype, keys))
}

/// Write the tensors as safetensors under the reference's keys (`mot.<MoT key>`,
/// `proprio_encoder.<key>`), written atomically (temp file + rename).
pub fn save_safetensors(tensors: &BTreeMap<String, Tensor>, path: &Path) -> Result<()> {
    let tmp = path.with_extension("safetensors.tmp");
    let map: HashMap<String, Tensor> = tensors
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.to_device(&Device::Cpu)?.contiguous()?)))
        .collect::<Result<_>>()?;
    candle_core::safetensors::save(&map, &tmp).map_err(|e| ck_err(path, e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|source| WamError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// A minimal pickle (protocol 2) writer for the torch payload.
struct Pickle(Vec<u8>);

impl Pickle {
    fn op(&mut self, b: u8) {
        self.0.push(b);
    }
    fn str(&mut self, s: &str) {
        self.0.push(b'X');
        self.0.extend((s.len() as u32).to_le_bytes());
        self.0.extend(s.as_bytes());
    }
    fn global(&mut self, module: &str, name: &str) {
        self.0.push(b'c');
        self.0.extend(format!("{module}\n{name}\n").as_bytes());
    }
    fn int(&mut self, v: i64) {
        if let Ok(i) = i32::try_from(v) {
            self.0.push(b'J');
            self.0.extend(i.to_le_bytes());
        } else {
            self.0.push(0x8a); // LONG1
            self.0.push(8);
            self.0.extend(v.to_le_bytes());
        }
    }
    fn ordered_dict_start(&mut self) {
        self.global("collections", "OrderedDict");
        self.op(b')'); // EMPTY_TUPLE
        self.op(b'R'); // REDUCE
    }
    /// `_rebuild_tensor_v2(persistent storage, 0, size, stride, False, OrderedDict())`.
    fn tensor(&mut self, storage_class: &str, key: &str, dims: &[usize]) {
        self.global("torch._utils", "_rebuild_tensor_v2");
        self.op(b'(');
        self.op(b'(');
        self.str("storage");
        self.global("torch", storage_class);
        self.str(key);
        self.str("cpu");
        self.int(dims.iter().product::<usize>() as i64);
        self.op(b't');
        self.op(b'Q'); // BINPERSID
        self.int(0);
        self.op(b'(');
        for &d in dims {
            self.int(d as i64);
        }
        self.op(b't');
        self.op(b'(');
        let mut stride = vec![1usize; dims.len()];
        for i in (0..dims.len().saturating_sub(1)).rev() {
            stride[i] = stride[i + 1] * dims[i + 1];
        }
        for s in stride {
            self.int(s as i64);
        }
        self.op(b't');
        self.op(0x89); // NEWFALSE
        self.ordered_dict_start();
        self.op(b't');
        self.op(b'R');
    }
}

/// Write the reference's `torch.save` payload (`FastWAM.save_checkpoint`): a dict with `"mot"`
/// (keys without the `mot.` prefix), `"step"`, `"torch_dtype"` and `"proprio_encoder"`, tensors
/// cast to `dtype` (F32 or BF16), in torch's zip layout (stored, 64-byte aligned storages).
/// Written atomically (temp file + rename).
pub fn save_payload(
    tensors: &BTreeMap<String, Tensor>,
    step: i64,
    dtype: candle_core::DType,
    path: &Path,
) -> Result<()> {
    use candle_core::DType;
    let (storage_class, dtype_name) = match dtype {
        DType::F32 => ("FloatStorage", "torch.float32"),
        DType::BF16 => ("BFloat16Storage", "torch.bfloat16"),
        DType::F16 => ("HalfStorage", "torch.float16"),
        other => {
            return Err(ck_err(
                path,
                format!("cannot save dtype {other:?}; use f32, bf16 or f16"),
            ))
        }
    };
    let mut p = Pickle(vec![0x80, 2]);
    let mut blobs: Vec<Vec<u8>> = vec![];
    p.op(b'}');
    p.op(b'(');
    let mut write_group = |p: &mut Pickle, name: &str, prefix: &str| -> Result<()> {
        p.str(name);
        p.ordered_dict_start();
        p.op(b'(');
        for (k, t) in tensors.iter().filter(|(k, _)| k.starts_with(prefix)) {
            let t = t.to_device(&Device::Cpu)?.to_dtype(dtype)?.contiguous()?;
            let flat = t.flatten_all()?;
            let bytes: Vec<u8> = match dtype {
                DType::F32 => flat
                    .to_vec1::<f32>()?
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
                DType::BF16 => flat
                    .to_vec1::<half::bf16>()?
                    .iter()
                    .flat_map(|v| v.to_bits().to_le_bytes())
                    .collect(),
                _ => flat
                    .to_vec1::<half::f16>()?
                    .iter()
                    .flat_map(|v| v.to_bits().to_le_bytes())
                    .collect(),
            };
            p.str(&k[prefix.len()..]);
            p.tensor(storage_class, &blobs.len().to_string(), t.dims());
            blobs.push(bytes);
        }
        p.op(b'u'); // SETITEMS
        Ok(())
    };
    write_group(&mut p, "mot", "mot.")?;
    p.str("step");
    p.int(step);
    p.str("torch_dtype");
    p.str(dtype_name);
    write_group(&mut p, "proprio_encoder", "proprio_encoder.")?;
    p.op(b'u');
    p.op(b'.');

    let io = |e: std::io::Error| WamError::Io {
        path: path.display().to_string(),
        source: e,
    };
    let zerr = |e: zip::result::ZipError| ck_err(path, e.to_string());
    let tmp = path.with_extension("pt.tmp");
    let archive = path
        .file_stem()
        .and_then(|s| s.to_str())
        .filter(|s| !s.is_empty())
        .unwrap_or("archive")
        .to_string();
    let file = std::fs::File::create(&tmp).map_err(io)?;
    let mut zw = zip::ZipWriter::new(std::io::BufWriter::new(file));
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored)
        .large_file(true)
        .with_alignment(64);
    let mut put = |name: String, data: &[u8]| -> Result<()> {
        use std::io::Write;
        zw.start_file(name, opts).map_err(zerr)?;
        zw.write_all(data).map_err(io)
    };
    put(format!("{archive}/data.pkl"), &p.0)?;
    put(format!("{archive}/.format_version"), b"1")?;
    put(format!("{archive}/.storage_alignment"), b"64")?;
    put(format!("{archive}/byteorder"), b"little")?;
    for (i, b) in blobs.iter().enumerate() {
        put(format!("{archive}/data/{i}"), b)?;
    }
    put(format!("{archive}/version"), b"3\n")?;
    zw.finish().map_err(zerr)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// The video-expert prefix inside the MoT state dict.
pub const VIDEO_PREFIX: &str = "mot.mixtures.video.";

/// Read the Wan2.2 TI2V-5B base DiT (`diffusion_pytorch_model*.safetensors`, diffusers-style
/// shards whose keys are the video-expert keys without `mixtures.video.`) and return its tensors
/// under `mot.mixtures.video.*`. `path` is one shard or a directory (every
/// `diffusion_pytorch_model*.safetensors` in it). Strict against `expected_video` (the
/// `mot.mixtures.video.*` subset of [`FastWamConfig::param_shapes`](super::config::FastWamConfig::param_shapes)).
pub fn read_wan22_video_dit(
    path: &Path,
    expected_video: &BTreeMap<String, Vec<usize>>,
) -> Result<HashMap<String, Tensor>> {
    let files: Vec<std::path::PathBuf> = if path.is_dir() {
        let mut v: Vec<_> = std::fs::read_dir(path)
            .map_err(|source| WamError::Io {
                path: path.display().to_string(),
                source,
            })?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                let n = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
                n.starts_with("diffusion_pytorch_model") && n.ends_with(".safetensors")
            })
            .collect();
        v.sort();
        v
    } else {
        vec![path.to_path_buf()]
    };
    if files.is_empty() {
        return Err(ck_err(
            path,
            "no diffusion_pytorch_model*.safetensors here; point at the Wan2.2-TI2V-5B folder",
        ));
    }
    let mut out = HashMap::new();
    for f in &files {
        let t = candle_core::safetensors::load(f, &Device::Cpu)
            .map_err(|e| ck_err(f, e.to_string()))?;
        for (k, v) in t {
            if out.insert(format!("{VIDEO_PREFIX}{k}"), v).is_some() {
                return Err(ck_err(f, format!("tensor `{k}` appears in two shards")));
            }
        }
    }
    check_strict(expected_video, &out, &path.display().to_string())?;
    Ok(out)
}
