#!/usr/bin/env python3
"""Regenerate tests/fixtures/datasets/mw-v30-video-3cam: mw-v30-video with a third camera.

The shared MetaWorld datasets all have two cameras; RoboTwin-style recipes have three. This
derives a 3-camera LeRobot v3.0 video dataset from `mw-v30-video` without re-rendering:
`observation.images.corner_mirror` is the `corner` video mirrored left-right (ffmpeg `hflip`),
re-encoded with lerobot's own settings for that dataset (libsvtav1, crf 30, g 2, preset 12,
yuv420p, 20 fps), so it is a genuinely different AV1 stream with the same frame count and
timestamps. meta/info.json gains the feature (a copy of corner's), meta/episodes gains its
`videos/<key>/*` columns (corner's chunk/file/from/to) and `stats/<key>/*` columns, and
meta/stats.json its entry: per-channel statistics are invariant under a mirror, so corner's are
used (exact for the original renders; the re-encode moves them by a few levels at most).
`_reference/` is not copied: this dataset is a training fixture, not a decoding oracle.

Needs the ffmpeg CLI with libsvtav1 (Debian 12: `apt-get install ffmpeg`) and pyarrow.
Usage: python3 scripts/make_3cam_fixture.py
"""
import json
import shutil
import subprocess
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "datasets"
SRC = ROOT / "mw-v30-video"
DST = ROOT / "mw-v30-video-3cam"
BASE = "observation.images.corner"
NEW = "observation.images.corner_mirror"


def frames(path: Path) -> int:
    out = subprocess.run(
        ["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0",
         "-show_entries", "stream=nb_read_frames", "-of", "csv=p=0", str(path)],
        check=True, capture_output=True, text=True)
    return int(out.stdout.strip())


def main() -> None:
    if DST.exists():
        shutil.rmtree(DST)
    shutil.copytree(SRC, DST, ignore=shutil.ignore_patterns("_reference"))

    src_mp4 = DST / "videos" / BASE / "chunk-000" / "file-000.mp4"
    dst_mp4 = DST / "videos" / NEW / "chunk-000" / "file-000.mp4"
    dst_mp4.parent.mkdir(parents=True)
    subprocess.run(
        ["ffmpeg", "-v", "error", "-y", "-i", str(src_mp4), "-vf", "hflip",
         "-c:v", "libsvtav1", "-crf", "30", "-g", "2", "-preset", "12",
         "-pix_fmt", "yuv420p", "-r", "20", "-fps_mode", "passthrough", str(dst_mp4)],
        check=True)
    assert frames(src_mp4) == frames(dst_mp4), "the mirrored video lost or gained frames"

    info_path = DST / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    feats = info["features"]
    new_feats = {}
    for k, v in feats.items():
        new_feats[k] = v
        if k == BASE:
            new_feats[NEW] = json.loads(json.dumps(v))
    info["features"] = new_feats
    info_path.write_text(json.dumps(info, indent=4) + "\n")

    stats_path = DST / "meta" / "stats.json"
    stats = json.loads(stats_path.read_text())
    stats[NEW] = stats[BASE]
    stats_path.write_text(json.dumps(stats, indent=4) + "\n")

    ep_path = DST / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    t = pq.read_table(ep_path)
    for name in list(t.schema.names):
        for prefix in ("videos/", "stats/"):
            if name.startswith(f"{prefix}{BASE}/"):
                new_name = name.replace(f"{prefix}{BASE}/", f"{prefix}{NEW}/", 1)
                t = t.append_column(pa.field(new_name, t.schema.field(name).type), t.column(name))
    pq.write_table(t, ep_path)
    print(f"wrote {DST}: cameras {[k for k, v in new_feats.items() if v['dtype'] == 'video']}")


if __name__ == "__main__":
    main()
