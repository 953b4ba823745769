//! The LeRobot dataset reader against the three committed fixture datasets (written by the
//! official lerobot library) and their `_reference/` (what `LeRobotDataset[index]` returns).
//! See tests/fixtures/datasets/README.md.

mod common;

use std::path::{Path, PathBuf};

use common::copy_dir;
use robust_wam::data::{DataError, LeRobotDataset};
use safetensors::{Dtype, SafeTensors};
use serde_json::Value;

type Result<T = ()> = std::result::Result<T, Box<dyn std::error::Error>>;

const LENGTHS: [usize; 9] = [61, 54, 44, 73, 72, 65, 62, 62, 59];
const TASKS: [&str; 3] = [
    "reach the goal position with the gripper",
    "push the puck to the goal",
    "pick up the puck and place it at the goal",
];
const CAMERAS: [&str; 2] = ["observation.images.corner", "observation.images.gripper"];

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/datasets")
        .join(name)
}

struct Reference {
    json: Value,
    bytes: Vec<u8>,
}

impl Reference {
    fn load(name: &str) -> Result<Self> {
        let dir = fixture(name).join("_reference");
        let json = serde_json::from_str(&std::fs::read_to_string(dir.join("reference.json"))?)?;
        let bytes = std::fs::read(dir.join("reference.safetensors"))?;
        Ok(Reference { json, bytes })
    }

    /// (tensor name, its reference.json entry) for names starting with `prefix`.
    fn entries(&self, prefix: &str) -> Vec<(String, Value)> {
        self.json["tensors"]
            .as_object()
            .unwrap()
            .iter()
            .filter(|(k, _)| k.starts_with(prefix))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }
}

fn idx(v: &Value, key: &str) -> usize {
    v[key].as_u64().unwrap_or_else(|| panic!("no {key} in {v}")) as usize
}

/// Every `frames/<index>/<camera>` reference (uint8 CHW) against `frames()` (HWC); returns the
/// max abs difference and checks that reading the whole episode gives the same pixels.
fn check_reference_frames(name: &str) -> Result<u8> {
    let ds = LeRobotDataset::open(&fixture(name))?;
    let r = Reference::load(name)?;
    let st = SafeTensors::deserialize(&r.bytes)?;
    let entries = r.entries("frames/");
    assert_eq!(entries.len(), 20, "10 indices x 2 cameras");
    let mut max_diff = 0u8;
    for (tensor_name, meta) in entries {
        let (ep, frame) = (idx(&meta, "episode_index"), idx(&meta, "frame_index"));
        let camera = meta["camera_key"].as_str().unwrap();
        let t = st.tensor(&tensor_name)?;
        assert_eq!(t.dtype(), Dtype::U8);
        let (c, h, w) = (t.shape()[0], t.shape()[1], t.shape()[2]);
        let single = ds.frames(ep, camera, &[frame])?;
        let whole = ds.frames(
            ep,
            camera,
            &(0..ds.episodes()[ep].length).collect::<Vec<_>>(),
        )?;
        assert_eq!(
            single[0], whole[frame],
            "{tensor_name}: single vs whole-episode read"
        );
        let img = &single[0];
        assert_eq!((img.width() as usize, img.height() as usize, c), (w, h, 3));
        let chw = t.data();
        for y in 0..h {
            for x in 0..w {
                let px = img.get_pixel(x as u32, y as u32);
                for ch in 0..3 {
                    let want = chw[ch * h * w + y * w + x];
                    max_diff = max_diff.max(want.abs_diff(px[ch]));
                }
            }
        }
    }
    Ok(max_diff)
}

/// Every `data/<index>/<key>` reference value against `column_f32()`, exact.
fn check_reference_values(name: &str) -> Result {
    let ds = LeRobotDataset::open(&fixture(name))?;
    let r = Reference::load(name)?;
    let st = SafeTensors::deserialize(&r.bytes)?;
    let entries = r.entries("data/");
    assert!(
        entries.len() >= 40,
        "{name}: {} data references",
        entries.len()
    );
    for (tensor_name, meta) in entries {
        let (ep, frame) = (idx(&meta, "episode_index"), idx(&meta, "frame_index"));
        let key = meta["key"].as_str().unwrap();
        let t = st.tensor(&tensor_name)?;
        let want: Vec<f32> = match t.dtype() {
            Dtype::F32 => t
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            Dtype::U8 | Dtype::BOOL => t.data().iter().map(|&b| b as f32).collect(),
            Dtype::I64 => t
                .data()
                .chunks_exact(8)
                .map(|b| i64::from_le_bytes(b.try_into().unwrap()) as f32)
                .collect(),
            other => panic!("{tensor_name}: unexpected dtype {other:?}"),
        };
        let (values, dim) = ds.column_f32(ep, key)?;
        assert_eq!(values.len(), dim * ds.episodes()[ep].length);
        assert_eq!(dim, want.len(), "{tensor_name}: dim");
        let got = &values[frame * dim..(frame + 1) * dim];
        assert_eq!(got, &want[..], "{name} {tensor_name}");
    }
    Ok(())
}

fn check_metadata(name: &str, version: &str, cam_hw: u32) -> Result {
    let ds = LeRobotDataset::open(&fixture(name))?;
    assert_eq!(ds.codebase_version(), version);
    assert_eq!(ds.fps(), 20.0);
    assert_eq!(ds.camera_keys(), CAMERAS);
    assert_eq!(ds.episodes().len(), 9);
    assert_eq!(ds.total_frames(), 552);
    assert_eq!(ds.tasks(), TASKS);
    let mut from = 0;
    for (i, ep) in ds.episodes().iter().enumerate() {
        assert_eq!(ep.index, i);
        assert_eq!(ep.length, LENGTHS[i], "{name} episode {i} length");
        assert_eq!(ep.tasks, [TASKS[i / 3]], "{name} episode {i} tasks");
        assert_eq!(ep.from_index, from, "{name} episode {i} from_index");
        from += ep.length;
    }
    let state = ds.feature("observation.state").unwrap();
    assert_eq!((state.dtype.as_str(), state.dim()), ("float32", 18));
    assert_eq!(ds.feature("action").unwrap().shape, [4]);
    let cam = ds.feature(CAMERAS[0]).unwrap();
    assert_eq!(cam.shape, [cam_hw as usize, cam_hw as usize, 3]);
    // The reference's task strings agree with the episode table.
    let r = Reference::load(name)?;
    for (index, task) in r.json["tensors"]["_task_strings"].as_object().unwrap() {
        let index: usize = index.parse()?;
        let ep = ds
            .episodes()
            .iter()
            .find(|e| (e.from_index..e.from_index + e.length).contains(&index))
            .unwrap();
        assert_eq!(ep.tasks[0], task.as_str().unwrap());
    }
    Ok(())
}

#[test]
fn metadata_v30_image() -> Result {
    check_metadata("mw-v30-image", "v3.0", 64)
}

#[test]
fn metadata_v30_video() -> Result {
    check_metadata("mw-v30-video", "v3.0", 96)
}

#[test]
fn metadata_v21_video() -> Result {
    check_metadata("mw-v21-video", "v2.1", 96)
}

#[test]
fn reference_frames_v30_image_exact() -> Result {
    assert_eq!(check_reference_frames("mw-v30-image")?, 0);
    Ok(())
}

#[test]
fn reference_frames_v30_video_exact() -> Result {
    let d = check_reference_frames("mw-v30-video")?;
    assert_eq!(d, 0, "max abs diff {d}");
    Ok(())
}

#[test]
fn reference_frames_v21_video_exact() -> Result {
    let d = check_reference_frames("mw-v21-video")?;
    assert_eq!(d, 0, "max abs diff {d}");
    Ok(())
}

#[test]
fn reference_values_v30_image() -> Result {
    check_reference_values("mw-v30-image")
}

#[test]
fn reference_values_v30_video() -> Result {
    check_reference_values("mw-v30-video")
}

#[test]
fn reference_values_v21_video() -> Result {
    check_reference_values("mw-v21-video")
}

/// Video lookups use lerobot's timestamps: the episode's from_timestamp in the packed v3.0 file
/// plus the row's timestamp; v2.1 files start at 0 for each episode.
#[test]
fn video_timestamps_follow_lerobot() -> Result {
    let v30 = LeRobotDataset::open(&fixture("mw-v30-video"))?;
    let r = Reference::load("mw-v30-video")?;
    for (_, meta) in r.entries("frames/") {
        let (ep, frame) = (idx(&meta, "episode_index"), idx(&meta, "frame_index"));
        let cam = meta["camera_key"].as_str().unwrap();
        let (path, ts) = v30.video_timestamps(ep, cam, &[frame])?;
        assert!(path.ends_with(format!("videos/{cam}/chunk-000/file-000.mp4")));
        let from = v30.episodes()[ep].videos[cam].from_timestamp;
        let want = from + meta["timestamp"].as_f64().unwrap();
        assert!(
            (ts[0] - want).abs() < 1e-6,
            "{ep}/{frame}: {} vs {want}",
            ts[0]
        );
    }
    // Episode 1 starts where episode 0 (61 frames at 20 fps) ends.
    assert!((v30.episodes()[1].videos[CAMERAS[0]].from_timestamp - 3.05).abs() < 1e-9);

    let v21 = LeRobotDataset::open(&fixture("mw-v21-video"))?;
    let (path, ts) = v21.video_timestamps(3, CAMERAS[1], &[0, 10, 72])?;
    assert!(path.ends_with(format!(
        "videos/chunk-000/{}/episode_000003.mp4",
        CAMERAS[1]
    )));
    for (t, f) in ts.iter().zip([0.0, 10.0, 72.0]) {
        assert!((t - f / 20.0).abs() < 1e-6, "{t} vs frame {f}");
    }
    Ok(())
}

#[test]
fn frames_keep_request_order_and_repeats() -> Result {
    let ds = LeRobotDataset::open(&fixture("mw-v30-image"))?;
    let cam = CAMERAS[1];
    let many = ds.frames(4, cam, &[7, 0, 7, 71])?;
    let single: Vec<_> = [7, 0, 71]
        .iter()
        .map(|&f| ds.frames(4, cam, &[f]).map(|mut v| v.remove(0)))
        .collect::<std::result::Result<_, _>>()?;
    assert_eq!(many.len(), 4);
    assert_eq!(many[0], single[0]);
    assert_eq!(many[1], single[1]);
    assert_eq!(many[2], single[0]);
    assert_eq!(many[3], single[2]);
    assert_ne!(many[0], many[1], "different frames should differ");
    assert!(ds.frames(4, cam, &[])?.is_empty());
    Ok(())
}

#[test]
fn fingerprint_is_stable_and_detects_changes() -> Result {
    let tmp = tempfile::tempdir()?;
    let copy = tmp.path().join("ds");
    copy_dir(&fixture("mw-v30-image"), &copy)?;
    let a = LeRobotDataset::open(&fixture("mw-v30-image"))?.fingerprint()?;
    let b = LeRobotDataset::open(&copy)?.fingerprint()?;
    assert_eq!(
        a, b,
        "same files, same fingerprint (independent of location)"
    );
    assert_eq!(a.len(), 64);
    let other = LeRobotDataset::open(&fixture("mw-v30-video"))?.fingerprint()?;
    assert_ne!(a, other);
    // A data file of a different size changes it.
    let data = copy.join("data/chunk-000/file-000.parquet");
    let mut bytes = std::fs::read(&data)?;
    bytes.push(0);
    std::fs::write(&data, bytes)?;
    assert_ne!(LeRobotDataset::open(&copy)?.fingerprint()?, a);
    Ok(())
}

#[test]
fn resolve_cameras() -> Result {
    let ds = LeRobotDataset::open(&fixture("mw-v21-video"))?;
    assert_eq!(ds.resolve_cameras(None)?, CAMERAS);
    let one = vec![CAMERAS[1].to_string()];
    assert_eq!(ds.resolve_cameras(Some(&one))?, one);
    let err = ds
        .resolve_cameras(Some(&["observation.images.wrist".to_string()]))
        .unwrap_err();
    assert!(matches!(err, DataError::UnknownCamera { .. }));
    let msg = err.to_string();
    assert!(
        msg.contains("observation.images.wrist")
            && msg.contains(CAMERAS[0])
            && msg.contains(CAMERAS[1]),
        "{msg}"
    );
    Ok(())
}

// ---------------------------------------------------------------- errors

fn broken_copy(name: &str) -> Result<(tempfile::TempDir, PathBuf)> {
    let tmp = tempfile::tempdir()?;
    let root = tmp.path().join(name);
    copy_dir(&fixture(name), &root)?;
    Ok((tmp, root))
}

#[test]
fn error_missing_directory() {
    let err = LeRobotDataset::open(Path::new("/nonexistent/dataset/root")).unwrap_err();
    assert!(matches!(err, DataError::MissingDirectory(_)));
    let msg = err.to_string();
    assert!(
        msg.contains("/nonexistent/dataset/root") && msg.contains("meta/info.json"),
        "{msg}"
    );
}

#[test]
fn error_not_a_dataset() -> Result {
    let tmp = tempfile::tempdir()?;
    std::fs::create_dir_all(tmp.path().join("data"))?;
    let err = LeRobotDataset::open(tmp.path()).unwrap_err();
    assert!(matches!(err, DataError::NotADataset { .. }));
    let msg = err.to_string();
    assert!(
        msg.contains("is not a LeRobot dataset") && msg.contains("meta/info.json"),
        "{msg}"
    );
    Ok(())
}

#[test]
fn error_unsupported_version() -> Result {
    let (_tmp, root) = broken_copy("mw-v21-video")?;
    let info = root.join("meta/info.json");
    let text = std::fs::read_to_string(&info)?.replace("\"v2.1\"", "\"v1.6\"");
    std::fs::write(&info, text)?;
    let err = LeRobotDataset::open(&root).unwrap_err();
    assert!(matches!(err, DataError::UnsupportedVersion { .. }));
    let msg = err.to_string();
    assert!(
        msg.contains("v1.6") && msg.contains("v2.1, v3.0") && msg.contains("info.json"),
        "{msg}"
    );
    Ok(())
}

#[test]
fn error_invalid_info_json() -> Result {
    let (_tmp, root) = broken_copy("mw-v30-image")?;
    std::fs::write(
        root.join("meta/info.json"),
        "{\"codebase_version\": \"v3.0\", \"fps\": ",
    )?;
    let err = LeRobotDataset::open(&root).unwrap_err();
    assert!(matches!(err, DataError::Json { .. }), "{err}");
    assert!(err.to_string().contains("info.json"), "{err}");
    Ok(())
}

#[test]
fn error_episode_and_frame_out_of_range() -> Result {
    let ds = LeRobotDataset::open(&fixture("mw-v30-image"))?;
    let err = ds.frames(9, CAMERAS[0], &[0]).unwrap_err();
    assert!(matches!(
        err,
        DataError::EpisodeOutOfRange { episode: 9, .. }
    ));
    assert!(err.to_string().contains("0..=8"), "{err}");
    assert!(matches!(
        ds.column_f32(42, "action").unwrap_err(),
        DataError::EpisodeOutOfRange { episode: 42, .. }
    ));
    let err = ds.frames(2, CAMERAS[0], &[0, 44]).unwrap_err();
    assert!(matches!(
        err,
        DataError::FrameOutOfRange {
            episode: 2,
            frame: 44,
            length: 44
        }
    ));
    assert!(err.to_string().contains("episode 2"), "{err}");
    let err = ds.frames(0, "observation.images.top", &[0]).unwrap_err();
    assert!(matches!(err, DataError::UnknownCamera { .. }), "{err}");
    let err = ds.column_f32(0, "observation.effort").unwrap_err();
    assert!(matches!(err, DataError::UnknownFeature { .. }), "{err}");
    assert!(err.to_string().contains("observation.state"), "{err}");
    Ok(())
}

#[test]
fn error_truncated_parquet_names_file_and_episode() -> Result {
    for name in ["mw-v30-image", "mw-v21-video"] {
        let (_tmp, root) = broken_copy(name)?;
        let ds = LeRobotDataset::open(&root)?;
        let rel = ds.episodes()[1].data_file.clone();
        let path = root.join(&rel);
        let bytes = std::fs::read(&path)?;
        std::fs::write(&path, &bytes[..bytes.len() / 2])?;
        let err = ds.column_f32(1, "action").unwrap_err();
        assert!(
            matches!(
                err,
                DataError::Parquet {
                    episode: Some(1),
                    ..
                }
            ),
            "{err}"
        );
        let msg = err.to_string();
        assert!(
            msg.contains(rel.to_str().unwrap()) && msg.contains("episode 1"),
            "{msg}"
        );
    }
    Ok(())
}

#[test]
fn error_truncated_episode_table() -> Result {
    let (_tmp, root) = broken_copy("mw-v30-video")?;
    let path = root.join("meta/episodes/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&path)?;
    std::fs::write(&path, &bytes[..bytes.len() - 100])?;
    let err = LeRobotDataset::open(&root).unwrap_err();
    assert!(matches!(err, DataError::Parquet { .. }), "{err}");
    assert!(
        err.to_string()
            .contains("meta/episodes/chunk-000/file-000.parquet"),
        "{err}"
    );
    Ok(())
}

#[test]
fn error_missing_data_file() -> Result {
    let (_tmp, root) = broken_copy("mw-v21-video")?;
    std::fs::remove_file(root.join("data/chunk-000/episode_000004.parquet"))?;
    let ds = LeRobotDataset::open(&root)?;
    let err = ds.column_f32(4, "observation.state").unwrap_err();
    assert!(matches!(err, DataError::Io { .. }), "{err}");
    assert!(err.to_string().contains("episode_000004.parquet"), "{err}");
    Ok(())
}

/// Replaces the v3.0 image dataset's data file with one whose image cells hold bytes that are
/// not PNG/JPEG (written with the parquet crate's low-level writer).
#[test]
fn error_corrupt_image_names_file_episode_frame() -> Result {
    use parquet::data_type::{ByteArray, ByteArrayType, Int64Type};
    use parquet::file::properties::WriterProperties;
    use parquet::file::writer::SerializedFileWriter;
    use std::sync::Arc;

    let (_tmp, root) = broken_copy("mw-v30-image")?;
    let schema = parquet::schema::parser::parse_message_type(
        "message schema {
            OPTIONAL group observation.images.corner {
                OPTIONAL BYTE_ARRAY bytes;
                OPTIONAL BYTE_ARRAY path (STRING);
            }
            OPTIONAL INT64 episode_index;
        }",
    )?;
    let episodes: Vec<i64> = LENGTHS
        .iter()
        .enumerate()
        .flat_map(|(e, &n)| std::iter::repeat_n(e as i64, n))
        .collect();
    let n = episodes.len();
    let path = root.join("data/chunk-000/file-000.parquet");
    let file = std::fs::File::create(&path)?;
    let mut w = SerializedFileWriter::new(
        file,
        Arc::new(schema),
        Arc::new(WriterProperties::builder().build()),
    )?;
    let mut rg = w.next_row_group()?;
    // bytes: present (def 2) = garbage; path: null (def 1).
    let garbage: Vec<ByteArray> = (0..n)
        .map(|i| ByteArray::from(format!("not a png {i}").as_bytes().to_vec()))
        .collect();
    let mut col = rg.next_column()?.unwrap();
    col.typed::<ByteArrayType>()
        .write_batch(&garbage, Some(&vec![2; n]), None)?;
    col.close()?;
    let mut col = rg.next_column()?.unwrap();
    col.typed::<ByteArrayType>()
        .write_batch(&[], Some(&vec![1; n]), None)?;
    col.close()?;
    let mut col = rg.next_column()?.unwrap();
    col.typed::<Int64Type>()
        .write_batch(&episodes, Some(&vec![1; n]), None)?;
    col.close()?;
    rg.close()?;
    w.close()?;

    let ds = LeRobotDataset::open(&root)?;
    let err = ds.frames(3, CAMERAS[0], &[5]).unwrap_err();
    assert!(
        matches!(&err, DataError::CorruptImage { episode: 3, frame: 5, camera, .. } if camera == CAMERAS[0]),
        "{err}"
    );
    let msg = err.to_string();
    assert!(
        msg.contains("data/chunk-000/file-000.parquet")
            && msg.contains("episode 3")
            && msg.contains("frame 5"),
        "{msg}"
    );
    // A camera column the file lacks is named as such.
    let err = ds.frames(3, CAMERAS[1], &[5]).unwrap_err();
    assert!(
        err.to_string().contains(CAMERAS[1]) && err.to_string().contains("no column"),
        "{err}"
    );
    Ok(())
}

#[test]
fn error_episode_length_mismatch() -> Result {
    let (_tmp, root) = broken_copy("mw-v21-video")?;
    let p = root.join("meta/episodes.jsonl");
    let text = std::fs::read_to_string(&p)?.replace("\"length\": 61", "\"length\": 60");
    std::fs::write(&p, text)?;
    let ds = LeRobotDataset::open(&root)?;
    let err = ds.column_f32(0, "action").unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("episode 0 has 61 rows") && msg.contains("length 60"),
        "{msg}"
    );
    Ok(())
}

#[test]
fn error_video_wrapped_with_episode_and_camera() -> Result {
    let (_tmp, root) = broken_copy("mw-v21-video")?;
    let mp4 = root.join(format!(
        "videos/chunk-000/{}/episode_000002.mp4",
        CAMERAS[0]
    ));
    std::fs::write(&mp4, b"this is not an mp4")?;
    let ds = LeRobotDataset::open(&root)?;
    let err = ds.frames(2, CAMERAS[0], &[0]).unwrap_err();
    assert!(
        matches!(&err, DataError::Video { episode: 2, camera, .. } if camera == CAMERAS[0]),
        "{err}"
    );
    let msg = err.to_string();
    assert!(
        msg.contains("episode_000002.mp4") && msg.contains("episode 2"),
        "{msg}"
    );
    Ok(())
}

/// Episode indices are `episode_index` values, not positions: with episode 4 missing from the
/// table, 4 is out of range (the message says there are gaps) and 5 still reads its own file.
#[test]
fn episode_indices_with_gaps() -> Result {
    let (_tmp, root) = broken_copy("mw-v21-video")?;
    let p = root.join("meta/episodes.jsonl");
    let text: String = std::fs::read_to_string(&p)?
        .lines()
        .filter(|l| !l.contains("\"episode_index\": 4,"))
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&p, text)?;
    let ds = LeRobotDataset::open(&root)?;
    assert_eq!(ds.episodes().len(), 8);
    assert_eq!(ds.total_frames(), 552 - LENGTHS[4]);
    let err = ds.column_f32(4, "action").unwrap_err();
    assert!(matches!(
        err,
        DataError::EpisodeOutOfRange {
            episode: 4,
            count: 8,
            ..
        }
    ));
    assert!(err.to_string().contains("gaps"), "{err}");
    let full = LeRobotDataset::open(&fixture("mw-v21-video"))?;
    assert_eq!(ds.column_f32(5, "action")?, full.column_f32(5, "action")?);
    assert_eq!(ds.episode(5)?.length, LENGTHS[5]);
    Ok(())
}

#[test]
fn dataset_is_send_and_sync() {
    fn check<T: Send + Sync>() {}
    check::<LeRobotDataset>();
    check::<DataError>();
}

/// The pixel of synthetic frame (episode, frame): every frame distinct.
fn synthetic_pixel(e: usize, f: usize) -> image::Rgb<u8> {
    image::Rgb([e as u8 * 20, f as u8, 255 - f as u8])
}

/// Rewrites the v3.0 image dataset's data file as ONE row group holding the episodes in
/// `order`, with synthetic 4×4 PNG frames in `observation.images.corner`; episode 8's cells hold
/// a path (relative to the root) instead of bytes.
fn write_packed_image_file(root: &Path, order: &[usize]) -> Result {
    use parquet::data_type::{ByteArray, ByteArrayType, Int64Type};
    use parquet::file::properties::WriterProperties;
    use parquet::file::writer::SerializedFileWriter;
    use std::sync::Arc;

    let schema = parquet::schema::parser::parse_message_type(
        "message schema {
            OPTIONAL group observation.images.corner {
                OPTIONAL BYTE_ARRAY bytes;
                OPTIONAL BYTE_ARRAY path (STRING);
            }
            OPTIONAL INT64 episode_index;
        }",
    )?;
    let (mut bytes, mut bytes_def, mut paths, mut paths_def, mut eps) =
        (vec![], vec![], vec![], vec![], vec![]);
    std::fs::create_dir_all(root.join("images"))?;
    for &e in order {
        for f in 0..LENGTHS[e] {
            let img = image::RgbImage::from_pixel(4, 4, synthetic_pixel(e, f));
            let mut png = std::io::Cursor::new(Vec::new());
            img.write_to(&mut png, image::ImageFormat::Png)?;
            if e == 8 {
                let rel = format!("images/e{e}_f{f}.png");
                std::fs::write(root.join(&rel), png.into_inner())?;
                bytes_def.push(1);
                paths.push(ByteArray::from(rel.as_bytes().to_vec()));
                paths_def.push(2);
            } else {
                bytes.push(ByteArray::from(png.into_inner()));
                bytes_def.push(2);
                paths_def.push(1);
            }
            eps.push(e as i64);
        }
    }
    let props = WriterProperties::builder()
        .set_data_page_row_count_limit(16) // many pages, so skipping pages matters
        .set_write_batch_size(16)
        .build();
    let file = std::fs::File::create(root.join("data/chunk-000/file-000.parquet"))?;
    let mut w = SerializedFileWriter::new(file, Arc::new(schema), Arc::new(props))?;
    let mut rg = w.next_row_group()?;
    let mut col = rg.next_column()?.unwrap();
    col.typed::<ByteArrayType>()
        .write_batch(&bytes, Some(&bytes_def), None)?;
    col.close()?;
    let mut col = rg.next_column()?.unwrap();
    col.typed::<ByteArrayType>()
        .write_batch(&paths, Some(&paths_def), None)?;
    col.close()?;
    let mut col = rg.next_column()?.unwrap();
    col.typed::<Int64Type>()
        .write_batch(&eps, Some(&vec![1; eps.len()]), None)?;
    col.close()?;
    rg.close()?;
    w.close()?;
    Ok(())
}

/// A packed v3.0 file with all episodes in one row group (as lerobot's v2.1 → v3.0 conversion
/// writes them) reads the right frames, whether the episodes are in dataset order (located by
/// `dataset_from_index`) or shuffled (found by scanning `episode_index`), and path-only cells
/// are read from the dataset root.
#[test]
fn packed_single_row_group_in_order_and_shuffled() -> Result {
    for order in [(0..9).collect::<Vec<_>>(), vec![8, 2, 0, 5, 1, 7, 3, 6, 4]] {
        let (_tmp, root) = broken_copy("mw-v30-image")?;
        write_packed_image_file(&root, &order)?;
        let ds = LeRobotDataset::open(&root)?;
        for (e, &len) in LENGTHS.iter().enumerate() {
            let frames: Vec<usize> = (0..len).collect();
            let imgs = ds.frames(e, CAMERAS[0], &frames)?;
            for (f, img) in imgs.iter().enumerate() {
                assert_eq!(img.dimensions(), (4, 4));
                assert_eq!(
                    *img.get_pixel(3, 3),
                    synthetic_pixel(e, f),
                    "order {order:?} e{e} f{f}"
                );
            }
            // Numeric columns take the same two paths.
            assert_eq!(ds.column_f32(e, "episode_index")?, (vec![e as f32; len], 1));
            let last = ds.frames(e, CAMERAS[0], &[len - 1, 0])?;
            assert_eq!(*last[0].get_pixel(0, 0), synthetic_pixel(e, len - 1));
            assert_eq!(*last[1].get_pixel(0, 0), synthetic_pixel(e, 0));
        }
    }
    Ok(())
}
