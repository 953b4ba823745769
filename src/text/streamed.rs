//! A VarBuilder backend that reads each tensor of a set of safetensors files with one
//! positioned read, instead of memory-mapping the files.
//!
//! With a mapped file every page a tensor was copied from stays resident until the map goes, so
//! loading umT5-XXL (10.6 GiB in bf16) peaks near twice its size. Reading tensor by tensor peaks
//! at the weights plus one tensor; a tensor whose file dtype is the requested dtype is read
//! straight into its final buffer.

use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use candle_core::{DType, Device, Result, Shape, Tensor};

/// One tensor's place in a file.
#[derive(Debug, Clone)]
struct Entry {
    file: usize,
    dtype: DType,
    shape: Vec<usize>,
    /// Absolute byte range in the file.
    start: u64,
    end: u64,
}

/// Safetensors files indexed by tensor name, read on demand.
#[derive(Debug)]
pub(crate) struct StreamedSafetensors {
    files: Vec<(PathBuf, Mutex<File>)>,
    index: HashMap<String, Entry>,
}

fn dtype_of(s: &str) -> Option<DType> {
    Some(match s {
        "BF16" => DType::BF16,
        "F16" => DType::F16,
        "F32" => DType::F32,
        "F64" => DType::F64,
        "I64" => DType::I64,
        "U32" => DType::U32,
        "U8" | "BOOL" => DType::U8,
        _ => return None,
    })
}

impl StreamedSafetensors {
    /// Read the headers of `paths` (no tensor data yet).
    pub(crate) fn open(paths: &[PathBuf]) -> std::result::Result<Self, String> {
        let mut files = Vec::new();
        let mut index = HashMap::new();
        for (fi, path) in paths.iter().enumerate() {
            let (entries, file) = read_header(path)?;
            for (name, mut e) in entries {
                e.file = fi;
                if index.insert(name.clone(), e).is_some() {
                    return Err(format!(
                        "{}: tensor {name} is also in an earlier file",
                        path.display()
                    ));
                }
            }
            files.push((path.clone(), Mutex::new(file)));
        }
        Ok(Self { files, index })
    }

    /// Name → shape of every tensor.
    pub(crate) fn shapes(&self) -> impl Iterator<Item = (&String, &Vec<usize>)> {
        self.index.iter().map(|(n, e)| (n, &e.shape))
    }

    fn read(&self, name: &str, dtype: DType, dev: &Device) -> Result<Tensor> {
        let e = self
            .index
            .get(name)
            .ok_or_else(|| candle_core::Error::Msg(format!("cannot find tensor {name}")).bt())?;
        let n: usize = e.shape.iter().product();
        let bytes = (e.end - e.start) as usize;
        if bytes != n * e.dtype.size_in_bytes() {
            candle_core::bail!(
                "{name}: {bytes} bytes for shape {:?} of {:?}",
                e.shape,
                e.dtype
            )
        }
        let (path, file) = &self.files[e.file];
        let mut file = file
            .lock()
            .map_err(|_| candle_core::Error::Msg("poisoned".into()))?;
        file.seek(SeekFrom::Start(e.start))?;
        let io = |err: std::io::Error| {
            candle_core::Error::Msg(format!("{}: reading {name}: {err}", path.display()))
        };
        // Read straight into the tensor's final buffer. The buffer is allocated as zeroed
        // integers/floats (a calloc, fast even in unoptimised builds), then reinterpreted.
        macro_rules! direct {
            ($raw:ty, $t:ty) => {{
                let mut v: Vec<$raw> = vec![0 as $raw; n];
                // SAFETY: the byte view covers exactly the vector's initialised storage.
                let buf = unsafe {
                    std::slice::from_raw_parts_mut(
                        v.as_mut_ptr() as *mut u8,
                        n * std::mem::size_of::<$raw>(),
                    )
                };
                file.read_exact(buf).map_err(io)?;
                let mut v = std::mem::ManuallyDrop::new(v);
                // SAFETY: `$t` has the size and alignment of `$raw` (half's bf16/f16 are
                // `repr(transparent)` over u16; f32 is f32) and every bit pattern is valid, so
                // the allocation can be handed over as a `Vec<$t>` of the same length/capacity.
                let v: Vec<$t> = unsafe {
                    Vec::from_raw_parts(v.as_mut_ptr() as *mut $t, v.len(), v.capacity())
                };
                Tensor::from_vec(v, e.shape.as_slice(), dev)
            }};
        }
        let t = match e.dtype {
            DType::BF16 if cfg!(target_endian = "little") => direct!(u16, half::bf16)?,
            DType::F16 if cfg!(target_endian = "little") => direct!(u16, half::f16)?,
            DType::F32 if cfg!(target_endian = "little") => direct!(f32, f32)?,
            other => {
                let mut buf = vec![0u8; bytes];
                file.read_exact(&mut buf).map_err(io)?;
                Tensor::from_raw_buffer(&buf, other, &e.shape, dev)?
            }
        };
        t.to_dtype(dtype)
    }
}

fn read_header(path: &Path) -> std::result::Result<(Vec<(String, Entry)>, File), String> {
    let err = |m: String| format!("{}: {m}", path.display());
    let mut f = File::open(path).map_err(|e| err(format!("cannot open: {e}")))?;
    let total = f.metadata().map_err(|e| err(e.to_string()))?.len();
    let mut len = [0u8; 8];
    f.read_exact(&mut len)
        .map_err(|_| err("too short for a safetensors file".into()))?;
    let n = u64::from_le_bytes(len);
    if n > 100 << 20 || 8 + n > total {
        return Err(err(format!(
            "header length {n} is implausible: not a safetensors file"
        )));
    }
    let mut header = vec![0u8; n as usize];
    f.read_exact(&mut header).map_err(|e| err(e.to_string()))?;
    let json: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&header)
        .map_err(|e| err(format!("not a safetensors file: bad header JSON: {e}")))?;
    let data_start = 8 + n;
    let mut out = Vec::new();
    for (name, v) in json {
        if name == "__metadata__" {
            continue;
        }
        let bad = || err(format!("tensor {name}: malformed header entry {v}"));
        let dt = v.get("dtype").and_then(|d| d.as_str()).ok_or_else(bad)?;
        let dtype = dtype_of(dt)
            .ok_or_else(|| err(format!("tensor {name}: dtype {dt} is not supported")))?;
        let shape = v
            .get("shape")
            .and_then(|s| s.as_array())
            .ok_or_else(bad)?
            .iter()
            .map(|d| d.as_u64().map(|d| d as usize))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(bad)?;
        let offs = v
            .get("data_offsets")
            .and_then(|s| s.as_array())
            .filter(|a| a.len() == 2)
            .ok_or_else(bad)?;
        let (s, e) = (
            offs[0].as_u64().ok_or_else(bad)?,
            offs[1].as_u64().ok_or_else(bad)?,
        );
        if s > e || data_start + e > total {
            return Err(err(format!(
                "tensor {name}: data offsets [{s}, {e}] outside the file"
            )));
        }
        out.push((
            name,
            Entry {
                file: 0,
                dtype,
                shape,
                start: data_start + s,
                end: data_start + e,
            },
        ));
    }
    Ok((out, f))
}

impl candle_nn::var_builder::SimpleBackend for StreamedSafetensors {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> Result<Tensor> {
        let t = self.read(name, dtype, dev)?;
        if t.shape() != &s {
            Err(candle_core::Error::UnexpectedShape {
                msg: format!("shape mismatch for {name}"),
                expected: s,
                got: t.shape().clone(),
            }
            .bt())?
        }
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> Result<Tensor> {
        self.read(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }
}
