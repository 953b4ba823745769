#!/usr/bin/env python3
"""Reference CLS targets: HF transformers' DINOv3 run on the frames exactly as lerobot decodes them.

For each committed dataset in tests/fixtures/datasets/<name>, this reads `_reference/
reference.safetensors` (frames returned by `LeRobotDataset[index]`, uint8 CHW, decoded by lerobot
itself), runs transformers' `DINOv3ViTImageProcessor` + `DINOv3ViTModel` (the tiny random
teacher in tests/fixtures/dinov3/tiny_a) on them in float32 on CPU, and writes
tests/fixtures/targets/<name>.safetensors with `cls/<index>/<camera key>` = pooler_output [D]
plus a JSON sidecar mapping each index to its episode and frame. `tests/extract_targets.rs`
compares `robust-wam extract-targets` output against these numbers.

Needs: torch, torchvision, transformers (>= 5), safetensors, numpy.
    python3 scripts/gen_targets_reference.py
"""
import json
import pathlib

import numpy as np
import torch
from safetensors.numpy import load_file, save_file
from transformers import DINOv3ViTImageProcessor, DINOv3ViTModel

ROOT = pathlib.Path(__file__).resolve().parent.parent
DATASETS = ["mw-v30-image", "mw-v30-video", "mw-v21-video"]
TEACHER = ROOT / "tests/fixtures/dinov3/tiny_a"
PREPROC = ROOT / "tests/fixtures/dinov3"


def main():
    torch.manual_seed(0)
    model = DINOv3ViTModel.from_pretrained(TEACHER).eval()
    proc = DINOv3ViTImageProcessor.from_pretrained(PREPROC)
    out_dir = ROOT / "tests/fixtures/targets"
    out_dir.mkdir(parents=True, exist_ok=True)
    import transformers

    for name in DATASETS:
        ref_dir = ROOT / "tests/fixtures/datasets" / name / "_reference"
        frames = load_file(str(ref_dir / "reference.safetensors"))
        meta = json.loads((ref_dir / "reference.json").read_text())
        keys = sorted(k for k in frames if k.startswith("frames/"))
        images = [torch.from_numpy(frames[k].copy()) for k in keys]  # uint8 CHW
        pixel_values = proc(images, return_tensors="pt")["pixel_values"]
        with torch.inference_mode():
            pooler = model(pixel_values=pixel_values).pooler_output.numpy()
        tensors, sidecar = {}, {}
        for k, v in zip(keys, pooler):
            _, index, camera = k.split("/", 2)
            info = meta["tensors"][k]
            tensors[f"cls/{index}/{camera}"] = np.ascontiguousarray(v, dtype=np.float32)
            sidecar[f"cls/{index}/{camera}"] = {
                "index": info["index"],
                "episode_index": info["episode_index"],
                "frame_index": info["frame_index"],
                "camera_key": camera,
            }
        save_file(tensors, str(out_dir / f"{name}.safetensors"))
        (out_dir / f"{name}.json").write_text(
            json.dumps(
                {
                    "what": "transformers DINOv3ViTModel(tiny_a).pooler_output on lerobot-decoded frames",
                    "transformers": transformers.__version__,
                    "torch": torch.__version__,
                    "tensors": sidecar,
                },
                indent=1,
            )
        )
        print(name, len(tensors), "targets")


if __name__ == "__main__":
    main()
