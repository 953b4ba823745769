//! Crafted `torch.save` archives: a zip member declaring 1 TiB, pickle memo bombs, a stride
//! that overflows, a global outside the allow-list, and the limits' edges.

use std::path::Path;

use robust_wam::torch_pt::{read_pt, read_pt_value, torch_save_bytes, PtDType, PtTensor};

use super::{run_child, CHILD_LIMIT_MIB};

/// A stored zip of `records`; `declare` overrides a record's size in the headers (through a
/// zip64 extra field), the bytes stay what they are.
pub fn zip_of(records: &[(&str, &[u8])], declare: Option<(&str, u64)>) -> Vec<u8> {
    let mut out = Vec::new();
    let mut central = Vec::new();
    for (name, data) in records {
        let offset = out.len() as u32;
        let crc = crc32fast::hash(data);
        let size = match declare {
            Some((n, s)) if n == *name => s,
            _ => data.len() as u64,
        };
        let big = size >= u32::MAX as u64;
        let mut extra = vec![];
        if big {
            extra.extend_from_slice(&1u16.to_le_bytes());
            extra.extend_from_slice(&16u16.to_le_bytes());
            extra.extend_from_slice(&size.to_le_bytes());
            extra.extend_from_slice(&size.to_le_bytes());
        }
        let size32 = if big { u32::MAX } else { size as u32 };
        let version: u16 = if big { 45 } else { 20 };
        let mut h = vec![];
        h.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
        h.extend_from_slice(&version.to_le_bytes());
        h.extend_from_slice(&0u16.to_le_bytes()); // flags
        h.extend_from_slice(&0u16.to_le_bytes()); // stored
        h.extend_from_slice(&[0u8; 4]); // time, date
        h.extend_from_slice(&crc.to_le_bytes());
        h.extend_from_slice(&size32.to_le_bytes());
        h.extend_from_slice(&size32.to_le_bytes());
        h.extend_from_slice(&(name.len() as u16).to_le_bytes());
        h.extend_from_slice(&(extra.len() as u16).to_le_bytes());
        h.extend_from_slice(name.as_bytes());
        h.extend_from_slice(&extra);
        out.extend_from_slice(&h);
        out.extend_from_slice(data);
        let c = &mut central;
        c.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
        c.extend_from_slice(&version.to_le_bytes()); // made by
        c.extend_from_slice(&version.to_le_bytes()); // needed
        c.extend_from_slice(&0u16.to_le_bytes());
        c.extend_from_slice(&0u16.to_le_bytes());
        c.extend_from_slice(&[0u8; 4]);
        c.extend_from_slice(&crc.to_le_bytes());
        c.extend_from_slice(&size32.to_le_bytes());
        c.extend_from_slice(&size32.to_le_bytes());
        c.extend_from_slice(&(name.len() as u16).to_le_bytes());
        c.extend_from_slice(&(extra.len() as u16).to_le_bytes());
        c.extend_from_slice(&[0u8; 6]); // comment len, disk, internal attrs
        c.extend_from_slice(&0u32.to_le_bytes()); // external attrs
        c.extend_from_slice(&offset.to_le_bytes());
        c.extend_from_slice(name.as_bytes());
        c.extend_from_slice(&extra);
    }
    let cd_offset = out.len() as u32;
    out.extend_from_slice(&central);
    out.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
    out.extend_from_slice(&[0u8; 4]);
    let n = records.len() as u16;
    out.extend_from_slice(&n.to_le_bytes());
    out.extend_from_slice(&n.to_le_bytes());
    out.extend_from_slice(&(central.len() as u32).to_le_bytes());
    out.extend_from_slice(&cd_offset.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    out
}

/// A torch.save-shaped archive (`a/data.pkl`, `a/byteorder`, then `a/data/<key>` records).
pub fn archive(pickle: &[u8], storages: &[(&str, &[u8])], declare: Option<(&str, u64)>) -> Vec<u8> {
    let names: Vec<String> = storages
        .iter()
        .map(|(k, _)| format!("a/data/{k}"))
        .collect();
    let mut records: Vec<(&str, &[u8])> =
        vec![("a/data.pkl", pickle), ("a/byteorder", &b"little"[..])];
    for ((_, d), n) in storages.iter().zip(&names) {
        records.push((n.as_str(), *d));
    }
    zip_of(&records, declare)
}

/// Pickle bytes, written by hand (protocol 2, the opcodes torch.save uses).
#[derive(Default)]
pub struct Pk(pub Vec<u8>);

impl Pk {
    pub fn new() -> Self {
        Pk(vec![0x80, 2])
    }
    pub fn op(mut self, b: &[u8]) -> Self {
        self.0.extend_from_slice(b);
        self
    }
    pub fn global(self, module: &str, name: &str) -> Self {
        self.op(format!("c{module}\n{name}\n").as_bytes())
    }
    pub fn str(mut self, s: &str) -> Self {
        self.0.push(b'X');
        self.0.extend_from_slice(&(s.len() as u32).to_le_bytes());
        self.0.extend_from_slice(s.as_bytes());
        self
    }
    /// An int (LONG1 with 8 bytes, any i64).
    pub fn int(mut self, v: i64) -> Self {
        self.0.extend_from_slice(&[0x8a, 8]);
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn ints(self, vs: &[i64]) -> Self {
        vs.iter().fold(self.op(b"("), |p, &v| p.int(v)).op(b"t")
    }
    /// `_rebuild_tensor_v2(('storage', FloatStorage, key, 'cpu', numel), offset, shape,
    /// stride, False, OrderedDict())`.
    pub fn tensor(self, key: &str, numel: i64, offset: i64, shape: &[i64], stride: &[i64]) -> Self {
        self.global("torch._utils", "_rebuild_tensor_v2")
            .op(b"(")
            .op(b"(")
            .str("storage")
            .global("torch", "FloatStorage")
            .str(key)
            .str("cpu")
            .int(numel)
            .op(b"tQ")
            .int(offset)
            .ints(shape)
            .ints(stride)
            .op(&[0x89])
            .global("collections", "OrderedDict")
            .op(b")R")
            .op(b"tR")
    }
    pub fn stop(self) -> Vec<u8> {
        self.op(b".").0
    }
}

/// `{name: tensor}` over one storage `key`.
pub fn one_tensor_pickle(
    name: &str,
    key: &str,
    numel: i64,
    shape: &[i64],
    stride: &[i64],
) -> Vec<u8> {
    Pk::new()
        .op(b"}(")
        .str(name)
        .tensor(key, numel, 0, shape, stride)
        .op(b"u")
        .stop()
}

/// A memo bomb: `levels` tuples, each holding `fan` memo gets of the previous one (the old
/// reader cloned each get: `fan^levels` objects from a few hundred bytes).
pub fn memo_bomb(fan: usize, levels: usize) -> Vec<u8> {
    let mut p = Pk::new().op(b"K\x01q\x00");
    for l in 1..=levels {
        p = p.op(b"(");
        for _ in 0..fan {
            p = p.op(&[b'h', (l - 1) as u8]);
        }
        p = p.op(&[b't', b'q', l as u8]);
    }
    p.stop()
}

/// Child side: read `path` both ways and print the outcome.
pub fn child(path: &Path) {
    match read_pt_value(path) {
        Ok(_) => println!("CHILD read_pt_value: ok"),
        Err(e) => println!("CHILD read_pt_value error: {e}"),
    }
    match read_pt(path) {
        Ok(_) => println!("CHILD read_pt: ok"),
        Err(e) => println!("CHILD read_pt error: {e}"),
    }
    // What `predict` / `export` call: the error names the file.
    match robust_wam::wam::fastwam::checkpoint::read_checkpoint(path) {
        Ok(_) => println!("CHILD read_checkpoint: ok"),
        Err(e) => println!("CHILD read_checkpoint error: {e}"),
    }
}

/// Write `bytes` to a temp `.pt`, run the child under the memory limit, assert it ended
/// cleanly with both readers refusing the file with `needle` in the message.
/// The child's report line starting at `tag` (libtest may print `test child_entry ... ` in
/// front of the first one).
fn child_line<'a>(output: &'a str, tag: &str) -> Option<&'a str> {
    output.lines().find_map(|l| l.find(tag).map(|i| &l[i..]))
}

fn refused_in_child(name: &str, bytes: &[u8], needle: &str) -> String {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join(name);
    std::fs::write(&p, bytes).unwrap();
    let r = run_child("pt", &p, CHILD_LIMIT_MIB);
    assert!(
        r.ok,
        "{name}: the child probe died (abort / out of memory / panic):\n{}",
        r.output
    );
    for reader in ["read_pt_value", "read_pt", "read_checkpoint"] {
        let line = child_line(&r.output, &format!("CHILD {reader} "))
            .unwrap_or_else(|| panic!("{name}: no {reader} line:\n{}", r.output));
        assert!(
            line.contains("error") && line.contains(needle),
            "{name}: {reader}: expected an error containing {needle:?}, got: {line}"
        );
    }
    let ck = child_line(&r.output, "CHILD read_checkpoint").unwrap();
    assert!(
        ck.contains(&p.display().to_string()),
        "{name}: the file is named: {ck}"
    );
    assert!(r.elapsed.as_secs() < 60, "{name}: took {:?}", r.elapsed);
    r.output
}

#[test]
fn zip_member_declaring_1_tib_is_refused_without_allocating_it() {
    let pickle = one_tensor_pickle("w", "0", 2, &[2], &[1]);
    let data = [0u8; 8];
    // The storage record declares 1 TiB.
    let f = archive(&pickle, &[("0", &data[..])], Some(("a/data/0", 1 << 40)));
    assert!(f.len() < 1024, "{} bytes", f.len());
    refused_in_child("tib_storage.pt", &f, "declares 1099511627776 bytes");
    // data.pkl itself declares 1 TiB.
    let f = archive(&pickle, &[("0", &data[..])], Some(("a/data.pkl", 1 << 40)));
    refused_in_child(
        "tib_pickle.pt",
        &f,
        "record a/data.pkl declares 1099511627776 bytes",
    );
}

#[test]
fn storage_larger_than_the_file_is_refused_before_reading() {
    // The pickle says the storage has 2^40 floats; the record holds 8 bytes.
    let pickle = one_tensor_pickle("w", "0", 1 << 40, &[2], &[1]);
    let f = archive(&pickle, &[("0", &[0u8; 8][..])], None);
    refused_in_child("big_storage.pt", &f, "but the whole file is");
}

#[test]
fn memo_bombs_are_refused_within_budget() {
    // 10^8 and 16^8 objects from a few hundred bytes.
    for (fan, levels) in [(10, 8), (16, 8)] {
        let pickle = memo_bomb(fan, levels);
        let f = archive(&pickle, &[], None);
        assert!(f.len() < 1024, "{} bytes", f.len());
        let out = refused_in_child(&format!("bomb_{fan}_{levels}.pt"), &f, "memo bomb");
        assert!(out.contains("data.pkl"), "{out}");
    }
}

#[test]
fn huge_string_length_is_refused_without_allocating() {
    // BINUNICODE declaring 4 GiB - 1 with 3 bytes behind it.
    let pickle = Pk::new().op(b"X\xff\xff\xff\xffabc").stop();
    refused_in_child("long_str.pt", &archive(&pickle, &[], None), "are left");
}

#[test]
fn overflowing_stride_is_an_error_not_a_panic() {
    let data = 1.0f32.to_le_bytes().repeat(4);
    for (shape, stride, needle) in [
        (vec![5i64], vec![i64::MAX], "overflows"),
        (vec![1 << 62, 1 << 62], vec![1, 1], "overflows"),
        (vec![2, 2], vec![1, 4], "reaches element"),
        (vec![8], vec![0], "more than its"),
        (vec![2], vec![-1], "non-negative"),
    ] {
        let pickle = one_tensor_pickle("w", "0", 4, &shape, &stride);
        let f = archive(&pickle, &[("0", &data[..])], None);
        let out = refused_in_child("stride.pt", &f, needle);
        assert!(out.contains("\"w\""), "the entry is named: {out}");
    }
}

#[test]
fn globals_outside_the_allow_list_are_refused_by_name() {
    // {"mot": {"w": <tensor>, "evil": os.system(("echo hi",))}}: the old reader skipped it.
    let pickle = Pk::new()
        .op(b"}(")
        .str("mot")
        .op(b"}(")
        .str("w")
        .tensor("0", 1, 0, &[1], &[1])
        .str("evil")
        .global("os", "system")
        .op(b"(")
        .str("echo hi")
        .op(b"tR")
        .op(b"u")
        .op(b"u")
        .stop();
    let f = archive(&pickle, &[("0", &[0u8; 4][..])], None);
    refused_in_child("global.pt", &f, "refusing the global `os.system`");
    // And a custom class where a tensor would be.
    let pickle = Pk::new()
        .op(b"}(")
        .str("w")
        .global("__main__", "Payload")
        .op(b")R")
        .op(b"u")
        .stop();
    refused_in_child(
        "class.pt",
        &archive(&pickle, &[], None),
        "`__main__.Payload`",
    );
}

#[test]
fn deep_nesting_is_refused() {
    let mut p = Pk::new().op(b"N");
    for _ in 0..100_000 {
        p = p.op(&[0x85]); // TUPLE1
    }
    refused_in_child("deep.pt", &archive(&p.stop(), &[], None), "nest deeper");
}

/// The limits leave real files alone: a valid archive written by our writer (PyTorch's
/// layout), with a view sharing a storage, reads back through the hand-made zip too.
#[test]
fn valid_archives_still_read() {
    let t = PtTensor {
        dtype: PtDType::F32,
        shape: vec![2, 2],
        data: [1.0f32, 2.0, 3.0, 4.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
    };
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ok.pt");
    std::fs::write(
        &p,
        torch_save_bytes(&[("w", &t)], "ok", &"1".repeat(40)).unwrap(),
    )
    .unwrap();
    assert_eq!(read_pt(&p).unwrap().get("w").unwrap().0, &t);

    // Two views of one storage (tied weights), the second transposed.
    let pickle = Pk::new()
        .op(b"}(")
        .str("a")
        .tensor("0", 4, 0, &[2, 2], &[2, 1])
        .str("b")
        .tensor("0", 4, 0, &[2, 2], &[1, 2])
        .op(b"u")
        .stop();
    std::fs::write(&p, archive(&pickle, &[("0", t.data.as_slice())], None)).unwrap();
    let a = read_pt(&p).unwrap();
    assert_eq!(a.get("a").unwrap().0, &t);
    let b: Vec<f32> = a
        .get("b")
        .unwrap()
        .0
        .data
        .chunks(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    assert_eq!(b, [1.0, 3.0, 2.0, 4.0]);
    // Dict order is the file's (a, then b).
    let names: Vec<&str> = a.tensors.iter().map(|(n, _, _)| n.as_str()).collect();
    assert_eq!(names, ["a", "b"]);
}
