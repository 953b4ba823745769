#!/usr/bin/env bash
# Regenerate tests/fixtures/video/: small H.264 mp4s and the rgb24 frames FFmpeg decodes from them.
#
# Expected frames come from the ffmpeg CLI's own default yuv420p -> rgb24 conversion
# (`-f rawvideo -pix_fmt rgb24`), which is the conversion lerobot's decoders use.
# Needs the ffmpeg CLI built with libx264 (Debian 12: `apt-get install ffmpeg`).
set -euo pipefail
out="$(cd "$(dirname "$0")/.." && pwd)/tests/fixtures/video"
mkdir -p "$out"
cd "$out"

# 64x32, 12 frames at 10 fps, keyframe every 6 frames, 2 B-frames (exercises reordering and
# seeking between keyframes); moov at the front so a truncated copy still opens.
ffmpeg -v error -y -f lavfi -i "testsrc=size=64x32:rate=10" -frames:v 12 \
  -c:v libx264 -preset veryfast -pix_fmt yuv420p -g 6 -keyint_min 6 -sc_threshold 0 -bf 2 -x264-params b-adapt=0 \
  -movflags +faststart h264_64x32.mp4
ffmpeg -v error -y -i h264_64x32.mp4 -fps_mode passthrough -f rawvideo -pix_fmt rgb24 h264_64x32.rgb

# 38x30 (width not a multiple of 8: swscale's scalar tail), 6 frames at 25 fps, moov at the end.
ffmpeg -v error -y -f lavfi -i "testsrc2=size=38x30:rate=25" -frames:v 6 \
  -c:v libx264 -preset veryfast -pix_fmt yuv420p -g 3 -bf 0 h264_38x30.mp4
ffmpeg -v error -y -i h264_38x30.mp4 -fps_mode passthrough -f rawvideo -pix_fmt rgb24 h264_38x30.rgb

# 10-bit 4:2:0 (no unscaled swscale converter: chroma is interpolated by the scaler, so the
# interpolation matters). Expected frames use the bilinear filter that torchcodec
# (`scale=W:H:sws_flags=bilinear`) and PyAV (`interpolation=BILINEAR`) use; the CLI's default
# bicubic differs by up to ~70 levels here.
ffmpeg -v error -y -f lavfi -i "testsrc2=size=64x32:rate=10" -frames:v 3 \
  -c:v libx264 -preset veryfast -pix_fmt yuv420p10le -g 3 -bf 0 h264_10bit_64x32.mp4
ffmpeg -v error -y -i h264_10bit_64x32.mp4 -fps_mode passthrough \
  -vf "scale=64:32:sws_flags=bilinear,format=rgb24" -f rawvideo h264_10bit_64x32.rgb

for f in h264_64x32 h264_38x30 h264_10bit_64x32; do
  echo "$f: $(ffprobe -v error -select_streams v:0 -show_entries frame=pts_time,key_frame,pict_type -of csv=p=0 $f.mp4 | tr '\n' ' ')"
done
ls -l "$out"
