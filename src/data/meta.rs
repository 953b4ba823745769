//! Dataset metadata: `meta/info.json` (version, fps, features, path templates) and the episode
//! table of both layouts — v2.1 (`meta/episodes.jsonl`, `meta/tasks.jsonl`, one parquet and one
//! mp4 per episode) and v3.0 (`meta/episodes/chunk-*/file-*.parquet`, `meta/tasks.parquet`,
//! packed files addressed by chunk/file index, per-camera from/to timestamps).

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::{MapAccess, Visitor};
use serde::{Deserialize, Deserializer};

use super::error::DataError;
use super::paths::check_relative;
use super::table::{field_f64, field_i64, field_strings, Table};

/// The on-disk layout, from `codebase_version`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// One parquet file and one mp4 per camera per episode (lerobot ≤ 0.3).
    V21,
    /// Episodes packed into chunked files; episode table in parquet (lerobot ≥ 0.4).
    V30,
}

/// Most frames an episode may declare (about 93 hours at 30 fps): a larger `length` is a
/// damaged episode table, refused before anything is sized by it.
pub const MAX_EPISODE_FRAMES: usize = 10_000_000;

/// Most scalars one frame of a feature may declare (`prod(shape)`; a 4K RGB image is 25 M).
pub const MAX_FEATURE_ELEMENTS: usize = 1 << 28;

/// One feature of `info.json`.
#[derive(Debug, Clone, Deserialize)]
pub struct Feature {
    /// `"video"`, `"image"`, `"float32"`, `"int64"`, `"bool"`, `"string"`, ...
    pub dtype: String,
    /// Per-frame shape (images: `[height, width, channels]`).
    #[serde(default)]
    pub shape: Vec<usize>,
}

impl Feature {
    /// Whether this is a camera (stored as video or as image bytes).
    pub fn is_camera(&self) -> bool {
        self.dtype == "video" || self.dtype == "image"
    }

    /// Whether the values are numbers (or booleans) readable with `column_f32`.
    pub fn is_numeric(&self) -> bool {
        matches!(
            self.dtype.as_str(),
            "float16"
                | "float32"
                | "float64"
                | "int8"
                | "int16"
                | "int32"
                | "int64"
                | "uint8"
                | "uint16"
                | "uint32"
                | "uint64"
                | "bool"
        )
    }

    /// Number of scalars per frame (product of the shape; 1 for shape `[]`).
    pub fn dim(&self) -> usize {
        self.shape.iter().product()
    }
}

/// Features in info.json order (serde_json's map would sort them).
#[derive(Debug, Clone, Default)]
pub struct OrderedFeatures(pub Vec<(String, Feature)>);

impl<'de> Deserialize<'de> for OrderedFeatures {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = OrderedFeatures;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a map of feature name to {dtype, shape}")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut m: A) -> Result<Self::Value, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = m.next_entry::<String, Feature>()? {
                    out.push((k, v));
                }
                Ok(OrderedFeatures(out))
            }
        }
        d.deserialize_map(V)
    }
}

/// The fields of `meta/info.json` this reader uses (others are ignored).
#[derive(Debug, Clone, Deserialize)]
pub struct Info {
    /// `"v2.1"` or `"v3.0"`.
    pub codebase_version: String,
    /// Frames per second.
    pub fps: f64,
    /// Features, info.json order.
    pub features: OrderedFeatures,
    /// Declared number of episodes.
    #[serde(default)]
    pub total_episodes: usize,
    /// Declared number of frames.
    #[serde(default)]
    pub total_frames: usize,
    /// Episodes per chunk (v2.1: `episode_chunk = episode_index / chunks_size`).
    #[serde(default)]
    pub chunks_size: Option<usize>,
    /// Python format template of the parquet files.
    pub data_path: String,
    /// Python format template of the mp4 files (null without video features).
    #[serde(default)]
    pub video_path: Option<String>,
}

/// Reads and parses `meta/info.json`, checking the version.
pub(crate) fn read_info(root: &Path) -> Result<(Info, Layout), DataError> {
    let path = root.join("meta").join("info.json");
    if !path.is_file() {
        return Err(DataError::NotADataset {
            root: root.to_path_buf(),
            expected: path,
        });
    }
    let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
    // Check the version before the rest, so old layouts get the version error.
    let raw: serde_json::Value = serde_json::from_str(&text).map_err(|e| DataError::Json {
        path: path.clone(),
        line: None,
        source: e,
    })?;
    let version = raw
        .get("codebase_version")
        .and_then(|v| v.as_str())
        .ok_or_else(|| {
            DataError::invalid(
                &path,
                "no \"codebase_version\" string; this is not a LeRobot info.json",
            )
        })?;
    let layout = match version {
        "v2.1" => Layout::V21,
        "v3.0" => Layout::V30,
        other => {
            return Err(DataError::UnsupportedVersion {
                path,
                version: other.to_string(),
            })
        }
    };
    let info: Info = serde_json::from_str(&text).map_err(|e| DataError::Json {
        path: path.clone(),
        line: None,
        source: e,
    })?;
    for (key, f) in &info.features.0 {
        let n = f.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        if n.is_none_or(|n| n > MAX_FEATURE_ELEMENTS) {
            return Err(DataError::invalid(
                &path,
                format!(
                    "feature {key:?} has shape {:?}, more than {MAX_FEATURE_ELEMENTS} values per \
                     frame; the info.json is damaged",
                    f.shape
                ),
            ));
        }
    }
    if !(info.fps.is_finite() && info.fps > 0.0) {
        return Err(DataError::invalid(
            &path,
            format!("fps must be positive, found {}", info.fps),
        ));
    }
    Ok((info, layout))
}

/// A value substituted into a path template.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Arg<'a> {
    Int(usize),
    Str(&'a str),
}

/// Fills a Python format template such as `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`.
/// Supports `{name}` and `{name:0Nd}` / `{name:d}`, which is what lerobot writes.
pub(crate) fn format_template(template: &str, args: &[(&str, Arg)]) -> Result<String, String> {
    let mut out = String::with_capacity(template.len() + 16);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| format!("unclosed '{{' in path template {template:?}"))?
            + open;
        let inner = &rest[open + 1..close];
        let (name, spec) = match inner.split_once(':') {
            Some((n, s)) => (n, s),
            None => (inner, ""),
        };
        let value = args
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| *v)
            .ok_or_else(|| {
                format!(
                    "path template {template:?} uses {{{name}}}, which this layout does not \
                     provide (known: {})",
                    args.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")
                )
            })?;
        match (value, spec) {
            (Arg::Str(s), "") => out.push_str(s),
            (Arg::Int(i), "") | (Arg::Int(i), "d") => out.push_str(&i.to_string()),
            (Arg::Int(i), s) if s.ends_with('d') && s[..s.len() - 1].parse::<usize>().is_ok() => {
                let width: usize = s[..s.len() - 1].parse().unwrap_or(0);
                if s.starts_with('0') {
                    out.push_str(&format!("{i:0width$}"));
                } else {
                    out.push_str(&format!("{i:width$}"));
                }
            }
            _ => {
                return Err(format!(
                    "unsupported format spec {{{inner}}} in path template {template:?}"
                ))
            }
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// Where one camera's frames of an episode live in a video file.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoSegment {
    /// The mp4, relative to the dataset root.
    pub file: PathBuf,
    /// Time in the file of the episode's frame 0 (v2.1: always 0).
    pub from_timestamp: f64,
    /// End of the episode in the file, when recorded (v3.0).
    pub to_timestamp: Option<f64>,
}

/// One episode of the dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// `episode_index` as stored in the dataset.
    pub index: usize,
    /// Number of frames.
    pub length: usize,
    /// Task strings (language instructions).
    pub tasks: Vec<String>,
    /// Dataset-wide index (`index` column) of the episode's frame 0.
    pub from_index: usize,
    /// The parquet file holding the episode's rows, relative to the root.
    pub data_file: PathBuf,
    /// Video cameras: where each camera's frames are.
    pub videos: BTreeMap<String, VideoSegment>,
}

fn usize_of(
    v: &serde_json::Value,
    key: &str,
    path: &Path,
    line: usize,
) -> Result<usize, DataError> {
    v.get(key)
        .and_then(|x| x.as_u64())
        .map(|x| x as usize)
        .ok_or_else(|| {
            DataError::invalid(
                path,
                format!("line {line}: missing or non-integer \"{key}\""),
            )
        })
}

fn read_jsonl(path: &Path) -> Result<Vec<(usize, serde_json::Value)>, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v = serde_json::from_str(line).map_err(|e| DataError::Json {
            path: path.to_path_buf(),
            line: Some(i + 1),
            source: e,
        })?;
        out.push((i + 1, v));
    }
    Ok(out)
}

/// v2.1: `meta/tasks.jsonl` (task strings by task_index) and `meta/episodes.jsonl`.
pub(crate) fn read_v21(
    root: &Path,
    info: &Info,
    cameras: &[(String, bool)],
) -> Result<(Vec<Episode>, Vec<String>), DataError> {
    let meta = root.join("meta");
    let tasks_path = meta.join("tasks.jsonl");
    let mut tasks: Vec<(usize, String)> = Vec::new();
    if tasks_path.is_file() {
        for (line, v) in read_jsonl(&tasks_path)? {
            let idx = usize_of(&v, "task_index", &tasks_path, line)?;
            let task = v.get("task").and_then(|t| t.as_str()).ok_or_else(|| {
                DataError::invalid(&tasks_path, format!("line {line}: missing \"task\""))
            })?;
            tasks.push((idx, task.to_string()));
        }
    }
    tasks.sort_by_key(|t| t.0);

    let ep_path = meta.join("episodes.jsonl");
    if !ep_path.is_file() {
        return Err(DataError::invalid(
            &ep_path,
            "missing: a v2.1 dataset lists its episodes in meta/episodes.jsonl",
        ));
    }
    let chunks_size = info.chunks_size.unwrap_or(1000).max(1);
    let info_path = meta.join("info.json");
    let mut episodes = Vec::new();
    let mut seen: BTreeMap<usize, usize> = BTreeMap::new();
    for (line, v) in read_jsonl(&ep_path)? {
        let index = usize_of(&v, "episode_index", &ep_path, line)?;
        if let Some(first) = seen.insert(index, line) {
            return Err(duplicate_episode(
                &ep_path,
                index,
                &format!("lines {first} and {line}"),
            ));
        }
        let length = usize_of(&v, "length", &ep_path, line)?;
        check_length(&ep_path, index, length)?;
        let ep_tasks = v
            .get("tasks")
            .and_then(|t| t.as_array())
            .map(|a| {
                a.iter()
                    .filter_map(|s| s.as_str().map(str::to_string))
                    .collect()
            })
            .unwrap_or_default();
        let chunk = index / chunks_size;
        let data_file = format_template(
            &info.data_path,
            &[
                ("episode_chunk", Arg::Int(chunk)),
                ("episode_index", Arg::Int(index)),
            ],
        )
        .map_err(|r| DataError::invalid(&info_path, r))?;
        check_relative(Path::new(&data_file), &info_path, "data_path")?;
        let mut videos = BTreeMap::new();
        for (key, is_video) in cameras {
            if !is_video {
                continue;
            }
            let template = info.video_path.as_deref().ok_or_else(|| {
                DataError::invalid(
                    &info_path,
                    format!("feature {key:?} is a video but \"video_path\" is null"),
                )
            })?;
            let file = format_template(
                template,
                &[
                    ("episode_chunk", Arg::Int(chunk)),
                    ("episode_index", Arg::Int(index)),
                    ("video_key", Arg::Str(key)),
                ],
            )
            .map_err(|r| DataError::invalid(&info_path, r))?;
            check_relative(Path::new(&file), &info_path, "video_path")?;
            videos.insert(
                key.clone(),
                VideoSegment {
                    file: PathBuf::from(file),
                    from_timestamp: 0.0,
                    to_timestamp: None,
                },
            );
        }
        episodes.push(Episode {
            index,
            length,
            tasks: ep_tasks,
            from_index: 0,
            data_file: PathBuf::from(data_file),
            videos,
        });
    }
    episodes.sort_by_key(|e| e.index);
    // lerobot v2.1 numbers frames dataset-wide in episode order.
    let mut acc = 0;
    for e in &mut episodes {
        e.from_index = acc;
        acc += e.length;
    }
    Ok((episodes, tasks.into_iter().map(|t| t.1).collect()))
}

fn check_length(path: &Path, index: usize, length: usize) -> Result<(), DataError> {
    if length > MAX_EPISODE_FRAMES {
        return Err(DataError::invalid(
            path,
            format!(
                "episode {index} declares length {length}, more than {MAX_EPISODE_FRAMES} frames; \
                 the episode table is damaged, re-download the dataset"
            ),
        ));
    }
    Ok(())
}

/// `episode_index` listed twice: the episode table is damaged (a merge gone wrong, a copy
/// appended twice); reading on would silently drop or double an episode.
fn duplicate_episode(path: &Path, index: usize, at: &str) -> DataError {
    DataError::invalid(
        path,
        format!(
            "episode_index {index} is listed twice ({at}); every episode must appear once: the \
             episode table is damaged, re-download the dataset or regenerate its meta/ files"
        ),
    )
}

/// All files under `dir` (recursively, directories left out, each folder listed once even
/// through symlinks), sorted by path.
pub(crate) fn files_recursive(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    // Folders already listed, resolved: a symlink loop (`data/a -> ..`) is listed once.
    let mut seen = std::collections::HashSet::new();
    while let Some(d) = stack.pop() {
        if !seen.insert(d.canonicalize().map_err(|e| DataError::io(&d, e))?) {
            continue;
        }
        for entry in std::fs::read_dir(&d).map_err(|e| DataError::io(&d, e))? {
            let entry = entry.map_err(|e| DataError::io(&d, e))?;
            let p = entry.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// All `*.parquet` files under `dir` (recursively), sorted by path.
pub(crate) fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    Ok(files_recursive(dir)?
        .into_iter()
        .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
        .collect())
}

/// v3.0: `meta/tasks.parquet` and the episode table `meta/episodes/chunk-*/file-*.parquet`
/// (only the addressing columns are read, never the per-episode stats).
pub(crate) fn read_v30(
    root: &Path,
    info: &Info,
    cameras: &[(String, bool)],
) -> Result<(Vec<Episode>, Vec<String>), DataError> {
    let meta = root.join("meta");
    let info_path = meta.join("info.json");

    let tasks_path = meta.join("tasks.parquet");
    let mut tasks: Vec<(usize, String)> = Vec::new();
    if tasks_path.is_file() {
        let t = Table::open(&tasks_path, None)?;
        for row in t.rows(&["task_index", "task"], None)? {
            let idx = field_i64(&row[0]);
            let task = match &row[1] {
                parquet::record::Field::Str(s) => Some(s.clone()),
                _ => None,
            };
            match (idx, task) {
                (Some(i), Some(s)) if i >= 0 => tasks.push((i as usize, s)),
                _ => {
                    return Err(DataError::invalid(
                        &tasks_path,
                        "row without an integer task_index and a string task",
                    ))
                }
            }
        }
    }
    tasks.sort_by_key(|t| t.0);

    let ep_dir = meta.join("episodes");
    if !ep_dir.is_dir() {
        return Err(DataError::invalid(
            &ep_dir,
            "missing: a v3.0 dataset lists its episodes in meta/episodes/chunk-*/file-*.parquet",
        ));
    }
    let files = parquet_files(&ep_dir)?;
    if files.is_empty() {
        return Err(DataError::invalid(
            &ep_dir,
            "holds no parquet files; expected meta/episodes/chunk-*/file-*.parquet",
        ));
    }
    let video_keys: Vec<&String> = cameras.iter().filter(|c| c.1).map(|c| &c.0).collect();
    let mut names: Vec<String> = [
        "episode_index",
        "tasks",
        "length",
        "data/chunk_index",
        "data/file_index",
        "dataset_from_index",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for k in &video_keys {
        for c in [
            "chunk_index",
            "file_index",
            "from_timestamp",
            "to_timestamp",
        ] {
            names.push(format!("videos/{k}/{c}"));
        }
    }
    let name_refs: Vec<&str> = names.iter().map(String::as_str).collect();
    let video_template = info.video_path.as_deref();

    let mut episodes = Vec::new();
    let mut seen: BTreeMap<usize, (&Path, usize)> = BTreeMap::new();
    for file in &files {
        let t = Table::open(file, None)?;
        for (row_no, row) in (1..).zip(t.rows(&name_refs, None)?) {
            let int = |i: usize| -> Result<usize, DataError> {
                field_i64(&row[i])
                    .filter(|v| *v >= 0)
                    .map(|v| v as usize)
                    .ok_or_else(|| {
                        DataError::invalid(
                            file,
                            format!("episode row with missing or negative {:?}", name_refs[i]),
                        )
                    })
            };
            let index = int(0)?;
            if let Some((first, first_row)) = seen.insert(index, (file, row_no)) {
                let at = if first == file.as_path() {
                    format!("rows {first_row} and {row_no}")
                } else {
                    format!("row {first_row} of {} and row {row_no}", first.display())
                };
                return Err(duplicate_episode(file, index, &at));
            }
            let ep_tasks = field_strings(&row[1]).unwrap_or_default();
            let length = int(2)?;
            check_length(file, index, length)?;
            let data_file = format_template(
                &info.data_path,
                &[
                    ("chunk_index", Arg::Int(int(3)?)),
                    ("file_index", Arg::Int(int(4)?)),
                ],
            )
            .map_err(|r| DataError::invalid(&info_path, r))?;
            check_relative(Path::new(&data_file), &info_path, "data_path")?;
            let from_index = int(5)?;
            let mut videos = BTreeMap::new();
            for (k, key) in video_keys.iter().enumerate() {
                let base = 6 + 4 * k;
                let template = video_template.ok_or_else(|| {
                    DataError::invalid(
                        &info_path,
                        format!("feature {key:?} is a video but \"video_path\" is null"),
                    )
                })?;
                let vfile = format_template(
                    template,
                    &[
                        ("video_key", Arg::Str(key)),
                        ("chunk_index", Arg::Int(int(base)?)),
                        ("file_index", Arg::Int(int(base + 1)?)),
                    ],
                )
                .map_err(|r| DataError::invalid(&info_path, r))?;
                check_relative(Path::new(&vfile), &info_path, "video_path")?;
                let from_timestamp = field_f64(&row[base + 2]).ok_or_else(|| {
                    DataError::invalid(
                        file,
                        format!("episode {index}: missing {:?}", name_refs[base + 2]),
                    )
                })?;
                videos.insert(
                    (*key).clone(),
                    VideoSegment {
                        file: PathBuf::from(vfile),
                        from_timestamp,
                        to_timestamp: field_f64(&row[base + 3]),
                    },
                );
            }
            episodes.push(Episode {
                index,
                length,
                tasks: ep_tasks,
                from_index,
                data_file: PathBuf::from(data_file),
                videos,
            });
        }
    }
    episodes.sort_by_key(|e| e.index);
    Ok((episodes, tasks.into_iter().map(|t| t.1).collect()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn template_v30() {
        let s = format_template(
            "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            &[
                ("video_key", Arg::Str("cam")),
                ("chunk_index", Arg::Int(2)),
                ("file_index", Arg::Int(17)),
            ],
        )
        .unwrap();
        assert_eq!(s, "videos/cam/chunk-002/file-017.mp4");
    }

    #[test]
    fn template_v21_and_plain() {
        let s = format_template(
            "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            &[
                ("episode_chunk", Arg::Int(1)),
                ("episode_index", Arg::Int(1234)),
            ],
        )
        .unwrap();
        assert_eq!(s, "data/chunk-001/episode_001234.parquet");
        let s = format_template("{a}-{a:d}-{a:4d}", &[("a", Arg::Int(7))]).unwrap();
        assert_eq!(s, "7-7-   7");
    }

    #[test]
    fn template_errors_name_the_field() {
        let e = format_template("x/{nope:03d}", &[("a", Arg::Int(1))]).unwrap_err();
        assert!(e.contains("{nope}") && e.contains("known: a"), "{e}");
        let e = format_template("x/{a:x}", &[("a", Arg::Int(1))]).unwrap_err();
        assert!(e.contains("unsupported format spec"), "{e}");
        let e = format_template("x/{a", &[("a", Arg::Int(1))]).unwrap_err();
        assert!(e.contains("unclosed"), "{e}");
    }

    #[test]
    fn features_keep_order() {
        let j = r#"{"zeta": {"dtype": "video", "shape": [2,2,3]},
                    "alpha": {"dtype": "float32", "shape": [4]}}"#;
        let f: OrderedFeatures = serde_json::from_str(j).unwrap();
        assert_eq!(f.0[0].0, "zeta");
        assert_eq!(f.0[1].0, "alpha");
        assert!(f.0[0].1.is_camera() && f.0[1].1.is_numeric());
        assert_eq!(f.0[1].1.dim(), 4);
    }
}
