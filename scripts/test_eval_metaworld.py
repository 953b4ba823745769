#!/usr/bin/env python3
"""A check of scripts/eval_metaworld.py without robust-wam: a stand-in openpi server (openpi's
msgpack-numpy over websockets, robust-wam's metadata keys) answers every request with a fixed
[8, 4] chunk, and records what the harness sent.

    .venv-metaworld/bin/python scripts/test_eval_metaworld.py

Checks: the requests carry the keys from the metadata, uint8 HWC images at --image-size, an
18-D float32 state equal to the first 18 entries of the observation, the task's instruction;
--replan N queries every N steps; results.json / summary.md are written with the right counts;
the perturbations are deterministic per seed and restored between episodes; bad flags and an
unreachable server fail with messages naming the flag and the fix.
"""

import json
import os
import subprocess
import sys
import tempfile
import threading

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import eval_metaworld as H  # noqa: E402

import numpy as np  # noqa: E402
from openpi_client import msgpack_numpy  # noqa: E402
from websockets.exceptions import ConnectionClosed  # noqa: E402
from websockets.sync.server import serve  # noqa: E402

META = {"server": "stand-in", "model": "fastwam", "checkpoint": "stand-in",
        "cameras": ["observation.images.corner", "observation.images.gripper"],
        "image_keys": ["observation/image", "observation/wrist_image"],
        "state_keys": ["observation/state"], "prompt_key": "prompt", "state_dim": 18,
        "action_dim": 4, "action_horizon": 8, "image_size": [64, 64]}
CHUNK = np.tile(np.array([[0.5, -0.5, 2.0, 1.0]], np.float32), (8, 1))  # 2.0: the harness clips
REQUESTS = []


def handler(ws):
    ws.send(msgpack_numpy.packb(META))
    try:
        for msg in ws:
            REQUESTS.append(msgpack_numpy.unpackb(msg))
            ws.send(msgpack_numpy.packb({"actions": CHUNK}))
    except ConnectionClosed as e:
        raise AssertionError(f"the harness left without a close frame: {e}") from e


def run(args, check=True):
    p = subprocess.run([sys.executable, "-W", "ignore", os.path.join(HERE, "eval_metaworld.py"), *args],
                       capture_output=True, text=True)
    if check and p.returncode != 0:
        raise AssertionError(f"eval_metaworld {args} failed:\n{p.stdout}\n{p.stderr}")
    return p


def main():
    server = serve(handler, "127.0.0.1", 0)
    port = server.socket.getsockname()[1]
    threading.Thread(target=server.serve_forever, daemon=True).start()
    with tempfile.TemporaryDirectory() as out:
        run(["--port", str(port), "--tasks", "push-v3", "--conditions", "ind,image_noise:2",
             "--episodes", "2", "--max-steps", "20", "--replan", "5", "--out", out])
        doc = json.load(open(os.path.join(out, "results.json")))
        assert len(doc["episodes"]) == 4, doc["episodes"]
        assert all(e["length"] == 20 and e["queries"] == 4 and not e["success"] for e in doc["episodes"])
        assert len(REQUESTS) == 16, len(REQUESTS)
        for r in REQUESTS:
            assert sorted(r) == ["observation/image", "observation/state", "observation/wrist_image", "prompt"]
            for k in ("observation/image", "observation/wrist_image"):
                assert r[k].dtype == np.uint8 and r[k].shape == (64, 64, 3), (k, r[k].dtype, r[k].shape)
            assert r["observation/state"].dtype == np.float32 and r["observation/state"].shape == (18,)
            assert r["prompt"] == "push the puck to the goal"
        # the first request of an InD episode is the reset observation of train task 0
        tenv = H.TaskEnv("push-v3", 0, 96, 64, list(H.CAMERAS))
        tenv.snapshot.restore(tenv.env, tenv.set_layout(0))
        obs, _ = tenv.env.reset()
        assert np.array_equal(REQUESTS[0]["observation/state"], obs[:18].astype(np.float32))
        clean = tenv.render()
        assert np.array_equal(REQUESTS[0]["observation/image"], clean["observation.images.corner"])
        # image_noise episode 0 (request 8): noisy, and not the clean frame
        noisy = REQUESTS[8]["observation/image"].astype(int)
        d = np.abs(noisy - clean["observation.images.corner"].astype(int))
        assert 5 < d.mean() < 15, d.mean()  # sigma 12
        # the clipped action moved the hand: +x, -y, z at the clip
        assert REQUESTS[1]["observation/state"][0] > REQUESTS[0]["observation/state"][0]
        assert "| ind |" in open(os.path.join(out, "summary.md")).read()

        # determinism and restore: the same draw twice, and the model back to nominal afterwards
        for kind, fn in H.MODEL_PERTURBATIONS.items():
            rv = tenv.set_layout(1)
            a = fn(tenv.env, H.episode_rng(0, "push-v3", kind, 1), 4)
            tenv.snapshot.restore(tenv.env, rv)
            b = fn(tenv.env, H.episode_rng(0, "push-v3", kind, 1), 4)
            assert a == b, (kind, a, b)
            tenv.snapshot.restore(tenv.env, rv)
            for f, v in tenv.snapshot.arrays.items():
                assert np.array_equal(getattr(tenv.env.model, f), v), (kind, f)
            assert np.array_equal(tenv.env._last_rand_vec, rv)
        tenv.close()

        # errors name the flag / value and the fix
        for args, want in [
            (["--conditions", "fog:2"], "--conditions: unknown condition `fog`"),
            (["--conditions", "lighting:9"], "must be an integer 1..5"),
            (["--tasks", "door-open-v3"], "--tasks: unknown task `door-open-v3`"),
            (["--replan", "0"], "--replan must be at least 1"),
            (["--port", "1"], "robust-wam serve --checkpoint"),
        ]:
            p = run(["--out", out, *args], check=False)
            assert p.returncode != 0 and want in p.stderr, (args, p.stderr)
    server.shutdown()
    print("test_eval_metaworld: all checks passed")


if __name__ == "__main__":
    main()
