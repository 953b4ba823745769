//! `torch.save` archives, read and written without PyTorch: the zip layout of PyTorch's
//! `PyTorchStreamWriter` and the pickle of a flat `{name: tensor}` dict.
//!
//! Reading handles what candle's `pickle` module does not: `BoolStorage`, a record prefix
//! other than `archive/` (FastWAM's atomic save leaves `.<name>.tmp/`), and tensors that are
//! views into a larger storage (`storage_offset` > 0, a storage bigger than the tensor).
//!
//! Writing reproduces PyTorch 2.x byte layout: stored (uncompressed) records in PyTorch's
//! order, local headers with a `FB` extra field padding each record to 64 bytes, data
//! descriptors, a zip64 end record, and the same pickle opcodes and memo indices.

use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::Path;

use candle_core::pickle::{Object, Stack};

/// Element types of `torch.save` storages we read and write.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PtDType {
    /// `torch.bool` (`BoolStorage`), one byte per element (0 or 1).
    Bool,
    /// `torch.uint8` (`ByteStorage`).
    U8,
    /// `torch.int32` (`IntStorage`).
    I32,
    /// `torch.int64` (`LongStorage`).
    I64,
    /// `torch.float16` (`HalfStorage`).
    F16,
    /// `torch.bfloat16` (`BFloat16Storage`).
    BF16,
    /// `torch.float32` (`FloatStorage`).
    F32,
    /// `torch.float64` (`DoubleStorage`).
    F64,
}

impl PtDType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Self::Bool | Self::U8 => 1,
            Self::F16 | Self::BF16 => 2,
            Self::I32 | Self::F32 => 4,
            Self::I64 | Self::F64 => 8,
        }
    }

    /// PyTorch's storage class name.
    pub fn storage_class(self) -> &'static str {
        match self {
            Self::Bool => "BoolStorage",
            Self::U8 => "ByteStorage",
            Self::I32 => "IntStorage",
            Self::I64 => "LongStorage",
            Self::F16 => "HalfStorage",
            Self::BF16 => "BFloat16Storage",
            Self::F32 => "FloatStorage",
            Self::F64 => "DoubleStorage",
        }
    }

    fn from_storage_class(name: &str) -> Option<Self> {
        [
            Self::Bool,
            Self::U8,
            Self::I32,
            Self::I64,
            Self::F16,
            Self::BF16,
            Self::F32,
            Self::F64,
        ]
        .into_iter()
        .find(|d| d.storage_class() == name)
    }
}

/// One tensor of a `torch.save` file, made contiguous: little-endian bytes in row-major order.
#[derive(Debug, Clone, PartialEq)]
pub struct PtTensor {
    /// Element type.
    pub dtype: PtDType,
    /// Shape.
    pub shape: Vec<usize>,
    /// `prod(shape) · dtype.size()` bytes.
    pub data: Vec<u8>,
}

/// How a tensor sat in the file (for structural checks): its storage and view.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PtStorageInfo {
    /// Storage record key (`data/<key>`).
    pub key: String,
    /// Elements in the whole storage.
    pub storage_numel: usize,
    /// `storage_offset` of the tensor, in elements.
    pub offset: usize,
    /// Strides, in elements.
    pub stride: Vec<usize>,
}

/// The tensors of a `torch.save` archive, in dict order, with where they came from.
#[derive(Debug, Clone)]
pub struct PtArchive {
    /// The record prefix (`archive`, or `.<name>.tmp` for FastWAM's caches).
    pub prefix: String,
    /// Record names in file order, prefix included.
    pub records: Vec<String>,
    /// `(name, tensor, storage info)`; the order is the pickle parser's (candle reverses each
    /// `SETITEMS` batch), so look tensors up by name ([`PtArchive::get`]).
    pub tensors: Vec<(String, PtTensor, PtStorageInfo)>,
}

impl PtArchive {
    /// The tensor stored under `name`, with its storage info.
    pub fn get(&self, name: &str) -> Option<(&PtTensor, &PtStorageInfo)> {
        self.tensors
            .iter()
            .find(|(n, _, _)| n == name)
            .map(|(_, t, i)| (t, i))
    }
}

type Res<T> = Result<T, String>;

/// Read a `torch.save` file holding a flat dict of tensors.
pub fn read_pt(path: &Path) -> Res<PtArchive> {
    let file = std::fs::File::open(path).map_err(|e| format!("cannot open: {e}"))?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| format!("not a torch.save zip archive: {e}"))?;
    let records: Vec<String> = (0..zip.len())
        .map(|i| {
            let f = zip
                .by_index(i)
                .map_err(|e| format!("bad zip entry {i}: {e}"))?;
            f.name()
                .map(|n| n.to_string())
                .map_err(|e| format!("bad zip entry name {i}: {e}"))
        })
        .collect::<Res<_>>()?;
    let pkl = records
        .iter()
        .find(|n| n.ends_with("/data.pkl") || n.as_str() == "data.pkl")
        .ok_or("no data.pkl record: not a torch.save file")?
        .clone();
    let prefix = pkl.strip_suffix("data.pkl").unwrap_or("").to_string();
    let read_record = |zip: &mut zip::ZipArchive<_>, name: &str| -> Res<Vec<u8>> {
        let mut f = zip
            .by_name(name)
            .map_err(|e| format!("missing record {name}: {e}"))?;
        let mut buf = Vec::with_capacity(f.size() as usize);
        f.read_to_end(&mut buf)
            .map_err(|e| format!("cannot read record {name}: {e}"))?;
        Ok(buf)
    };
    if records.iter().any(|r| *r == format!("{prefix}byteorder")) {
        let order = read_record(&mut zip, &format!("{prefix}byteorder"))?;
        if order != b"little" {
            return Err(format!(
                "byteorder {:?} is not supported (only little-endian)",
                String::from_utf8_lossy(&order)
            ));
        }
    }
    let pickle = read_record(&mut zip, &pkl)?;
    let mut stack = Stack::empty();
    stack
        .read_loop(&mut std::io::BufReader::new(pickle.as_slice()))
        .map_err(|e| format!("cannot parse data.pkl: {e}"))?;
    let obj = stack
        .finalize()
        .map_err(|e| format!("cannot parse data.pkl: {e}"))?;
    let entries = match obj {
        Object::Dict(d) => d,
        other => return Err(format!("data.pkl is not a dict of tensors: {other:?}")),
    };
    let mut tensors = Vec::with_capacity(entries.len());
    let mut storages: HashMap<String, Vec<u8>> = HashMap::new();
    for (k, v) in entries {
        let name = match k {
            Object::Unicode(s) => s,
            other => return Err(format!("dict key {other:?} is not a string")),
        };
        let (dtype, info, shape) = rebuild_args(v).map_err(|e| format!("entry {name:?}: {e}"))?;
        if !storages.contains_key(&info.key) {
            let bytes = read_record(&mut zip, &format!("{prefix}data/{}", info.key))?;
            storages.insert(info.key.clone(), bytes);
        }
        let storage = &storages[&info.key];
        if storage.len() != info.storage_numel * dtype.size() {
            return Err(format!(
                "entry {name:?}: storage data/{} has {} bytes, expected {} elements of {} bytes",
                info.key,
                storage.len(),
                info.storage_numel,
                dtype.size()
            ));
        }
        let data = gather(storage, dtype.size(), &shape, &info.stride, info.offset)
            .map_err(|e| format!("entry {name:?}: {e}"))?;
        tensors.push((name, PtTensor { dtype, shape, data }, info));
    }
    Ok(PtArchive {
        prefix,
        records,
        tensors,
    })
}

/// Parse `_rebuild_tensor_v2((storage pid), offset, size, stride, requires_grad, hooks)`.
fn rebuild_args(obj: Object) -> Res<(PtDType, PtStorageInfo, Vec<usize>)> {
    let (callable, args) = match obj {
        Object::Reduce { callable, args } => (*callable, *args),
        other => return Err(format!("not a tensor: {other:?}")),
    };
    match callable {
        Object::Class {
            module_name,
            class_name,
        } if module_name == "torch._utils" && class_name == "_rebuild_tensor_v2" => {}
        other => return Err(format!("unsupported tensor constructor {other:?}")),
    }
    let mut args = match args {
        Object::Tuple(t) if t.len() >= 4 => t.into_iter(),
        other => return Err(format!("unexpected _rebuild_tensor_v2 arguments {other:?}")),
    };
    let pid = match args.next() {
        Some(Object::PersistentLoad(p)) => *p,
        other => return Err(format!("storage is not a persistent id: {other:?}")),
    };
    let offset = as_usize(args.next())?;
    let shape = as_usize_tuple(args.next())?;
    let stride = as_usize_tuple(args.next())?;
    if shape.len() != stride.len() {
        return Err(format!(
            "size {shape:?} and stride {stride:?} differ in rank"
        ));
    }
    let pid = match pid {
        Object::Tuple(t) if t.len() == 5 => t,
        other => return Err(format!("unexpected storage id {other:?}")),
    };
    let mut pid = pid.into_iter();
    match pid.next() {
        Some(Object::Unicode(s)) if s == "storage" => {}
        other => return Err(format!("unexpected storage tag {other:?}")),
    }
    let dtype = match pid.next() {
        Some(Object::Class {
            module_name,
            class_name,
        }) if module_name == "torch" => PtDType::from_storage_class(&class_name)
            .ok_or_else(|| format!("unsupported storage type torch.{class_name}"))?,
        other => return Err(format!("unexpected storage type {other:?}")),
    };
    let key = match pid.next() {
        Some(Object::Unicode(s)) => s,
        other => return Err(format!("unexpected storage key {other:?}")),
    };
    let _location = pid.next();
    let storage_numel = as_usize(pid.next())?;
    Ok((
        dtype,
        PtStorageInfo {
            key,
            storage_numel,
            offset,
            stride,
        },
        shape,
    ))
}

fn as_usize(o: Option<Object>) -> Res<usize> {
    match o {
        Some(Object::Int(v)) if v >= 0 => Ok(v as usize),
        Some(Object::Long(v)) if v >= 0 => Ok(v as usize),
        other => Err(format!("expected a non-negative int, got {other:?}")),
    }
}

fn as_usize_tuple(o: Option<Object>) -> Res<Vec<usize>> {
    match o {
        Some(Object::Tuple(t)) => t.into_iter().map(|v| as_usize(Some(v))).collect(),
        other => Err(format!("expected a tuple of ints, got {other:?}")),
    }
}

/// Copy a strided view out of `storage` into row-major bytes.
fn gather(
    storage: &[u8],
    elem: usize,
    shape: &[usize],
    stride: &[usize],
    offset: usize,
) -> Res<Vec<u8>> {
    let numel: usize = shape.iter().product();
    let storage_numel = storage.len() / elem;
    if numel == 0 {
        return Ok(Vec::new());
    }
    let last = offset
        + shape
            .iter()
            .zip(stride)
            .map(|(n, s)| (n - 1) * s)
            .sum::<usize>();
    if last >= storage_numel {
        return Err(format!(
            "view (offset {offset}, size {shape:?}, stride {stride:?}) reaches element {last} of a {storage_numel}-element storage"
        ));
    }
    let contiguous = {
        let mut expect = 1;
        let mut ok = true;
        for (n, s) in shape.iter().zip(stride).rev() {
            if *n != 1 && *s != expect {
                ok = false;
            }
            expect *= n;
        }
        ok
    };
    if contiguous {
        return Ok(storage[offset * elem..(offset + numel) * elem].to_vec());
    }
    let mut out = Vec::with_capacity(numel * elem);
    let mut idx = vec![0usize; shape.len()];
    for _ in 0..numel {
        let pos = offset + idx.iter().zip(stride).map(|(i, s)| i * s).sum::<usize>();
        out.extend_from_slice(&storage[pos * elem..(pos + 1) * elem]);
        for d in (0..shape.len()).rev() {
            idx[d] += 1;
            if idx[d] < shape[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    Ok(out)
}

/// Python pickle (protocol 2) emitter with the memo behaviour of CPython's `Pickler`.
struct Pickler {
    out: Vec<u8>,
    memo: HashMap<String, u32>,
    next: u32,
}

impl Pickler {
    fn new() -> Self {
        Self {
            out: vec![0x80, 2],
            memo: HashMap::new(),
            next: 0,
        }
    }

    fn put(&mut self) -> u32 {
        let i = self.next;
        self.next += 1;
        if i < 256 {
            self.out.extend_from_slice(&[b'q', i as u8]);
        } else {
            self.out.push(b'r');
            self.out.extend_from_slice(&i.to_le_bytes());
        }
        i
    }

    fn get(&mut self, i: u32) {
        if i < 256 {
            self.out.extend_from_slice(&[b'h', i as u8]);
        } else {
            self.out.push(b'j');
            self.out.extend_from_slice(&i.to_le_bytes());
        }
    }

    fn memoized(&mut self, key: String, write: impl FnOnce(&mut Vec<u8>)) {
        if let Some(&i) = self.memo.get(&key) {
            self.get(i);
        } else {
            write(&mut self.out);
            let i = self.put();
            self.memo.insert(key, i);
        }
    }

    fn unicode(&mut self, s: &str) {
        self.memoized(format!("str:{s}"), |out| {
            out.push(b'X');
            out.extend_from_slice(&(s.len() as u32).to_le_bytes());
            out.extend_from_slice(s.as_bytes());
        });
    }

    fn global(&mut self, module: &str, name: &str) {
        self.memoized(format!("global:{module}\n{name}"), |out| {
            out.push(b'c');
            out.extend_from_slice(module.as_bytes());
            out.push(b'\n');
            out.extend_from_slice(name.as_bytes());
            out.push(b'\n');
        });
    }

    fn int(&mut self, v: i64) {
        if (0..=0xff).contains(&v) {
            self.out.extend_from_slice(&[b'K', v as u8]);
        } else if (0..=0xffff).contains(&v) {
            self.out.push(b'M');
            self.out.extend_from_slice(&(v as u16).to_le_bytes());
        } else if (i32::MIN as i64..=i32::MAX as i64).contains(&v) {
            self.out.push(b'J');
            self.out.extend_from_slice(&(v as i32).to_le_bytes());
        } else {
            // LONG1: minimal two's-complement little-endian bytes.
            let mut bytes = v.to_le_bytes().to_vec();
            while bytes.len() > 1 {
                let last = bytes[bytes.len() - 1];
                let prev = bytes[bytes.len() - 2];
                if (last == 0 && prev & 0x80 == 0) || (last == 0xff && prev & 0x80 != 0) {
                    bytes.pop();
                } else {
                    break;
                }
            }
            self.out.extend_from_slice(&[0x8a, bytes.len() as u8]);
            self.out.extend_from_slice(&bytes);
        }
    }

    fn int_tuple(&mut self, vals: &[usize]) {
        match vals.len() {
            0 => {
                self.out.push(b')');
                return;
            }
            1..=3 => {
                for v in vals {
                    self.int(*v as i64);
                }
                self.out.push([0x85, 0x86, 0x87][vals.len() - 1]);
            }
            _ => {
                self.out.push(b'(');
                for v in vals {
                    self.int(*v as i64);
                }
                self.out.push(b't');
            }
        }
        self.put();
    }
}

/// The `data.pkl` of `torch.save({name: tensor, ...})` for compact CPU tensors whose storages
/// are `data/0`, `data/1`, ... in dict order.
fn pickle_tensor_dict(tensors: &[(&str, &PtTensor)]) -> Vec<u8> {
    let mut p = Pickler::new();
    p.out.push(b'}');
    p.put();
    if tensors.len() > 1 {
        p.out.push(b'(');
    }
    for (i, (name, t)) in tensors.iter().enumerate() {
        p.unicode(name);
        p.global("torch._utils", "_rebuild_tensor_v2");
        p.out.push(b'(');
        p.out.push(b'(');
        p.unicode("storage");
        p.global("torch", t.dtype.storage_class());
        p.unicode(&i.to_string());
        p.unicode("cpu");
        p.int(t.shape.iter().product::<usize>() as i64);
        p.out.push(b't');
        p.put();
        p.out.push(b'Q');
        p.int(0);
        p.int_tuple(&t.shape);
        let mut stride = vec![1usize; t.shape.len()];
        for d in (0..t.shape.len().saturating_sub(1)).rev() {
            stride[d] = stride[d + 1] * t.shape[d + 1];
        }
        p.int_tuple(&stride);
        p.out.push(0x89); // requires_grad = False
        p.global("collections", "OrderedDict");
        p.out.push(b')');
        p.out.push(b'R');
        p.put();
        p.out.push(b't');
        p.put();
        p.out.push(b'R');
        p.put();
    }
    p.out.push(if tensors.len() > 1 { b'u' } else { b's' });
    if tensors.is_empty() {
        p.out.pop();
    }
    p.out.push(b'.');
    p.out
}

/// Zip writer with PyTorch's stream-writer layout.
struct TorchZip {
    out: Vec<u8>,
    central: Vec<u8>,
    entries: u64,
}

const ALIGNMENT: usize = 64;

impl TorchZip {
    fn record(&mut self, name: &str, data: &[u8]) -> Res<()> {
        if data.len() >= u32::MAX as usize || self.out.len() >= u32::MAX as usize {
            return Err("records over 4 GiB are not supported".into());
        }
        let offset = self.out.len();
        let start = offset + 30 + name.len() + 4;
        let pad = (ALIGNMENT - start % ALIGNMENT) % ALIGNMENT;
        let crc = crc32fast::hash(data);
        let o = &mut self.out;
        o.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
        o.extend_from_slice(&0u16.to_le_bytes()); // version needed
        o.extend_from_slice(&0x0808u16.to_le_bytes()); // data descriptor + UTF-8
        o.extend_from_slice(&[0u8; 18]); // method, time, date, crc, sizes: in the descriptor
        o.extend_from_slice(&(name.len() as u16).to_le_bytes());
        o.extend_from_slice(&((pad + 4) as u16).to_le_bytes());
        o.extend_from_slice(name.as_bytes());
        o.extend_from_slice(b"FB");
        o.extend_from_slice(&(pad as u16).to_le_bytes());
        o.extend(std::iter::repeat_n(b'Z', pad));
        o.extend_from_slice(data);
        o.extend_from_slice(&0x0807_4b50u32.to_le_bytes());
        o.extend_from_slice(&crc.to_le_bytes());
        o.extend_from_slice(&(data.len() as u32).to_le_bytes());
        o.extend_from_slice(&(data.len() as u32).to_le_bytes());
        let c = &mut self.central;
        c.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
        c.extend_from_slice(&0u16.to_le_bytes()); // made by
        c.extend_from_slice(&0u16.to_le_bytes()); // needed
        c.extend_from_slice(&0x0808u16.to_le_bytes());
        c.extend_from_slice(&[0u8; 6]); // method, time, date
        c.extend_from_slice(&crc.to_le_bytes());
        c.extend_from_slice(&(data.len() as u32).to_le_bytes());
        c.extend_from_slice(&(data.len() as u32).to_le_bytes());
        c.extend_from_slice(&(name.len() as u16).to_le_bytes());
        c.extend_from_slice(&[0u8; 12]); // extra, comment, disk, internal, external attrs
        c.extend_from_slice(&(offset as u32).to_le_bytes());
        c.extend_from_slice(name.as_bytes());
        self.entries += 1;
        Ok(())
    }

    fn finish(mut self) -> Vec<u8> {
        let cd_offset = self.out.len() as u64;
        let cd_size = self.central.len() as u64;
        let central = std::mem::take(&mut self.central);
        self.out.extend_from_slice(&central);
        let z64 = self.out.len() as u64;
        let o = &mut self.out;
        o.extend_from_slice(&0x0606_4b50u32.to_le_bytes());
        o.extend_from_slice(&44u64.to_le_bytes());
        o.extend_from_slice(&0x031eu16.to_le_bytes());
        o.extend_from_slice(&45u16.to_le_bytes());
        o.extend_from_slice(&0u32.to_le_bytes());
        o.extend_from_slice(&0u32.to_le_bytes());
        o.extend_from_slice(&self.entries.to_le_bytes());
        o.extend_from_slice(&self.entries.to_le_bytes());
        o.extend_from_slice(&cd_size.to_le_bytes());
        o.extend_from_slice(&cd_offset.to_le_bytes());
        o.extend_from_slice(&0x0706_4b50u32.to_le_bytes());
        o.extend_from_slice(&0u32.to_le_bytes());
        o.extend_from_slice(&z64.to_le_bytes());
        o.extend_from_slice(&1u32.to_le_bytes());
        o.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
        o.extend_from_slice(&[0u8; 4]);
        o.extend_from_slice(&(self.entries as u16).to_le_bytes());
        o.extend_from_slice(&(self.entries as u16).to_le_bytes());
        o.extend_from_slice(&(cd_size as u32).to_le_bytes());
        o.extend_from_slice(&(cd_offset as u32).to_le_bytes());
        o.extend_from_slice(&0u16.to_le_bytes());
        self.out
    }
}

/// The bytes of `torch.save(dict(tensors))` with record prefix `prefix` (PyTorch names it after
/// the file being written, minus its extension) and the given 40-digit serialization id.
pub fn torch_save_bytes(
    tensors: &[(&str, &PtTensor)],
    prefix: &str,
    serialization_id: &str,
) -> Res<Vec<u8>> {
    for (name, t) in tensors {
        let want = t.shape.iter().product::<usize>() * t.dtype.size();
        if t.data.len() != want {
            return Err(format!(
                "tensor {name:?}: {} bytes for shape {:?} of {:?}",
                t.data.len(),
                t.shape,
                t.dtype
            ));
        }
    }
    let mut zip = TorchZip {
        out: Vec::new(),
        central: Vec::new(),
        entries: 0,
    };
    zip.record(&format!("{prefix}/data.pkl"), &pickle_tensor_dict(tensors))?;
    zip.record(&format!("{prefix}/.format_version"), b"1")?;
    zip.record(&format!("{prefix}/.storage_alignment"), b"64")?;
    zip.record(&format!("{prefix}/byteorder"), b"little")?;
    for (i, (_, t)) in tensors.iter().enumerate() {
        zip.record(&format!("{prefix}/data/{i}"), &t.data)?;
    }
    zip.record(&format!("{prefix}/version"), b"3\n")?;
    zip.record(
        &format!("{prefix}/.data/serialization_id"),
        serialization_id.as_bytes(),
    )?;
    Ok(zip.finish())
}

/// Write `bytes` to `path` atomically: a hidden temp file in the same folder, then rename.
pub fn write_atomic(path: &Path, tmp_name: &str, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path.parent().unwrap_or_else(|| Path::new("."));
    std::fs::create_dir_all(dir)?;
    let tmp = dir.join(tmp_name);
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}
