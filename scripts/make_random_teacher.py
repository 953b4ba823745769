#!/usr/bin/env python3
"""Write a random-weight DINOv3 ViT-B/16 teacher directory (config.json + model.safetensors) for
throughput checks (scripts/gpu_check.sh): the real key list and shapes
(tests/fixtures/dinov3/vitb16_keys.txt, as save_pretrained writes them) and the real config
(tests/fixtures/dinov3/vitb16_config.json), uniform values with O(1) activations. Its features
are meaningless; only speed and memory are. Standard library only (numpy is used when present).

    python3 scripts/make_random_teacher.py OUT_DIR
"""

import json
import math
import os
import random
import shutil
import struct
import sys
from array import array

HERE = os.path.dirname(os.path.abspath(__file__))
FIX = os.path.join(HERE, "..", "tests", "fixtures", "dinov3")
POOL = 1 << 20


def read_keys(path):
    keys = []
    with open(path) as f:
        for line in f:
            if not line.strip() or line.startswith("#"):
                continue
            name, shape, dtype = line.rstrip("\n").split("\t")
            if dtype != "F32":
                raise SystemExit(f"{path}: {name} has dtype {dtype}, expected F32")
            keys.append((name, json.loads(shape)))
    return keys


def scale_of(name, shape):
    """(low, high) of the uniform values: biases and tokens small, norms near 1."""
    if name.endswith("lambda1"):
        return (0.1, 1.0)
    if "norm" in name and name.endswith(".weight"):
        return (0.8, 1.2)
    if name.endswith(".bias"):
        return (-0.1, 0.1)
    if "token" in name:
        return (-1.7, 1.7)
    fan_in = max(1, math.prod(shape[1:]))
    a = math.sqrt(3.0 / fan_in)
    return (-a, a)


def values(n, lo, hi, rng, pools):
    try:
        import numpy as np

        return np.random.default_rng(rng.getrandbits(32)).uniform(lo, hi, n).astype("<f4").tobytes()
    except ImportError:
        pass
    # stdlib: a seeded pool per range, tiled (periodic, but no zeros and the right scale)
    key = (lo, hi)
    if key not in pools:
        pools[key] = array("f", (rng.uniform(lo, hi) for _ in range(POOL)))
    pool = pools[key]
    reps = -(-n // POOL)
    out = (pool * reps)[:n] if reps > 1 else pool[:n]
    if sys.byteorder != "little":
        out.byteswap()
    return out.tobytes()


def main():
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    keys = read_keys(os.path.join(FIX, "vitb16_keys.txt"))
    header, offset = {}, 0
    for name, shape in keys:
        nbytes = 4 * math.prod(shape)
        header[name] = {"dtype": "F32", "shape": shape, "data_offsets": [offset, offset + nbytes]}
        offset += nbytes
    hjson = json.dumps(header, separators=(",", ":")).encode()
    hjson += b" " * (-len(hjson) % 8)
    rng, pools = random.Random(0), {}
    tmp = os.path.join(out, "model.safetensors.partial")
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(hjson)))
        f.write(hjson)
        for name, shape in keys:
            f.write(values(math.prod(shape), *scale_of(name, shape), rng, pools))
    os.replace(tmp, os.path.join(out, "model.safetensors"))
    shutil.copy(os.path.join(FIX, "vitb16_config.json"), os.path.join(out, "config.json"))
    shutil.copy(os.path.join(FIX, "preprocessor_config.json"), os.path.join(out, "preprocessor_config.json"))
    print(f"{out}: {len(keys)} tensors, {offset / 1e6:.0f} MB of f32 random weights")


if __name__ == "__main__":
    main()
