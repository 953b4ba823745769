//! Dataset metadata that reaches outside the dataset (`../` and absolute `data_path` /
//! `video_path` templates, image cells with a `path` out of the root, symlinks out), symlinked
//! datasets that must keep working (a linked root, a Hugging Face hub cache snapshot), and a
//! duplicated `episode_index`.

use std::path::{Path, PathBuf};

use robust_wam::data::LeRobotDataset;

use crate::common::copy_dir;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/datasets")
        .join(name)
}

fn copy(name: &str) -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join(name);
    copy_dir(&fixture(name), &root).unwrap();
    (tmp, root)
}

fn set_info(root: &Path, key: &str, value: &str) {
    let p = root.join("meta/info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    v[key] = serde_json::Value::String(value.into());
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

/// `data_path` / `video_path` climbing out of the root, or absolute, pointing at real copies of
/// the data outside: the old reader read them (rc 0); now opening refuses, naming info.json,
/// the key and the value.
#[test]
fn templates_leaving_the_root_are_refused() {
    for (key, layout, template) in [
        (
            "data_path",
            "mw-v21-video",
            "../outside/episode_{episode_index:06d}.parquet",
        ),
        (
            "data_path",
            "mw-v21-video",
            "data/../../outside/episode_{episode_index:06d}.parquet",
        ),
        (
            "data_path",
            "mw-v21-video",
            "ABS/episode_{episode_index:06d}.parquet",
        ),
        (
            "video_path",
            "mw-v21-video",
            "../outside/{video_key}/episode_{episode_index:06d}.mp4",
        ),
        (
            "data_path",
            "mw-v30-video",
            "../outside/file-{file_index:03d}.parquet",
        ),
        (
            "video_path",
            "mw-v30-video",
            "ABS/{video_key}/file-{file_index:03d}.mp4",
        ),
    ] {
        let (tmp, root) = copy(layout);
        let outside = tmp.path().join("outside");
        copy_dir(&root.join("data/chunk-000"), &outside).unwrap();
        let template = template.replace("ABS", &outside.display().to_string());
        set_info(&root, key, &template);
        let err = LeRobotDataset::open(&root)
            .map(|_| ())
            .expect_err(&format!("{key} = {template} must be refused"));
        let msg = err.to_string();
        assert!(
            msg.contains("meta/info.json")
                && msg.contains(key)
                && msg.contains("not a path inside the dataset")
                && msg.contains("outside"),
            "{key} = {template}: {msg}"
        );
    }
}

/// A 2×2 PNG.
fn png() -> Vec<u8> {
    let img = image::RgbImage::from_pixel(2, 2, image::Rgb([200, 10, 10]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// Rewrite the image dataset's data file with `path` image cells (null bytes) of `camera`.
fn write_path_cells(root: &Path, ds: &LeRobotDataset, camera: &str, path: &str) {
    use parquet::data_type::{ByteArray, ByteArrayType, Int64Type};
    use parquet::file::properties::WriterProperties;
    use parquet::file::writer::SerializedFileWriter;
    use std::sync::Arc;

    let schema = parquet::schema::parser::parse_message_type(&format!(
        "message schema {{
            OPTIONAL group {camera} {{
                OPTIONAL BYTE_ARRAY bytes;
                OPTIONAL BYTE_ARRAY path (STRING);
            }}
            OPTIONAL INT64 episode_index;
        }}"
    ))
    .unwrap();
    let episodes: Vec<i64> = ds
        .episodes()
        .iter()
        .flat_map(|e| std::iter::repeat_n(e.index as i64, e.length))
        .collect();
    let n = episodes.len();
    let file = std::fs::File::create(root.join("data/chunk-000/file-000.parquet")).unwrap();
    let mut w = SerializedFileWriter::new(
        file,
        Arc::new(schema),
        Arc::new(WriterProperties::builder().build()),
    )
    .unwrap();
    let mut rg = w.next_row_group().unwrap();
    let mut col = rg.next_column().unwrap().unwrap();
    col.typed::<ByteArrayType>()
        .write_batch(&[], Some(&vec![1; n]), None)
        .unwrap();
    col.close().unwrap();
    let paths: Vec<ByteArray> = (0..n).map(|_| ByteArray::from(path)).collect();
    let mut col = rg.next_column().unwrap().unwrap();
    col.typed::<ByteArrayType>()
        .write_batch(&paths, Some(&vec![2; n]), None)
        .unwrap();
    col.close().unwrap();
    let mut col = rg.next_column().unwrap().unwrap();
    col.typed::<Int64Type>()
        .write_batch(&episodes, Some(&vec![1; n]), None)
        .unwrap();
    col.close().unwrap();
    rg.close().unwrap();
    w.close().unwrap();
}

/// Image cells whose `path` leaves the root (a real PNG lies there): refused naming the parquet
/// file, the episode/frame/camera and the value; a path inside the root still reads.
#[test]
fn image_cell_paths_leaving_the_root_are_refused() {
    let (tmp, root) = copy("mw-v30-image");
    let ds = LeRobotDataset::open(&root).unwrap();
    let camera = ds.camera_keys()[0].clone();
    std::fs::write(tmp.path().join("secret.png"), png()).unwrap();
    std::fs::write(root.join("inside.png"), png()).unwrap();
    let abs = tmp.path().join("secret.png").display().to_string();
    for bad in ["../secret.png", abs.as_str(), "data/../../secret.png"] {
        write_path_cells(&root, &ds, &camera, bad);
        let ds = LeRobotDataset::open(&root).unwrap();
        let err = ds.frames(0, &camera, &[1]).expect_err(bad);
        let msg = err.to_string();
        assert!(
            msg.contains("data/chunk-000/file-000.parquet")
                && msg.contains("image path of episode 0 frame 1")
                && msg.contains(bad),
            "{bad}: {msg}"
        );
    }
    write_path_cells(&root, &ds, &camera, "inside.png");
    let ds = LeRobotDataset::open(&root).unwrap();
    let f = ds.frames(0, &camera, &[1]).unwrap();
    assert_eq!(f[0].dimensions(), (2, 2));
}

/// A data file that is a symlink out of the dataset (not into a hub cache's blobs/) is
/// refused with the fix; the dataset folder itself may be a symlink.
#[cfg(unix)]
#[test]
fn symlinks_out_of_the_dataset_are_refused_but_a_linked_root_works() {
    use std::os::unix::fs::symlink;
    let (tmp, root) = copy("mw-v21-video");
    // The root reached through a symlink reads.
    let link = tmp.path().join("linked");
    symlink(&root, &link).unwrap();
    let ds = LeRobotDataset::open(&link).unwrap();
    let (v, dim) = ds.column_f32(0, "action").unwrap();
    assert_eq!(v.len(), ds.episodes()[0].length * dim);
    // One episode's parquet replaced by a link to a copy outside.
    let rel = "data/chunk-000/episode_000002.parquet";
    let outside = tmp.path().join("elsewhere.parquet");
    std::fs::rename(root.join(rel), &outside).unwrap();
    symlink(&outside, root.join(rel)).unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let msg = ds.column_f32(2, "action").unwrap_err().to_string();
    assert!(
        msg.contains("outside the dataset folder")
            && msg.contains("elsewhere.parquet")
            && msg.contains("symlink the whole dataset folder"),
        "{msg}"
    );
    ds.column_f32(1, "action").unwrap();
}

/// The Hugging Face hub cache layout: `snapshots/<rev>/…` files are symlinks into
/// `../../blobs/<hash>`. Such a dataset opens and reads like a plain copy.
#[cfg(unix)]
#[test]
fn hugging_face_cache_snapshot_reads() {
    use std::os::unix::fs::symlink;
    let tmp = tempfile::tempdir().unwrap();
    let repo = tmp.path().join("hub/datasets--org--mw");
    let snap = repo.join("snapshots/0123abcd");
    let blobs = repo.join("blobs");
    std::fs::create_dir_all(&blobs).unwrap();
    let src = fixture("mw-v21-video");
    let mut stack = vec![src.clone()];
    let mut n = 0;
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
                continue;
            }
            let rel = p.strip_prefix(&src).unwrap();
            let blob = blobs.join(format!("blob{n:04}"));
            n += 1;
            std::fs::copy(&p, &blob).unwrap();
            let dst = snap.join(rel);
            std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
            // Relative, as the hub client writes them: ../ once per folder level, then blobs/.
            let up = "../".repeat(rel.components().count() - 1 + 2);
            symlink(format!("{up}blobs/blob{:04}", n - 1), &dst).unwrap();
        }
    }
    let ds = LeRobotDataset::open(&snap).unwrap();
    let plain = LeRobotDataset::open(&src).unwrap();
    assert_eq!(ds.episodes().len(), plain.episodes().len());
    assert_eq!(
        ds.column_f32(3, "action").unwrap(),
        plain.column_f32(3, "action").unwrap()
    );
    let cam = ds.camera_keys()[0].clone();
    let (p, _) = ds.video_timestamps(3, &cam, &[0]).unwrap();
    assert!(p.starts_with(&snap), "{}", p.display());
}

/// An episode listed twice: the old reader went on ("extracted 9 episodes", an incomplete
/// manifest); now opening refuses, naming the file, the index and both lines.
#[test]
fn duplicate_episode_index_is_refused() {
    let (_tmp, root) = copy("mw-v21-video");
    let p = root.join("meta/episodes.jsonl");
    let text = std::fs::read_to_string(&p).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    // Episode 3's line replaced by a second copy of episode 5's.
    let mut out: Vec<&str> = lines.clone();
    out[3] = lines[5];
    std::fs::write(&p, out.join("\n") + "\n").unwrap();
    let msg = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(
        msg.contains("meta/episodes.jsonl")
            && msg.contains("episode_index 5 is listed twice")
            && msg.contains("lines 4 and 6"),
        "{msg}"
    );
}

/// Two symlink loops under `data/` (each level doubles the paths: 2^40 before ELOOP): the
/// fingerprint lists each folder once and returns (the old walk had 2^40 paths to list).
#[cfg(unix)]
#[test]
fn symlink_loops_do_not_hang_the_fingerprint() {
    use std::os::unix::fs::symlink;
    let (_tmp, root) = copy("mw-v21-video");
    symlink("..", root.join("data/a")).unwrap();
    symlink("..", root.join("data/b")).unwrap();
    let start = std::time::Instant::now();
    LeRobotDataset::open(&root).unwrap().fingerprint().unwrap();
    assert!(start.elapsed().as_secs() < 60, "{:?}", start.elapsed());
}
