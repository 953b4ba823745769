//! Errors of the dataset reader. Every message names the file (and the episode / frame / camera
//! where one is involved) and says how to fix the problem. Underlying errors are kept as
//! `source()` (not repeated in the message): print the chain (`{:#}` with anyhow) to see them.

use std::path::PathBuf;

use super::video::VideoError;

/// Codebase versions of the LeRobot format this reader understands.
pub const SUPPORTED_VERSIONS: &[&str] = &["v2.1", "v3.0"];

/// Everything that can go wrong while opening or reading a LeRobot dataset.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The dataset root does not exist or is not a directory.
    #[error(
        "dataset directory {} does not exist (or is not a directory); pass the root folder of a \
         LeRobot dataset (the one that holds meta/info.json)",
        .0.display()
    )]
    MissingDirectory(PathBuf),

    /// The root exists but has no `meta/info.json`.
    #[error(
        "{} is not a LeRobot dataset: expected {} (LeRobot v2.1 or v3.0 layout: meta/info.json, \
         data/, and videos/ for video cameras); pass the dataset's root folder",
        root.display(),
        expected.display()
    )]
    NotADataset {
        /// The directory that was opened.
        root: PathBuf,
        /// The file that was expected and is missing.
        expected: PathBuf,
    },

    /// `codebase_version` in info.json is not one this reader understands.
    #[error(
        "{}: codebase_version {version:?} is not supported (supported: {}); convert the dataset \
         with lerobot's conversion scripts (e.g. lerobot.datasets.v30.convert_dataset_v21_to_v30)",
        path.display(),
        SUPPORTED_VERSIONS.join(", ")
    )]
    UnsupportedVersion {
        /// The info.json that was read.
        path: PathBuf,
        /// The version found there.
        version: String,
    },

    /// A file could not be read.
    #[error("cannot read {}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },

    /// A JSON metadata file (or one line of a JSON-lines file) does not parse.
    #[error("{}{}: invalid JSON; the metadata file is damaged, re-download the dataset",
        path.display(), line.map(|l| format!(" line {l}")).unwrap_or_default())]
    Json {
        /// The file.
        path: PathBuf,
        /// 1-based line number for `.jsonl` files.
        line: Option<usize>,
        /// The underlying error.
        #[source]
        source: serde_json::Error,
    },

    /// Metadata parses but is inconsistent or lacks a required field.
    #[error("{}: {reason}", path.display())]
    InvalidMetadata {
        /// The metadata file (or data file) at fault.
        path: PathBuf,
        /// What is wrong and how to fix it.
        reason: String,
    },

    /// A parquet file is unreadable (truncated, not parquet, bad column).
    #[error("{}{}: corrupt or unreadable parquet; re-download or re-export this file",
        path.display(), episode.map(|e| format!(" (episode {e})")).unwrap_or_default())]
    Parquet {
        /// The parquet file.
        path: PathBuf,
        /// The episode being read, if any.
        episode: Option<usize>,
        /// The underlying error.
        #[source]
        source: Box<parquet::errors::ParquetError>,
    },

    /// A requested camera key is not an image/video feature of the dataset.
    #[error("unknown camera {key:?}; this dataset's cameras are: {}", available.join(", "))]
    UnknownCamera {
        /// The requested key.
        key: String,
        /// The camera keys of the dataset, info.json order.
        available: Vec<String>,
    },

    /// A requested numeric column is not a numeric feature of the dataset.
    #[error("unknown numeric feature {key:?}; this dataset's numeric features are: {}",
        available.join(", "))]
    UnknownFeature {
        /// The requested key.
        key: String,
        /// The numeric feature keys of the dataset.
        available: Vec<String>,
    },

    /// The episode index is not one of the dataset's episodes.
    #[error("episode {episode} is out of range: the dataset has {count} episodes ({range})")]
    EpisodeOutOfRange {
        /// The requested episode index.
        episode: usize,
        /// Number of episodes.
        count: usize,
        /// Description of the valid indices.
        range: String,
    },

    /// A frame index is past the end of its episode.
    #[error(
        "frame {frame} is out of range for episode {episode}, which has {length} frames \
             (valid: 0..{length})"
    )]
    FrameOutOfRange {
        /// The episode.
        episode: usize,
        /// The requested frame index.
        frame: usize,
        /// The episode's length.
        length: usize,
    },

    /// PNG/JPEG bytes stored in a parquet file do not decode.
    #[error("{} (episode {episode}, frame {frame}, camera {camera:?}): corrupt image bytes \
             (not a decodable PNG/JPEG); re-export this episode", path.display())]
    CorruptImage {
        /// The parquet file holding the bytes.
        path: PathBuf,
        /// The episode.
        episode: usize,
        /// The frame index within the episode.
        frame: usize,
        /// The camera key.
        camera: String,
        /// The underlying error.
        #[source]
        source: Box<image::ImageError>,
    },

    /// The video decoder failed.
    #[error("{} (episode {episode}, camera {camera:?}): video decoding failed",
        path.display())]
    Video {
        /// The mp4 file.
        path: PathBuf,
        /// The episode.
        episode: usize,
        /// The camera key.
        camera: String,
        /// The decoder's error.
        #[source]
        source: Box<VideoError>,
    },
}

impl DataError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn invalid(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        DataError::InvalidMetadata {
            path: path.into(),
            reason: reason.into(),
        }
    }

    pub(crate) fn parquet(
        path: impl Into<PathBuf>,
        episode: Option<usize>,
        source: parquet::errors::ParquetError,
    ) -> Self {
        DataError::Parquet {
            path: path.into(),
            episode,
            source: Box::new(source),
        }
    }
}
