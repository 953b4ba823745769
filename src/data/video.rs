//! mp4 video decoding through FFmpeg's libraries, returning the RGB frames lerobot returns.
//!
//! lerobot (`decode_video_frames_torchcodec`, and `decode_video_frames_torchvision` with pyav)
//! decodes through libavcodec (libdav1d for AV1) and converts to RGB with libswscale. This
//! module does the same with the same libraries, so frames match lerobot's `uint8` values
//! exactly (0 levels max abs diff on the committed v2.1 and v3.0 AV1 fixtures).
//!
//! # Conversion to RGB
//! Each decoded frame goes through a swscale context created the way torchcodec's CPU path
//! creates it: `sws_getContext(w, h, src_fmt, w, h, RGB24, SWS_BILINEAR)`, then
//! `sws_setColorspaceDetails` with the coefficient table of the frame's own colour matrix
//! (`sws_getCoefficients(frame.colorspace)`; unspecified → BT.601) and swscale's default
//! source/destination ranges. Size is never changed, so for yuv420p → rgb24 swscale uses its
//! unscaled `yuv2rgb` converter, which is FFmpeg's default conversion (the `ffmpeg` CLI's
//! auto-inserted scale filter, PyAV's `to_rgb()` and torchcodec all land there). Other
//! conversions — `SWS_ACCURATE_RND`, `SWS_FULL_CHR_H_INT`, or hand-written YUV maths — differ
//! from lerobot's frames by up to 92 levels, so none is used. Any pixel format FFmpeg can decode
//! (yuv444p, yuvj420p, 10-bit, ...) goes through the same swscale call to rgb24. For formats
//! without an unscaled converter (e.g. yuv420p10le) the scaler interpolates chroma, and then the
//! filter matters: bilinear, as torchcodec (swscale or `scale=…:sws_flags=bilinear`) and PyAV
//! use; the `ffmpeg` CLI's default bicubic differs by up to ~70 levels there.
//!
//! # Frame selection
//! For a set of timestamps the file is opened once, seeked once to the keyframe at or before the
//! earliest timestamp, and decoded sequentially until the first frame whose presentation time
//! (pts) reaches the latest timestamp (lerobot's pyav path does exactly this). Each timestamp
//! gets the decoded frame with the closest pts; on a tie the earlier frame wins (torch's
//! `argmin` picks the first minimum). For constant-frame-rate files this is the frame torchcodec
//! returns for `round(ts · fps)`. Only the chosen frames are converted to RGB; at most two
//! decoded frames are held at any time, so memory does not grow with the span decoded.
//! If a B-frame stream's keyframe index makes the seek land after the earliest timestamp, the
//! decoder seeks further back (one second, then the start of the file) and starts again.
//!
//! # Tolerance
//! As in lerobot, a timestamp is served only if the chosen frame's pts is *strictly* closer than
//! `tolerance_s` (`LeRobotDataset`'s default `tolerance_s` is `1e-4` s); otherwise the call
//! fails with [`VideoError::OutsideTolerance`], naming the timestamp, the nearest pts and the
//! file. Timestamps are in seconds of the file's own timeline (pts × time base, no start-time
//! offset removed), which for LeRobot v3.0's concatenated files means
//! `from_timestamp + timestamp`. A timestamp outside `[start − tol, start + duration + tol]` is
//! rejected before decoding ([`VideoError::TimestampOutOfRange`]); a stream that stops short of
//! the duration its header gives is reported as [`VideoError::Truncated`].
//!
//! # Speed
//! Decoding costs what FFmpeg itself costs: ≈0.9 ms CPU per 224×224 AV1 frame (libsvtav1,
//! g = 2) including the RGB conversion, the same as `ffmpeg -threads 1 -i f.mp4 -f null -`;
//! a single frame from the middle of a 3000-frame file (open, probe, seek, decode) ≈2 ms.
//!
//! # Threads
//! Every call owns its own demuxer, decoder and scaler, so the function may be called from many
//! rayon threads at once. Each decoder runs single-threaded (`thread_count = 1`): parallelism
//! comes from the callers, and libdav1d's default of one thread per core per decoder would
//! oversubscribe the machine when many decoders run side by side. `ffmpeg::init()` runs once.

#[cfg(not(feature = "video"))]
use std::path::Path;

/// One decoded frame: RGB, row-major HWC, `u8`.
pub type RgbFrame = image::RgbImage;

/// Errors of the video decoder; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    /// The crate was built without the `video` feature, so FFmpeg is not linked.
    #[error(
        "cannot decode {path}: robust-wam was built without the `video` feature; rebuild with \
         `--features video` (needs the FFmpeg dev libraries: libavcodec-dev libavformat-dev \
         libavutil-dev libswscale-dev, plus clang and pkg-config)"
    )]
    FeatureDisabled {
        /// The video file.
        path: String,
    },
    /// FFmpeg's global initialisation failed.
    #[error("FFmpeg failed to initialise: {reason}")]
    Init {
        /// FFmpeg's error text.
        reason: String,
    },
    /// The file does not exist or is not a file.
    #[error("video file {path} does not exist (or is not a file); check the dataset root and the video path template in meta/info.json")]
    NotFound {
        /// The video file.
        path: String,
    },
    /// The path cannot be handed to FFmpeg (not valid UTF-8).
    #[error("video path {path} is not valid UTF-8; rename the file or its folders")]
    BadPath {
        /// The video file (lossy display).
        path: String,
    },
    /// FFmpeg could not open or probe the file: not a video container, or corrupt/truncated.
    #[error("cannot open {path} as a video ({reason}): the file is not a video container or is corrupt/truncated; re-download or re-encode it")]
    Open {
        /// The video file.
        path: String,
        /// FFmpeg's error text.
        reason: String,
    },
    /// The container holds no video stream.
    #[error("{path} contains no video stream; point the camera key at a video file")]
    NoVideoStream {
        /// The video file.
        path: String,
    },
    /// FFmpeg has no decoder for the stream's codec.
    #[error(
        "{path}: video codec '{codec}' (tag '{tag}') has no decoder in this FFmpeg build; \
         supported are AV1 (through libdav1d), H.264 and every other codec libavcodec decodes. \
         Re-encode the video (e.g. `ffmpeg -i IN -c:v libsvtav1 -pix_fmt yuv420p OUT.mp4`) or \
         install an FFmpeg built with that decoder"
    )]
    UnsupportedCodec {
        /// The video file.
        path: String,
        /// FFmpeg's codec name (`none` when the container's tag maps to no known codec).
        codec: String,
        /// The container's four-character codec tag.
        tag: String,
    },
    /// The decoder could not be opened or failed on the stream.
    #[error("decoding {path} failed ({reason}); the file is probably corrupt: re-download or re-encode it")]
    Decode {
        /// The video file.
        path: String,
        /// What failed.
        reason: String,
    },
    /// A decoded frame could not be converted to rgb24.
    #[error("{path}: cannot convert {width}x{height} {pix_fmt} frames to rgb24 ({reason})")]
    Convert {
        /// The video file.
        path: String,
        /// The decoded pixel format.
        pix_fmt: String,
        /// Frame width.
        width: u32,
        /// Frame height.
        height: u32,
        /// FFmpeg's error text.
        reason: String,
    },
    /// `tolerance_s` is not a positive finite number.
    #[error("tolerance {tolerance_s} s for {path} must be a positive finite number of seconds (lerobot uses 1e-4)")]
    BadTolerance {
        /// The video file.
        path: String,
        /// The tolerance passed.
        tolerance_s: f64,
    },
    /// A timestamp lies outside the video's time range (or is not finite).
    #[error(
        "timestamp {timestamp} s is outside the time range [{start_s}, {end_s}] s of {path}; \
         for LeRobot v3.0 files add the episode's `from_timestamp`, and check that the episode \
         index and fps are right"
    )]
    TimestampOutOfRange {
        /// The video file.
        path: String,
        /// The requested timestamp.
        timestamp: f64,
        /// Start of the video stream (s).
        start_s: f64,
        /// End of the video stream: start + duration (s).
        end_s: f64,
    },
    /// The frame closest to a timestamp is not within the tolerance.
    #[error(
        "no frame of {path} lies within {tolerance_s} s of timestamp {timestamp} s: the nearest \
         frame is at pts {nearest_pts} s. The dataset's timestamps and the video disagree \
         (lerobot raises the same error); skip this item or re-encode the video"
    )]
    OutsideTolerance {
        /// The video file.
        path: String,
        /// The requested timestamp.
        timestamp: f64,
        /// Presentation time of the nearest decoded frame (s).
        nearest_pts: f64,
        /// The tolerance (s).
        tolerance_s: f64,
    },
    /// The stream ended before a requested timestamp although the container promises more.
    #[error(
        "{path} ended at pts {last_pts} s, before timestamp {timestamp} s although its header \
         gives a duration up to {end_s} s: the file is probably truncated; re-download it"
    )]
    Truncated {
        /// The video file.
        path: String,
        /// The requested timestamp.
        timestamp: f64,
        /// Presentation time of the last decoded frame (s), or the stream start if none decoded.
        last_pts: f64,
        /// End of the stream according to the container (s).
        end_s: f64,
    },
}

/// Facts about a file's video stream, read from the container without decoding frames.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoInfo {
    /// FFmpeg's codec name (`av1`, `h264`, ...).
    pub codec: String,
    /// Name of the decoder FFmpeg will use (`libdav1d`, `h264`, ...), `None` if there is none.
    pub decoder: Option<String>,
    /// Pixel format of the coded stream (`yuv420p`, ...).
    pub pix_fmt: String,
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// Average frame rate (frames per second), `None` if the container does not know it.
    pub fps: Option<f64>,
    /// Stream start (s): pts of the first frame.
    pub start_s: f64,
    /// Stream duration (s), `None` if unknown.
    pub duration_s: Option<f64>,
    /// Number of frames the container declares, `None` if it does not say.
    pub frame_count: Option<u64>,
}

#[cfg(feature = "video")]
pub use imp::{decode_frames_at, probe};

#[cfg(not(feature = "video"))]
/// Decode the frames shown at `timestamps` (built without the `video` feature: always an error).
pub fn decode_frames_at(
    path: &Path,
    _timestamps: &[f64],
    _tolerance_s: f64,
) -> Result<Vec<RgbFrame>, VideoError> {
    Err(VideoError::FeatureDisabled {
        path: path.display().to_string(),
    })
}

#[cfg(not(feature = "video"))]
/// Read a file's video stream facts (built without the `video` feature: always an error).
pub fn probe(path: &Path) -> Result<VideoInfo, VideoError> {
    Err(VideoError::FeatureDisabled {
        path: path.display().to_string(),
    })
}

#[cfg_attr(not(feature = "video"), allow(dead_code))]
/// Index of the frame, among two consecutive candidates `prev` (earlier pts) and `next`, that
/// lerobot picks for timestamp `t`: the closest, the earlier one on a tie.
fn prefer_earlier(t: f64, prev_pts: f64, next_pts: f64) -> bool {
    (t - prev_pts).abs() <= (next_pts - t).abs()
}

#[cfg_attr(not(feature = "video"), allow(dead_code))]
/// Four-character code of a codec tag, non-printable bytes shown as `.`.
fn fourcc(tag: u32) -> String {
    tag.to_le_bytes()
        .iter()
        .map(|&b| {
            if b.is_ascii_graphic() || b == b' ' {
                b as char
            } else {
                '.'
            }
        })
        .collect()
}

#[cfg(feature = "video")]
mod imp {
    use super::{fourcc, prefer_earlier, RgbFrame, VideoError, VideoInfo};
    use ffmpeg::ffi;
    use ffmpeg::format::Pixel;
    use ffmpeg::software::scaling;
    use ffmpeg::util::frame::Video as AvFrame;
    use ffmpeg_next as ffmpeg;
    use std::os::raw::c_int;
    use std::path::Path;
    use std::sync::OnceLock;

    /// Runs `ffmpeg::init()` once per process and quiets FFmpeg's logging to errors only
    /// (libdav1d otherwise prints its version on every decoder opened).
    fn init() -> Result<(), VideoError> {
        static INIT: OnceLock<Result<(), String>> = OnceLock::new();
        INIT.get_or_init(|| {
            ffmpeg::init().map_err(|e| e.to_string())?;
            ffmpeg::util::log::set_level(ffmpeg::util::log::Level::Error);
            Ok(())
        })
        .clone()
        .map_err(|reason| VideoError::Init { reason })
    }

    /// An opened file: demuxer, the chosen video stream and its timing.
    struct Source {
        input: ffmpeg::format::context::Input,
        path: String,
        stream_index: usize,
        time_base: f64,
        tb_num: i64,
        tb_den: i64,
        start_s: f64,
        end_s: Option<f64>,
        /// 1 / average frame rate, when the container knows the rate.
        frame_duration_s: Option<f64>,
        /// No packet has been read since opening (decoding would start at the file's start).
        fresh: bool,
    }

    impl Source {
        fn open(path: &Path) -> Result<Self, VideoError> {
            init()?;
            let shown = path.display().to_string();
            if !path.is_file() {
                return Err(VideoError::NotFound { path: shown });
            }
            let utf8 = path.to_str().ok_or_else(|| VideoError::BadPath {
                path: shown.clone(),
            })?;
            // The `file:` prefix keeps a ':' in the path from being read as a protocol name.
            let url = format!("file:{utf8}");
            let input = ffmpeg::format::input(&url).map_err(|e| VideoError::Open {
                path: shown.clone(),
                reason: e.to_string(),
            })?;
            let stream = input
                .streams()
                .best(ffmpeg::media::Type::Video)
                .ok_or_else(|| VideoError::NoVideoStream {
                    path: shown.clone(),
                })?;
            let tb = stream.time_base();
            if tb.numerator() <= 0 || tb.denominator() <= 0 {
                return Err(VideoError::Open {
                    path: shown,
                    reason: format!("invalid stream time base {tb}"),
                });
            }
            let time_base = f64::from(tb);
            let start_s = match stream.start_time() {
                ffi::AV_NOPTS_VALUE => 0.0,
                s => s as f64 * time_base,
            };
            let duration_s = match stream.duration() {
                d if d > 0 && d != ffi::AV_NOPTS_VALUE => Some(d as f64 * time_base),
                _ => match input.duration() {
                    d if d > 0 && d != ffi::AV_NOPTS_VALUE => {
                        Some(d as f64 / f64::from(ffi::AV_TIME_BASE))
                    }
                    _ => None,
                },
            };
            let rate = stream.avg_frame_rate();
            let frame_duration_s =
                (rate.numerator() > 0 && rate.denominator() > 0).then(|| 1.0 / f64::from(rate));
            Ok(Source {
                frame_duration_s,
                fresh: true,
                stream_index: stream.index(),
                time_base,
                tb_num: i64::from(tb.numerator()),
                tb_den: i64::from(tb.denominator()),
                start_s,
                end_s: duration_s.map(|d| start_s + d),
                path: shown,
                input,
            })
        }

        fn stream(&self) -> ffmpeg::format::stream::Stream<'_> {
            self.input
                .stream(self.stream_index)
                .expect("stream index was taken from this input")
        }

        /// Seconds → stream time-base ticks, rounded down.
        fn to_ticks(&self, seconds: f64) -> i64 {
            (seconds * self.tb_den as f64 / self.tb_num as f64).floor() as i64
        }

        /// Seek so that decoding starts at the keyframe at or before `ticks` (stream time base);
        /// `None` seeks to the start of the file.
        fn seek(&mut self, ticks: Option<i64>) -> Result<(), VideoError> {
            let idx = self.stream_index as c_int;
            // SAFETY: the pointer is only used while `self.input` is alive and borrowed here.
            let ctx = unsafe { self.input.as_mut_ptr() };
            let ret = match ticks {
                // SAFETY: `ctx` is a valid, opened input owned by `self`.
                Some(ts) => unsafe { ffi::avformat_seek_file(ctx, idx, i64::MIN, ts, ts, 0) },
                None if self.fresh => return Ok(()),
                None => {
                    let start = self.to_ticks(self.start_s);
                    // SAFETY: as above.
                    unsafe {
                        match ffi::av_seek_frame(ctx, idx, start, ffi::AVSEEK_FLAG_BACKWARD) {
                            r if r >= 0 => r,
                            _ => ffi::avformat_seek_file(ctx, idx, i64::MIN, start, i64::MAX, 0),
                        }
                    }
                }
            };
            if ret < 0 {
                if ticks.is_some() {
                    // Some demuxers cannot seek to an arbitrary time; decode from the start.
                    return self.seek(None);
                }
                return Err(VideoError::Decode {
                    path: self.path.clone(),
                    reason: format!(
                        "seeking back to the start failed: {}",
                        ffmpeg::Error::from(ret)
                    ),
                });
            }
            self.fresh = false;
            Ok(())
        }
    }

    /// Open the decoder for the source's video stream (libdav1d preferred for AV1).
    fn open_decoder(src: &Source) -> Result<ffmpeg::decoder::Video, VideoError> {
        let stream = src.stream();
        let params = stream.parameters();
        let id = params.id();
        // SAFETY: parameters point at the stream's valid AVCodecParameters.
        let tag = unsafe { (*params.as_ptr()).codec_tag };
        let codec = if id == ffmpeg::codec::Id::AV1 {
            ffmpeg::decoder::find_by_name("libdav1d").or_else(|| ffmpeg::decoder::find(id))
        } else {
            ffmpeg::decoder::find(id)
        };
        let codec = codec.ok_or_else(|| VideoError::UnsupportedCodec {
            path: src.path.clone(),
            codec: id.name().to_string(),
            tag: fourcc(tag),
        })?;
        let decode_err = |e: ffmpeg::Error| VideoError::Decode {
            path: src.path.clone(),
            reason: format!("cannot open the {} decoder: {e}", codec.name()),
        };
        let mut ctx = ffmpeg::codec::Context::from_parameters(params).map_err(decode_err)?;
        ctx.set_threading(ffmpeg::codec::threading::Config {
            kind: ffmpeg::codec::threading::Type::Frame,
            count: 1,
            ..Default::default()
        });
        let mut decoder = ctx.decoder();
        decoder.set_packet_time_base(stream.time_base());
        decoder
            .open_as(codec)
            .and_then(|o| o.video())
            .map_err(decode_err)
    }

    /// Read a file's video stream facts from the container (no frame is decoded).
    pub fn probe(path: &Path) -> Result<VideoInfo, VideoError> {
        let src = Source::open(path)?;
        let stream = src.stream();
        let params = stream.parameters();
        let id = params.id();
        // SAFETY: parameters point at the stream's valid AVCodecParameters.
        let (width, height, format) = unsafe {
            let p = &*params.as_ptr();
            (p.width, p.height, p.format)
        };
        let decoder = if id == ffmpeg::codec::Id::AV1 {
            ffmpeg::decoder::find_by_name("libdav1d").or_else(|| ffmpeg::decoder::find(id))
        } else {
            ffmpeg::decoder::find(id)
        };
        let pix_fmt = if format < 0 {
            "unknown".to_string()
        } else {
            // SAFETY: av_get_pix_fmt_name accepts any value and returns NULL when unknown.
            unsafe {
                let name = ffi::av_get_pix_fmt_name(
                    std::mem::transmute::<c_int, ffi::AVPixelFormat>(format),
                );
                if name.is_null() {
                    "unknown".to_string()
                } else {
                    std::ffi::CStr::from_ptr(name)
                        .to_string_lossy()
                        .into_owned()
                }
            }
        };
        let rate = stream.avg_frame_rate();
        let fps = (rate.numerator() > 0 && rate.denominator() > 0).then(|| f64::from(rate));
        let frames = stream.frames();
        Ok(VideoInfo {
            codec: id.name().to_string(),
            decoder: decoder.map(|c| c.name().to_string()),
            pix_fmt,
            width: width.max(0) as u32,
            height: height.max(0) as u32,
            fps,
            start_s: src.start_s,
            duration_s: src.end_s.map(|e| e - src.start_s),
            frame_count: (frames > 0).then_some(frames as u64),
        })
    }

    /// yuv (or any decodable format) → rgb24 at the same size, as torchcodec's CPU path does it.
    struct Converter {
        ctx: Option<(scaling::Context, Pixel, u32, u32, c_int)>,
        out: AvFrame,
    }

    impl Converter {
        fn new() -> Self {
            Converter {
                ctx: None,
                out: AvFrame::empty(),
            }
        }

        fn convert(&mut self, frame: &AvFrame, path: &str) -> Result<RgbFrame, VideoError> {
            let (fmt, w, h) = (frame.format(), frame.width(), frame.height());
            // SAFETY: `frame` wraps a valid decoded AVFrame.
            let colorspace = unsafe { (*frame.as_ptr()).colorspace as c_int };
            let err = |reason: String| VideoError::Convert {
                path: path.to_string(),
                pix_fmt: fmt
                    .descriptor()
                    .map(|d| d.name().to_string())
                    .unwrap_or_else(|| format!("{fmt:?}")),
                width: w,
                height: h,
                reason,
            };
            let stale = !matches!(&self.ctx, Some((_, f, cw, ch, cs))
                if *f == fmt && *cw == w && *ch == h && *cs == colorspace);
            if stale {
                let mut ctx =
                    scaling::Context::get(fmt, w, h, Pixel::RGB24, w, h, scaling::Flags::BILINEAR)
                        .map_err(|e| err(e.to_string()))?;
                // SAFETY: ctx is a valid SwsContext; the out-pointers are valid locals, and
                // sws_getCoefficients returns a static table for any colour-space value.
                unsafe {
                    let sws = ctx.as_mut_ptr();
                    let mut inv_table: *mut c_int = std::ptr::null_mut();
                    let mut table: *mut c_int = std::ptr::null_mut();
                    let (mut src_range, mut dst_range) = (0, 0);
                    let (mut brightness, mut contrast, mut saturation) = (0, 0, 0);
                    let got = ffi::sws_getColorspaceDetails(
                        sws,
                        &mut inv_table,
                        &mut src_range,
                        &mut table,
                        &mut dst_range,
                        &mut brightness,
                        &mut contrast,
                        &mut saturation,
                    );
                    // -1 means the formats take no colour matrix (e.g. rgb input): keep as is.
                    if got >= 0 {
                        let coefficients = ffi::sws_getCoefficients(colorspace);
                        let set = ffi::sws_setColorspaceDetails(
                            sws,
                            coefficients,
                            src_range,
                            coefficients,
                            dst_range,
                            brightness,
                            contrast,
                            saturation,
                        );
                        if set < 0 {
                            return Err(err(format!(
                                "sws_setColorspaceDetails failed for colour space {colorspace}"
                            )));
                        }
                    }
                }
                self.ctx = Some((ctx, fmt, w, h, colorspace));
                self.out = AvFrame::empty();
            }
            let (ctx, ..) = self.ctx.as_mut().expect("set above");
            ctx.run(frame, &mut self.out)
                .map_err(|e| err(e.to_string()))?;
            // The rgb24 frame has padded rows (linesize ≥ 3w): copy row by row.
            let stride = self.out.stride(0);
            let data = self.out.data(0);
            let row = 3 * w as usize;
            let mut rgb = Vec::with_capacity(row * h as usize);
            for y in 0..h as usize {
                rgb.extend_from_slice(&data[y * stride..y * stride + row]);
            }
            Ok(RgbFrame::from_raw(w, h, rgb).expect("buffer is exactly w*h*3"))
        }
    }

    /// Decoder state for one sequential pass.
    struct Pass {
        decoder: ffmpeg::decoder::Video,
        packet: ffmpeg::Packet,
        eof_sent: bool,
    }

    impl Pass {
        /// Next decoded frame of the video stream with its pts in seconds, `None` at the end.
        fn next_frame(&mut self, src: &mut Source) -> Result<Option<(f64, AvFrame)>, VideoError> {
            loop {
                let mut frame = AvFrame::empty();
                match self.decoder.receive_frame(&mut frame) {
                    Ok(()) => {
                        let Some(pts) = frame.pts().or_else(|| frame.timestamp()) else {
                            return Err(VideoError::Decode {
                                path: src.path.clone(),
                                reason: "a decoded frame carries no timestamp".into(),
                            });
                        };
                        return Ok(Some((pts as f64 * src.time_base, frame)));
                    }
                    Err(ffmpeg::Error::Eof) => return Ok(None),
                    Err(ffmpeg::Error::Other { errno }) if errno == ffmpeg::util::error::EAGAIN => {
                    }
                    Err(e) => {
                        return Err(VideoError::Decode {
                            path: src.path.clone(),
                            reason: e.to_string(),
                        })
                    }
                }
                if self.eof_sent {
                    return Ok(None);
                }
                // The decoder wants input: feed the next packet of our stream.
                loop {
                    src.fresh = false;
                    match self.packet.read(&mut src.input) {
                        Ok(()) => {
                            if self.packet.stream() != src.stream_index {
                                continue;
                            }
                            self.decoder.send_packet(&self.packet).map_err(|e| {
                                VideoError::Decode {
                                    path: src.path.clone(),
                                    reason: format!(
                                        "packet at pts {:?} rejected: {e}",
                                        self.packet.pts().map(|p| p as f64 * src.time_base)
                                    ),
                                }
                            })?;
                            break;
                        }
                        Err(ffmpeg::Error::Eof) => {
                            self.decoder.send_eof().map_err(|e| VideoError::Decode {
                                path: src.path.clone(),
                                reason: e.to_string(),
                            })?;
                            self.eof_sent = true;
                            break;
                        }
                        Err(e) => {
                            return Err(VideoError::Decode {
                                path: src.path.clone(),
                                reason: format!("reading a packet failed: {e}"),
                            })
                        }
                    }
                }
            }
        }
    }

    /// Index in `images` of `frame`'s RGB conversion, converting it on first use.
    fn image_slot(
        slot: &mut Option<usize>,
        frame: &AvFrame,
        images: &mut Vec<RgbFrame>,
        converter: &mut Converter,
        path: &str,
    ) -> Result<usize, VideoError> {
        if let Some(i) = *slot {
            return Ok(i);
        }
        images.push(converter.convert(frame, path)?);
        *slot = Some(images.len() - 1);
        Ok(images.len() - 1)
    }

    /// Decode the frames shown at `timestamps` (seconds, in the file's own time base, in any
    /// order, repeats allowed) from the video at `path`: one seek to the keyframe at or before
    /// the earliest timestamp, one sequential pass up to the latest. Each timestamp gets the
    /// frame with the closest pts, which must lie strictly within `tolerance_s`. Returns one
    /// frame per requested timestamp, in request order (an empty request returns at once).
    ///
    /// # Shapes
    /// Each returned frame is `[h, w, 3]` RGB `u8` (an [`image::RgbImage`]).
    pub fn decode_frames_at(
        path: &Path,
        timestamps: &[f64],
        tolerance_s: f64,
    ) -> Result<Vec<RgbFrame>, VideoError> {
        if !(tolerance_s.is_finite() && tolerance_s > 0.0) {
            return Err(VideoError::BadTolerance {
                path: path.display().to_string(),
                tolerance_s,
            });
        }
        if timestamps.is_empty() {
            return Ok(Vec::new());
        }
        let mut src = Source::open(path)?;
        let end_s = src.end_s.unwrap_or(f64::INFINITY);
        for &t in timestamps {
            if !t.is_finite() || t < src.start_s - tolerance_s || t > end_s + tolerance_s {
                return Err(VideoError::TimestampOutOfRange {
                    path: src.path.clone(),
                    timestamp: t,
                    start_s: src.start_s,
                    end_s,
                });
            }
        }
        // Request positions sorted by time.
        let mut order: Vec<usize> = (0..timestamps.len()).collect();
        order.sort_by(|&a, &b| timestamps[a].total_cmp(&timestamps[b]));
        let t_min = timestamps[order[0]];

        // Seek targets, tried in turn until the first decoded frame is at or before `t_min`.
        let start_ticks = src.to_ticks(src.start_s);
        let attempts = [
            Some(src.to_ticks(t_min)),
            Some(src.to_ticks(t_min - 1.0)),
            None,
        ];
        let frame_dur = src.frame_duration_s;
        let mut chosen: Vec<Option<(f64, usize)>> = vec![None; timestamps.len()];
        let mut images: Vec<RgbFrame> = Vec::new();
        let mut converter = Converter::new();
        'attempt: for (attempt, &seek_to) in attempts.iter().enumerate() {
            let last_attempt = attempt + 1 == attempts.len();
            if seek_to.is_some_and(|ts| ts <= start_ticks) {
                // At or before the stream start: that is the last attempt's seek.
                continue;
            }
            src.seek(seek_to)?;
            let mut pass = Pass {
                decoder: open_decoder(&src)?,
                packet: ffmpeg::Packet::empty(),
                eof_sent: false,
            };
            chosen.iter_mut().for_each(|c| *c = None);
            images.clear();
            // The previous decoded frame: (pts, frame, index in `images` once converted).
            let mut prev: Option<(f64, AvFrame, Option<usize>)> = None;
            let mut next = 0; // first unresolved position in `order`
            while next < order.len() {
                let Some((pts, frame)) = pass.next_frame(&mut src)? else {
                    break;
                };
                if prev.is_none() && pts > t_min && !last_attempt {
                    // The seek landed after the earliest timestamp: seek further back.
                    continue 'attempt;
                }
                let mut cur_img: Option<usize> = None;
                // Every timestamp up to this frame's pts lies between `prev` and this frame.
                while next < order.len() && timestamps[order[next]] <= pts {
                    let t = timestamps[order[next]];
                    let resolved = match prev.as_mut() {
                        Some((q, f, img)) if prefer_earlier(t, *q, pts) => (
                            *q,
                            image_slot(img, f, &mut images, &mut converter, &src.path)?,
                        ),
                        _ => (
                            pts,
                            image_slot(
                                &mut cur_img,
                                &frame,
                                &mut images,
                                &mut converter,
                                &src.path,
                            )?,
                        ),
                    };
                    chosen[order[next]] = Some(resolved);
                    next += 1;
                }
                prev = Some((pts, frame, cur_img));
            }
            // Timestamps after the last decoded frame take the last frame.
            if next < order.len() {
                let t = timestamps[order[next]];
                let Some((q, f, img)) = prev.as_mut() else {
                    return Err(VideoError::Truncated {
                        path: src.path.clone(),
                        timestamp: t,
                        last_pts: src.start_s,
                        end_s,
                    });
                };
                // The header promises at least one more frame but the stream has ended.
                if let Some(d) = frame_dur {
                    if t - *q >= tolerance_s && end_s - *q > 1.5 * d {
                        return Err(VideoError::Truncated {
                            path: src.path.clone(),
                            timestamp: t,
                            last_pts: *q,
                            end_s,
                        });
                    }
                }
                let slot = image_slot(img, f, &mut images, &mut converter, &src.path)?;
                for &i in &order[next..] {
                    chosen[i] = Some((*q, slot));
                }
            }
            break;
        }

        let mut out = Vec::with_capacity(timestamps.len());
        for (i, &t) in timestamps.iter().enumerate() {
            let (pts, slot) = chosen[i].expect("every timestamp is resolved by the pass");
            if (t - pts).abs() >= tolerance_s {
                return Err(VideoError::OutsideTolerance {
                    path: src.path.clone(),
                    timestamp: t,
                    nearest_pts: pts,
                    tolerance_s,
                });
            }
            out.push(images[slot].clone());
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::{fourcc, prefer_earlier};

    #[test]
    fn closest_frame_ties_go_to_the_earlier_frame() {
        assert!(prefer_earlier(0.5, 0.4, 0.6)); // tie
        assert!(prefer_earlier(0.44, 0.4, 0.5));
        assert!(!prefer_earlier(0.46, 0.4, 0.5));
        assert!(!prefer_earlier(0.5, 0.4, 0.5)); // exact hit on the later frame
    }

    #[test]
    fn fourcc_is_printable() {
        assert_eq!(fourcc(u32::from_le_bytes(*b"avc1")), "avc1");
        assert_eq!(fourcc(0), "....");
    }
}
