//! A small deterministic mutation fuzzer over valid fixtures: seeded byte flips, truncations,
//! length-field edits (any little-endian u32/u64 that looks like a size or offset is set to 0,
//! ±1, 2^31, 2^32-1 or 2^40), JSON leaf edits, and for `.pt` files, mutations of `data.pkl`
//! re-zipped with a correct CRC (so they reach the unpickler). Every case must end in `Ok` or an
//! `Err` with a message, without a panic, an abort, or a long stall. The loop runs in a child
//! process under the address-space limit, so an allocation a file dictates kills only the child
//! and the last `case` line names the culprit.

use std::io::Read;
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use robust_wam::data::LeRobotDataset;
use robust_wam::torch_pt::{read_pt, read_pt_value, torch_save_bytes, PtDType, PtTensor};

use super::pt::{archive, one_tensor_pickle, zip_of};
use super::targets::{read_all, targets_dir};
use super::{run_child, CHILD_LIMIT_MIB};

/// Longest a single case may take before it counts as a stall (debug build, loaded CI box).
const CASE_LIMIT: Duration = Duration::from_secs(10);

/// One mutation of `data`, chosen by `rng`; returns a short description.
fn mutate(rng: &mut StdRng, data: &mut Vec<u8>, json: bool) -> String {
    let kind = rng.gen_range(0..if json { 5 } else { 4 });
    match kind {
        0 => {
            let n = rng.gen_range(1..=8);
            for _ in 0..n {
                if data.is_empty() {
                    break;
                }
                let i = rng.gen_range(0..data.len());
                data[i] = rng.gen();
            }
            format!("flip {n} bytes")
        }
        1 => {
            let at = rng.gen_range(0..=data.len());
            data.truncate(at);
            format!("truncate at {at}")
        }
        2 | 3 => {
            // A little-endian word whose value could be a size or offset into this file.
            let wide = kind == 3;
            let w = if wide { 8 } else { 4 };
            let len = data.len() as u64;
            let spots: Vec<usize> = (0..data.len().saturating_sub(w))
                .filter(|&i| {
                    let v = if wide {
                        u64::from_le_bytes(data[i..i + 8].try_into().unwrap())
                    } else {
                        u32::from_le_bytes(data[i..i + 4].try_into().unwrap()) as u64
                    };
                    v > 0 && v <= len
                })
                .collect();
            if spots.is_empty() {
                data.push(rng.gen());
                return "append a byte".into();
            }
            let i = spots[rng.gen_range(0..spots.len())];
            let old = if wide {
                u64::from_le_bytes(data[i..i + 8].try_into().unwrap())
            } else {
                u32::from_le_bytes(data[i..i + 4].try_into().unwrap()) as u64
            };
            let new = [
                0,
                old + 1,
                old - 1,
                1 << 31,
                u32::MAX as u64,
                1 << 40,
                u64::MAX,
            ][rng.gen_range(0..7)];
            if wide {
                data[i..i + 8].copy_from_slice(&new.to_le_bytes());
            } else {
                data[i..i + 4].copy_from_slice(&(new as u32).to_le_bytes());
            }
            format!("length field at {i}: {old} -> {new}")
        }
        _ => json_mutate(rng, data),
    }
}

/// Replace one leaf of a JSON (or JSON-lines) text with a hostile value.
fn json_mutate(rng: &mut StdRng, data: &mut Vec<u8>) -> String {
    let text = String::from_utf8_lossy(data).into_owned();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    if lines.is_empty() {
        return "empty".into();
    }
    let li = rng.gen_range(0..lines.len());
    let Ok(mut v) = serde_json::from_str::<serde_json::Value>(&lines[li]) else {
        // A multi-line JSON document: edit the whole text.
        let Ok(mut v) = serde_json::from_str::<serde_json::Value>(&text) else {
            return "not json".into();
        };
        let d = edit_leaf(rng, &mut v);
        *data = serde_json::to_vec_pretty(&v).unwrap();
        return d;
    };
    let d = edit_leaf(rng, &mut v);
    lines[li] = serde_json::to_string(&v).unwrap();
    *data = (lines.join("\n") + "\n").into_bytes();
    format!("line {li}: {d}")
}

fn edit_leaf(rng: &mut StdRng, v: &mut serde_json::Value) -> String {
    use serde_json::{json, Value};
    let hostile = [
        json!(-1),
        json!(0),
        json!(1e300),
        json!(u64::MAX),
        json!(""),
        json!("../../etc/passwd"),
        json!("/etc/passwd"),
        json!(null),
        json!([]),
        json!({}),
        json!("{episode_index:999999999d}"),
        json!([u64::MAX, u64::MAX]),
    ];
    // Walk down a random path to a leaf (or stop early and replace a container), as a JSON
    // pointer.
    let mut cur: &Value = v;
    let mut ptr = String::new();
    for _ in 0..6 {
        match cur {
            Value::Object(m) if !m.is_empty() && rng.gen_bool(0.8) => {
                let (k, next) = m.iter().nth(rng.gen_range(0..m.len())).unwrap();
                ptr.push('/');
                ptr.push_str(&k.replace('~', "~0").replace('/', "~1"));
                cur = next;
            }
            Value::Array(a) if !a.is_empty() && rng.gen_bool(0.8) => {
                let i = rng.gen_range(0..a.len());
                ptr.push_str(&format!("/{i}"));
                cur = &a[i];
            }
            _ => break,
        }
    }
    let h = hostile[rng.gen_range(0..hostile.len())].clone();
    let d = format!("{ptr} = {h}");
    *v.pointer_mut(&ptr).expect("the walked path") = h;
    d
}

/// Run `case` for one input: no panic, an error (if any) with a message, within the time.
fn check(
    label: &str,
    i: usize,
    what: &str,
    counts: &mut [usize; 3],
    case: impl FnOnce() -> Result<(), String>,
) {
    println!("case {label} {i}: {what}");
    let start = Instant::now();
    let r = std::panic::catch_unwind(AssertUnwindSafe(case));
    let took = start.elapsed();
    match r {
        Ok(Ok(())) => counts[0] += 1,
        Ok(Err(e)) => {
            assert!(!e.trim().is_empty(), "{label} {i} ({what}): empty error");
            counts[1] += 1;
        }
        Err(p) => {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            println!("PANIC {label} {i} ({what}): {msg}");
            counts[2] += 1;
        }
    }
    assert!(
        took < CASE_LIMIT,
        "{label} {i} ({what}) took {took:?}, over {CASE_LIMIT:?}"
    );
}

fn report(label: &str, counts: [usize; 3], start: Instant) {
    println!(
        "FUZZ {label} done: {} ok, {} refused, {} panics in {:.1?}",
        counts[0],
        counts[1],
        counts[2],
        start.elapsed()
    );
}

/// The records of a zip, in order.
fn unzip(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
    let mut z = zip::ZipArchive::new(std::io::Cursor::new(bytes)).unwrap();
    (0..z.len())
        .map(|i| {
            let mut f = z.by_index(i).unwrap();
            let mut b = vec![];
            f.read_to_end(&mut b).unwrap();
            (f.name().unwrap().to_string(), b)
        })
        .collect()
}

fn pt_seeds() -> Vec<Vec<u8>> {
    let f32s = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let a = PtTensor {
        dtype: PtDType::F32,
        shape: vec![2, 3],
        data: f32s(&[1., 2., 3., 4., 5., 6.]),
    };
    let b = PtTensor {
        dtype: PtDType::Bool,
        shape: vec![4],
        data: vec![1, 0, 1, 1],
    };
    let c = PtTensor {
        dtype: PtDType::BF16,
        shape: vec![3],
        data: vec![0x80, 0x3f, 0, 0x40, 0x40, 0x40],
    };
    let views = std::fs::read(crate::common::fixture("fastwam", "offset_views.pt")).unwrap();
    vec![
        torch_save_bytes(
            &[("a", &a), ("mask", &b), ("c", &c)],
            "seed",
            &"3".repeat(40),
        )
        .unwrap(),
        views,
        archive(
            &one_tensor_pickle("w", "0", 6, &[3, 2], &[1, 3]),
            &[("0", a.data.as_slice())],
            None,
        ),
    ]
}

fn fuzz_pt(cases: usize) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("case.pt");
    let seeds = pt_seeds();
    let mut rng = StdRng::seed_from_u64(0x5eed_0001);
    let (start, mut counts) = (Instant::now(), [0; 3]);
    for i in 0..cases {
        let seed = &seeds[i % seeds.len()];
        let (bytes, what) = if rng.gen_bool(0.5) {
            let mut b = seed.clone();
            let w = mutate(&mut rng, &mut b, false);
            (b, format!("file: {w}"))
        } else {
            // Mutate one record (mostly data.pkl) and re-zip with good CRCs.
            let mut recs = unzip(seed);
            let pkl = recs
                .iter()
                .position(|(n, _)| n.ends_with("data.pkl"))
                .unwrap();
            let r = if rng.gen_bool(0.8) {
                pkl
            } else {
                rng.gen_range(0..recs.len())
            };
            let w = mutate(&mut rng, &mut recs[r].1, false);
            let refs: Vec<(&str, &[u8])> = recs
                .iter()
                .map(|(n, b)| (n.as_str(), b.as_slice()))
                .collect();
            (zip_of(&refs, None), format!("{}: {w}", recs[r].0))
        };
        std::fs::write(&p, &bytes).unwrap();
        check("pt", i, &what, &mut counts, || {
            read_pt_value(&p)?;
            read_pt(&p).map(|_| ())
        });
    }
    report("pt", counts, start);
}

fn fuzz_targets(cases: usize) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = targets_dir(tmp.path());
    let files: Vec<PathBuf> = vec![
        dir.join("manifest.json"),
        dir.join("episodes/episode_000000.safetensors"),
        dir.join("episodes/episode_000001.safetensors"),
    ];
    let originals: Vec<Vec<u8>> = files.iter().map(|f| std::fs::read(f).unwrap()).collect();
    let mut rng = StdRng::seed_from_u64(0x5eed_0002);
    let (start, mut counts) = (Instant::now(), [0; 3]);
    for i in 0..cases {
        let k = rng.gen_range(0..files.len());
        let mut b = originals[k].clone();
        let w = mutate(&mut rng, &mut b, k == 0);
        std::fs::write(&files[k], &b).unwrap();
        let name = files[k].file_name().unwrap().to_string_lossy().into_owned();
        check("targets", i, &format!("{name}: {w}"), &mut counts, || {
            read_all(&dir)
        });
        std::fs::write(&files[k], &originals[k]).unwrap();
    }
    report("targets", counts, start);
}

/// Open the dataset and read what a training run reads of the first episodes (numeric
/// columns, video addressing; video decoding is the decoder's, not ours).
fn read_dataset(root: &Path) -> Result<(), String> {
    let ds = LeRobotDataset::open(root).map_err(|e| e.to_string())?;
    ds.fingerprint().map_err(|e| e.to_string())?;
    let eps: Vec<usize> = ds.episodes().iter().take(2).map(|e| e.index).collect();
    for e in eps {
        for k in ds.numeric_keys() {
            ds.column_f32(e, &k).map_err(|e| e.to_string())?;
        }
        for c in ds.camera_keys() {
            ds.video_timestamps(e, &c, &[0])
                .map_err(|e| e.to_string())?;
        }
    }
    Ok(())
}

fn fuzz_dataset(cases: usize) {
    let tmp = tempfile::tempdir().unwrap();
    let mut targets: Vec<(PathBuf, PathBuf)> = vec![];
    for (name, files) in [
        (
            "mw-v21-video",
            &[
                "meta/info.json",
                "meta/episodes.jsonl",
                "meta/tasks.jsonl",
                "meta/episodes_stats.jsonl",
                "data/chunk-000/episode_000000.parquet",
            ][..],
        ),
        (
            "mw-v30-video",
            &[
                "meta/info.json",
                "meta/stats.json",
                "meta/tasks.parquet",
                "meta/episodes/chunk-000/file-000.parquet",
                "data/chunk-000/file-000.parquet",
            ][..],
        ),
    ] {
        let root = tmp.path().join(name);
        let src = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/datasets")
            .join(name);
        // Only what the reader touches (videos are addressed, not decoded).
        for sub in ["meta", "data"] {
            crate::common::copy_dir(&src.join(sub), &root.join(sub)).unwrap();
        }
        for f in files {
            targets.push((root.clone(), root.join(f)));
        }
    }
    let originals: Vec<Vec<u8>> = targets
        .iter()
        .map(|(_, f)| std::fs::read(f).unwrap())
        .collect();
    for (root, _) in &targets {
        read_dataset(root).unwrap();
    }
    let mut rng = StdRng::seed_from_u64(0x5eed_0003);
    let (start, mut counts) = (Instant::now(), [0; 3]);
    for i in 0..cases {
        let k = rng.gen_range(0..targets.len());
        let (root, file) = &targets[k];
        let json = file
            .extension()
            .is_some_and(|e| e == "json" || e == "jsonl");
        let mut b = originals[k].clone();
        let w = mutate(&mut rng, &mut b, json);
        std::fs::write(file, &b).unwrap();
        let rel = file.strip_prefix(tmp.path()).unwrap().display().to_string();
        check("dataset", i, &format!("{rel}: {w}"), &mut counts, || {
            read_dataset(root)
        });
        std::fs::write(file, &originals[k]).unwrap();
    }
    report("dataset", counts, start);
}

/// Child side: `which` is `pt`, `targets` or `dataset`.
pub fn child(which: &Path) {
    match which.to_str().unwrap() {
        "pt" => fuzz_pt(PT_CASES),
        "targets" => fuzz_targets(TARGETS_CASES),
        "dataset" => fuzz_dataset(DATASET_CASES),
        other => panic!("unknown fuzz target {other}"),
    }
}

const PT_CASES: usize = 300;
const TARGETS_CASES: usize = 150;
const DATASET_CASES: usize = 200;

fn run(which: &str) {
    let r = run_child("fuzz", Path::new(which), CHILD_LIMIT_MIB);
    let last_case = r
        .output
        .lines()
        .rfind(|l| l.starts_with("case "))
        .unwrap_or("none")
        .to_string();
    assert!(
        r.ok,
        "fuzz {which}: the child died (abort / out of memory / failed check); last case: \
         {last_case}\n{}",
        tail(&r.output)
    );
    let panics: Vec<&str> = r
        .output
        .lines()
        .filter(|l| l.starts_with("PANIC"))
        .collect();
    assert!(
        panics.is_empty(),
        "fuzz {which}: panics:\n{}",
        panics.join("\n")
    );
    let done = r
        .output
        .lines()
        .find(|l| l.starts_with(&format!("FUZZ {which} done")))
        .unwrap_or_else(|| panic!("fuzz {which}: no summary\n{}", tail(&r.output)));
    println!("{done}");
}

fn tail(s: &str) -> String {
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(30)..].join("\n")
}

#[test]
fn fuzz_pt_reader() {
    run("pt");
}

#[test]
fn fuzz_targets_reader() {
    run("targets");
}

#[test]
fn fuzz_dataset_reader() {
    run("dataset");
}
