//! TensorBoard event files (`train.tensorboard: true`): the run's scalars in
//! `RUN/tensorboard/events.out.tfevents.<unix time>.<host>.<pid>`, readable by `tensorboard
//! --logdir RUN/tensorboard` (and by `tensorboard`'s Python `EventAccumulator`, which
//! `tests/train_tracking.rs` uses to check the format).
//!
//! The format, written by hand (no protobuf dependency):
//! - a file is a sequence of TFRecords: `u64 length` (little endian), `u32 masked CRC-32C of
//!   the length bytes`, the payload, `u32 masked CRC-32C of the payload`; the mask is
//!   `((crc >> 15) | (crc << 17)) + 0xa282ead8` (TensorFlow's `crc32c::Mask`);
//! - each payload is a serialised `tensorflow.Event`: `wall_time` (field 1, double), `step`
//!   (field 2, int64), then either `file_version` (field 3, string; the first record,
//!   `"brain.Event:2"`) or `summary` (field 5) holding repeated `Summary.Value`s with `tag`
//!   (field 1, string) and `simple_value` (field 2, float).
//!
//! Each process that trains the run (a start, every resume) opens its own file, as PyTorch's
//! `SummaryWriter` does; TensorBoard merges the files of a directory by step. Records are
//! flushed after every write, so a killed run keeps everything logged before the kill.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), bytewise table.
fn crc32c(data: &[u8]) -> u32 {
    static TABLE: std::sync::OnceLock<[u32; 256]> = std::sync::OnceLock::new();
    let t = TABLE.get_or_init(|| {
        let mut t = [0u32; 256];
        for (i, e) in t.iter_mut().enumerate() {
            let mut c = i as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    (c >> 1) ^ 0x82F6_3B78
                } else {
                    c >> 1
                };
            }
            *e = c;
        }
        t
    });
    let mut c = !0u32;
    for &b in data {
        c = t[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

/// TensorFlow's masked CRC (so a CRC of data holding CRCs stays well distributed).
fn masked_crc(data: &[u8]) -> u32 {
    let c = crc32c(data);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One TFRecord around `payload`.
pub fn tf_record(payload: &[u8]) -> Vec<u8> {
    let len = (payload.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(payload.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(payload);
    out.extend_from_slice(&masked_crc(payload).to_le_bytes());
    out
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A length-delimited field (wire type 2).
fn bytes_field(out: &mut Vec<u8>, field: u32, b: &[u8]) {
    varint(out, ((field as u64) << 3) | 2);
    varint(out, b.len() as u64);
    out.extend_from_slice(b);
}

/// The `Event` header fields: `wall_time` (1, double) and `step` (2, int64 varint).
fn event_head(wall_time: f64, step: i64) -> Vec<u8> {
    let mut e = vec![(1 << 3) | 1];
    e.extend_from_slice(&wall_time.to_le_bytes());
    varint(&mut e, 2 << 3);
    varint(&mut e, step as u64);
    e
}

/// A serialised `Event{wall_time, step, file_version}`.
pub fn file_version_event(wall_time: f64) -> Vec<u8> {
    let mut e = event_head(wall_time, 0);
    bytes_field(&mut e, 3, b"brain.Event:2");
    e
}

/// A serialised `Event{wall_time, step, summary{value: [{tag, simple_value}…]}}`.
pub fn scalars_event(wall_time: f64, step: i64, scalars: &[(&str, f32)]) -> Vec<u8> {
    let mut summary = vec![];
    for (tag, v) in scalars {
        let mut val = vec![];
        bytes_field(&mut val, 1, tag.as_bytes());
        val.push((2 << 3) | 5); // simple_value: fixed32 float
        val.extend_from_slice(&v.to_le_bytes());
        bytes_field(&mut summary, 1, &val);
    }
    let mut e = event_head(wall_time, step);
    bytes_field(&mut e, 5, &summary);
    e
}

/// Seconds since the Unix epoch (what `wall_time` and `metrics.jsonl`'s `time` hold).
pub fn unix_time() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// An open event file.
#[derive(Debug)]
pub struct EventWriter {
    path: PathBuf,
    file: File,
}

impl EventWriter {
    /// Create `dir` and a new event file in it, starting with the file-version record.
    pub fn create(dir: &Path) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let now = unix_time();
        let host = hostname();
        let path = dir.join(format!(
            "events.out.tfevents.{}.{host}.{}",
            now as u64,
            std::process::id()
        ));
        let file = std::fs::OpenOptions::new()
            .create_new(true)
            .write(true)
            .open(&path)?;
        let mut w = Self { path, file };
        w.write(&file_version_event(now))?;
        Ok(w)
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, event: &[u8]) -> std::io::Result<()> {
        self.file.write_all(&tf_record(event))?;
        self.file.flush()
    }

    /// Append the `scalars` of `step` (tags as TensorBoard groups them: `train/loss`, …).
    pub fn scalars(&mut self, step: u64, scalars: &[(&str, f32)]) -> std::io::Result<()> {
        self.write(&scalars_event(unix_time(), step as i64, scalars))
    }
}

/// The host name for the file name (as TensorBoard's writers use it), `localhost` when unknown;
/// characters other than `[A-Za-z0-9._-]` become `_`.
fn hostname() -> String {
    let h = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::env::var("HOSTNAME"))
        .unwrap_or_default();
    let h: String = h
        .trim()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "._-".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    if h.is_empty() {
        "localhost".into()
    } else {
        h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_check_value() {
        // the CRC-32C check value (RFC 3720 B.4)
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
    }

    #[test]
    fn a_record_frames_its_payload() {
        let r = tf_record(b"abc");
        assert_eq!(r.len(), 8 + 4 + 3 + 4);
        assert_eq!(u64::from_le_bytes(r[..8].try_into().unwrap()), 3);
        assert_eq!(&r[12..15], b"abc");
        assert_eq!(
            u32::from_le_bytes(r[8..12].try_into().unwrap()),
            masked_crc(&3u64.to_le_bytes())
        );
    }

    #[test]
    fn a_scalar_event_is_the_protobuf_encoding() {
        // Event{wall_time: 1.5, step: 300, summary{value{tag: "a", simple_value: 2.0}}},
        // encoded by hand from the proto definitions
        let e = scalars_event(1.5, 300, &[("a", 2.0)]);
        let mut want = vec![0x09];
        want.extend_from_slice(&1.5f64.to_le_bytes());
        want.extend_from_slice(&[0x10, 0xAC, 0x02]); // step 300 as a varint
        want.extend_from_slice(&[0x2A, 0x0A, 0x0A, 0x08, 0x0A, 0x01, b'a', 0x15]);
        want.extend_from_slice(&2.0f32.to_le_bytes());
        assert_eq!(e, want);
    }
}
