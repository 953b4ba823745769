//! The openpi wire encoding: one MessagePack map per binary frame, numpy arrays as marker maps.
//!
//! This is openpi-client's `msgpack_numpy` dialect (not the `msgpack-numpy` PyPI package's):
//! an ndarray is a map whose keys are msgpack **bin** `__ndarray__` → `true`, `data` → bin (raw
//! C-order element bytes), `dtype` → **str** (numpy's `dtype.str`, e.g. `|u1`, `<f4`) and
//! `shape` → array of ints; a numpy scalar is a map with bin keys `__npgeneric__` → `true`,
//! `data` → a plain scalar and `dtype` → str. Every other map is ordinary, with str keys.
//! See shared/serving/OPENPI_PROTOCOL.md §5.

use std::collections::BTreeMap;

use rmpv::Value;

/// Why a frame could not be decoded into an [`Item`] tree (or an item has the wrong form).
#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    /// The frame is not one valid MessagePack value.
    #[error("the frame is not valid MessagePack: {0}")]
    Msgpack(String),
    /// The top-level value is not a map.
    #[error("the frame's top-level value is a {0}, expected a map (a Python dict)")]
    NotAMap(&'static str),
    /// A map key is neither str nor bin.
    #[error("map key at `{path}` is a {kind}; only str (or bin) keys are allowed")]
    BadKey {
        /// Where the map is (`/`-joined keys).
        path: String,
        /// The msgpack kind of the key.
        kind: &'static str,
    },
    /// The frame is valid MessagePack but would decode into more than the decoder's budget
    /// ([`DecodeLimits`]): too many values, or nesting too deep.
    #[error("the frame is refused before decoding: {0}")]
    Budget(String),
    /// An `__ndarray__` / `__npgeneric__` marker map is malformed.
    #[error("array `{path}`: {reason}")]
    BadArray {
        /// The observation key of the array.
        path: String,
        /// What is wrong, and how to fix it.
        reason: String,
    },
}

/// A numpy element type the protocol carries (`dtype.str` without the byte-order char).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DType {
    /// `|b1`
    Bool,
    /// `|u1`
    U8,
    /// `<u2`
    U16,
    /// `<u4`
    U32,
    /// `<u8`
    U64,
    /// `|i1`
    I8,
    /// `<i2`
    I16,
    /// `<i4`
    I32,
    /// `<i8`
    I64,
    /// `<f2` (IEEE half)
    F16,
    /// `<f4`
    F32,
    /// `<f8`
    F64,
}

impl DType {
    /// Every dtype, for tests and error messages.
    pub const ALL: [DType; 12] = [
        DType::Bool,
        DType::U8,
        DType::U16,
        DType::U32,
        DType::U64,
        DType::I8,
        DType::I16,
        DType::I32,
        DType::I64,
        DType::F16,
        DType::F32,
        DType::F64,
    ];

    /// Bytes per element.
    pub fn itemsize(self) -> usize {
        match self {
            DType::Bool | DType::U8 | DType::I8 => 1,
            DType::U16 | DType::I16 | DType::F16 => 2,
            DType::U32 | DType::I32 | DType::F32 => 4,
            DType::U64 | DType::I64 | DType::F64 => 8,
        }
    }

    /// numpy's `dtype.str` for a little-endian array: `|u1`, `<f4`, ...
    pub fn numpy_str(self) -> &'static str {
        match self {
            DType::Bool => "|b1",
            DType::U8 => "|u1",
            DType::U16 => "<u2",
            DType::U32 => "<u4",
            DType::U64 => "<u8",
            DType::I8 => "|i1",
            DType::I16 => "<i2",
            DType::I32 => "<i4",
            DType::I64 => "<i8",
            DType::F16 => "<f2",
            DType::F32 => "<f4",
            DType::F64 => "<f8",
        }
    }

    /// Parse numpy's `dtype.str`. Returns the dtype and whether the data is big-endian
    /// (multi-byte types with `>`), or a message saying what is not supported.
    pub fn parse(s: &str) -> Result<(DType, bool), String> {
        let (order, rest) = match s.chars().next() {
            Some(c @ ('<' | '>' | '|' | '=')) => (c, &s[1..]),
            _ => ('=', s),
        };
        let dtype = match rest {
            "b1" | "?" => DType::Bool,
            "u1" | "B" => DType::U8,
            "u2" | "H" => DType::U16,
            "u4" | "I" => DType::U32,
            "u8" | "Q" => DType::U64,
            "i1" | "b" => DType::I8,
            "i2" | "h" => DType::I16,
            "i4" | "i" => DType::I32,
            "i8" | "q" => DType::I64,
            "f2" | "e" => DType::F16,
            "f4" | "f" => DType::F32,
            "f8" | "d" => DType::F64,
            _ if rest.starts_with('U') || rest.starts_with('S') => {
                return Err(format!(
                    "dtype `{s}` is a string array, which the server does not take; send a str \
                     (not a numpy string array)"
                ))
            }
            _ => {
                return Err(format!(
                    "dtype `{s}` is not supported; send one of bool, uint8/16/32/64, \
                     int8/16/32/64, float16/32/64"
                ))
            }
        };
        let big = order == '>' && dtype.itemsize() > 1;
        let big = big || (order == '=' && cfg!(target_endian = "big") && dtype.itemsize() > 1);
        Ok((dtype, big))
    }
}

impl std::fmt::Display for DType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.numpy_str())
    }
}

/// A numpy ndarray off the wire: dtype, shape and the raw little-endian C-order element bytes
/// (`data.len() == shape.iter().product() * dtype.itemsize()` always holds).
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    dtype: DType,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl NdArray {
    /// Build an array from little-endian element bytes; checks the length against the shape.
    pub fn new(dtype: DType, shape: Vec<usize>, data: Vec<u8>) -> Result<Self, String> {
        let numel = shape
            .iter()
            .try_fold(1usize, |acc, &d| acc.checked_mul(d))
            .ok_or_else(|| format!("shape {shape:?} overflows"))?;
        let want = numel
            .checked_mul(dtype.itemsize())
            .ok_or_else(|| format!("shape {shape:?} overflows"))?;
        if data.len() != want {
            return Err(format!(
                "`data` holds {} bytes but shape {shape:?} of dtype {dtype} needs {want} \
                 ({numel} elements × {} bytes); send a C-contiguous array \
                 (np.ascontiguousarray)",
                data.len(),
                dtype.itemsize()
            ));
        }
        Ok(NdArray { dtype, shape, data })
    }

    /// A float32 array of the given shape (the form of `actions`).
    pub fn from_f32(shape: Vec<usize>, values: &[f32]) -> Result<Self, String> {
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        NdArray::new(DType::F32, shape, data)
    }

    /// The element type.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The shape (empty for a 0-d array).
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// The raw little-endian element bytes in C order.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every element converted to f64 (bool → 0/1), in C order.
    pub fn to_f64_vec(&self) -> Vec<f64> {
        let n = self.dtype.itemsize();
        self.data
            .chunks_exact(n)
            .map(|b| match self.dtype {
                DType::Bool => f64::from(u8::from(b[0] != 0)),
                DType::U8 => f64::from(b[0]),
                DType::I8 => f64::from(b[0] as i8),
                DType::U16 => f64::from(u16::from_le_bytes([b[0], b[1]])),
                DType::I16 => f64::from(i16::from_le_bytes([b[0], b[1]])),
                DType::F16 => f64::from(half::f16::from_le_bytes([b[0], b[1]])),
                DType::U32 => f64::from(u32::from_le_bytes(b.try_into().unwrap())),
                DType::I32 => f64::from(i32::from_le_bytes(b.try_into().unwrap())),
                DType::F32 => f64::from(f32::from_le_bytes(b.try_into().unwrap())),
                DType::U64 => u64::from_le_bytes(b.try_into().unwrap()) as f64,
                DType::I64 => i64::from_le_bytes(b.try_into().unwrap()) as f64,
                DType::F64 => f64::from_le_bytes(b.try_into().unwrap()),
            })
            .collect()
    }

    /// Every element converted to f32, in C order.
    pub fn to_f32_vec(&self) -> Vec<f32> {
        if self.dtype == DType::F32 {
            return self
                .data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                .collect();
        }
        self.to_f64_vec().into_iter().map(|v| v as f32).collect()
    }

    /// The marker map openpi-client decodes into a numpy array.
    pub fn to_value(&self) -> Value {
        Value::Map(vec![
            (bin_key(NDARRAY), Value::Boolean(true)),
            (bin_key(b"data"), Value::Binary(self.data.clone())),
            (bin_key(b"dtype"), Value::from(self.dtype.numpy_str())),
            (
                bin_key(b"shape"),
                Value::Array(self.shape.iter().map(|&d| Value::from(d)).collect()),
            ),
        ])
    }
}

const NDARRAY: &[u8] = b"__ndarray__";
const NPGENERIC: &[u8] = b"__npgeneric__";

fn bin_key(k: &[u8]) -> Value {
    Value::Binary(k.to_vec())
}

/// One decoded value of an observation: arrays are recognised, everything else stays plain.
#[derive(Debug, Clone, PartialEq)]
pub enum Item {
    /// A numpy ndarray.
    Array(NdArray),
    /// A numpy scalar (`np.float32(1.0)`): its dtype string and its plain msgpack value.
    Scalar {
        /// numpy's dtype string, as sent.
        dtype: String,
        /// The value (bool, int, float or str).
        value: Value,
    },
    /// A nested map (str keys), e.g. ALOHA's `images: {cam_high: ...}`.
    Map(BTreeMap<String, Item>),
    /// A list.
    List(Vec<Item>),
    /// Any other plain msgpack value (str, int, float, bool, nil, bin).
    Plain(Value),
}

impl Item {
    /// The string, if this is a str.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Item::Plain(Value::String(s)) => s.as_str(),
            _ => None,
        }
    }

    /// The array, if this is an ndarray.
    pub fn as_array(&self) -> Option<&NdArray> {
        match self {
            Item::Array(a) => Some(a),
            _ => None,
        }
    }

    /// A short description of the kind, for error messages ("str", "array |u1 [224, 224, 3]").
    pub fn describe(&self) -> String {
        match self {
            Item::Array(a) => format!("array {} {:?}", a.dtype, a.shape),
            Item::Scalar { dtype, .. } => format!("numpy scalar {dtype}"),
            Item::Map(_) => "map".into(),
            Item::List(l) => format!("list of {}", l.len()),
            Item::Plain(v) => kind(v).into(),
        }
    }
}

/// A decoded observation: the top-level map of a request frame.
pub type Observation = BTreeMap<String, Item>;

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "bool",
        Value::Integer(_) => "int",
        Value::F32(_) | Value::F64(_) => "float",
        Value::String(_) => "str",
        Value::Binary(_) => "bin",
        Value::Array(_) => "list",
        Value::Map(_) => "map",
        Value::Ext(..) => "ext",
    }
}

/// The decoder's budget for one frame. A frame of `n` bytes holds at most `n` msgpack values
/// (each takes at least one byte), but each decoded value costs ~100 bytes of memory (an
/// [`rmpv::Value`], then an [`Item`]), so without a budget a frame of nils decodes to ~100× its
/// size. Real observations hold a few dozen values (an ndarray is 9: its map, 4 keys, 4 values),
/// and their bytes sit in a few bin payloads, which are copied once.
///
/// What a frame materialises is therefore at most its own size (payloads) plus
/// `max_values × ~150 B` (nodes): under 10 MiB above the frame with the defaults.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeLimits {
    /// Most msgpack values (maps, lists, keys, scalars, strings, bins: every node) in a frame.
    pub max_values: usize,
    /// Deepest nesting of maps and lists (the top-level map is depth 1).
    pub max_depth: usize,
}

impl Default for DecodeLimits {
    fn default() -> Self {
        DecodeLimits {
            max_values: 1 << 16,
            max_depth: 32,
        }
    }
}

/// What [`check_structure`] found in a frame that is within its budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameStats {
    /// msgpack values (nodes) in the frame.
    pub values: usize,
    /// Deepest nesting of maps and lists.
    pub depth: usize,
    /// Bytes of str, bin and ext payloads (what decoding copies).
    pub payload_bytes: usize,
}

/// The msgpack kind a marker byte starts, for error messages.
fn marker_kind(b: u8) -> &'static str {
    match b {
        0x00..=0x7f | 0xcc..=0xd3 | 0xe0..=0xff => "int",
        0x80..=0x8f | 0xde | 0xdf => "map",
        0x90..=0x9f | 0xdc | 0xdd => "list",
        0xa0..=0xbf | 0xd9..=0xdb => "str",
        0xc0 => "nil",
        0xc2 | 0xc3 => "bool",
        0xc4..=0xc6 => "bin",
        0xc7..=0xc9 | 0xd4..=0xd8 => "ext",
        0xca | 0xcb => "float",
        0xc1 => "reserved byte 0xc1",
    }
}

/// Walk the msgpack structure of `frame` without building anything, and refuse it if it is
/// not exactly one well-formed value or is over `limits`. Iterative (no recursion), O(1) memory
/// per nesting level, stops at the first value past the budget: a 64 MiB frame of nils is
/// refused after reading `max_values` bytes. Every length field is checked against the bytes
/// left, so a decoder run afterwards never pre-allocates more than the frame can hold.
pub fn check_structure(frame: &[u8], limits: &DecodeLimits) -> Result<FrameStats, CodecError> {
    let truncated = |pos: usize, what: &str, need: u64| {
        CodecError::Msgpack(format!(
            "truncated at byte {pos}: {what} needs {need} more bytes, the frame has {} left; \
             send the whole packb() output as one binary frame",
            frame.len().saturating_sub(pos)
        ))
    };
    let mut stats = FrameStats {
        values: 0,
        depth: 0,
        payload_bytes: 0,
    };
    // Children still to read in each open map/list, innermost last.
    let mut open: Vec<u64> = Vec::new();
    let mut pos = 0usize;
    loop {
        let Some(&b) = frame.get(pos) else {
            return Err(if frame.is_empty() {
                CodecError::Msgpack("the frame is empty; send one msgpack map".into())
            } else {
                truncated(pos, "the next value", 1)
            });
        };
        stats.values += 1;
        if stats.values > limits.max_values {
            return Err(CodecError::Budget(format!(
                "it holds more than {} msgpack values (an observation holds a few dozen); \
                 send arrays as numpy arrays (msgpack_numpy), not as nested lists",
                limits.max_values
            )));
        }
        pos += 1;
        // (payload bytes to skip, child values to read); a length field moves `pos` past it.
        let uint = |pos: usize, n: usize| -> Result<u64, CodecError> {
            let field = frame
                .get(pos..pos + n)
                .ok_or_else(|| truncated(pos, "a length field", n as u64))?;
            Ok(field.iter().fold(0u64, |acc, &x| (acc << 8) | u64::from(x)))
        };
        let (skip, children): (u64, u64) = match b {
            0x00..=0x7f | 0xe0..=0xff | 0xc0 | 0xc2 | 0xc3 => (0, 0),
            0x80..=0x8f => (0, 2 * u64::from(b & 0x0f)),
            0x90..=0x9f => (0, u64::from(b & 0x0f)),
            0xa0..=0xbf => (u64::from(b & 0x1f), 0),
            0xc1 => {
                return Err(CodecError::Msgpack(format!(
                    "byte {} is 0xc1, which msgpack never uses",
                    pos - 1
                )))
            }
            0xc4 | 0xd9 => {
                let n = uint(pos, 1)?;
                pos += 1;
                (n, 0)
            }
            0xc5 | 0xda => {
                let n = uint(pos, 2)?;
                pos += 2;
                (n, 0)
            }
            0xc6 | 0xdb => {
                let n = uint(pos, 4)?;
                pos += 4;
                (n, 0)
            }
            // ext 8/16/32: length, then a type byte, then the data.
            0xc7 => {
                let n = uint(pos, 1)?;
                pos += 1;
                (n + 1, 0)
            }
            0xc8 => {
                let n = uint(pos, 2)?;
                pos += 2;
                (n + 1, 0)
            }
            0xc9 => {
                let n = uint(pos, 4)?;
                pos += 4;
                (n + 1, 0)
            }
            0xca => (4, 0),
            0xcb => (8, 0),
            0xcc | 0xd0 => (1, 0),
            0xcd | 0xd1 => (2, 0),
            0xce | 0xd2 => (4, 0),
            0xcf | 0xd3 => (8, 0),
            0xd4 => (2, 0),
            0xd5 => (3, 0),
            0xd6 => (5, 0),
            0xd7 => (9, 0),
            0xd8 => (17, 0),
            0xdc => {
                let n = uint(pos, 2)?;
                pos += 2;
                (0, n)
            }
            0xdd => {
                let n = uint(pos, 4)?;
                pos += 4;
                (0, n)
            }
            0xde => {
                let n = uint(pos, 2)?;
                pos += 2;
                (0, 2 * n)
            }
            0xdf => {
                let n = uint(pos, 4)?;
                pos += 4;
                (0, 2 * n)
            }
        };
        let left = (frame.len() - pos) as u64;
        if skip > left {
            return Err(truncated(pos, marker_kind(b), skip));
        }
        if matches!(b, 0xa0..=0xbf | 0xc4..=0xc9 | 0xd4..=0xdb) {
            stats.payload_bytes += skip as usize;
        }
        pos += skip as usize;
        if children > 0 {
            // Each child takes at least one byte.
            if children > left {
                return Err(truncated(
                    pos,
                    &format!("a {} of {children} values", marker_kind(b)),
                    children,
                ));
            }
            if open.len() >= limits.max_depth {
                return Err(CodecError::Budget(format!(
                    "its maps/lists nest deeper than {} levels (an observation nests 2 or 3)",
                    limits.max_depth
                )));
            }
            open.push(children);
            stats.depth = stats.depth.max(open.len());
            continue;
        }
        // A value is complete: close every container it completes.
        loop {
            match open.last_mut() {
                None => {
                    if pos != frame.len() {
                        return Err(CodecError::Msgpack(format!(
                            "{} trailing bytes after the first value; send exactly one value \
                             per frame",
                            frame.len() - pos
                        )));
                    }
                    return Ok(stats);
                }
                Some(c) => {
                    *c -= 1;
                    if *c > 0 {
                        break;
                    }
                    open.pop();
                }
            }
        }
    }
}

/// Decode one binary frame into an observation map, within the default [`DecodeLimits`].
pub fn decode_observation(frame: &[u8]) -> Result<Observation, CodecError> {
    decode_observation_with(frame, &DecodeLimits::default())
}

/// Decode one binary frame into an observation map: the structure is checked against `limits`
/// first ([`check_structure`]), so nothing is built for a frame over its budget.
pub fn decode_observation_with(
    frame: &[u8],
    limits: &DecodeLimits,
) -> Result<Observation, CodecError> {
    if let Some(&b) = frame.first() {
        if !matches!(b, 0x80..=0x8f | 0xde | 0xdf) {
            return Err(CodecError::NotAMap(marker_kind(b)));
        }
    }
    check_structure(frame, limits)?;
    let mut rd = frame;
    // check_structure has bounded the depth; rmpv spends two of its levels per container (the
    // value and its body) and one per str/bin, so its own limit is a backstop at 2·depth + 4
    let value = rmpv::decode::read_value_with_max_depth(&mut rd, 2 * limits.max_depth + 4)
        .map_err(|e| CodecError::Msgpack(e.to_string()))?;
    if !rd.is_empty() {
        return Err(CodecError::Msgpack(format!(
            "{} trailing bytes after the first value; send exactly one value per frame",
            rd.len()
        )));
    }
    match value {
        Value::Map(entries) => decode_map(entries, ""),
        other => Err(CodecError::NotAMap(kind(&other))),
    }
}

fn key_str(k: &Value) -> Option<&[u8]> {
    match k {
        Value::String(s) => Some(s.as_bytes()),
        Value::Binary(b) => Some(b),
        _ => None,
    }
}

fn join(path: &str, key: &str) -> String {
    if path.is_empty() {
        key.to_string()
    } else {
        format!("{path}/{key}")
    }
}

fn decode_map(entries: Vec<(Value, Value)>, path: &str) -> Result<Observation, CodecError> {
    let mut out = BTreeMap::new();
    for (k, v) in entries {
        let key = match key_str(&k) {
            Some(b) => String::from_utf8_lossy(b).into_owned(),
            None => {
                return Err(CodecError::BadKey {
                    path: path.to_string(),
                    kind: kind(&k),
                })
            }
        };
        let item = decode_item(v, &join(path, &key))?;
        out.insert(key, item);
    }
    Ok(out)
}

fn decode_item(v: Value, path: &str) -> Result<Item, CodecError> {
    match v {
        Value::Map(entries) => {
            // openpi-client's rule: any map with the (bin) key `__ndarray__` is an array; then
            // `__npgeneric__` is a scalar. We also take str marker keys (a courtesy).
            let has = |m: &[u8]| entries.iter().any(|(k, _)| key_str(k) == Some(m));
            if has(NDARRAY) {
                decode_ndarray(entries, path).map(Item::Array)
            } else if has(NPGENERIC) {
                decode_scalar(entries, path)
            } else {
                decode_map(entries, path).map(Item::Map)
            }
        }
        Value::Array(items) => items
            .into_iter()
            .enumerate()
            .map(|(i, v)| decode_item(v, &join(path, &i.to_string())))
            .collect::<Result<Vec<_>, _>>()
            .map(Item::List),
        other => Ok(Item::Plain(other)),
    }
}

fn take(entries: &mut Vec<(Value, Value)>, key: &[u8]) -> Option<Value> {
    let i = entries.iter().position(|(k, _)| key_str(k) == Some(key))?;
    Some(entries.swap_remove(i).1)
}

fn decode_ndarray(mut entries: Vec<(Value, Value)>, path: &str) -> Result<NdArray, CodecError> {
    let bad = |reason: String| CodecError::BadArray {
        path: path.to_string(),
        reason,
    };
    let dtype = match take(&mut entries, b"dtype") {
        Some(Value::String(s)) => s
            .into_str()
            .ok_or_else(|| bad("`dtype` is not valid UTF-8".into()))?,
        Some(other) => {
            return Err(bad(format!(
                "`dtype` is a {}, expected a str such as \"<f4\"",
                kind(&other)
            )))
        }
        None => return Err(bad("marker map has no `dtype` entry".into())),
    };
    let (dtype, big_endian) = DType::parse(&dtype).map_err(bad)?;
    let shape = match take(&mut entries, b"shape") {
        Some(Value::Array(dims)) => dims
            .iter()
            .map(|d| d.as_u64().map(|d| d as usize))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| bad("`shape` must be a list of non-negative ints".into()))?,
        Some(other) => {
            return Err(bad(format!(
                "`shape` is a {}, expected a list of ints",
                kind(&other)
            )))
        }
        None => return Err(bad("marker map has no `shape` entry".into())),
    };
    let mut data = match take(&mut entries, b"data") {
        Some(Value::Binary(b)) => b,
        Some(other) => {
            return Err(bad(format!(
                "`data` is a {}, expected bin (the array's raw bytes)",
                kind(&other)
            )))
        }
        None => return Err(bad("marker map has no `data` entry".into())),
    };
    if big_endian {
        // Byte-swap each element into little-endian order.
        let n = dtype.itemsize();
        if data.len() % n == 0 {
            data.chunks_exact_mut(n).for_each(|c| c.reverse());
        }
    }
    NdArray::new(dtype, shape, data).map_err(bad)
}

fn decode_scalar(mut entries: Vec<(Value, Value)>, path: &str) -> Result<Item, CodecError> {
    let dtype = match take(&mut entries, b"dtype") {
        Some(Value::String(s)) => s.into_str().unwrap_or_default(),
        _ => {
            return Err(CodecError::BadArray {
                path: path.to_string(),
                reason: "numpy scalar has no str `dtype`".into(),
            })
        }
    };
    let value = take(&mut entries, b"data").ok_or_else(|| CodecError::BadArray {
        path: path.to_string(),
        reason: "numpy scalar has no `data`".into(),
    })?;
    Ok(Item::Scalar { dtype, value })
}

/// Convert a JSON value into the plain msgpack value the metadata frame carries.
pub fn json_to_msgpack(v: &serde_json::Value) -> Value {
    match v {
        serde_json::Value::Null => Value::Nil,
        serde_json::Value::Bool(b) => Value::Boolean(*b),
        serde_json::Value::Number(n) => {
            if let Some(u) = n.as_u64() {
                Value::from(u)
            } else if let Some(i) = n.as_i64() {
                Value::from(i)
            } else {
                Value::F64(n.as_f64().unwrap_or(f64::NAN))
            }
        }
        serde_json::Value::String(s) => Value::from(s.as_str()),
        serde_json::Value::Array(a) => Value::Array(a.iter().map(json_to_msgpack).collect()),
        serde_json::Value::Object(m) => Value::Map(
            m.iter()
                .map(|(k, v)| (Value::from(k.as_str()), json_to_msgpack(v)))
                .collect(),
        ),
    }
}

/// Encode one value as the bytes of a frame.
pub fn encode(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, value).expect("writing msgpack into a Vec cannot fail");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The spec's worked example: `{"actions": float32 [[0,1,2],[3,4,5]]}` (§5, verified bytes).
    fn spec_example() -> Vec<u8> {
        let mut b = vec![0x81, 0xa7];
        b.extend_from_slice(b"actions");
        b.push(0x84);
        b.extend_from_slice(&[0xc4, 0x0b]);
        b.extend_from_slice(b"__ndarray__");
        b.push(0xc3);
        b.extend_from_slice(&[0xc4, 0x04]);
        b.extend_from_slice(b"data");
        b.extend_from_slice(&[0xc4, 0x18]);
        for v in 0..6 {
            b.extend_from_slice(&(v as f32).to_le_bytes());
        }
        b.extend_from_slice(&[0xc4, 0x05]);
        b.extend_from_slice(b"dtype");
        b.extend_from_slice(&[0xa3]);
        b.extend_from_slice(b"<f4");
        b.extend_from_slice(&[0xc4, 0x05]);
        b.extend_from_slice(b"shape");
        b.extend_from_slice(&[0x92, 0x02, 0x03]);
        b
    }

    #[test]
    fn encodes_the_spec_example_byte_for_byte() {
        let a = NdArray::from_f32(vec![2, 3], &[0., 1., 2., 3., 4., 5.]).unwrap();
        let frame = encode(&Value::Map(vec![(Value::from("actions"), a.to_value())]));
        assert_eq!(frame, spec_example());
    }

    #[test]
    fn decodes_the_spec_example() {
        let obs = decode_observation(&spec_example()).unwrap();
        let a = obs["actions"].as_array().unwrap();
        assert_eq!(a.dtype(), DType::F32);
        assert_eq!(a.shape(), &[2, 3]);
        assert_eq!(a.to_f32_vec(), vec![0., 1., 2., 3., 4., 5.]);
    }

    #[test]
    fn parses_numpy_dtype_strings() {
        for d in DType::ALL {
            assert_eq!(DType::parse(d.numpy_str()).unwrap(), (d, false));
        }
        assert_eq!(DType::parse(">f4").unwrap(), (DType::F32, true));
        assert_eq!(DType::parse(">u1").unwrap(), (DType::U8, false));
        assert!(DType::parse("<U5").unwrap_err().contains("string array"));
        assert!(DType::parse("<c8").unwrap_err().contains("not supported"));
    }

    #[test]
    fn big_endian_data_is_byte_swapped() {
        let m = Value::Map(vec![(
            Value::from("x"),
            Value::Map(vec![
                (bin_key(NDARRAY), Value::Boolean(true)),
                (bin_key(b"dtype"), Value::from(">i2")),
                (bin_key(b"shape"), Value::Array(vec![Value::from(2)])),
                (
                    bin_key(b"data"),
                    Value::Binary(vec![0x01, 0x02, 0xff, 0xfe]),
                ),
            ]),
        )]);
        let obs = decode_observation(&encode(&m)).unwrap();
        assert_eq!(obs["x"].as_array().unwrap().to_f64_vec(), vec![258.0, -2.0]);
    }

    #[test]
    fn length_mismatch_and_bad_marker_types_are_refused() {
        let arr = |dtype: Value, data: Value| {
            Value::Map(vec![(
                Value::from("observation/state"),
                Value::Map(vec![
                    (bin_key(NDARRAY), Value::Boolean(true)),
                    (bin_key(b"dtype"), dtype),
                    (bin_key(b"shape"), Value::Array(vec![Value::from(8)])),
                    (bin_key(b"data"), data),
                ]),
            )])
        };
        let err = decode_observation(&encode(&arr(
            Value::from("<f8"),
            Value::Binary(vec![0; 60]),
        )))
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("observation/state") && err.contains("64"),
            "{err}"
        );
        let err = decode_observation(&encode(&arr(
            Value::Binary(b"<f8".to_vec()),
            Value::Binary(vec![0; 64]),
        )))
        .unwrap_err()
        .to_string();
        assert!(err.contains("`dtype` is a bin"), "{err}");
        let err = decode_observation(&encode(&arr(Value::from("<f8"), Value::from("x"))))
            .unwrap_err()
            .to_string();
        assert!(err.contains("`data` is a str"), "{err}");
    }

    #[test]
    fn non_map_and_int_keys_are_refused() {
        let err = decode_observation(&encode(&Value::Array(vec![]))).unwrap_err();
        assert!(err.to_string().contains("list"), "{err}");
        let m = Value::Map(vec![(Value::from(1), Value::Nil)]);
        assert!(matches!(
            decode_observation(&encode(&m)),
            Err(CodecError::BadKey { kind: "int", .. })
        ));
        assert!(matches!(
            decode_observation(&[0x81]),
            Err(CodecError::Msgpack(_))
        ));
    }

    /// `{"x": [nil × n]}` with an array32 header: the probe's nil bomb.
    fn nil_bomb(n: usize) -> Vec<u8> {
        let mut b = vec![0x81, 0xa1, b'x', 0xdd];
        b.extend_from_slice(&(n as u32).to_be_bytes());
        b.resize(b.len() + n, 0xc0);
        b
    }

    #[test]
    fn the_value_budget_is_exact_and_a_nil_bomb_is_refused_before_decoding() {
        let limits = DecodeLimits {
            max_values: 100,
            max_depth: 8,
        };
        // map + key + list + 97 nils = 100 values: accepted; one more nil is not.
        let stats = check_structure(&nil_bomb(97), &limits).unwrap();
        assert_eq!(
            (stats.values, stats.depth, stats.payload_bytes),
            (100, 2, 1)
        );
        assert_eq!(
            decode_observation_with(&nil_bomb(97), &limits).unwrap()["x"],
            Item::List(vec![Item::Plain(Value::Nil); 97])
        );
        let err = decode_observation_with(&nil_bomb(98), &limits).unwrap_err();
        assert!(
            matches!(&err, CodecError::Budget(m) if m.contains("more than 100 msgpack values")),
            "{err}"
        );
        // 16 MiB of nils with the default budget: refused after 65 536 of them.
        let t = std::time::Instant::now();
        let err = decode_observation(&nil_bomb(16 << 20)).unwrap_err();
        assert!(matches!(err, CodecError::Budget(_)), "{err}");
        assert!(
            t.elapsed() < std::time::Duration::from_secs(2),
            "{:?}",
            t.elapsed()
        );
    }

    #[test]
    fn nesting_is_bounded_without_recursion() {
        let limits = DecodeLimits {
            max_values: 1 << 20,
            max_depth: 32,
        };
        // {"a": [[[...[nil]...]]]}: the map is depth 1, then `lists` lists.
        let nested = |lists: usize| {
            let mut b = vec![0x81, 0xa1, b'a'];
            b.resize(3 + lists, 0x91);
            b.push(0xc0);
            b
        };
        assert_eq!(check_structure(&nested(31), &limits).unwrap().depth, 32);
        decode_observation_with(&nested(31), &limits).unwrap();
        let err = decode_observation_with(&nested(32), &limits).unwrap_err();
        assert!(
            matches!(&err, CodecError::Budget(m) if m.contains("deeper than 32")),
            "{err}"
        );
        // 1 M levels: refused at level 33, no stack overflow.
        assert!(matches!(
            decode_observation_with(&nested(1 << 20), &limits),
            Err(CodecError::Budget(_))
        ));
    }

    #[test]
    fn declared_lengths_beyond_the_frame_are_refused() {
        // A map declaring 2^32 − 1 entries, a bin declaring 4 GiB, a str32, an ext32.
        let cases: Vec<Vec<u8>> = vec![
            vec![0xdf, 0xff, 0xff, 0xff, 0xff, 0xa1, b'a', 0xc0],
            vec![0x81, 0xa1, b'a', 0xc6, 0xff, 0xff, 0xff, 0xff, 0],
            vec![0x81, 0xa1, b'a', 0xdb, 0x00, 0x01, 0x00, 0x00, b'x'],
            vec![0x81, 0xa1, b'a', 0xc9, 0x00, 0x00, 0x10, 0x00, 1, 2],
            vec![0x81, 0xa1, b'a', 0xcb, 0, 0, 0],
            vec![0x81, 0xa1, b'a', 0xdd, 0, 0],
            vec![0x81, 0xa1],
            vec![],
        ];
        for frame in cases {
            match decode_observation(&frame) {
                Err(CodecError::Msgpack(m)) => assert!(
                    m.contains("truncated") || m.contains("empty"),
                    "{frame:x?}: {m}"
                ),
                other => panic!("{frame:x?}: {other:?}"),
            }
        }
        assert!(matches!(
            decode_observation(&[0x81, 0xa1, b'a', 0xc1]),
            Err(CodecError::Msgpack(m)) if m.contains("0xc1")
        ));
        assert!(matches!(
            decode_observation(&[0x81, 0xa1, b'a', 0xc0, 0xc0]),
            Err(CodecError::Msgpack(m)) if m.contains("1 trailing bytes")
        ));
    }

    #[test]
    fn every_dtype_converts_to_f64() {
        let cases: Vec<(DType, Vec<u8>, Vec<f64>)> = vec![
            (DType::Bool, vec![0, 1, 2], vec![0., 1., 1.]),
            (DType::U8, vec![0, 255], vec![0., 255.]),
            (DType::I8, vec![0x80, 0x7f], vec![-128., 127.]),
            (DType::U16, 65535u16.to_le_bytes().to_vec(), vec![65535.]),
            (DType::I16, (-3i16).to_le_bytes().to_vec(), vec![-3.]),
            (
                DType::F16,
                half::f16::from_f32(0.5).to_le_bytes().to_vec(),
                vec![0.5],
            ),
            (DType::U32, 7u32.to_le_bytes().to_vec(), vec![7.]),
            (DType::I32, (-7i32).to_le_bytes().to_vec(), vec![-7.]),
            (DType::F32, 1.25f32.to_le_bytes().to_vec(), vec![1.25]),
            (DType::U64, 9u64.to_le_bytes().to_vec(), vec![9.]),
            (DType::I64, (-9i64).to_le_bytes().to_vec(), vec![-9.]),
            (DType::F64, 2.5f64.to_le_bytes().to_vec(), vec![2.5]),
        ];
        for (d, bytes, want) in cases {
            let n = bytes.len() / d.itemsize();
            let a = NdArray::new(d, vec![n], bytes).unwrap();
            assert_eq!(a.to_f64_vec(), want, "{d}");
        }
    }
}
