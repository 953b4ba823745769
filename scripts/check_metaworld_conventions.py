#!/usr/bin/env python3
"""Checks scripts/eval_metaworld.py's simulator conventions against a committed MetaWorld dataset.

For every reference frame in DATASET/_reference (episode e, frame f), it rebuilds the episode's
environment from DATASET/_reference/generation.json (MT1 seed, train task, reset seed), replays
MetaWorld's scripted expert for f steps (actions clipped to [-1, 1]), and compares with the
stored frame:
- `observation.state` with the first 18 entries of the 39-D observation;
- `action` with the expert's clipped action at that frame;
- `next.success` with info["success"] after that action;
- both camera images with the harness's own rendering (`TaskEnv.render`: camera `corner` with its
  rows flipped, `gripperPOV` as rendered, at 96×96, resized with PIL bilinear).

    .venv-metaworld/bin/python scripts/check_metaworld_conventions.py tests/fixtures/datasets/mw-v30-image

Exits non-zero when a state, action or success differs, or an image differs by more than
--max-pixel-diff (default 0: bit-exact; use e.g. 60 for the AV1 video sets, which are lossy).
"""

import argparse
import json
import os
import struct
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import eval_metaworld as H  # noqa: E402  (sets MUJOCO_GL before mujoco is imported)


def load_safetensors(path):
    import numpy as np

    b = open(path, "rb").read()
    n = struct.unpack("<Q", b[:8])[0]
    header = json.loads(b[8:8 + n])
    dtypes = {"U8": np.uint8, "F32": np.float32, "F64": np.float64, "I64": np.int64, "BOOL": np.bool_}
    out = {}
    for k, v in header.items():
        if k == "__metadata__":
            continue
        s, e = v["data_offsets"]
        out[k] = np.frombuffer(b[8 + n + s:8 + n + e], dtype=dtypes[v["dtype"]]).reshape(v["shape"])
    return out


def main():
    import numpy as np

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", help="a committed MetaWorld dataset root with _reference/")
    p.add_argument("--max-pixel-diff", type=int, default=0, help="largest allowed |pixel difference| (default 0)")
    args = p.parse_args()
    ref_dir = os.path.join(args.dataset, "_reference")
    if not os.path.isfile(os.path.join(ref_dir, "generation.json")):
        raise SystemExit(f"error: {ref_dir}/generation.json not found; pass a dataset root such as "
                         "tests/fixtures/datasets/mw-v30-image")
    gen = json.load(open(os.path.join(ref_dir, "generation.json")))
    ref = load_safetensors(os.path.join(ref_dir, "reference.safetensors"))
    meta = json.load(open(os.path.join(ref_dir, "reference.json")))
    size = gen.get("image_size_hw", [gen["cfg"]["height"]])[0]
    render = gen["cfg"]["height"]
    bad = 0
    envs = {}
    for idx in meta["indices"]:
        t = meta["tensors"][f"data/{idx}/observation.state"]
        ep, frame = t["episode_index"], t["frame_index"]
        e = gen["episodes"][ep]
        key = (e["task"], e["mt1_seed"])
        if key not in envs:
            envs[key] = H.TaskEnv(e["task"], e["mt1_seed"], render, size, list(H.CAMERAS))
        tenv = envs[key]
        tenv.set_layout(e["metaworld_train_task"])
        obs, _ = tenv.env.reset(seed=e["reset_seed"])
        expert = tenv.expert()
        for _ in range(frame):
            obs, _, _, _, info = tenv.env.step(np.clip(expert.get_action(obs), -1, 1))
        state_d = float(np.abs(obs[:18].astype(np.float32) - ref[f"data/{idx}/observation.state"]).max())
        action = np.clip(expert.get_action(obs), -1, 1).astype(np.float32)
        action_d = float(np.abs(action - ref[f"data/{idx}/action"]).max())
        imgs = tenv.render()
        img_d, img_mean = {}, {}
        for cam, img in imgs.items():
            stored = ref[f"frames/{idx}/{cam}"].transpose(1, 2, 0)
            diff = np.abs(img.astype(int) - stored.astype(int))
            img_d[cam] = int(diff.max())
            img_mean[cam] = float(diff.mean())
        _, _, _, _, info = tenv.env.step(action)
        succ = bool(info["success"] > 0.5)
        succ_ref = bool(np.asarray(ref[f"data/{idx}/next.success"]).reshape(-1)[0])
        ok = state_d == 0 and action_d == 0 and succ == succ_ref and max(img_d.values()) <= args.max_pixel_diff
        bad += not ok
        print(f"index {idx:3d} = episode {ep} ({e['task']}, train task {e['metaworld_train_task']}) frame {frame:3d}: "
              f"state max|d| {state_d:.2g}, action max|d| {action_d:.2g}, next.success {succ} (stored {succ_ref}), "
              "image max|d| (mean) " + ", ".join(f"{k.split('.')[-1]} {v} ({img_mean[k]:.2f})" for k, v in img_d.items())
              + ("" if ok else "   <-- MISMATCH"))
    for tenv in envs.values():
        tenv.close()
    print(f"{len(meta['indices']) - bad}/{len(meta['indices'])} reference frames reproduced")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
