//! Small shared helpers: atomic file writes, hashing, progress reporting.

use std::fs;
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use sha2::{Digest, Sha256};

/// The temporary name a file is written under before [`atomic_write`] renames it into place:
/// `.<name>.partial` in the same directory, so a reader never mistakes it for a finished file.
pub fn partial_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.partial"))
}

/// Whether `path` names a temporary file written by [`atomic_write`].
pub fn is_partial_path(path: &Path) -> bool {
    path.file_name()
        .map(|n| {
            let n = n.to_string_lossy();
            n.starts_with('.') && n.ends_with(".partial")
        })
        .unwrap_or(false)
}

/// Write a file atomically: `write` fills a temporary file next to `path`, which is synced and
/// then renamed over `path`. A crash at any point leaves either the old file or the new one,
/// never a half-written file under the final name.
pub fn atomic_write_with(
    path: &Path,
    write: impl FnOnce(&Path) -> io::Result<()>,
) -> io::Result<()> {
    let tmp = partial_path(path);
    let result = (|| {
        write(&tmp)?;
        fs::File::open(&tmp)?.sync_all()?;
        fs::rename(&tmp, path)?;
        if let Some(dir) = path.parent() {
            // Persist the rename itself; not every platform lets a directory be opened.
            if let Ok(d) = fs::File::open(if dir.as_os_str().is_empty() {
                Path::new(".")
            } else {
                dir
            }) {
                let _ = d.sync_all();
            }
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// Write `bytes` to `path` atomically (see [`atomic_write_with`]).
pub fn atomic_write(path: &Path, bytes: &[u8]) -> io::Result<()> {
    atomic_write_with(path, |tmp| {
        let mut f = fs::File::create(tmp)?;
        f.write_all(bytes)?;
        f.flush()
    })
}

/// The names of the tensors that hold a NaN or an infinity (in the order given). One pass per
/// tensor (`x · 0` is 0 for every finite `x`, NaN otherwise, so the sum is 0 or NaN) and one
/// device → host copy for all of them.
pub fn non_finite_names<'a>(
    named: impl IntoIterator<Item = (&'a str, &'a candle_core::Tensor)>,
) -> candle_core::Result<Vec<String>> {
    let mut names = vec![];
    let mut sums = vec![];
    for (k, t) in named {
        if !t.dtype().is_float() || t.elem_count() == 0 {
            continue;
        }
        let s = t
            .detach()
            .affine(0.0, 0.0)?
            .sum_all()?
            .to_dtype(candle_core::DType::F32)?;
        names.push(k.to_string());
        sums.push(s.to_device(&candle_core::Device::Cpu)?);
    }
    if sums.is_empty() {
        return Ok(vec![]);
    }
    let v: Vec<f32> = candle_core::Tensor::stack(&sums, 0)?.to_vec1()?;
    Ok(names
        .into_iter()
        .zip(v)
        .filter(|(_, s)| !s.is_finite())
        .map(|(k, _)| k)
        .collect())
}

/// `n of m tensors (a, b, c, …)`: a short list of non-finite tensor names for a message.
pub fn name_some(names: &[String], of: usize) -> String {
    let shown: Vec<&str> = names.iter().take(3).map(String::as_str).collect();
    format!(
        "{} of {of} tensors ({}{})",
        names.len(),
        shown.join(", "),
        if names.len() > 3 { ", …" } else { "" }
    )
}

/// Write tensors as a safetensors file, atomically (see [`atomic_write_with`]), streamed tensor
/// by tensor. Unlike `safetensors::serialize_to_file` (a private temp file, mode 0600) the file
/// gets the usual permissions (0666 minus the umask, like any file this tool writes).
pub fn write_safetensors<S, V>(
    path: &Path,
    tensors: impl IntoIterator<Item = (S, V)>,
    metadata: Option<std::collections::HashMap<String, String>>,
) -> io::Result<()>
where
    S: AsRef<str>,
    V: safetensors::View,
{
    let mut items: Vec<(String, V)> = tensors
        .into_iter()
        .map(|(k, v)| (k.as_ref().to_string(), v))
        .collect();
    items.sort_by(|a, b| a.0.cmp(&b.0));
    let mut header = serde_json::Map::new();
    if let Some(m) = metadata {
        header.insert("__metadata__".into(), serde_json::json!(m));
    }
    let mut offset = 0usize;
    for (k, v) in &items {
        let n = v.data_len();
        header.insert(
            k.clone(),
            serde_json::json!({"dtype": v.dtype(), "shape": v.shape(), "data_offsets": [offset, offset + n]}),
        );
        offset += n;
    }
    let mut h = serde_json::to_vec(&header).map_err(io::Error::other)?;
    while h.len() % 8 != 0 {
        h.push(b' ');
    }
    atomic_write_with(path, |tmp| {
        let mut f = io::BufWriter::with_capacity(1 << 20, fs::File::create(tmp)?);
        f.write_all(&(h.len() as u64).to_le_bytes())?;
        f.write_all(&h)?;
        for (_, v) in &items {
            f.write_all(&v.data())?;
        }
        f.flush()
    })
}

/// The shard file names a safetensors index (`*.safetensors.index.json`) lists: its
/// `weight_map` values, sorted and deduplicated. Every value must be a plain file name (no
/// directory part), and there must be at least one. The error says what is wrong, without the
/// path (the caller names the file).
pub fn index_shard_names(index: &Path) -> Result<Vec<String>, String> {
    let text = fs::read_to_string(index).map_err(|e| format!("cannot read: {e}"))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| format!("not JSON: {e}"))?;
    let map = v
        .get("weight_map")
        .and_then(|m| m.as_object())
        .ok_or_else(|| "no \"weight_map\" object (not a safetensors index)".to_string())?;
    let mut shards = map
        .values()
        .map(|s| match s.as_str() {
            Some(n) if !n.is_empty() && !n.contains('/') && !n.contains('\\') && n != ".." => {
                Ok(n.to_string())
            }
            _ => Err(format!("weight_map value {s} is not a plain file name")),
        })
        .collect::<Result<Vec<_>, _>>()?;
    shards.sort_unstable();
    shards.dedup();
    if shards.is_empty() {
        return Err("\"weight_map\" lists no shard".into());
    }
    Ok(shards)
}

/// SHA-256 of a file's bytes, as lowercase hex.
pub fn sha256_file(path: &Path) -> io::Result<String> {
    let mut f = fs::File::open(path)?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hex(&hasher.finalize()))
}

/// SHA-256 of a byte string, as lowercase hex.
pub fn sha256_bytes(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// How a long job shows its progress.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ProgressMode {
    /// A bar when stderr is a terminal, plain periodic lines otherwise.
    Auto,
    /// Always a bar.
    Bar,
    /// Always plain lines (one every 10 s, and a last one).
    Lines,
    /// Nothing.
    None,
}

/// Progress of a long job: an indicatif bar on a terminal, otherwise a plain line every
/// `interval` (10 s) so logs of batch jobs stay readable.
pub struct Progress {
    label: String,
    unit: String,
    total: u64,
    done: u64,
    initial: u64,
    start: Instant,
    last_line: Instant,
    interval: Duration,
    mode: ProgressMode,
    bar: Option<indicatif::ProgressBar>,
}

impl Progress {
    /// A reporter for `total` items of `unit` (e.g. "images"), `already_done` of which were
    /// finished by an earlier run (they count toward the total, not toward the rate).
    pub fn new(label: &str, unit: &str, total: u64, already_done: u64, mode: ProgressMode) -> Self {
        use std::io::IsTerminal;
        let mode = match mode {
            ProgressMode::Auto if io::stderr().is_terminal() => ProgressMode::Bar,
            ProgressMode::Auto => ProgressMode::Lines,
            m => m,
        };
        let bar = (mode == ProgressMode::Bar).then(|| {
            let bar = indicatif::ProgressBar::new(total);
            bar.set_style(
                indicatif::ProgressStyle::with_template(&format!(
                    "{label} [{{elapsed_precise}}] {{wide_bar}} {{pos}}/{{len}} {unit} \
                     ({{per_sec}}, ETA {{eta}})"
                ))
                .expect("valid progress template"),
            );
            bar.set_position(already_done);
            bar.reset_eta();
            bar
        });
        let now = Instant::now();
        Progress {
            label: label.to_string(),
            unit: unit.to_string(),
            total,
            done: already_done,
            initial: already_done,
            start: now,
            last_line: now,
            interval: Duration::from_secs(10),
            mode,
            bar,
        }
    }

    /// Set the interval between plain lines.
    pub fn with_interval(mut self, interval: Duration) -> Self {
        self.interval = interval;
        self
    }

    /// Print a message without breaking the bar (suppressed only in `None` mode); it is
    /// recorded in the [`tee`] capture in every mode.
    pub fn println(&self, msg: &str) {
        tee(msg);
        match (&self.bar, self.mode) {
            (Some(bar), _) => bar.println(msg),
            (None, ProgressMode::None) => {}
            (None, _) => eprintln!("{msg}"),
        }
    }

    /// Add `n` finished items.
    pub fn inc(&mut self, n: u64) {
        self.done += n;
        if let Some(bar) = &self.bar {
            bar.inc(n);
        } else if self.mode == ProgressMode::Lines && self.last_line.elapsed() >= self.interval {
            self.last_line = Instant::now();
            let l = self.line();
            eprintln!("{l}");
            tee(&l);
        }
    }

    /// The plain progress line: `label: done/total unit (pct%), rate unit/s, ETA s`.
    pub fn line(&self) -> String {
        let secs = self.start.elapsed().as_secs_f64().max(1e-9);
        let rate = self.done.saturating_sub(self.initial) as f64 / secs;
        let left = self.total.saturating_sub(self.done) as f64;
        let eta = if rate > 0.0 {
            format!("{:.0}s", left / rate)
        } else {
            "?".to_string()
        };
        let pct = if self.total > 0 {
            100.0 * self.done as f64 / self.total as f64
        } else {
            100.0
        };
        format!(
            "{}: {}/{} {} ({pct:.1}%), {rate:.1} {}/s, ETA {eta}",
            self.label, self.done, self.total, self.unit, self.unit
        )
    }

    /// Finish the bar, or print a last line.
    pub fn finish(&self) {
        match (&self.bar, self.mode) {
            (Some(bar), _) => bar.finish(),
            (None, ProgressMode::Lines) => eprintln!("{}", self.line()),
            _ => {}
        }
    }
}

/// Parse a `--device` value: `cpu`, `cuda`, `cuda:N` or `metal`.
pub fn parse_device(name: &str) -> anyhow::Result<candle_core::Device> {
    parse_device_from(name, "--device")
}

/// [`parse_device`] for a value that came from `origin` (`--device`, or a config key such as
/// `train.device`): errors name where the value came from, so the user fixes the right place.
pub fn parse_device_from(name: &str, origin: &str) -> anyhow::Result<candle_core::Device> {
    use candle_core::Device;
    let lower = name.trim().to_ascii_lowercase();
    let (kind, ordinal) = match lower.split_once(':') {
        Some((k, i)) => (
            k.to_string(),
            i.parse::<usize>().map_err(|_| {
                anyhow::anyhow!("{origin} {name:?}: the part after ':' must be a GPU number")
            })?,
        ),
        None => (lower.clone(), 0),
    };
    match kind.as_str() {
        "cpu" => Ok(Device::Cpu),
        "cuda" | "gpu" => Device::new_cuda(ordinal).map_err(|e| {
            anyhow::anyhow!(
                "{origin} {name}: {e}. A CUDA device needs a build with `--features cuda` \
                 and a visible GPU"
            )
        }),
        "metal" => Device::new_metal(ordinal).map_err(|e| {
            anyhow::anyhow!("{origin} {name}: {e}. Metal needs a macOS build with Metal support")
        }),
        _ => anyhow::bail!("{origin} {name:?}: expected cpu, cuda, cuda:N or metal"),
    }
}

/// A copy of what a command prints, for a run directory's `train.log`: [`tee_start`] begins
/// capturing (lines are held in memory until the file exists, so a refused start writes no
/// file), [`tee_attach`] opens the log (appending: a resumed run adds to it) and writes what was
/// held, [`tee`] records one line with its UTC time. Without `tee_start` nothing is recorded.
static TEE: std::sync::Mutex<Option<TeeState>> = std::sync::Mutex::new(None);

struct TeeState {
    pending: Vec<String>,
    file: Option<fs::File>,
}

/// Begin capturing printed lines (see [`tee`]).
pub fn tee_start() {
    if let Ok(mut t) = TEE.lock() {
        *t = Some(TeeState {
            pending: vec![],
            file: None,
        });
    }
}

/// Write captured lines to `path` from now on (appending); the lines held so far go first. A
/// no-op when capturing was not started or a file is already attached.
pub fn tee_attach(path: &Path) -> io::Result<()> {
    let Ok(mut guard) = TEE.lock() else {
        return Ok(());
    };
    let Some(t) = guard.as_mut() else {
        return Ok(());
    };
    if t.file.is_some() {
        return Ok(());
    }
    let mut f = fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)?;
    for l in t.pending.drain(..) {
        f.write_all(l.as_bytes())?;
    }
    f.flush()?;
    t.file = Some(f);
    Ok(())
}

/// Stop capturing (the file is closed).
pub fn tee_stop() {
    if let Ok(mut t) = TEE.lock() {
        *t = None;
    }
}

/// Record `msg` (one or more lines) in the capture, each line prefixed with the UTC time
/// (`2026-12-17T09:41:07Z`). Written and flushed at once when a file is attached, so a killed
/// run keeps every line; a write error is ignored (the console still has the line).
pub fn tee(msg: &str) {
    let Ok(mut guard) = TEE.lock() else {
        return;
    };
    let Some(t) = guard.as_mut() else {
        return;
    };
    let now = utc_timestamp(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs()),
    );
    let mut s = String::new();
    for l in msg.lines() {
        s.push_str(&format!("{now} {l}\n"));
    }
    match &mut t.file {
        Some(f) => {
            let _ = f.write_all(s.as_bytes()).and_then(|_| f.flush());
        }
        None => t.pending.push(s),
    }
}

/// `secs` since the Unix epoch as `YYYY-MM-DDTHH:MM:SSZ` (proleptic Gregorian, UTC).
pub fn utc_timestamp(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // civil-from-days (H. Hinnant)
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// `eprintln!` that also records the line in the [`tee`] capture (`train.log`).
#[macro_export]
macro_rules! say {
    ($($arg:tt)*) => {{
        let s = format!($($arg)*);
        eprintln!("{s}");
        $crate::util::tee(&s);
    }};
}

/// `println!` that also records the line in the [`tee`] capture (`train.log`).
#[macro_export]
macro_rules! say_out {
    ($($arg:tt)*) => {{
        let s = format!($($arg)*);
        println!("{s}");
        $crate::util::tee(&s);
    }};
}

#[cfg(test)]
mod tests {
    #[test]
    fn utc_timestamps_are_the_civil_dates() {
        assert_eq!(utc_timestamp(0), "1970-01-01T00:00:00Z");
        assert_eq!(utc_timestamp(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(utc_timestamp(1_797_500_000), "2026-12-17T09:33:20Z");
    }

    use super::*;

    #[test]
    fn atomic_write_replaces_and_leaves_no_partial() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        atomic_write(&p, b"one").unwrap();
        atomic_write(&p, b"two").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"two");
        assert!(!partial_path(&p).exists());
        assert!(is_partial_path(&partial_path(&p)));
        assert!(!is_partial_path(&p));
    }

    #[test]
    fn failed_write_keeps_old_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        atomic_write(&p, b"old").unwrap();
        let err = atomic_write_with(&p, |tmp| {
            fs::write(tmp, b"half")?;
            Err(io::Error::other("boom"))
        });
        assert!(err.is_err());
        assert_eq!(fs::read(&p).unwrap(), b"old");
        assert!(!partial_path(&p).exists());
    }

    #[test]
    fn safetensors_round_trip_with_normal_permissions() {
        use candle_core::{Device, Tensor};
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.safetensors");
        let a = Tensor::new(&[[1.0f32, 2.0], [3.0, 4.0]], &Device::Cpu).unwrap();
        let b = Tensor::new(&[7u8], &Device::Cpu).unwrap();
        let c = a.to_dtype(candle_core::DType::BF16).unwrap();
        let meta = [("k".to_string(), "v".to_string())].into_iter().collect();
        write_safetensors(&p, [("a", &a), ("b", &b), ("c", &c)], Some(meta)).unwrap();
        let back = candle_core::safetensors::load(&p, &Device::Cpu).unwrap();
        assert_eq!(
            back["a"].to_vec2::<f32>().unwrap(),
            a.to_vec2::<f32>().unwrap()
        );
        assert_eq!(back["b"].to_vec1::<u8>().unwrap(), vec![7]);
        assert_eq!(back["c"].dtype(), candle_core::DType::BF16);
        let bytes = fs::read(&p).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        assert_eq!(st.names().len(), 3);
        let (_, m) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        assert_eq!(m.metadata().as_ref().unwrap()["k"], "v");
        // the mode a plain File::create gets under this process's umask, not 0600
        let probe = dir.path().join("probe");
        fs::File::create(&probe).unwrap();
        let want = fs::metadata(&probe).unwrap().permissions().mode() & 0o777;
        let got = fs::metadata(&p).unwrap().permissions().mode() & 0o777;
        assert_eq!(got, want, "{got:o} vs {want:o}");
        assert!(!partial_path(&p).exists());
    }

    /// A full disk, simulated for one file: its temporary name is a symlink to /dev/full, so
    /// the write fails with ENOSPC; the old file is kept and no partial file is left.
    #[test]
    fn a_full_disk_keeps_the_old_file() {
        if !Path::new("/dev/full").exists() {
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.safetensors");
        fs::write(&p, b"old").unwrap();
        std::os::unix::fs::symlink("/dev/full", partial_path(&p)).unwrap();
        let t =
            candle_core::Tensor::zeros(4096, candle_core::DType::F32, &candle_core::Device::Cpu)
                .unwrap();
        let e = write_safetensors(&p, [("t", &t)], None).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::StorageFull, "{e}");
        assert_eq!(fs::read(&p).unwrap(), b"old");
        assert!(fs::symlink_metadata(partial_path(&p)).is_err());
    }

    #[test]
    fn devices_parse() {
        assert!(parse_device("cpu").unwrap().is_cpu());
        assert!(parse_device("CPU").unwrap().is_cpu());
        let e = parse_device("tpu").unwrap_err().to_string();
        assert!(e.contains("expected cpu, cuda"), "{e}");
        assert!(parse_device("cuda:x").is_err());
    }

    #[test]
    fn progress_line_counts_only_this_runs_rate() {
        let mut p = Progress::new("job", "images", 100, 40, ProgressMode::None);
        p.inc(10);
        let l = p.line();
        assert!(l.starts_with("job: 50/100 images (50.0%)"), "{l}");
    }

    #[test]
    fn non_finite_tensors_are_named() {
        use candle_core::{Device, Tensor};
        let d = Device::Cpu;
        let a = Tensor::new(&[1.0f32, -3e38, 0.0], &d).unwrap();
        let b = Tensor::new(&[1.0f32, f32::NAN], &d).unwrap();
        let c = Tensor::new(&[f32::NEG_INFINITY], &d).unwrap();
        let i = Tensor::new(&[1u32, 2], &d).unwrap();
        let big = Tensor::full(3e38f32, 1000, &d).unwrap(); // its sum overflows; it is finite
        let n =
            non_finite_names([("a", &a), ("b", &b), ("c", &c), ("i", &i), ("big", &big)]).unwrap();
        assert_eq!(n, vec!["b".to_string(), "c".to_string()]);
        let h = b.to_dtype(candle_core::DType::BF16).unwrap();
        assert_eq!(
            non_finite_names([("h", &h)]).unwrap(),
            vec!["h".to_string()]
        );
        assert_eq!(name_some(&n, 5), "2 of 5 tensors (b, c)");
    }

    #[test]
    fn sha256_known_value() {
        assert_eq!(
            sha256_bytes(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }
}
