//! [`LeRobotDataset`]: open a dataset root, list episodes and cameras, read frames and numeric
//! columns of one episode at a time.
//!
//! Frames are addressed by (episode index, camera key, frame index within the episode). Frame
//! `i` of an episode is its `i`-th row in the data parquet file. Video frames are looked up at
//! exactly the timestamps lerobot's `LeRobotDataset.__getitem__` uses: the row's `timestamp`
//! column, shifted by the episode's `videos/<camera>/from_timestamp` in v3.0 packed files, with
//! lerobot's tolerance of 1e-4 s.

use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use image::RgbImage;
use parquet::data_type::{ByteArrayType, FloatType, Int64Type};
use parquet::record::Field;
use sha2::{Digest, Sha256};

use super::error::DataError;
use super::meta::{self, Episode, Feature, Info, Layout};
use super::paths::Containment;
use super::table::{field_f64, push_numbers, Leaf, Table};
use super::video;

/// lerobot's default `tolerance_s` between a requested and a decoded frame's timestamp.
pub const TOLERANCE_S: f64 = 1e-4;

/// A LeRobot dataset on local disk (codebase v2.1 or v3.0).
///
/// Opening reads only the metadata (info.json and the episode/task tables, never the per-episode
/// statistics); data parquet files and videos are read on demand, one episode at a time.
pub struct LeRobotDataset {
    root: PathBuf,
    /// Where the files the metadata names may resolve to (docs/dataset.md, "Paths").
    contain: Containment,
    info: Info,
    layout: Layout,
    episodes: Vec<Episode>,
    tasks: Vec<String>,
    /// v3.0: per data file, the dataset-wide index of its first row.
    file_first_index: HashMap<PathBuf, usize>,
    /// Per-episode `timestamp` column, cached after the first video read.
    timestamps: Mutex<HashMap<usize, Arc<Vec<f64>>>>,
}

impl std::fmt::Debug for LeRobotDataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LeRobotDataset")
            .field("root", &self.root)
            .field("codebase_version", &self.info.codebase_version)
            .field("episodes", &self.episodes.len())
            .field("cameras", &self.camera_keys())
            .finish()
    }
}

impl LeRobotDataset {
    /// Opens the dataset whose root folder (the one holding `meta/info.json`) is `root`.
    pub fn open(root: &Path) -> Result<Self, DataError> {
        if !root.is_dir() {
            return Err(DataError::MissingDirectory(root.to_path_buf()));
        }
        let contain = Containment::new(root)?;
        let (info, layout) = meta::read_info(root)?;
        let cameras: Vec<(String, bool)> = info
            .features
            .0
            .iter()
            .filter(|(_, f)| f.is_camera())
            .map(|(k, f)| (k.clone(), f.dtype == "video"))
            .collect();
        let (episodes, tasks) = match layout {
            Layout::V21 => meta::read_v21(root, &info, &cameras)?,
            Layout::V30 => meta::read_v30(root, &info, &cameras)?,
        };
        if episodes.is_empty() {
            return Err(DataError::invalid(
                root.join("meta"),
                "the dataset lists no episodes",
            ));
        }
        let mut file_first_index: HashMap<PathBuf, usize> = HashMap::new();
        for e in &episodes {
            let first = file_first_index
                .entry(e.data_file.clone())
                .or_insert(e.from_index);
            *first = (*first).min(e.from_index);
        }
        Ok(LeRobotDataset {
            root: root.to_path_buf(),
            contain,
            info,
            layout,
            episodes,
            tasks,
            file_first_index,
            timestamps: Mutex::new(HashMap::new()),
        })
    }

    /// The dataset root folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `codebase_version` from info.json (`"v2.1"` or `"v3.0"`).
    pub fn codebase_version(&self) -> &str {
        &self.info.codebase_version
    }

    /// Frames per second.
    pub fn fps(&self) -> f64 {
        self.info.fps
    }

    /// All features, info.json order.
    pub fn features(&self) -> &[(String, Feature)] {
        &self.info.features.0
    }

    /// The feature named `key`, if any.
    pub fn feature(&self, key: &str) -> Option<&Feature> {
        self.info
            .features
            .0
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, f)| f)
    }

    /// Camera keys (features with dtype `video` or `image`), info.json order.
    pub fn camera_keys(&self) -> Vec<String> {
        self.features()
            .iter()
            .filter(|(_, f)| f.is_camera())
            .map(|(k, _)| k.clone())
            .collect()
    }

    /// Numeric feature keys (readable with [`Self::column_f32`]), info.json order.
    pub fn numeric_keys(&self) -> Vec<String> {
        self.features()
            .iter()
            .filter(|(_, f)| f.is_numeric())
            .map(|(k, _)| k.clone())
            .collect()
    }

    /// Checks requested camera keys: `None` means all cameras; an unknown key is an error that
    /// lists the available ones. Returns the keys in the requested order.
    pub fn resolve_cameras(&self, requested: Option<&[String]>) -> Result<Vec<String>, DataError> {
        let all = self.camera_keys();
        match requested {
            None => Ok(all),
            Some(req) => {
                for k in req {
                    if !all.contains(k) {
                        return Err(DataError::UnknownCamera {
                            key: k.clone(),
                            available: all,
                        });
                    }
                }
                Ok(req.to_vec())
            }
        }
    }

    /// Episodes, sorted by index.
    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }

    /// Task strings by `task_index`.
    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }

    /// Total number of frames (sum of episode lengths).
    pub fn total_frames(&self) -> usize {
        self.episodes.iter().map(|e| e.length).sum()
    }

    /// The episode with `episode_index == episode`.
    pub fn episode(&self, episode: usize) -> Result<&Episode, DataError> {
        let found = match self.episodes.get(episode) {
            Some(e) if e.index == episode => Some(e),
            _ => self
                .episodes
                .binary_search_by_key(&episode, |e| e.index)
                .ok()
                .map(|i| &self.episodes[i]),
        };
        found.ok_or_else(|| {
            let (first, last) = (
                self.episodes[0].index,
                self.episodes[self.episodes.len() - 1].index,
            );
            let contiguous = last - first + 1 == self.episodes.len();
            DataError::EpisodeOutOfRange {
                episode,
                count: self.episodes.len(),
                range: if contiguous {
                    format!("valid indices: {first}..={last}")
                } else {
                    format!("indices between {first} and {last}, with gaps")
                },
            }
        })
    }

    fn camera_feature(&self, camera: &str) -> Result<&Feature, DataError> {
        match self.feature(camera) {
            Some(f) if f.is_camera() => Ok(f),
            _ => Err(DataError::UnknownCamera {
                key: camera.to_string(),
                available: self.camera_keys(),
            }),
        }
    }

    fn check_frames(&self, ep: &Episode, frame_indices: &[usize]) -> Result<(), DataError> {
        match frame_indices.iter().find(|&&f| f >= ep.length) {
            Some(&frame) => Err(DataError::FrameOutOfRange {
                episode: ep.index,
                frame,
                length: ep.length,
            }),
            None => Ok(()),
        }
    }

    /// The episode's data parquet, checked to lie inside the dataset.
    fn data_file(&self, ep: &Episode) -> Result<PathBuf, DataError> {
        self.contain.resolve(
            &self.root,
            &ep.data_file,
            &self.root.join("meta/info.json"),
            "data_path",
        )
    }

    /// Reads `names` for the rows of `ep` and checks the row count against the episode length.
    fn episode_rows(&self, ep: &Episode, names: &[&str]) -> Result<Vec<Vec<Field>>, DataError> {
        let path = self.data_file(ep)?;
        let table = Table::open(&path, Some(ep.index))?;
        let rows = match self.layout {
            // One file per episode: every row belongs to it.
            Layout::V21 => table.rows(names, Some(ep.index))?,
            Layout::V30 => table.episode_rows(names, ep.index)?,
        };
        if rows.len() != ep.length {
            return Err(DataError::invalid(
                &path,
                format!(
                    "episode {} has {} rows in this file but the metadata says length {}; the \
                     data and meta/ files disagree, re-download the dataset",
                    ep.index,
                    rows.len(),
                    ep.length
                ),
            ));
        }
        Ok(rows)
    }

    /// The `timestamp` column of an episode (seconds from the episode start), cached.
    fn episode_timestamps(&self, ep: &Episode) -> Result<Arc<Vec<f64>>, DataError> {
        if let Some(ts) = self.timestamps.lock().unwrap().get(&ep.index) {
            return Ok(ts.clone());
        }
        let path = self.data_file(ep)?;
        let fast = if self.feature("timestamp").is_some() {
            let table = Table::open(&path, Some(ep.index))?;
            match self.episode_range(ep, &table)? {
                Some(range) => table
                    .leaf_range::<FloatType>(&["timestamp"], range, Some(ep.index))?
                    .filter(|l| l.values.len() == ep.length)
                    .map(|l| l.values.iter().map(|&t| t as f64).collect::<Vec<f64>>()),
                None => None,
            }
        } else {
            None
        };
        let ts: Vec<f64> = if let Some(ts) = fast {
            ts
        } else if self.feature("timestamp").is_some() {
            self.episode_rows(ep, &["timestamp"])?
                .iter()
                .enumerate()
                .map(|(i, r)| {
                    field_f64(&r[0]).ok_or_else(|| {
                        DataError::invalid(
                            &path,
                            format!("episode {} frame {i}: timestamp is not a number", ep.index),
                        )
                    })
                })
                .collect::<Result<_, _>>()?
        } else {
            (0..ep.length).map(|i| i as f64 / self.fps()).collect()
        };
        let ts = Arc::new(ts);
        self.timestamps.lock().unwrap().insert(ep.index, ts.clone());
        Ok(ts)
    }

    /// Frames (RGB u8, HWC) of one camera at the given frame indices of an episode, in request
    /// order (repeats allowed). Asking for a whole episode costs one parquet read (image
    /// cameras) or one sequential decode of the episode's video segment (video cameras).
    pub fn frames(
        &self,
        episode: usize,
        camera: &str,
        frame_indices: &[usize],
    ) -> Result<Vec<RgbImage>, DataError> {
        let feature = self.camera_feature(camera)?;
        let ep = self.episode(episode)?;
        self.check_frames(ep, frame_indices)?;
        if frame_indices.is_empty() {
            return Ok(Vec::new());
        }
        if feature.dtype == "image" {
            self.image_frames(ep, camera, frame_indices)
        } else {
            self.video_frames(ep, camera, frame_indices)
        }
    }

    /// The mp4 holding `camera`'s frames of `episode`, and the timestamps (seconds in that file)
    /// at which lerobot looks up the given frames: `from_timestamp + timestamp[frame]`.
    pub fn video_timestamps(
        &self,
        episode: usize,
        camera: &str,
        frame_indices: &[usize],
    ) -> Result<(PathBuf, Vec<f64>), DataError> {
        let feature = self.camera_feature(camera)?;
        let ep = self.episode(episode)?;
        self.check_frames(ep, frame_indices)?;
        let seg = match ep.videos.get(camera) {
            Some(seg) if feature.dtype == "video" => seg,
            _ => {
                return Err(DataError::invalid(
                    self.root.join("meta"),
                    format!(
                        "episode {} has no video for camera {camera:?} (dtype {:?})",
                        ep.index, feature.dtype
                    ),
                ))
            }
        };
        let ts = self.episode_timestamps(ep)?;
        let query = frame_indices
            .iter()
            .map(|&f| seg.from_timestamp + ts[f])
            .collect();
        let path = self.contain.resolve(
            &self.root,
            &seg.file,
            &self.root.join("meta/info.json"),
            "video_path",
        )?;
        Ok((path, query))
    }

    fn video_frames(
        &self,
        ep: &Episode,
        camera: &str,
        frame_indices: &[usize],
    ) -> Result<Vec<RgbImage>, DataError> {
        let (path, query) = self.video_timestamps(ep.index, camera, frame_indices)?;
        let frames = video::decode_frames_at(&path, &query, TOLERANCE_S).map_err(|source| {
            DataError::Video {
                path: path.clone(),
                episode: ep.index,
                camera: camera.to_string(),
                source: Box::new(source),
            }
        })?;
        if frames.len() != query.len() {
            return Err(DataError::invalid(
                &path,
                format!(
                    "episode {} camera {camera:?}: the decoder returned {} frames for {} \
                     timestamps",
                    ep.index,
                    frames.len(),
                    query.len()
                ),
            ));
        }
        Ok(frames)
    }

    /// The episode's rows in its data file as a range, when it can be located without a scan
    /// and checked: v2.1 files are the episode; in v3.0 packed files the episode occupies the
    /// rows `dataset_from_index - (first dataset_from_index of the file)` onwards, as lerobot
    /// assumes — confirmed here by the `episode_index` column over the range. `None` means
    /// "scan the file for the episode's rows" (the general, slower path).
    fn episode_range(
        &self,
        ep: &Episode,
        table: &Table,
    ) -> Result<Option<Range<usize>>, DataError> {
        let range = match self.layout {
            Layout::V21 => 0..ep.length,
            Layout::V30 => {
                let Some(&first) = self.file_first_index.get(&ep.data_file) else {
                    return Ok(None);
                };
                let start = ep.from_index - first;
                let Some(end) = start.checked_add(ep.length) else {
                    return Ok(None);
                };
                start..end
            }
        };
        if range.end > table.num_rows()
            || (self.layout == Layout::V21 && range.end != table.num_rows())
        {
            return Ok(None);
        }
        // Check the range and one row on each side (the episode must not extend past it).
        let lo = range.start.saturating_sub(1);
        let hi = (range.end + 1).min(table.num_rows());
        let Some(leaf) =
            table.leaf_range::<Int64Type>(&["episode_index"], lo..hi, Some(ep.index))?
        else {
            return Ok(None);
        };
        let want = ep.index as i64;
        let ok = leaf.values.len() == hi - lo
            && leaf.values.iter().enumerate().all(|(i, &v)| {
                let inside = (range.start..range.end).contains(&(lo + i));
                (v == want) == inside
            });
        Ok(ok.then_some(range))
    }

    fn image_frames(
        &self,
        ep: &Episode,
        camera: &str,
        frame_indices: &[usize],
    ) -> Result<Vec<RgbImage>, DataError> {
        let path = self.data_file(ep)?;
        let table = Table::open(&path, Some(ep.index))?;
        let cells = match self.image_cells_fast(ep, camera, &table)? {
            Some(cells) => cells,
            None => self
                .episode_rows(ep, &[camera])?
                .into_iter()
                .enumerate()
                .map(|(frame, row)| cell_of_field(&row[0]).ok_or(frame))
                .collect::<Result<Vec<_>, usize>>()
                .map_err(|frame| {
                    DataError::invalid(
                        &path,
                        format!(
                            "episode {} frame {frame} camera {camera:?}: image cell is not a \
                             struct<bytes, path>",
                            ep.index
                        ),
                    )
                })?,
        };
        let mut decoded: HashMap<usize, RgbImage> = HashMap::new();
        let mut out = Vec::with_capacity(frame_indices.len());
        for &f in frame_indices {
            if let Some(img) = decoded.get(&f) {
                out.push(img.clone());
                continue;
            }
            let cell = cells.get(f).ok_or_else(|| {
                DataError::invalid(
                    &path,
                    format!(
                        "episode {} has {} image cells for camera {camera:?}, fewer than its \
                         length {}; the data and meta/ files disagree",
                        ep.index,
                        cells.len(),
                        ep.length
                    ),
                )
            })?;
            let img = self.decode_image(&path, ep.index, f, camera, cell)?;
            decoded.insert(f, img.clone());
            out.push(img);
        }
        Ok(out)
    }

    /// The image cells of an episode read leaf by leaf over its row range (pages of other
    /// episodes are skipped undecompressed); `None` when the fast path does not apply.
    fn image_cells_fast(
        &self,
        ep: &Episode,
        camera: &str,
        table: &Table,
    ) -> Result<Option<Vec<ImageCell>>, DataError> {
        let Some(range) = self.episode_range(ep, table)? else {
            return Ok(None);
        };
        let Some(bytes) =
            table.leaf_range::<ByteArrayType>(&[camera, "bytes"], range.clone(), Some(ep.index))?
        else {
            return Ok(None);
        };
        let bytes = bytes.into_options();
        let paths = if bytes.iter().any(Option::is_none) {
            match table.leaf_range::<ByteArrayType>(&[camera, "path"], range, Some(ep.index))? {
                Some(p) => p.into_options(),
                None => vec![None; bytes.len()],
            }
        } else {
            vec![None; bytes.len()]
        };
        Ok(Some(
            bytes
                .into_iter()
                .zip(paths)
                .map(|(b, p)| match (b, p) {
                    (Some(b), _) => ImageCell::Bytes(b.data().to_vec()),
                    (None, Some(p)) => ImageCell::Path(String::from_utf8_lossy(p.data()).into()),
                    (None, None) => ImageCell::Empty,
                })
                .collect(),
        ))
    }

    /// Decodes one image cell (PNG/JPEG bytes, or a file path relative to the root when the
    /// bytes are null).
    fn decode_image(
        &self,
        path: &Path,
        episode: usize,
        frame: usize,
        camera: &str,
        cell: &ImageCell,
    ) -> Result<RgbImage, DataError> {
        let read;
        let (bytes, src): (&[u8], PathBuf) = match cell {
            ImageCell::Bytes(b) => (b, path.to_path_buf()),
            ImageCell::Path(f) => {
                let what =
                    format!("image path of episode {episode} frame {frame} camera {camera:?}");
                let p = self
                    .contain
                    .resolve(&self.root, Path::new(f), path, &what)?;
                read = std::fs::read(&p).map_err(|e| DataError::io(&p, e))?;
                (&read, p)
            }
            ImageCell::Empty => {
                return Err(DataError::invalid(
                    path,
                    format!(
                        "episode {episode} frame {frame} camera {camera:?}: image cell has \
                         neither bytes nor a path"
                    ),
                ))
            }
        };
        image::load_from_memory(bytes)
            .map(|i| i.to_rgb8())
            .map_err(|source| DataError::CorruptImage {
                path: src,
                episode,
                frame,
                camera: camera.to_string(),
                source: Box::new(source),
            })
    }

    /// A numeric per-frame column of an episode (e.g. `"action"`, `"observation.state"`):
    /// values row-major `[length, dim]` as f32 (booleans as 0/1), and `dim`.
    pub fn column_f32(&self, episode: usize, key: &str) -> Result<(Vec<f32>, usize), DataError> {
        let feature = match self.feature(key) {
            Some(f) if f.is_numeric() => f,
            _ => {
                return Err(DataError::UnknownFeature {
                    key: key.to_string(),
                    available: self.numeric_keys(),
                })
            }
        };
        let ep = self.episode(episode)?;
        let dim = feature.dim();
        let path = self.data_file(ep)?;
        let table = Table::open(&path, Some(ep.index))?;
        if let Some(values) = self.numeric_fast(ep, key, dim, &table)? {
            return Ok((values, dim));
        }
        let rows = self.episode_rows(ep, &[key])?;
        // Sized by rows actually read; `dim` comes from info.json.
        let mut values = Vec::with_capacity(rows.len().saturating_mul(dim).min(1 << 24));
        for (i, r) in rows.iter().enumerate() {
            let before = values.len();
            if !push_numbers(&r[0], &mut values) || values.len() - before != dim {
                return Err(DataError::invalid(
                    &path,
                    format!(
                        "episode {} frame {i}: column {key:?} should hold {dim} numbers \
                         (info.json shape {:?}), found {:?}",
                        ep.index, feature.shape, r[0]
                    ),
                ));
            }
        }
        Ok((values, dim))
    }

    /// `column_f32` over the episode's row range, leaf by leaf; `None` when the fast path does
    /// not apply or the values are not exactly `dim` non-null numbers per row (the record-reader
    /// path then reads them or reports the problem).
    fn numeric_fast(
        &self,
        ep: &Episode,
        key: &str,
        dim: usize,
        table: &Table,
    ) -> Result<Option<Vec<f32>>, DataError> {
        use parquet::basic::Type as P;
        use parquet::data_type::{BoolType, DoubleType, Int32Type};
        let Some((leaf, physical, repeated)) = table.numeric_leaf(key) else {
            return Ok(None);
        };
        let Some(range) = self.episode_range(ep, table)? else {
            return Ok(None);
        };
        let parts: Vec<&str> = leaf.iter().map(String::as_str).collect();
        let id = Some(ep.index);
        fn finish<V: Clone>(
            leaf: Option<Leaf<V>>,
            repeated: bool,
            dim: usize,
            conv: impl Fn(&V) -> f32,
        ) -> Option<Vec<f32>> {
            let leaf = leaf?;
            if repeated {
                let counts = leaf.list_counts()?;
                if counts.iter().any(|&c| c != dim) {
                    return None;
                }
            } else if dim != 1 || leaf.values.len() != leaf.def_levels.len() {
                return None;
            }
            Some(leaf.values.iter().map(conv).collect())
        }
        Ok(match physical {
            P::FLOAT => finish(
                table.leaf_range::<FloatType>(&parts, range, id)?,
                repeated,
                dim,
                |&v| v,
            ),
            P::DOUBLE => finish(
                table.leaf_range::<DoubleType>(&parts, range, id)?,
                repeated,
                dim,
                |&v| v as f32,
            ),
            P::INT32 => finish(
                table.leaf_range::<Int32Type>(&parts, range, id)?,
                repeated,
                dim,
                |&v| v as f32,
            ),
            P::INT64 => finish(
                table.leaf_range::<Int64Type>(&parts, range, id)?,
                repeated,
                dim,
                |&v| v as f32,
            ),
            P::BOOLEAN => finish(
                table.leaf_range::<BoolType>(&parts, range, id)?,
                repeated,
                dim,
                |&v| v as u8 as f32,
            ),
            _ => None,
        })
    }

    /// Stable fingerprint (hex SHA-256) of the dataset: the contents of every file under
    /// `meta/`, and the relative names and sizes of every file under `data/` and `videos/`.
    /// Detects a different or modified dataset without reading the data.
    pub fn fingerprint(&self) -> Result<String, DataError> {
        let mut h = Sha256::new();
        for (dir, hash_contents) in [("meta", true), ("data", false), ("videos", false)] {
            for (rel, path) in files_under(&self.root, dir)? {
                h.update(dir.as_bytes());
                h.update(b"\0");
                h.update(rel.as_bytes());
                h.update(b"\0");
                if hash_contents {
                    // Read only what lies in the dataset (a `meta/x -> /dev/zero` link is not).
                    let path = self
                        .contain
                        .resolve(&self.root, Path::new(&rel), &path, "file")?;
                    let bytes = std::fs::read(&path).map_err(|e| DataError::io(&path, e))?;
                    h.update(Sha256::digest(&bytes));
                } else {
                    let len = std::fs::metadata(&path)
                        .map_err(|e| DataError::io(&path, e))?
                        .len();
                    h.update(len.to_le_bytes());
                }
            }
        }
        Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
    }
}

/// One image cell of a `struct<bytes, path>` column.
#[derive(Clone)]
enum ImageCell {
    Bytes(Vec<u8>),
    Path(String),
    Empty,
}

/// The image cell of a record-API field; `None` when it is not a struct.
fn cell_of_field(f: &Field) -> Option<ImageCell> {
    let Field::Group(g) = f else {
        return None;
    };
    let mut cell = ImageCell::Empty;
    for (name, v) in g.get_column_iter() {
        match (name.as_str(), v) {
            ("bytes", Field::Bytes(b)) => return Some(ImageCell::Bytes(b.data().to_vec())),
            ("path", Field::Str(s)) => cell = ImageCell::Path(s.clone()),
            _ => {}
        }
    }
    Some(cell)
}

/// Files under `root/dir` (recursively) as (path relative to root with '/' separators, path),
/// sorted; an absent directory has none.
fn files_under(root: &Path, dir: &str) -> Result<Vec<(String, PathBuf)>, DataError> {
    let start = root.join(dir);
    if !start.is_dir() {
        return Ok(Vec::new());
    }
    let mut out: Vec<(String, PathBuf)> = meta::files_recursive(&start)?
        .into_iter()
        .map(|p| {
            let rel = p
                .strip_prefix(root)
                .unwrap_or(&p)
                .components()
                .map(|c| c.as_os_str().to_string_lossy().into_owned())
                .collect::<Vec<_>>()
                .join("/");
            (rel, p)
        })
        .collect();
    out.sort();
    Ok(out)
}
