//! LeRobot dataset reader: v2.1 and v3.0 layouts, parquet tables, image bytes and mp4 video.
//!
//! Frames are addressed by (episode, frame index, camera key).

pub mod video;
