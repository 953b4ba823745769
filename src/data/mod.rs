//! LeRobot dataset reader: v2.1 and v3.0 layouts, parquet tables, image bytes and mp4 video.
//!
//! Frames are addressed by (episode, frame index, camera key); see [`LeRobotDataset`] and
//! docs/dataset.md.

pub mod dataset;
pub mod error;
pub mod meta;
mod paths;
mod table;
pub mod video;

pub use dataset::{LeRobotDataset, TOLERANCE_S};
pub use error::{DataError, SUPPORTED_VERSIONS};
pub use meta::{Episode, Feature, Layout, VideoSegment};
