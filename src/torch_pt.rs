//! `torch.save` archives, read and written without PyTorch: the zip layout of PyTorch's
//! `PyTorchStreamWriter` and the pickle of a dict of tensors, ints, strings and nested
//! (`OrderedDict`) state dicts. Used by the text-embedding caches ([`crate::text`]) and the
//! FastWAM checkpoint payload ([`crate::wam::fastwam::checkpoint`]).
//!
//! Reading handles what candle's `pickle` module does not: `BoolStorage`, a record prefix
//! other than `archive/` (FastWAM's atomic save leaves `.<name>.tmp/`), and tensors that are
//! views into a larger storage (`storage_offset` > 0, a storage bigger than the tensor).
//!
//! Reading is safe on untrusted files: `data.pkl` runs on our own bounded pickle machine (no
//! code is executed; globals outside a short allow-list are refused by name; objects built or
//! copied through the memo are charged to a budget proportional to the pickle's size; nesting is
//! capped), every size, stride and offset is checked arithmetic, and no record is read past the
//! size the pickle derives for it or the file's own length, whatever its zip header declares.
//! See [`limits`].
//!
//! Writing reproduces PyTorch 2.x byte layout: stored (uncompressed) records in PyTorch's
//! order, local headers with a `FB` extra field padding each record to 64 bytes, data
//! descriptors, a zip64 end record, and the same pickle opcodes and memo indices (dicts are
//! written in `SETITEMS` batches of 1000, as CPython's pickler does). Archives past 4 GiB get
//! zip64 extra fields; records are streamed to any [`Write`], so a multi-GiB checkpoint is not
//! copied into one buffer.

use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::Path;

use candle_core::pickle::Object;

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
    /// `(name, tensor, storage info)` in the pickle's (the dict's) order; look tensors up by
    /// name ([`PtArchive::get`]).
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

/// A value read from a `torch.save` payload.
#[derive(Debug, Clone, PartialEq)]
pub enum PtValue {
    /// A tensor, made contiguous.
    Tensor(PtTensor),
    /// A Python `int`.
    Int(i64),
    /// A Python `str`.
    Str(String),
    /// A `dict` / `OrderedDict` with string keys, in the dict's order. A state dict's
    /// `_metadata` (set by `BUILD`) appears as one more entry.
    Dict(Vec<(String, PtValue)>),
    /// Anything else (lists, floats, unknown classes), described for error messages.
    Other(String),
}

/// A whole `torch.save` payload, read by [`read_pt_value`].
#[derive(Debug, Clone)]
pub struct PtFile {
    /// The record prefix (`archive`, or the file's stem / a temp name).
    pub prefix: String,
    /// Record names in file order, prefix included.
    pub records: Vec<String>,
    /// The unpickled object.
    pub root: PtValue,
}

/// An open archive: its records, record prefix and the unpickled `data.pkl`.
struct Opened {
    zip: zip::ZipArchive<std::io::BufReader<std::fs::File>>,
    /// The archive's length on disk: no record can be longer.
    file_len: u64,
    prefix: String,
    records: Vec<String>,
    obj: Object,
}

/// Read record `name`, refusing one that declares or holds more than `cap` bytes (`what` says
/// where the cap comes from). The declared size is never trusted for allocation: at most `cap`
/// bytes are read, and `cap` never exceeds the archive's own length (records are stored, not
/// compressed).
fn read_record<R: Read + std::io::Seek>(
    zip: &mut zip::ZipArchive<R>,
    name: &str,
    cap: u64,
    what: &str,
) -> Res<Vec<u8>> {
    let f = zip
        .by_name(name)
        .map_err(|e| format!("missing record {name}: {e}"))?;
    let declared = f.size();
    if declared > cap {
        return Err(format!(
            "record {name} declares {declared} bytes, more than the {cap} it may hold ({what}): \
             a corrupt or crafted archive"
        ));
    }
    let mut buf = Vec::with_capacity(declared as usize);
    f.take(cap + 1)
        .read_to_end(&mut buf)
        .map_err(|e| format!("cannot read record {name}: {e}"))?;
    if buf.len() as u64 > cap {
        return Err(format!(
            "record {name} holds more than the {cap} bytes it may ({what}): a corrupt or crafted \
             archive"
        ));
    }
    Ok(buf)
}

fn open(path: &Path) -> Res<Opened> {
    let file = std::fs::File::open(path).map_err(|e| format!("cannot open: {e}"))?;
    let file_len = file
        .metadata()
        .map_err(|e| format!("cannot stat: {e}"))?
        .len();
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| format!("not a torch.save zip archive: {e}"))?;
    let records: Vec<String> = (0..zip.len())
        .map(|i| {
            let f = zip
                .by_index(i)
                .map_err(|e| format!("bad zip entry {i}: {e}"))?;
            if f.compression() != zip::CompressionMethod::Stored {
                return Err(format!(
                    "zip entry {:?} is compressed ({:?}); torch.save stores records uncompressed",
                    f.name().map(|n| n.to_string()).unwrap_or_default(),
                    f.compression()
                ));
            }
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
    if records.iter().any(|r| *r == format!("{prefix}byteorder")) {
        let order = read_record(
            &mut zip,
            &format!("{prefix}byteorder"),
            16,
            "a byte order name",
        )?;
        if order != b"little" {
            return Err(format!(
                "byteorder {:?} is not supported (only little-endian)",
                String::from_utf8_lossy(&order)
            ));
        }
    }
    let pickle = read_record(
        &mut zip,
        &pkl,
        limits::MAX_PICKLE_BYTES.min(file_len),
        "the pickle limit, or the file's length",
    )?;
    let obj = Unpickler::new(&pickle)
        .run()
        .map_err(|e| format!("cannot parse data.pkl: {e}"))?;
    Ok(Opened {
        zip,
        file_len,
        prefix,
        records,
        obj,
    })
}
/// Limits on what a `torch.save` file may make the reader do. A file inside them reads; one
/// outside is refused with an error naming the limit, before the memory is taken.
pub mod limits {
    /// Largest `data.pkl` record read (a 1651-tensor FastWAM state dict's is about 250 KiB).
    pub const MAX_PICKLE_BYTES: u64 = 64 << 20;
    /// Objects the unpickler may materialise, in estimated bytes, per byte of `data.pkl`.
    /// Memo gets copy their object, so this is what bounds a "memo bomb"; a real state dict
    /// costs about 30 per byte.
    pub const OBJECT_BYTES_PER_PICKLE_BYTE: usize = 256;
    /// Object bytes allowed on top of the per-byte budget (small files).
    pub const OBJECT_BYTES_BASE: usize = 1 << 20;
    /// Deepest nesting of tuples / lists / dicts (a state dict nests about 8 deep).
    pub const MAX_DEPTH: usize = 64;
    /// Longest `GLOBAL` module or name.
    pub const MAX_GLOBAL_NAME: usize = 256;
    /// The tensors copied out may total at most this many times the file's length (views
    /// sharing a storage, as tied weights do, are each copied).
    pub const MAX_VIEW_AMPLIFICATION: u64 = 8;
}

/// The globals a `torch.save` state dict may name: tensor rebuilds, the storage classes we
/// read, and `OrderedDict`. Anything else is refused (nothing is ever executed, but a file that
/// names `os.system` or a custom class is not a state dict we understand).
const ALLOWED_GLOBALS: &[(&str, &str)] = &[
    ("torch._utils", "_rebuild_tensor_v2"),
    ("torch._utils", "_rebuild_parameter"),
    ("collections", "OrderedDict"),
    ("torch", "BoolStorage"),
    ("torch", "ByteStorage"),
    ("torch", "IntStorage"),
    ("torch", "LongStorage"),
    ("torch", "HalfStorage"),
    ("torch", "BFloat16Storage"),
    ("torch", "FloatStorage"),
    ("torch", "DoubleStorage"),
];

/// Estimated bytes of one object node (an `Object` plus its slot in a parent `Vec`).
const NODE_BYTES: usize = std::mem::size_of::<Object>() + 8;

/// A stack or memo slot: the object, its estimated size and its nesting depth.
#[derive(Clone)]
struct Item {
    obj: Object,
    cost: usize,
    depth: usize,
}

impl Item {
    fn leaf(obj: Object) -> Self {
        let extra = match &obj {
            Object::Unicode(s) => s.len(),
            Object::Class {
                module_name,
                class_name,
            } => module_name.len() + class_name.len(),
            _ => 0,
        };
        Self {
            obj,
            cost: NODE_BYTES + extra,
            depth: 0,
        }
    }

    /// A container over `children` (cost of the children plus one node, depth + 1).
    fn parent(children: &[Item]) -> (usize, usize) {
        let cost = NODE_BYTES + children.iter().map(|c| c.cost).sum::<usize>();
        let depth = 1 + children.iter().map(|c| c.depth).max().unwrap_or(0);
        (cost, depth)
    }
}

/// A bounded pickle machine for `torch.save`'s `data.pkl` (protocols 2–4), building candle's
/// [`Object`] tree. Every read is checked against the bytes left, every object it builds or
/// copies (memo gets copy) is charged to a byte budget proportional to the pickle's size, and
/// nesting is capped, so a crafted pickle ends in an error, never in an allocation it dictates.
struct Unpickler<'a> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<Item>,
    /// Stack heights at each `MARK`.
    marks: Vec<usize>,
    memo: HashMap<u32, Item>,
    used: usize,
    budget: usize,
}

impl<'a> Unpickler<'a> {
    fn new(data: &'a [u8]) -> Self {
        let budget = data
            .len()
            .saturating_mul(limits::OBJECT_BYTES_PER_PICKLE_BYTE)
            .saturating_add(limits::OBJECT_BYTES_BASE);
        Self {
            data,
            pos: 0,
            stack: Vec::new(),
            marks: Vec::new(),
            memo: HashMap::new(),
            used: 0,
            budget,
        }
    }

    fn err(&self, at: usize, msg: impl std::fmt::Display) -> String {
        format!("data.pkl byte {at}: {msg}")
    }

    fn take(&mut self, n: usize) -> Res<&'a [u8]> {
        if n > self.data.len() - self.pos {
            return Err(self.err(
                self.pos,
                format!(
                    "needs {n} more bytes but only {} are left (truncated or corrupt pickle)",
                    self.data.len() - self.pos
                ),
            ));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn u8(&mut self) -> Res<u8> {
        Ok(self.take(1)?[0])
    }

    fn arr<const N: usize>(&mut self) -> Res<[u8; N]> {
        Ok(self.take(N)?.try_into().expect("N bytes"))
    }

    fn line(&mut self) -> Res<String> {
        let rest = &self.data[self.pos..];
        let n = rest
            .iter()
            .take(limits::MAX_GLOBAL_NAME + 1)
            .position(|&b| b == b'\n')
            .ok_or_else(|| {
                self.err(
                    self.pos,
                    format!(
                        "GLOBAL name without a newline in its first {} bytes",
                        limits::MAX_GLOBAL_NAME
                    ),
                )
            })?;
        let s = self.take(n + 1)?;
        String::from_utf8(s[..n].to_vec())
            .map_err(|_| self.err(self.pos, "GLOBAL name is not UTF-8"))
    }

    fn charge(&mut self, at: usize, cost: usize) -> Res<()> {
        self.used = self.used.saturating_add(cost);
        if self.used > self.budget {
            return Err(self.err(
                at,
                format!(
                    "the pickle builds more than {} bytes of objects from {} bytes ({} per byte \
                     + {} allowed): a crafted pickle (memo bomb?), refusing to load",
                    self.budget,
                    self.data.len(),
                    limits::OBJECT_BYTES_PER_PICKLE_BYTE,
                    limits::OBJECT_BYTES_BASE
                ),
            ));
        }
        Ok(())
    }

    fn push(&mut self, at: usize, item: Item, new_cost: usize) -> Res<()> {
        if item.depth > limits::MAX_DEPTH {
            return Err(self.err(
                at,
                format!(
                    "objects nest deeper than {} levels: not a state dict",
                    limits::MAX_DEPTH
                ),
            ));
        }
        self.charge(at, new_cost)?;
        self.stack.push(item);
        Ok(())
    }

    fn push_leaf(&mut self, at: usize, obj: Object) -> Res<()> {
        let item = Item::leaf(obj);
        let cost = item.cost;
        self.push(at, item, cost)
    }

    /// A container over `children`: only its own node is new memory.
    fn push_parent(
        &mut self,
        at: usize,
        obj: Object,
        children_cost: usize,
        depth: usize,
    ) -> Res<()> {
        self.push(
            at,
            Item {
                obj,
                cost: NODE_BYTES + children_cost,
                depth,
            },
            NODE_BYTES,
        )
    }

    fn pop(&mut self, at: usize) -> Res<Item> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.err(at, "stack underflow (corrupt pickle)"));
        }
        Ok(self.stack.pop().expect("checked"))
    }

    fn pop_mark(&mut self, at: usize) -> Res<Vec<Item>> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| self.err(at, "no MARK to pop to (corrupt pickle)"))?;
        Ok(self.stack.split_off(m))
    }

    fn last(&mut self, at: usize) -> Res<&mut Item> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.err(at, "stack underflow (corrupt pickle)"));
        }
        Ok(self.stack.last_mut().expect("checked"))
    }

    /// Add `items` to the list or dict on top of the stack (`pairs`: dict items).
    fn extend_last(&mut self, at: usize, items: Vec<Item>, pairs: bool) -> Res<()> {
        if pairs && !items.len().is_multiple_of(2) {
            return Err(self.err(at, "SETITEMS with an odd number of objects"));
        }
        let (cost, depth) = Item::parent(&items);
        let top = self.last(at)?;
        top.cost += cost - NODE_BYTES;
        top.depth = top.depth.max(depth);
        let depth = top.depth;
        match (&mut top.obj, pairs) {
            (Object::Dict(d), true) => {
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.push((k.obj, v.obj));
                }
            }
            (Object::List(l), false) => l.extend(items.into_iter().map(|i| i.obj)),
            (other, _) => {
                let what = if pairs { "dict" } else { "list" };
                let got = describe(other);
                return Err(self.err(at, format!("expected a {what} on the stack, got {got}")));
            }
        }
        if depth > limits::MAX_DEPTH {
            return Err(self.err(
                at,
                format!("objects nest deeper than {} levels", limits::MAX_DEPTH),
            ));
        }
        Ok(())
    }

    fn memo_get(&mut self, at: usize, id: u32) -> Res<()> {
        let Some(cost) = self.memo.get(&id).map(|i| i.cost) else {
            return Err(self.err(at, format!("memo entry {id} was never stored")));
        };
        // Charge before copying: the copy is what a memo bomb multiplies.
        self.charge(at, cost)?;
        let item = self.memo[&id].clone();
        self.push(at, item, 0)
    }

    fn memo_put(&mut self, at: usize, id: u32) -> Res<()> {
        let cost = self.last(at)?.cost;
        self.charge(at, cost)?;
        let item = self.last(at)?.clone();
        self.memo.insert(id, item);
        Ok(())
    }

    fn global(&mut self, at: usize, module: String, name: String) -> Res<()> {
        if !ALLOWED_GLOBALS
            .iter()
            .any(|(m, n)| *m == module && *n == name)
        {
            return Err(self.err(
                at,
                format!(
                    "refusing the global `{module}.{name}`: a torch.save state dict names only \
                     tensor rebuilds (torch._utils._rebuild_tensor_v2/_rebuild_parameter), \
                     torch storage classes and collections.OrderedDict; save plain tensors \
                     (e.g. `torch.save(model.state_dict(), path)`)"
                ),
            ));
        }
        self.push_leaf(
            at,
            Object::Class {
                module_name: module,
                class_name: name,
            },
        )
    }

    fn unicode(&mut self, at: usize, n: usize) -> Res<()> {
        let b = self.take(n)?;
        let s = std::str::from_utf8(b)
            .map_err(|_| self.err(at, "string is not UTF-8"))?
            .to_string();
        self.push_leaf(at, Object::Unicode(s))
    }

    fn tuple(&mut self, at: usize, items: Vec<Item>) -> Res<()> {
        let (cost, depth) = Item::parent(&items);
        let obj = Object::Tuple(items.into_iter().map(|i| i.obj).collect());
        self.push_parent(at, obj, cost - NODE_BYTES, depth)
    }

    /// `callable(args)` for REDUCE / NEWOBJ: `OrderedDict()` becomes an empty dict, anything
    /// else (the allow-listed tensor rebuilds) stays a [`Object::Reduce`] for the caller.
    fn reduce(&mut self, at: usize) -> Res<()> {
        let args = self.pop(at)?;
        let callable = self.pop(at)?;
        if matches!(&callable.obj, Object::Class { module_name, class_name }
            if module_name == "collections" && class_name == "OrderedDict")
        {
            return self.push_leaf(at, Object::Dict(vec![]));
        }
        let (cost, depth) = Item::parent(&[callable.clone_meta(), args.clone_meta()]);
        let obj = Object::Reduce {
            callable: Box::new(callable.obj),
            args: Box::new(args.obj),
        };
        self.push_parent(at, obj, cost - NODE_BYTES, depth)
    }

    /// Run to STOP; the object left on the stack.
    fn run(&mut self) -> Res<Object> {
        loop {
            let at = self.pos;
            let op = self.u8()?;
            match op {
                0x80 => {
                    let v = self.u8()?;
                    if v > 5 {
                        return Err(self.err(at, format!("unknown pickle protocol {v}")));
                    }
                }
                0x95 => {
                    self.take(8)?; // FRAME: the length of the next frame, nothing to do
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    self.global(at, module, name)?;
                }
                0x93 => {
                    // STACK_GLOBAL
                    let name = self.pop(at)?.obj;
                    let module = self.pop(at)?.obj;
                    match (module, name) {
                        (Object::Unicode(m), Object::Unicode(n)) => self.global(at, m, n)?,
                        _ => return Err(self.err(at, "STACK_GLOBAL without two strings")),
                    }
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push_leaf(at, Object::Int(v as i32))?
                }
                b'M' => {
                    let v = u16::from_le_bytes(self.arr()?);
                    self.push_leaf(at, Object::Int(v as i32))?
                }
                b'J' => {
                    let v = i32::from_le_bytes(self.arr()?);
                    self.push_leaf(at, Object::Int(v))?
                }
                0x8a => {
                    let n = self.u8()? as usize;
                    if n > 8 {
                        return Err(self.err(at, format!("LONG1 of {n} bytes does not fit i64")));
                    }
                    let b = self.take(n)?;
                    let mut buf = if b.last().is_some_and(|x| x & 0x80 != 0) {
                        [0xff; 8]
                    } else {
                        [0; 8]
                    };
                    buf[..n].copy_from_slice(b);
                    self.push_leaf(at, Object::Long(i64::from_le_bytes(buf)))?
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.arr()?);
                    self.push_leaf(at, Object::Float(v))?
                }
                b'N' => self.push_leaf(at, Object::None)?,
                0x88 => self.push_leaf(at, Object::Bool(true))?,
                0x89 => self.push_leaf(at, Object::Bool(false))?,
                b'X' => {
                    let n = u32::from_le_bytes(self.arr()?) as usize;
                    self.unicode(at, n)?
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    self.unicode(at, n)?
                }
                b')' => self.tuple(at, vec![])?,
                b't' => {
                    let items = self.pop_mark(at)?;
                    self.tuple(at, items)?
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop(at)?);
                    }
                    items.reverse();
                    self.tuple(at, items)?
                }
                b']' => self.push_leaf(at, Object::List(vec![]))?,
                b'}' => self.push_leaf(at, Object::Dict(vec![]))?,
                b'(' => {
                    self.marks.push(self.stack.len());
                    // A mark costs a slot; charge it so a run of MARKs stays bounded.
                    self.charge(at, NODE_BYTES)?;
                }
                b'a' => {
                    let v = self.pop(at)?;
                    self.extend_last(at, vec![v], false)?
                }
                b'e' => {
                    let items = self.pop_mark(at)?;
                    self.extend_last(at, items, false)?
                }
                b's' => {
                    let v = self.pop(at)?;
                    let k = self.pop(at)?;
                    self.extend_last(at, vec![k, v], true)?
                }
                b'u' => {
                    let items = self.pop_mark(at)?;
                    self.extend_last(at, items, true)?
                }
                b'd' => {
                    let items = self.pop_mark(at)?;
                    self.push_leaf(at, Object::Dict(vec![]))?;
                    self.extend_last(at, items, true)?
                }
                b'Q' => {
                    let pid = self.pop(at)?;
                    let (cost, depth) = Item::parent(std::slice::from_ref(&pid));
                    let obj = Object::PersistentLoad(Box::new(pid.obj));
                    self.push_parent(at, obj, cost - NODE_BYTES, depth)?
                }
                b'R' | 0x81 => self.reduce(at)?,
                b'b' => {
                    let args = self.pop(at)?;
                    let obj = self.pop(at)?;
                    let (cost, depth) = Item::parent(&[obj.clone_meta(), args.clone_meta()]);
                    let built = match (obj.obj, args.obj) {
                        (Object::Dict(mut o), Object::Dict(mut a)) => {
                            o.append(&mut a);
                            Object::Dict(o)
                        }
                        (o, a) => Object::Build {
                            callable: Box::new(o),
                            args: Box::new(a),
                        },
                    };
                    self.push_parent(at, built, cost - NODE_BYTES, depth)?
                }
                b'q' => {
                    let id = self.u8()? as u32;
                    self.memo_put(at, id)?
                }
                b'r' => {
                    let id = u32::from_le_bytes(self.arr()?);
                    self.memo_put(at, id)?
                }
                0x94 => {
                    let id = self.memo.len() as u32;
                    self.memo_put(at, id)?
                }
                b'h' => {
                    let id = self.u8()? as u32;
                    self.memo_get(at, id)?
                }
                b'j' => {
                    let id = u32::from_le_bytes(self.arr()?);
                    self.memo_get(at, id)?
                }
                b'0' => {
                    self.pop(at)?;
                }
                b'.' => {
                    if !self.marks.is_empty() {
                        return Err(self.err(at, "STOP inside an open MARK"));
                    }
                    let top = self.pop(at)?;
                    return Ok(top.obj);
                }
                other => {
                    return Err(self.err(
                        at,
                        format!(
                            "opcode 0x{other:02x} is not one torch.save writes (corrupt or not a \
                             state dict)"
                        ),
                    ))
                }
            }
        }
    }
}

impl Item {
    /// The size and depth without the object (for [`Item::parent`] over moved children).
    fn clone_meta(&self) -> Item {
        Item {
            obj: Object::None,
            cost: self.cost,
            depth: self.depth,
        }
    }
}

/// A tensor whose bytes are still in its storage record.
struct Pending {
    name: String,
    dtype: PtDType,
    info: PtStorageInfo,
    shape: Vec<usize>,
}

/// Check the storages and views the pickle declares against the archive before reading any
/// record: sizes computed with checked arithmetic, every storage within the file's length,
/// every view inside its storage, and the tensors together at most
/// [`limits::MAX_VIEW_AMPLIFICATION`] times the file. Returns each storage's byte size.
fn plan_storages(pending: &[Pending], file_len: u64) -> Res<HashMap<&str, u64>> {
    let mut sizes: HashMap<&str, (PtDType, u64)> = HashMap::new();
    let mut total_out: u64 = 0;
    for p in pending {
        let (name, dtype, info) = (&p.name, p.dtype, &p.info);
        let bytes = (info.storage_numel as u64)
            .checked_mul(dtype.size() as u64)
            .ok_or_else(|| {
                format!(
                    "entry {name:?}: storage data/{} of {} elements overflows",
                    info.key, info.storage_numel
                )
            })?;
        match sizes.get(info.key.as_str()) {
            Some(&(d, b)) if d != dtype || b != bytes => {
                return Err(format!(
                    "entry {name:?}: storage data/{} is declared twice, as {b} bytes of {d:?} \
                     and as {bytes} bytes of {dtype:?}",
                    info.key
                ))
            }
            Some(_) => {}
            None => {
                if bytes > file_len {
                    return Err(format!(
                        "entry {name:?}: storage data/{} declares {} elements ({bytes} bytes) but \
                         the whole file is {file_len} bytes: a corrupt or crafted archive",
                        info.key, info.storage_numel
                    ));
                }
                sizes.insert(&info.key, (dtype, bytes));
            }
        }
        let numel = check_view(&p.shape, &info.stride, info.offset, info.storage_numel)
            .map_err(|e| format!("entry {name:?}: {e}"))?;
        total_out = total_out.saturating_add((numel as u64).saturating_mul(dtype.size() as u64));
    }
    let stored: u64 = sizes.values().map(|(_, b)| *b).sum();
    let max_out = file_len.saturating_mul(limits::MAX_VIEW_AMPLIFICATION);
    if total_out > max_out {
        return Err(format!(
            "the tensors' views add up to {total_out} bytes, more than {} times the {file_len}-byte \
             file ({stored} bytes of storages): a crafted archive",
            limits::MAX_VIEW_AMPLIFICATION
        ));
    }
    Ok(sizes.into_iter().map(|(k, (_, b))| (k, b)).collect())
}

/// Copy every pending tensor out of its storage. Each storage record is read once (capped at
/// the size the pickle declares for it) and dropped after its last view, so peak memory is the
/// tensors plus one storage.
fn resolve<R: Read + std::io::Seek>(
    zip: &mut zip::ZipArchive<R>,
    file_len: u64,
    prefix: &str,
    pending: &[Pending],
) -> Res<Vec<PtTensor>> {
    let sizes = plan_storages(pending, file_len)?;
    let mut last_use: HashMap<&str, usize> = HashMap::new();
    for (i, p) in pending.iter().enumerate() {
        last_use.insert(&p.info.key, i);
    }
    let mut storages: HashMap<&str, Vec<u8>> = HashMap::new();
    let mut out = Vec::with_capacity(pending.len());
    for (i, p) in pending.iter().enumerate() {
        let (name, dtype, info) = (&p.name, p.dtype, &p.info);
        if !storages.contains_key(info.key.as_str()) {
            let want = sizes[info.key.as_str()];
            let bytes = read_record(
                zip,
                &format!("{prefix}data/{}", info.key),
                want,
                "the storage size data.pkl declares",
            )?;
            storages.insert(&info.key, bytes);
        }
        let storage = &storages[info.key.as_str()];
        if storage.len() as u64 != sizes[info.key.as_str()] {
            return Err(format!(
                "entry {name:?}: storage data/{} has {} bytes, expected {} elements of {} bytes",
                info.key,
                storage.len(),
                info.storage_numel,
                dtype.size()
            ));
        }
        let data = gather(storage, dtype.size(), &p.shape, &info.stride, info.offset)
            .map_err(|e| format!("entry {name:?}: {e}"))?;
        if last_use[info.key.as_str()] == i {
            storages.remove(info.key.as_str());
        }
        out.push(PtTensor {
            dtype,
            shape: p.shape.clone(),
            data,
        });
    }
    Ok(out)
}

/// Read a `torch.save` file holding a flat dict of tensors.
pub fn read_pt(path: &Path) -> Res<PtArchive> {
    let Opened {
        mut zip,
        file_len,
        prefix,
        records,
        obj,
    } = open(path)?;
    let entries = match obj {
        Object::Dict(d) => d,
        other => {
            return Err(format!(
                "data.pkl is not a dict of tensors: {}",
                describe(&other)
            ))
        }
    };
    let mut pending = Vec::with_capacity(entries.len());
    for (k, v) in entries {
        let name = match k {
            Object::Unicode(s) => s,
            other => return Err(format!("dict key {} is not a string", describe(&other))),
        };
        let (dtype, info, shape) = rebuild_args(v).map_err(|e| format!("entry {name:?}: {e}"))?;
        pending.push(Pending {
            name,
            dtype,
            info,
            shape,
        });
    }
    let tensors = resolve(&mut zip, file_len, &prefix, &pending)?;
    Ok(PtArchive {
        prefix,
        records,
        tensors: pending
            .into_iter()
            .zip(tensors)
            .map(|(p, t)| (p.name, t, p.info))
            .collect(),
    })
}

/// The unpickled tree, tensors not yet read.
enum Node {
    Tensor(usize),
    Int(i64),
    Str(String),
    Dict(Vec<(String, Node)>),
    Other(String),
}

fn is_tensor_rebuild(obj: &Object) -> bool {
    matches!(obj, Object::Reduce { callable, .. } if matches!(
        &**callable,
        Object::Class { module_name, class_name }
            if module_name == "torch._utils"
                && (class_name == "_rebuild_tensor_v2" || class_name == "_rebuild_parameter")
    ))
}

fn to_node(obj: Object, path: &str, pending: &mut Vec<Pending>) -> Res<Node> {
    Ok(match obj {
        Object::Int(v) => Node::Int(v as i64),
        Object::Long(v) => Node::Int(v),
        Object::Unicode(s) => Node::Str(s),
        Object::Dict(d) if d.iter().all(|(k, _)| matches!(k, Object::Unicode(_))) => {
            let mut items = Vec::with_capacity(d.len());
            for (k, v) in d {
                let Object::Unicode(k) = k else {
                    unreachable!("checked above")
                };
                let sub = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                let node = to_node(v, &sub, pending)?;
                items.push((k, node));
            }
            Node::Dict(items)
        }
        obj if is_tensor_rebuild(&obj) => {
            let (dtype, info, shape) =
                rebuild_args(obj).map_err(|e| format!("entry {path:?}: {e}"))?;
            pending.push(Pending {
                name: path.to_string(),
                dtype,
                info,
                shape,
            });
            Node::Tensor(pending.len() - 1)
        }
        other => Node::Other(describe(&other)),
    })
}

/// `{obj:?}`, cut at 120 characters without formatting the rest (a crafted object can be
/// large).
fn describe(obj: &Object) -> String {
    struct Capped(String);
    impl std::fmt::Write for Capped {
        fn write_str(&mut self, s: &str) -> std::fmt::Result {
            for c in s.chars() {
                if self.0.chars().count() >= 120 {
                    return Err(std::fmt::Error);
                }
                self.0.push(c);
            }
            Ok(())
        }
    }
    let mut w = Capped(String::new());
    use std::fmt::Write as _;
    match write!(w, "{obj:?}") {
        Ok(()) => w.0,
        Err(_) => format!("{}…", w.0),
    }
}

fn describe_opt(obj: &Option<Object>) -> String {
    obj.as_ref().map_or_else(|| "nothing".to_string(), describe)
}

fn to_value(node: Node, tensors: &mut [Option<PtTensor>]) -> PtValue {
    match node {
        Node::Tensor(i) => PtValue::Tensor(tensors[i].take().expect("each tensor once")),
        Node::Int(v) => PtValue::Int(v),
        Node::Str(s) => PtValue::Str(s),
        Node::Dict(d) => PtValue::Dict(
            d.into_iter()
                .map(|(k, v)| (k, to_value(v, tensors)))
                .collect(),
        ),
        Node::Other(s) => PtValue::Other(s),
    }
}

/// Read any `torch.save` payload: nested dicts (e.g. FastWAM's `{"mot": state_dict, "step":
/// int, "torch_dtype": str, ...}`), ints, strings and tensors (views and `BoolStorage`
/// included). Errors name the entry by its dotted path.
pub fn read_pt_value(path: &Path) -> Res<PtFile> {
    let Opened {
        mut zip,
        file_len,
        prefix,
        records,
        obj,
    } = open(path)?;
    let mut pending = vec![];
    let node = to_node(obj, "", &mut pending)?;
    let mut tensors: Vec<Option<PtTensor>> = resolve(&mut zip, file_len, &prefix, &pending)?
        .into_iter()
        .map(Some)
        .collect();
    Ok(PtFile {
        prefix,
        records,
        root: to_value(node, &mut tensors),
    })
}

/// Parse `_rebuild_tensor_v2((storage pid), offset, size, stride, requires_grad, hooks)`,
/// also when wrapped in `_rebuild_parameter(tensor, requires_grad, hooks)`.
fn rebuild_args(obj: Object) -> Res<(PtDType, PtStorageInfo, Vec<usize>)> {
    let (callable, args) = match obj {
        Object::Reduce { callable, args } => (*callable, *args),
        other => return Err(format!("not a tensor: {}", describe(&other))),
    };
    match callable {
        Object::Class {
            module_name,
            class_name,
        } if module_name == "torch._utils" && class_name == "_rebuild_parameter" => {
            return match args {
                Object::Tuple(t) if !t.is_empty() => {
                    rebuild_args(t.into_iter().next().expect("non-empty"))
                }
                other => Err(format!(
                    "unexpected _rebuild_parameter arguments {}",
                    describe(&other)
                )),
            };
        }
        Object::Class {
            module_name,
            class_name,
        } if module_name == "torch._utils" && class_name == "_rebuild_tensor_v2" => {}
        other => {
            return Err(format!(
                "unsupported tensor constructor {}",
                describe(&other)
            ))
        }
    }
    let mut args = match args {
        Object::Tuple(t) if t.len() >= 4 => t.into_iter(),
        other => {
            return Err(format!(
                "unexpected _rebuild_tensor_v2 arguments {}",
                describe(&other)
            ))
        }
    };
    let pid = match args.next() {
        Some(Object::PersistentLoad(p)) => *p,
        other => {
            return Err(format!(
                "storage is not a persistent id: {}",
                describe_opt(&other)
            ))
        }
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
        other => return Err(format!("unexpected storage id {}", describe(&other))),
    };
    let mut pid = pid.into_iter();
    match pid.next() {
        Some(Object::Unicode(s)) if s == "storage" => {}
        other => return Err(format!("unexpected storage tag {}", describe_opt(&other))),
    }
    let dtype = match pid.next() {
        Some(Object::Class {
            module_name,
            class_name,
        }) if module_name == "torch" => PtDType::from_storage_class(&class_name)
            .ok_or_else(|| format!("unsupported storage type torch.{class_name}"))?,
        other => return Err(format!("unexpected storage type {}", describe_opt(&other))),
    };
    let key = match pid.next() {
        Some(Object::Unicode(s)) => s,
        other => return Err(format!("unexpected storage key {}", describe_opt(&other))),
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
        other => Err(format!(
            "expected a non-negative int, got {}",
            describe_opt(&other)
        )),
    }
}

fn as_usize_tuple(o: Option<Object>) -> Res<Vec<usize>> {
    match o {
        Some(Object::Tuple(t)) => t.into_iter().map(|v| as_usize(Some(v))).collect(),
        other => Err(format!(
            "expected a tuple of ints, got {}",
            describe_opt(&other)
        )),
    }
}

/// Check a view (`size`, `stride`, `storage_offset`) against a storage of `storage_numel`
/// elements with checked arithmetic; returns the view's element count. A view with more
/// elements than its storage (stride 0 / overlapping, as `expand` makes) is refused: copying it
/// out would multiply the file.
fn check_view(
    shape: &[usize],
    stride: &[usize],
    offset: usize,
    storage_numel: usize,
) -> Res<usize> {
    let bad = || format!("view (offset {offset}, size {shape:?}, stride {stride:?}) overflows");
    if shape.len() != stride.len() {
        return Err(format!(
            "size {shape:?} and stride {stride:?} differ in rank"
        ));
    }
    let numel = shape
        .iter()
        .try_fold(1usize, |a, &n| a.checked_mul(n))
        .ok_or_else(bad)?;
    if numel == 0 {
        return Ok(0);
    }
    let mut last = offset;
    for (&n, &s) in shape.iter().zip(stride) {
        last = (n - 1)
            .checked_mul(s)
            .and_then(|x| last.checked_add(x))
            .ok_or_else(bad)?;
    }
    if last >= storage_numel {
        return Err(format!(
            "view (offset {offset}, size {shape:?}, stride {stride:?}) reaches element {last} of a \
             {storage_numel}-element storage"
        ));
    }
    if numel > storage_numel {
        return Err(format!(
            "view (size {shape:?}, stride {stride:?}) has {numel} elements, more than its \
             {storage_numel}-element storage (an expanded / overlapping view); save it with \
             `.contiguous()`"
        ));
    }
    Ok(numel)
}

/// Copy a strided view out of `storage` into row-major bytes.
fn gather(
    storage: &[u8],
    elem: usize,
    shape: &[usize],
    stride: &[usize],
    offset: usize,
) -> Res<Vec<u8>> {
    let storage_numel = storage.len() / elem;
    // After this every index below is < storage_numel, so no product overflows.
    let numel = check_view(shape, stride, offset, storage_numel)?;
    if numel == 0 {
        return Ok(Vec::new());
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

/// A value to write with [`torch_save`]: borrowed tensors, ints, strings and nested dicts.
#[derive(Debug, Clone)]
pub enum PtRef<'a> {
    /// A compact tensor.
    Tensor(&'a PtTensor),
    /// A Python `int`.
    Int(i64),
    /// A Python `str`.
    Str(&'a str),
    /// A nested dict, written as a `collections.OrderedDict` (what `state_dict()` returns).
    Dict(Vec<(&'a str, PtRef<'a>)>),
}

/// CPython's pickler batches `SETITEMS` in chunks of this many items.
const PICKLE_BATCH: usize = 1000;

/// Pickles a payload; tensors get storages `data/0`, `data/1`, ... in the order met.
struct PayloadPickler<'a> {
    p: Pickler,
    storages: Vec<&'a PtTensor>,
}

impl<'a> PayloadPickler<'a> {
    fn items(&mut self, items: &[(&'a str, PtRef<'a>)]) {
        for chunk in items.chunks(PICKLE_BATCH) {
            if chunk.len() > 1 {
                self.p.out.push(b'(');
            }
            for (name, v) in chunk {
                self.p.unicode(name);
                self.value(v);
            }
            self.p.out.push(if chunk.len() > 1 { b'u' } else { b's' });
        }
    }

    fn value(&mut self, v: &PtRef<'a>) {
        match v {
            PtRef::Tensor(t) => self.tensor(t),
            PtRef::Int(i) => self.p.int(*i),
            PtRef::Str(s) => self.p.unicode(s),
            PtRef::Dict(items) => {
                self.p.global("collections", "OrderedDict");
                self.p.out.push(b')');
                self.p.out.push(b'R');
                self.p.put();
                self.items(items);
            }
        }
    }

    fn tensor(&mut self, t: &'a PtTensor) {
        let key = self.storages.len();
        self.storages.push(t);
        let p = &mut self.p;
        p.global("torch._utils", "_rebuild_tensor_v2");
        p.out.push(b'(');
        p.out.push(b'(');
        p.unicode("storage");
        p.global("torch", t.dtype.storage_class());
        p.unicode(&key.to_string());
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
}

/// The `data.pkl` of `torch.save({name: value, ...})` and the tensors whose storages are
/// `data/0`, `data/1`, ... in that order.
fn pickle_payload<'a>(items: &[(&'a str, PtRef<'a>)]) -> (Vec<u8>, Vec<&'a PtTensor>) {
    let mut pp = PayloadPickler {
        p: Pickler::new(),
        storages: vec![],
    };
    pp.p.out.push(b'}');
    pp.p.put();
    pp.items(items);
    pp.p.out.push(b'.');
    (pp.p.out, pp.storages)
}

/// Zip writer with PyTorch's stream-writer layout, streaming to `out`.
struct TorchZip<W: Write> {
    out: W,
    pos: u64,
    central: Vec<u8>,
    entries: u64,
}

const ALIGNMENT: u64 = 64;
const U32_MAX: u64 = u32::MAX as u64;

impl<W: Write> TorchZip<W> {
    fn put(&mut self, bytes: &[u8]) -> Res<()> {
        self.out
            .write_all(bytes)
            .map_err(|e| format!("cannot write: {e}"))?;
        self.pos += bytes.len() as u64;
        Ok(())
    }

    /// One stored record. Below 4 GiB (size and offset) the bytes are PyTorch's; past it the
    /// sizes / offset move into zip64 extra fields (`0xFFFFFFFF` in the 32-bit slots) and the
    /// data descriptor carries 8-byte sizes.
    fn record(&mut self, name: &str, data: &[u8]) -> Res<()> {
        let offset = self.pos;
        let size = data.len() as u64;
        let big_size = size >= U32_MAX;
        let big_offset = offset >= U32_MAX;
        let zip64_local: Vec<u8> = if big_size {
            let mut x = vec![];
            x.extend_from_slice(&1u16.to_le_bytes());
            x.extend_from_slice(&16u16.to_le_bytes());
            x.extend_from_slice(&size.to_le_bytes());
            x.extend_from_slice(&size.to_le_bytes());
            x
        } else {
            vec![]
        };
        let version: u16 = if big_size || big_offset { 45 } else { 0 };
        let start = offset + 30 + name.len() as u64 + zip64_local.len() as u64 + 4;
        let pad = ((ALIGNMENT - start % ALIGNMENT) % ALIGNMENT) as usize;
        let crc = crc32fast::hash(data);
        let mut h = Vec::with_capacity(34 + name.len() + zip64_local.len() + pad);
        h.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
        h.extend_from_slice(&version.to_le_bytes()); // version needed
        h.extend_from_slice(&0x0808u16.to_le_bytes()); // data descriptor + UTF-8
        h.extend_from_slice(&[0u8; 10]); // method, time, date, crc: crc in the descriptor
        if big_size {
            h.extend_from_slice(&[0xff; 8]); // sizes in the zip64 extra field
        } else {
            h.extend_from_slice(&[0u8; 8]); // sizes in the descriptor
        }
        h.extend_from_slice(&(name.len() as u16).to_le_bytes());
        h.extend_from_slice(&((zip64_local.len() + pad + 4) as u16).to_le_bytes());
        h.extend_from_slice(name.as_bytes());
        h.extend_from_slice(&zip64_local);
        h.extend_from_slice(b"FB");
        h.extend_from_slice(&(pad as u16).to_le_bytes());
        h.extend(std::iter::repeat_n(b'Z', pad));
        self.put(&h)?;
        self.put(data)?;
        let mut d = Vec::with_capacity(24);
        d.extend_from_slice(&0x0807_4b50u32.to_le_bytes());
        d.extend_from_slice(&crc.to_le_bytes());
        if big_size {
            d.extend_from_slice(&size.to_le_bytes());
            d.extend_from_slice(&size.to_le_bytes());
        } else {
            d.extend_from_slice(&(size as u32).to_le_bytes());
            d.extend_from_slice(&(size as u32).to_le_bytes());
        }
        self.put(&d)?;
        let mut extra = vec![];
        if big_size || big_offset {
            let n = 8 * (2 * usize::from(big_size) + usize::from(big_offset));
            extra.extend_from_slice(&1u16.to_le_bytes());
            extra.extend_from_slice(&(n as u16).to_le_bytes());
            if big_size {
                extra.extend_from_slice(&size.to_le_bytes());
                extra.extend_from_slice(&size.to_le_bytes());
            }
            if big_offset {
                extra.extend_from_slice(&offset.to_le_bytes());
            }
        }
        let size32 = size.min(U32_MAX) as u32;
        let c = &mut self.central;
        c.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
        c.extend_from_slice(&0u16.to_le_bytes()); // made by
        c.extend_from_slice(&version.to_le_bytes()); // needed
        c.extend_from_slice(&0x0808u16.to_le_bytes());
        c.extend_from_slice(&[0u8; 6]); // method, time, date
        c.extend_from_slice(&crc.to_le_bytes());
        c.extend_from_slice(&size32.to_le_bytes());
        c.extend_from_slice(&size32.to_le_bytes());
        c.extend_from_slice(&(name.len() as u16).to_le_bytes());
        c.extend_from_slice(&(extra.len() as u16).to_le_bytes());
        c.extend_from_slice(&[0u8; 10]); // comment, disk, internal, external attrs
        c.extend_from_slice(&(offset.min(U32_MAX) as u32).to_le_bytes());
        c.extend_from_slice(name.as_bytes());
        c.extend_from_slice(&extra);
        self.entries += 1;
        Ok(())
    }

    fn finish(mut self) -> Res<W> {
        let cd_offset = self.pos;
        let cd_size = self.central.len() as u64;
        let central = std::mem::take(&mut self.central);
        self.put(&central)?;
        let z64 = self.pos;
        let mut o = Vec::with_capacity(98);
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
        let entries16 = self.entries.min(0xffff) as u16;
        o.extend_from_slice(&entries16.to_le_bytes());
        o.extend_from_slice(&entries16.to_le_bytes());
        o.extend_from_slice(&(cd_size.min(U32_MAX) as u32).to_le_bytes());
        o.extend_from_slice(&(cd_offset.min(U32_MAX) as u32).to_le_bytes());
        o.extend_from_slice(&0u16.to_le_bytes());
        self.put(&o)?;
        self.out.flush().map_err(|e| format!("cannot write: {e}"))?;
        Ok(self.out)
    }
}

fn check_sizes(items: &[(&str, PtRef)]) -> Res<()> {
    for (name, v) in items {
        match v {
            PtRef::Tensor(t) => {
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
            PtRef::Dict(d) => check_sizes(d)?,
            PtRef::Int(_) | PtRef::Str(_) => {}
        }
    }
    Ok(())
}

/// Stream `torch.save(dict(items))` to `out` (returned, flushed) with record prefix `prefix`
/// (PyTorch names it after the file being written, minus its extension) and the given
/// 40-digit serialization id (see [`random_serialization_id`]).
pub fn torch_save<W: Write>(
    out: W,
    items: &[(&str, PtRef)],
    prefix: &str,
    serialization_id: &str,
) -> Res<W> {
    torch_save_at(out, 0, items, prefix, serialization_id)
}

/// [`torch_save`] for an archive that starts `start` bytes into its file (tests use this to
/// reach zip64 offsets without writing 4 GiB).
fn torch_save_at<W: Write>(
    out: W,
    start: u64,
    items: &[(&str, PtRef)],
    prefix: &str,
    serialization_id: &str,
) -> Res<W> {
    check_sizes(items)?;
    let (pkl, storages) = pickle_payload(items);
    let mut zip = TorchZip {
        out,
        pos: start,
        central: Vec::new(),
        entries: 0,
    };
    zip.record(&format!("{prefix}/data.pkl"), &pkl)?;
    zip.record(&format!("{prefix}/.format_version"), b"1")?;
    zip.record(&format!("{prefix}/.storage_alignment"), b"64")?;
    zip.record(&format!("{prefix}/byteorder"), b"little")?;
    for (i, t) in storages.iter().enumerate() {
        zip.record(&format!("{prefix}/data/{i}"), &t.data)?;
    }
    zip.record(&format!("{prefix}/version"), b"3\n")?;
    zip.record(
        &format!("{prefix}/.data/serialization_id"),
        serialization_id.as_bytes(),
    )?;
    zip.finish()
}

/// The bytes of `torch.save(dict(tensors))` (a flat dict of tensors; see [`torch_save`]).
pub fn torch_save_bytes(
    tensors: &[(&str, &PtTensor)],
    prefix: &str,
    serialization_id: &str,
) -> Res<Vec<u8>> {
    let items: Vec<(&str, PtRef)> = tensors
        .iter()
        .map(|(n, t)| (*n, PtRef::Tensor(t)))
        .collect();
    torch_save(Vec::new(), &items, prefix, serialization_id)
}

/// A random 40-digit id for `.data/serialization_id` (PyTorch draws one per save).
pub fn random_serialization_id() -> String {
    use rand::Rng;
    let mut rng = rand::thread_rng();
    (0..40)
        .map(|_| char::from(b'0' + rng.gen_range(0..10u8)))
        .collect()
}

impl PtTensor {
    /// A candle tensor's bytes (made contiguous, copied to the CPU).
    pub fn from_tensor(t: &candle_core::Tensor) -> candle_core::Result<Self> {
        use candle_core::DType;
        let shape = t.dims().to_vec();
        let t = t.flatten_all()?.to_device(&candle_core::Device::Cpu)?;
        fn le<T: candle_core::WithDType, const N: usize>(
            t: &candle_core::Tensor,
            f: impl Fn(T) -> [u8; N],
        ) -> candle_core::Result<Vec<u8>> {
            Ok(t.to_vec1::<T>()?.into_iter().flat_map(f).collect())
        }
        let (dtype, data) = match t.dtype() {
            DType::BF16 => (PtDType::BF16, le(&t, half::bf16::to_le_bytes)?),
            DType::F16 => (PtDType::F16, le(&t, half::f16::to_le_bytes)?),
            DType::F32 => (PtDType::F32, le(&t, f32::to_le_bytes)?),
            DType::F64 => (PtDType::F64, le(&t, f64::to_le_bytes)?),
            DType::I64 => (PtDType::I64, le(&t, i64::to_le_bytes)?),
            DType::I32 => (PtDType::I32, le(&t, i32::to_le_bytes)?),
            DType::U8 => (PtDType::U8, le(&t, u8::to_le_bytes)?),
            other => candle_core::bail!("cannot write a {other:?} tensor to a torch.save file"),
        };
        Ok(Self { dtype, shape, data })
    }

    /// The tensor on `device`; `bool` becomes `u8` (0 / 1).
    pub fn to_tensor(
        &self,
        device: &candle_core::Device,
    ) -> candle_core::Result<candle_core::Tensor> {
        use candle_core::DType;
        let dtype = match self.dtype {
            PtDType::BF16 => DType::BF16,
            PtDType::F16 => DType::F16,
            PtDType::F32 => DType::F32,
            PtDType::F64 => DType::F64,
            PtDType::I64 => DType::I64,
            PtDType::I32 => DType::I32,
            PtDType::U8 | PtDType::Bool => DType::U8,
        };
        candle_core::Tensor::from_raw_buffer(&self.data, dtype, &self.shape, device)
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn f32_tensor(vals: &[f32], shape: &[usize]) -> PtTensor {
        PtTensor {
            dtype: PtDType::F32,
            shape: shape.to_vec(),
            data: vals.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    fn get<'a>(d: &'a [(String, PtValue)], k: &str) -> &'a PtValue {
        &d.iter()
            .find(|(n, _)| n == k)
            .unwrap_or_else(|| panic!("{k}"))
            .1
    }

    /// Nested dicts (one over CPython's 1000-item `SETITEMS` batch), ints and strings survive
    /// a write → read round trip.
    #[test]
    fn nested_payload_round_trips() {
        let many: Vec<(String, PtTensor)> = (0..1001)
            .map(|i| (format!("w{i}"), f32_tensor(&[i as f32], &[1])))
            .collect();
        let small = f32_tensor(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[2, 3]);
        let items = [
            (
                "mot",
                PtRef::Dict(
                    many.iter()
                        .map(|(n, t)| (n.as_str(), PtRef::Tensor(t)))
                        .collect(),
                ),
            ),
            ("step", PtRef::Int(5_000_000_000)),
            ("torch_dtype", PtRef::Str("torch.float32")),
            ("one", PtRef::Dict(vec![("w", PtRef::Tensor(&small))])),
        ];
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("ck.pt");
        std::fs::write(
            &p,
            torch_save(Vec::new(), &items, "ck", &"7".repeat(40)).unwrap(),
        )
        .unwrap();
        let f = read_pt_value(&p).unwrap();
        assert_eq!(f.prefix, "ck/");
        let PtValue::Dict(top) = f.root else {
            panic!("not a dict")
        };
        assert_eq!(get(&top, "step"), &PtValue::Int(5_000_000_000));
        assert_eq!(
            get(&top, "torch_dtype"),
            &PtValue::Str("torch.float32".into())
        );
        let PtValue::Dict(mot) = get(&top, "mot") else {
            panic!("mot")
        };
        assert_eq!(mot.len(), 1001);
        for (n, t) in &many {
            assert_eq!(get(mot, n), &PtValue::Tensor(t.clone()), "{n}");
        }
        let PtValue::Dict(one) = get(&top, "one") else {
            panic!("one")
        };
        assert_eq!(get(one, "w"), &PtValue::Tensor(small.clone()));
    }

    /// The unpickler's budget leaves real files at least 4× headroom: the committed FastWAM
    /// checkpoint (a nested state dict) and a text cache cost far less per pickle byte than
    /// [`limits::OBJECT_BYTES_PER_PICKLE_BYTE`].
    #[test]
    fn real_pickles_fit_the_budget_with_headroom() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
        let cache = std::fs::read_dir(root.join("umt5/cache"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.extension().is_some_and(|x| x == "pt"))
            .unwrap();
        for p in [root.join("fastwam/checkpoint_tiny.pt"), cache] {
            let f = std::fs::File::open(&p).unwrap();
            let mut zip = zip::ZipArchive::new(f).unwrap();
            let name = (0..zip.len())
                .map(|i| zip.by_index(i).unwrap().name().unwrap().to_string())
                .find(|n| n.ends_with("data.pkl"))
                .unwrap();
            let pkl = read_record(&mut zip, &name, 1 << 26, "test").unwrap();
            let mut u = Unpickler::new(&pkl);
            u.run().unwrap();
            let (used, budget) = (u.used, u.budget);
            let per_byte = used as f64 / pkl.len() as f64;
            eprintln!(
                "{}: {} pickle bytes, {used} object bytes ({per_byte:.1}/byte), budget {budget}",
                p.display(),
                pkl.len()
            );
            assert!(
                per_byte * 4.0 < limits::OBJECT_BYTES_PER_PICKLE_BYTE as f64,
                "{}: {per_byte:.1} object bytes per pickle byte",
                p.display()
            );
        }
    }

    /// Past 4 GiB the offsets move into zip64 extra fields: an archive written 4 GiB into a
    /// sparse file reads back.
    #[test]
    fn zip64_offsets_read_back() {
        use std::io::{Seek, SeekFrom};
        let t = f32_tensor(&[0.5, -1.0], &[2]);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("far.pt");
        let start = u32::MAX as u64 + 100;
        let mut f = std::fs::File::create(&p).unwrap();
        f.seek(SeekFrom::Start(start)).unwrap();
        torch_save_at(
            f,
            start,
            &[("x", PtRef::Tensor(&t))],
            "far",
            &"1".repeat(40),
        )
        .unwrap();
        let a = read_pt(&p).unwrap();
        assert_eq!(a.get("x").unwrap().0, &t);
    }
}
