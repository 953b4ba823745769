//! The reference's text-embedding cache files: reading the fixture `.pt` files (bf16 views at
//! an offset into a batch storage, `BoolStorage`, `.<name>.tmp/` record prefix), writing the
//! same format, and checking our files against the reference's structure record by record.

mod common;

use std::path::{Path, PathBuf};

use candle_core::pickle::{Object, Stack};
use candle_core::{DType, Device, IndexOp, Tensor};
use common::prompt_cases;
use robust_wam::text::{
    cache_file_name, read_cache_pt, read_cache_safetensors, safetensors_name, write_cache_pt,
    write_cache_safetensors, TextEmbedding, FASTWAM_ENC_ID,
};
use robust_wam::torch_pt::{read_pt, PtDType};

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn fixture(name: &str) -> PathBuf {
    common::fixture("umt5", name)
}

fn bits(t: &Tensor) -> Result<Vec<u16>> {
    Ok(t.flatten_all()?
        .to_vec1::<half::bf16>()?
        .iter()
        .map(|v| v.to_bits())
        .collect())
}

#[test]
fn reads_the_reference_cache_files_exactly() -> Result<()> {
    let cases = prompt_cases()?;
    let ref_t = candle_core::safetensors::load(fixture("cases.safetensors"), &Device::Cpu)?;
    let hidden = &ref_t["prompts.bf16.last_hidden_state"];
    let mask = ref_t["prompts.attention_mask"].to_vec2::<i64>()?;
    for (i, c) in cases.iter().enumerate() {
        assert_eq!(
            cache_file_name(&c.prompt, 128, FASTWAM_ENC_ID),
            c.cache_file
        );
        let path = fixture(&format!("cache/{}", c.cache_file));
        let emb = read_cache_pt(&path, &Device::Cpu)?;
        assert_eq!(emb.context.dtype(), DType::BF16);
        assert_eq!(emb.context.dims(), &[128, 64]);
        assert_eq!(
            bits(&emb.context)?,
            bits(&hidden.i(i)?)?,
            "context of {}",
            c.cache_file
        );
        let want: Vec<bool> = mask[i].iter().map(|m| *m != 0).collect();
        assert_eq!(emb.mask, want, "mask of {}", c.cache_file);

        // How it sat in the file: a view into the whole [4, 128, 64] batch storage.
        let archive = read_pt(&path)?;
        let entries: Vec<String> = {
            let mut e = archive.records.clone();
            e.sort();
            e
        };
        let mut want_entries = c.cache_zip_entries.clone();
        want_entries.sort();
        assert_eq!(entries, want_entries);
        assert_eq!(archive.prefix, format!(".{}.tmp/", c.cache_file));
        let (ctx, ctx_info) = archive.get("context").expect("context entry");
        let (m, m_info) = archive.get("mask").expect("mask entry");
        assert_eq!(ctx.dtype, PtDType::BF16);
        assert_eq!(m.dtype, PtDType::Bool);
        assert_eq!(ctx_info.storage_numel, c.cache_context_storage_numel);
        assert_eq!(ctx_info.offset, c.cache_context_storage_offset);
        assert_eq!(m_info.offset, c.cache_mask_storage_offset);
    }
    Ok(())
}

/// (name without prefix, version, flags, method, time, date, data offset % 64, extra-field tag,
/// has data descriptor)
type LocalShape = (String, u16, u16, u16, u16, u16, usize, Vec<u8>, bool);
/// (made by, needed, flags, method, extra len, comment len, internal attrs, external attrs)
type CentralShape = (u16, u16, u16, u16, u16, u16, u16, u32);

/// Zip structure of one file, everything but names, CRCs, sizes and offsets.
#[derive(Debug, PartialEq)]
struct ZipShape {
    locals: Vec<LocalShape>,
    centrals: Vec<CentralShape>,
    zip64: (u64, u16, u16, u64),
    eocd_entries: u16,
}

fn u16_at(d: &[u8], o: usize) -> u16 {
    u16::from_le_bytes([d[o], d[o + 1]])
}
fn u32_at(d: &[u8], o: usize) -> u32 {
    u32::from_le_bytes(d[o..o + 4].try_into().unwrap())
}
fn u64_at(d: &[u8], o: usize) -> u64 {
    u64::from_le_bytes(d[o..o + 8].try_into().unwrap())
}

fn zip_shape(d: &[u8], prefix: &str) -> ZipShape {
    let eocd = d.len() - 22;
    assert_eq!(u32_at(d, eocd), 0x0605_4b50);
    let entries = u16_at(d, eocd + 10);
    let cd = u32_at(d, eocd + 16) as usize;
    let loc = eocd - 20;
    assert_eq!(u32_at(d, loc), 0x0706_4b50);
    let z64 = u64_at(d, loc + 8) as usize;
    assert_eq!(u32_at(d, z64), 0x0606_4b50);
    let zip64 = (
        u64_at(d, z64 + 4),
        u16_at(d, z64 + 12),
        u16_at(d, z64 + 14),
        u64_at(d, z64 + 32),
    );
    let mut locals = Vec::new();
    let mut centrals = Vec::new();
    let mut c = cd;
    for _ in 0..entries {
        assert_eq!(u32_at(d, c), 0x0201_4b50);
        let nlen = u16_at(d, c + 28) as usize;
        let xlen = u16_at(d, c + 30);
        let clen = u16_at(d, c + 32);
        centrals.push((
            u16_at(d, c + 4),
            u16_at(d, c + 6),
            u16_at(d, c + 8),
            u16_at(d, c + 10),
            xlen,
            clen,
            u16_at(d, c + 36),
            u32_at(d, c + 38),
        ));
        let size = u32_at(d, c + 24) as usize;
        let off = u32_at(d, c + 42) as usize;
        let name = String::from_utf8(d[c + 46..c + 46 + nlen].to_vec()).unwrap();
        assert_eq!(u32_at(d, off), 0x0403_4b50);
        let lnlen = u16_at(d, off + 26) as usize;
        let lxlen = u16_at(d, off + 28) as usize;
        let data = off + 30 + lnlen + lxlen;
        let extra = &d[off + 30 + lnlen..data];
        let pad_ok = extra.len() >= 4 && extra[4..].iter().all(|b| *b == b'Z');
        assert!(pad_ok, "FB padding of {name}");
        let dd = u32_at(d, data + size) == 0x0807_4b50;
        locals.push((
            name.strip_prefix(prefix).unwrap().to_string(),
            u16_at(d, off + 4),
            u16_at(d, off + 6),
            u16_at(d, off + 8),
            u16_at(d, off + 10),
            u16_at(d, off + 12),
            data % 64,
            extra[..2].to_vec(),
            dd,
        ));
        c += 46 + nlen + xlen as usize + clen as usize;
    }
    ZipShape {
        locals,
        centrals,
        zip64,
        eocd_entries: entries,
    }
}

/// data.pkl parsed, with storage sizes and offsets (which legitimately differ: the
/// reference's tensors are views into a batch, ours are compact) set to 0.
fn normalized_pickle(path: &Path) -> Result<Object> {
    let file = std::fs::File::open(path)?;
    let mut zip = zip::ZipArchive::new(file)?;
    let name = (0..zip.len())
        .map(|i| zip.by_index(i).unwrap().name().unwrap().to_string())
        .find(|n| n.ends_with("data.pkl"))
        .unwrap();
    let mut buf = Vec::new();
    std::io::Read::read_to_end(&mut zip.by_name(&name)?, &mut buf)?;
    let mut stack = Stack::empty();
    stack.read_loop(&mut std::io::BufReader::new(buf.as_slice()))?;
    let obj = stack.finalize()?;
    fn norm(o: Object) -> Object {
        match o {
            Object::Dict(items) => {
                Object::Dict(items.into_iter().map(|(k, v)| (k, norm(v))).collect())
            }
            Object::Reduce { callable, args } => {
                let args = match *args {
                    Object::Tuple(mut t) if t.len() == 6 => {
                        if let Object::PersistentLoad(pid) = &mut t[0] {
                            if let Object::Tuple(p) = pid.as_mut() {
                                p[4] = Object::Int(0);
                            }
                        }
                        t[1] = Object::Int(0);
                        Object::Tuple(t)
                    }
                    other => other,
                };
                Object::Reduce {
                    callable,
                    args: Box::new(args),
                }
            }
            other => other,
        }
    }
    Ok(norm(obj))
}

#[test]
fn written_pt_has_the_reference_structure_and_reads_back() -> Result<()> {
    let cases = prompt_cases()?;
    let dir = tempfile::tempdir()?;
    for c in &cases {
        let src = fixture(&format!("cache/{}", c.cache_file));
        let emb = read_cache_pt(&src, &Device::Cpu)?;
        let dst = dir.path().join(&c.cache_file);
        write_cache_pt(&dst, &emb)?;
        // No temp file left behind.
        let leftovers: Vec<_> = std::fs::read_dir(dir.path())?
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().contains(".tmp."))
            .collect();
        assert!(leftovers.is_empty());

        let back = read_cache_pt(&dst, &Device::Cpu)?;
        assert_eq!(bits(&back.context)?, bits(&emb.context)?);
        assert_eq!(back.mask, emb.mask);

        let prefix = format!(".{}.tmp/", c.cache_file);
        let ours = std::fs::read(&dst)?;
        let theirs = std::fs::read(&src)?;
        assert_eq!(zip_shape(&ours, &prefix), zip_shape(&theirs, &prefix));
        assert_eq!(normalized_pickle(&dst)?, normalized_pickle(&src)?);
        // Ours are compact, as a CUDA run of the reference writes them.
        let a = read_pt(&dst)?;
        let (_, info) = a.get("context").unwrap();
        assert_eq!(info.offset, 0);
        assert_eq!(info.storage_numel, 128 * 64);
        assert_eq!(a.prefix, prefix);
    }
    Ok(())
}

fn record(path: &Path, suffix: &str) -> Result<Vec<u8>> {
    let mut zip = zip::ZipArchive::new(std::fs::File::open(path)?)?;
    let name = (0..zip.len())
        .map(|i| zip.by_index(i).unwrap().name().unwrap().to_string())
        .find(|n| n.ends_with(suffix))
        .unwrap();
    let mut buf = Vec::new();
    std::io::Read::read_to_end(&mut zip.by_name(&name)?, &mut buf)?;
    Ok(buf)
}

/// Byte-level: the first fixture file's tensors sit at offset 0, so its data.pkl differs from
/// a compact save only in the two storage sizes (32768 → 8192 elements for `context`,
/// BININT2 either way; 512 → 128 for `mask`, BININT2 → BININT1).
#[test]
fn written_pickle_is_byte_identical_up_to_storage_sizes() -> Result<()> {
    let c = &prompt_cases()?[0];
    assert_eq!(c.cache_context_storage_offset, 0);
    let src = fixture(&format!("cache/{}", c.cache_file));
    let dir = tempfile::tempdir()?;
    let dst = dir.path().join(&c.cache_file);
    write_cache_pt(&dst, &read_cache_pt(&src, &Device::Cpu)?)?;
    let theirs = record(&src, "data.pkl")?;
    let ctx_numel = [b'M', 0x00, 0x80]; // 32768
    let mask_numel = [b'M', 0x00, 0x02]; // 512
    let pos = |hay: &[u8], needle: &[u8]| hay.windows(needle.len()).position(|w| w == needle);
    let i = pos(&theirs, &ctx_numel).expect("context numel in the reference pickle");
    let mut expected = theirs.clone();
    expected.splice(i..i + 3, [b'M', 0x00, 0x20]); // 8192
    let j = pos(&expected, &mask_numel).expect("mask numel in the reference pickle");
    expected.splice(j..j + 3, [b'K', 0x80]); // 128
    assert_eq!(record(&dst, "data.pkl")?, expected);
    for r in [
        ".format_version",
        ".storage_alignment",
        "byteorder",
        "version",
    ] {
        assert_eq!(record(&dst, r)?, record(&src, r)?, "record {r}");
    }
    assert_eq!(record(&dst, ".data/serialization_id")?.len(), 40);
    Ok(())
}

#[test]
fn safetensors_twin_round_trips() -> Result<()> {
    let c = &prompt_cases()?[1];
    let emb = read_cache_pt(&fixture(&format!("cache/{}", c.cache_file)), &Device::Cpu)?;
    let dir = tempfile::tempdir()?;
    let p = dir.path().join(safetensors_name(&c.cache_file));
    assert!(p
        .to_string_lossy()
        .ends_with(".t5_len128.wan22ti2v5b.safetensors"));
    write_cache_safetensors(&p, &emb, &c.prompt)?;
    let back = read_cache_safetensors(&p, &Device::Cpu)?;
    assert_eq!(bits(&back.context)?, bits(&emb.context)?);
    assert_eq!(back.mask, emb.mask);
    // Zeroed context: padded rows exactly 0, valid rows untouched.
    let z = back.zeroed_context()?.to_dtype(DType::F32)?;
    let n = back.n_valid();
    assert_eq!(n, 43);
    let pad_max = z.i(n..)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
    assert_eq!(pad_max, 0.0);
    let valid = (z.i(..n)? - emb.context.to_dtype(DType::F32)?.i(..n)?)?
        .abs()?
        .flatten_all()?
        .max(0)?
        .to_scalar::<f32>()?;
    assert_eq!(valid, 0.0);
    Ok(())
}

#[test]
fn bad_cache_files_are_named() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let p = dir.path().join("junk.pt");
    std::fs::write(&p, b"not a zip")?;
    let msg = read_cache_pt(&p, &Device::Cpu).unwrap_err().to_string();
    assert!(
        msg.contains("junk.pt") && msg.contains("not a torch.save"),
        "{msg}"
    );
    let emb = TextEmbedding {
        context: Tensor::zeros((4, 2), DType::BF16, &Device::Cpu)?,
        mask: vec![true; 3],
    };
    let msg = write_cache_pt(&dir.path().join("x.pt"), &emb)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("4 rows but mask has 3"), "{msg}");
    Ok(())
}
