//! Video decoding against lerobot's own frames and FFmpeg's CLI output.
//!
//! - `_reference/reference.safetensors` of the AV1 datasets holds frames exactly as
//!   `LeRobotDataset(...)[index]` returned them (torchcodec; pyav identical), uint8 CHW.
//! - `tests/fixtures/video/h264_*.{mp4,rgb}` come from `scripts/make_video_fixtures.sh`: H.264
//!   files and the rgb24 frames `ffmpeg -f rawvideo -pix_fmt rgb24` decodes from them.
#![cfg(feature = "video")]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use robust_wam::data::video::{decode_frames_at, probe, RgbFrame, VideoError};

type Result<T> = std::result::Result<T, Box<dyn std::error::Error>>;

/// lerobot's default `tolerance_s`.
const TOL: f64 = 1e-4;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// One reference frame: which frame it is and its pixels (uint8 CHW).
struct RefFrame {
    name: String,
    episode: usize,
    timestamp: f64,
    camera: String,
    chw: Vec<u8>,
    shape: Vec<usize>,
}

fn load_reference(dataset: &str) -> Result<Vec<RefFrame>> {
    let dir = fixtures().join("datasets").join(dataset).join("_reference");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("reference.json"))?)?;
    let bytes = std::fs::read(dir.join("reference.safetensors"))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)?;
    let mut out = Vec::new();
    for (name, meta) in json["tensors"].as_object().ok_or("no tensors map")? {
        if !name.starts_with("frames/") {
            continue;
        }
        let view = st.tensor(name)?;
        assert_eq!(view.dtype(), safetensors::Dtype::U8, "{name}");
        out.push(RefFrame {
            name: name.clone(),
            episode: meta["episode_index"].as_u64().ok_or("episode_index")? as usize,
            timestamp: meta["timestamp"].as_f64().ok_or("timestamp")?,
            camera: meta["camera_key"].as_str().ok_or("camera_key")?.to_string(),
            chw: view.data().to_vec(),
            shape: view.shape().to_vec(),
        });
    }
    assert!(out.len() >= 20, "{dataset}: expected ≥ 20 reference frames");
    Ok(out)
}

/// Max |a − b| between a decoded HWC frame and a reference CHW frame.
fn max_abs_diff(frame: &RgbFrame, chw: &[u8], shape: &[usize]) -> u8 {
    let (h, w) = (frame.height() as usize, frame.width() as usize);
    assert_eq!(shape, [3, h, w], "reference shape vs decoded size");
    let hwc = frame.as_raw();
    let mut max = 0u8;
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                let d = hwc[(y * w + x) * 3 + c].abs_diff(chw[(c * h + y) * w + x]);
                max = max.max(d);
            }
        }
    }
    max
}

/// One episode's row of the v3.0 episodes table, for one camera.
struct EpisodeVideo {
    /// `videos/<camera>/from_timestamp`: where the episode starts in the concatenated file (s).
    from: f64,
    /// `length`: frames in the episode.
    len: usize,
    /// `videos/<camera>/{chunk_index, file_index}`.
    file: (i64, i64),
}

/// Per-episode video rows for `camera`, read from the v3.0 episodes table.
fn v30_episodes(camera: &str) -> Result<BTreeMap<usize, EpisodeVideo>> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    use parquet::record::Field;
    let path = fixtures().join("datasets/mw-v30-video/meta/episodes/chunk-000/file-000.parquet");
    let reader = SerializedFileReader::new(std::fs::File::open(&path)?)?;
    let want_from = format!("videos/{camera}/from_timestamp");
    let want_chunk = format!("videos/{camera}/chunk_index");
    let want_file = format!("videos/{camera}/file_index");
    let mut out = BTreeMap::new();
    for row in reader.get_row_iter(None)? {
        let row = row?;
        let (mut ep, mut from, mut len, mut chunk, mut file) = (None, None, None, None, None);
        for (name, field) in row.get_column_iter() {
            let int = match field {
                Field::Long(v) => Some(*v),
                Field::Int(v) => Some(i64::from(*v)),
                _ => None,
            };
            match name.as_str() {
                "episode_index" => ep = int,
                "length" => len = int,
                n if n == want_chunk => chunk = int,
                n if n == want_file => file = int,
                n if n == want_from => {
                    from = match field {
                        Field::Double(v) => Some(*v),
                        Field::Float(v) => Some(f64::from(*v)),
                        _ => None,
                    }
                }
                _ => {}
            }
        }
        let ep = ep.ok_or("episode_index missing")? as usize;
        out.insert(
            ep,
            EpisodeVideo {
                from: from.ok_or(format!("{want_from} missing"))?,
                len: len.ok_or("length missing")? as usize,
                file: (chunk.ok_or("chunk_index")?, file.ok_or("file_index")?),
            },
        );
    }
    Ok(out)
}

#[test]
fn v30_concatenated_av1_matches_lerobot_exactly() -> Result<()> {
    let refs = load_reference("mw-v30-video")?;
    let fps = 20.0;
    let mut worst = 0u8;
    for camera in ["observation.images.corner", "observation.images.gripper"] {
        let episodes = v30_episodes(camera)?;
        // from_timestamp is the sum of the previous episodes' durations in the one file.
        let mut acc = 0usize;
        for (&ep, &EpisodeVideo { from, len, file }) in &episodes {
            assert_eq!(file, (0, 0), "episode {ep}: all episodes live in file-000");
            let expect = acc as f64 / fps;
            assert!(
                (from - expect).abs() < 1e-9,
                "episode {ep} {camera}: from_timestamp {from} vs Σ lengths / fps = {expect}"
            );
            acc += len;
        }
        let video = fixtures().join(format!(
            "datasets/mw-v30-video/videos/{camera}/chunk-000/file-000.mp4"
        ));
        let info = probe(&video)?;
        assert_eq!(
            (info.codec.as_str(), info.width, info.height),
            ("av1", 96, 96)
        );
        assert_eq!(info.decoder.as_deref(), Some("libdav1d"));
        assert_eq!(info.frame_count, Some(acc as u64));

        // All reference frames of this camera in one call (one seek, one pass) ...
        let mine: Vec<&RefFrame> = refs.iter().filter(|r| r.camera == camera).collect();
        let ts: Vec<f64> = mine
            .iter()
            .map(|r| episodes[&r.episode].from + r.timestamp)
            .collect();
        let frames = decode_frames_at(&video, &ts, TOL)?;
        assert_eq!(frames.len(), mine.len());
        for (r, f) in mine.iter().zip(&frames) {
            let d = max_abs_diff(f, &r.chw, &r.shape);
            worst = worst.max(d);
            assert_eq!(d, 0, "{}: max abs diff {d}", r.name);
        }
        // ... and one at a time (a seek into the middle of the concatenated file each time).
        for (r, &t) in mine.iter().zip(&ts) {
            let f = decode_frames_at(&video, &[t], TOL)?;
            assert_eq!(max_abs_diff(&f[0], &r.chw, &r.shape), 0, "{} alone", r.name);
        }
    }
    println!("mw-v30-video: max abs uint8 diff vs lerobot = {worst}");
    Ok(())
}

#[test]
fn v21_per_episode_av1_matches_lerobot_exactly() -> Result<()> {
    let refs = load_reference("mw-v21-video")?;
    let mut worst = 0u8;
    for r in &refs {
        let video = fixtures().join(format!(
            "datasets/mw-v21-video/videos/chunk-000/{}/episode_{:06}.mp4",
            r.camera, r.episode
        ));
        let f = decode_frames_at(&video, &[r.timestamp], TOL)?;
        let d = max_abs_diff(&f[0], &r.chw, &r.shape);
        worst = worst.max(d);
        assert_eq!(d, 0, "{}: max abs diff {d}", r.name);
    }
    println!("mw-v21-video: max abs uint8 diff vs lerobot = {worst}");
    Ok(())
}

/// Frames of a committed H.264 fixture as `ffmpeg -f rawvideo -pix_fmt rgb24` wrote them.
fn cli_frames(stem: &str, w: u32, h: u32) -> Result<Vec<RgbFrame>> {
    let raw = std::fs::read(fixtures().join(format!("video/{stem}.rgb")))?;
    let size = (w * h * 3) as usize;
    assert_eq!(raw.len() % size, 0);
    Ok(raw
        .chunks(size)
        .map(|c| RgbFrame::from_raw(w, h, c.to_vec()).expect("frame size"))
        .collect())
}

#[test]
fn h264_with_b_frames_matches_ffmpeg_cli() -> Result<()> {
    let video = fixtures().join("video/h264_64x32.mp4");
    let expect = cli_frames("h264_64x32", 64, 32)?;
    assert_eq!(expect.len(), 12);
    let info = probe(&video)?;
    assert_eq!(
        (info.codec.as_str(), info.pix_fmt.as_str()),
        ("h264", "yuv420p")
    );
    assert_eq!(info.fps, Some(10.0));

    // All frames, shuffled and with a repeat, in one call.
    let idx = [7usize, 0, 11, 3, 3, 9, 1, 5, 2, 10, 4, 6, 8];
    let ts: Vec<f64> = idx.iter().map(|&i| i as f64 / 10.0).collect();
    let got = decode_frames_at(&video, &ts, TOL)?;
    for (&i, f) in idx.iter().zip(&got) {
        assert!(f == &expect[i], "frame {i} differs from ffmpeg's rgb24");
    }
    // Timestamps just before a keyframe whose decode timestamp precedes them (B-frames: the
    // keyframe at pts 0.6 has dts 0.4), so the first seek lands too late and must back off.
    for i in [4usize, 5] {
        let f = decode_frames_at(&video, &[i as f64 / 10.0], TOL)?;
        assert!(f[0] == expect[i], "frame {i} alone");
    }
    // Nearest-frame rule inside the tolerance.
    let f = decode_frames_at(&video, &[0.5 + 0.02, 0.5 - 0.03], 0.05)?;
    assert!(f[0] == expect[5] && f[1] == expect[5]);
    Ok(())
}

#[test]
fn h264_odd_width_matches_ffmpeg_cli() -> Result<()> {
    let video = fixtures().join("video/h264_38x30.mp4");
    let expect = cli_frames("h264_38x30", 38, 30)?;
    assert_eq!(expect.len(), 6);
    let ts: Vec<f64> = (0..6).map(|i| i as f64 / 25.0).collect();
    let got = decode_frames_at(&video, &ts, TOL)?;
    for (i, (g, e)) in got.iter().zip(&expect).enumerate() {
        assert!(g == e, "frame {i} differs from ffmpeg's rgb24");
    }
    Ok(())
}

#[test]
fn h264_10bit_matches_bilinear_swscale() -> Result<()> {
    // 10-bit has no unscaled converter, so the scaler's chroma interpolation shows: the expected
    // frames use torchcodec's / PyAV's bilinear filter (not the CLI's default bicubic).
    let video = fixtures().join("video/h264_10bit_64x32.mp4");
    assert_eq!(probe(&video)?.pix_fmt, "yuv420p10le");
    let expect = cli_frames("h264_10bit_64x32", 64, 32)?;
    assert_eq!(expect.len(), 3);
    let got = decode_frames_at(&video, &[0.0, 0.1, 0.2], TOL)?;
    for (i, (g, e)) in got.iter().zip(&expect).enumerate() {
        assert!(g == e, "frame {i} differs from swscale bilinear rgb24");
    }
    Ok(())
}

#[test]
fn concurrent_calls_agree() -> Result<()> {
    let video = fixtures()
        .join("datasets/mw-v30-video/videos/observation.images.corner/chunk-000/file-000.mp4");
    let ts: Vec<f64> = (0..40).map(|i| 3.05 + i as f64 * 0.35).collect();
    let ts: Vec<f64> = ts.iter().map(|t| (t * 20.0).round() / 20.0).collect();
    let alone = decode_frames_at(&video, &ts, TOL)?;
    let results: Vec<Vec<RgbFrame>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..4)
            .map(|_| s.spawn(|| decode_frames_at(&video, &ts, TOL).expect("decode")))
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("thread"))
            .collect()
    });
    for r in results {
        assert!(r == alone, "a concurrent call returned different frames");
    }
    Ok(())
}

fn err_text(e: &VideoError) -> String {
    e.to_string()
}

#[test]
fn missing_file_is_named() {
    let p = fixtures().join("video/does_not_exist.mp4");
    let e = decode_frames_at(&p, &[0.0], TOL).unwrap_err();
    assert!(matches!(e, VideoError::NotFound { .. }), "{e}");
    assert!(err_text(&e).contains("does_not_exist.mp4"));
}

#[test]
fn garbage_and_truncated_files_are_rejected() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let garbage = dir.path().join("garbage.mp4");
    std::fs::write(
        &garbage,
        (0..4096u32)
            .map(|i| (i * 7919 % 251) as u8)
            .collect::<Vec<_>>(),
    )?;
    let e = decode_frames_at(&garbage, &[0.0], TOL).unwrap_err();
    assert!(matches!(e, VideoError::Open { .. }), "{e}");
    assert!(err_text(&e).contains("garbage.mp4"), "{e}");

    // lerobot's mp4s keep the moov atom at the end: a truncated one cannot be opened.
    let src = fixtures().join(
        "datasets/mw-v21-video/videos/chunk-000/observation.images.corner/episode_000000.mp4",
    );
    let bytes = std::fs::read(&src)?;
    let cut = dir.path().join("cut_moov_at_end.mp4");
    std::fs::write(&cut, &bytes[..bytes.len() / 2])?;
    let e = decode_frames_at(&cut, &[0.0], TOL).unwrap_err();
    assert!(matches!(e, VideoError::Open { .. }), "{e}");
    assert!(err_text(&e).contains("cut_moov_at_end.mp4"), "{e}");

    // moov at the front (faststart): the file opens, but the stream stops early.
    let bytes = std::fs::read(fixtures().join("video/h264_64x32.mp4"))?;
    let cut = dir.path().join("cut_faststart.mp4");
    // The cut falls just before the packet of pts 0.9 s (bytes 2856..2960 of the 3064).
    assert_eq!(bytes.len(), 3064, "fixture changed: recompute the cut");
    std::fs::write(&cut, &bytes[..2856])?;
    let expect = cli_frames("h264_64x32", 64, 32)?;
    let early = decode_frames_at(&cut, &[0.0, 0.5], TOL)?;
    assert!(
        early == [expect[0].clone(), expect[5].clone()],
        "frames before the cut decode"
    );
    let e = decode_frames_at(&cut, &[0.0, 1.1], TOL).unwrap_err();
    assert!(matches!(e, VideoError::Truncated { .. }), "{e}");
    assert!(err_text(&e).contains("cut_faststart.mp4"), "{e}");

    // Cut inside a packet the decoder needs: the damaged packet is reported, not skipped.
    let cut = dir.path().join("cut_mid_packet.mp4");
    std::fs::write(&cut, &bytes[..2900])?;
    let e = decode_frames_at(&cut, &[0.9], TOL).unwrap_err();
    assert!(matches!(e, VideoError::Decode { .. }), "{e}");
    assert!(err_text(&e).contains("cut_mid_packet.mp4"), "{e}");
    Ok(())
}

#[test]
fn out_of_range_and_tolerance_errors() {
    let video = fixtures().join("video/h264_64x32.mp4");
    for t in [-0.5, 1.5, f64::NAN] {
        let e = decode_frames_at(&video, &[0.0, t], TOL).unwrap_err();
        assert!(
            matches!(e, VideoError::TimestampOutOfRange { .. }),
            "{t}: {e}"
        );
        assert!(err_text(&e).contains("h264_64x32.mp4"), "{e}");
    }
    // Between two frames, farther than the tolerance from both: names the nearest pts.
    let e = decode_frames_at(&video, &[0.43], TOL).unwrap_err();
    match &e {
        VideoError::OutsideTolerance {
            timestamp,
            nearest_pts,
            ..
        } => {
            assert_eq!(*timestamp, 0.43);
            assert!((nearest_pts - 0.4).abs() < 1e-9, "{e}");
        }
        other => panic!("expected OutsideTolerance, got {other}"),
    }
    assert!(err_text(&e).contains("0.43") && err_text(&e).contains("h264_64x32.mp4"));
    // Past the last frame (1.1 s) but inside the container's duration (1.2 s).
    let e = decode_frames_at(&video, &[1.16], TOL).unwrap_err();
    assert!(matches!(e, VideoError::OutsideTolerance { .. }), "{e}");
    let e = decode_frames_at(&video, &[0.0], 0.0).unwrap_err();
    assert!(matches!(e, VideoError::BadTolerance { .. }), "{e}");
    assert!(decode_frames_at(&video, &[], TOL).unwrap().is_empty());
}

#[test]
fn stream_without_a_decoder_is_unsupported_codec() -> Result<()> {
    // Rename the H.264 sample entry 'avc1' to an unknown four-character code: the container
    // still declares a video track, but no decoder exists for it.
    let mut bytes = std::fs::read(fixtures().join("video/h264_64x32.mp4"))?;
    let mut patched = 0;
    for i in 0..bytes.len() - 4 {
        if &bytes[i..i + 4] == b"avc1" {
            bytes[i..i + 4].copy_from_slice(b"zzv9");
            patched += 1;
        }
    }
    assert!(patched >= 1);
    let dir = tempfile::tempdir()?;
    let p = dir.path().join("unknown_codec.mp4");
    std::fs::write(&p, &bytes)?;
    let e = decode_frames_at(&p, &[0.0], TOL).unwrap_err();
    assert!(matches!(e, VideoError::UnsupportedCodec { .. }), "{e}");
    let text = err_text(&e);
    assert!(
        text.contains("unknown_codec.mp4") && text.contains("zzv9"),
        "{text}"
    );
    assert!(text.contains("AV1") && text.contains("H.264"), "{text}");
    Ok(())
}

#[test]
fn file_without_video_stream() -> Result<()> {
    // A minimal WAV file: a container FFmpeg opens, with one audio stream and no video.
    let mut wav = Vec::new();
    let samples = 800u32;
    wav.extend_from_slice(b"RIFF");
    wav.extend_from_slice(&(36 + samples * 2).to_le_bytes());
    wav.extend_from_slice(b"WAVEfmt ");
    wav.extend_from_slice(&16u32.to_le_bytes());
    wav.extend_from_slice(&1u16.to_le_bytes()); // PCM
    wav.extend_from_slice(&1u16.to_le_bytes()); // mono
    wav.extend_from_slice(&8000u32.to_le_bytes());
    wav.extend_from_slice(&16000u32.to_le_bytes());
    wav.extend_from_slice(&2u16.to_le_bytes());
    wav.extend_from_slice(&16u16.to_le_bytes());
    wav.extend_from_slice(b"data");
    wav.extend_from_slice(&(samples * 2).to_le_bytes());
    wav.resize(wav.len() + samples as usize * 2, 0);
    let dir = tempfile::tempdir()?;
    let p = dir.path().join("audio_only.wav");
    std::fs::write(&p, &wav)?;
    let e = decode_frames_at(&p, &[0.0], TOL).unwrap_err();
    assert!(matches!(e, VideoError::NoVideoStream { .. }), "{e}");
    assert!(err_text(&e).contains("audio_only.wav"));
    Ok(())
}
