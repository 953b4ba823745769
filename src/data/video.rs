//! mp4 video decoding through FFmpeg's libraries (libavcodec with libdav1d for AV1, H.264),
//! converted yuv → rgb24 with FFmpeg's default swscale conversion so frames match lerobot's.

use std::path::Path;

/// One decoded frame: RGB, row-major HWC, `u8`.
pub type RgbFrame = image::RgbImage;

/// Errors of the video decoder; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    /// Decoding is not built yet (placeholder until the decoder lands).
    #[error("video decoding is not built yet (file {0})")]
    NotBuilt(String),
}

/// Decode the frames shown at `timestamps` (seconds, in the file's own time base, ascending or
/// not) from the mp4 at `path`; a requested timestamp must lie within `tolerance_s` of a frame's
/// presentation time. Returns one frame per requested timestamp, in request order.
pub fn decode_frames_at(
    path: &Path,
    _timestamps: &[f64],
    _tolerance_s: f64,
) -> Result<Vec<RgbFrame>, VideoError> {
    Err(VideoError::NotBuilt(path.display().to_string()))
}
