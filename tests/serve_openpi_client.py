"""Drive a running `robust-wam serve` with the stock openpi-client from PyPI, as openpi's LIBERO
example does. Run by tests/serve_openpi_client.rs with the venv that `make deps` creates:

    .venv-serve/bin/python tests/serve_openpi_client.py HOST PORT MODE [DUMP_DIR]

MODE `echo`: the server runs the test double of tests/serve_openpi_client.rs, whose actions are a
known function of the observation (checked here exactly). MODE `model`: the server runs a real
checkpoint (tests/serve_cli.rs); the actions are checked for shape, dtype, finiteness and
determinism, and with DUMP_DIR the first observation (one PNG per camera, named after the
checkpoint's camera, plus obs.json with state, prompt and the served actions) is written there so
the test can run `robust-wam predict` on the same input and compare.

Prints one JSON line {"ok": true, "latency_ms": {...}, ...} on success; raises otherwise.
"""

import json
import sys
import time
from pathlib import Path

import numpy as np
from openpi_client import action_chunk_broker
from openpi_client import websocket_client_policy as wcp

host, port, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3]
H_ECHO, A_ECHO = 10, 7

client = wcp.WebsocketClientPolicy(host=host, port=port)
meta = client.get_server_metadata()
assert isinstance(meta, dict), meta
assert meta.get("server") == "robust-wam", meta
horizon, action_dim = int(meta["action_horizon"]), int(meta["action_dim"])
state_dim = int(meta["state_dim"])
if mode == "echo":
    assert (horizon, action_dim, state_dim) == (H_ECHO, A_ECHO, 8), meta
n_requests = 12 if mode == "echo" else 3
dump = Path(sys.argv[4]) if len(sys.argv) > 4 else None

rng = np.random.default_rng(0)
prompts = ["put the bowl on the plate", "open the top drawer"]


def libero_obs(i):
    """Exactly the observation openpi's examples/libero/main.py sends (after its flip + resize)."""
    return {
        "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        # float64 on the wire, as LIBERO sends it, holding float32-exact values
        "observation/state": rng.normal(size=state_dim).astype(np.float32).astype(np.float64),
        "prompt": prompts[i % 2],
    }


def expected_echo(obs):
    """The test double's actions: state[a] + 0.01 h + image[0,0,0]/255 + wrist[0,0,0]/255 + len(prompt)."""
    base = (
        obs["observation/image"][0, 0, 0] / 255.0
        + obs["observation/wrist_image"][0, 0, 0] / 255.0
        + len(obs["prompt"])
    )
    h = np.arange(H_ECHO)[:, None] * 0.01
    return (obs["observation/state"][None, :A_ECHO] + h + base).astype(np.float32)


latencies = []
first_obs = None
first_actions = None
for i in range(n_requests):
    obs = libero_obs(i)
    t = time.perf_counter()
    out = client.infer(obs)
    latencies.append((time.perf_counter() - t) * 1e3)
    actions = out["actions"]
    assert isinstance(actions, np.ndarray), type(actions)
    assert actions.dtype == np.float32, actions.dtype
    assert actions.shape == (horizon, action_dim), actions.shape
    assert np.isfinite(actions).all()
    # What LIBERO's main.py does with it.
    replan_steps = 5
    assert len(actions) >= min(replan_steps, horizon)
    rows = [row.tolist() for row in actions[:replan_steps]]
    assert all(isinstance(v, float) for row in rows for v in row)
    for k in ("server_timing", "policy_timing"):
        assert all(isinstance(v, float) for v in out[k].values()), out[k]
    assert "infer_ms" in out["server_timing"]
    if i > 0:
        assert "prev_total_ms" in out["server_timing"]
    if mode == "echo":
        np.testing.assert_allclose(actions, expected_echo(obs), rtol=0, atol=1e-5)
    if i == 0:
        first_obs, first_actions = obs, actions
        if dump is not None:
            from PIL import Image

            dump.mkdir(parents=True, exist_ok=True)
            for cam, key in zip(meta["cameras"], meta["image_keys"]):
                Image.fromarray(obs[key]).save(dump / f"{cam}.png")
            (dump / "obs.json").write_text(
                json.dumps(
                    {
                        "state": [float(v) for v in obs["observation/state"]],
                        "prompt": obs["prompt"],
                        "actions": actions.astype(np.float64).tolist(),
                    }
                )
            )

# The same observation again gives the same actions (no state leaks between requests).
again = client.infer(first_obs)["actions"]
np.testing.assert_array_equal(again, first_actions)

# ALOHA-style use: ActionChunkBroker slices every array along axis 0.
broker = action_chunk_broker.ActionChunkBroker(client, action_horizon=horizon)
obs = libero_obs(0)
for step in range(horizon + 2):
    out = broker.infer(obs)
    assert out["actions"].shape == (action_dim,), out["actions"].shape
broker.reset()
client.reset()  # sends nothing

# A malformed request: openpi's error behaviour (text frame → RuntimeError, then the socket closes).
bad = libero_obs(0)
del bad["observation/state"]
try:
    client.infer(bad)
    raise AssertionError("a request without observation/state was answered")
except RuntimeError as e:
    msg = str(e)
    assert msg.startswith("Error in inference server:"), msg
    assert "observation/state" in msg, msg
bad_shape = libero_obs(0)
bad_shape["observation/image"] = bad_shape["observation/image"][:, :, :2]
try:
    wcp.WebsocketClientPolicy(host=host, port=port).infer(bad_shape)
    raise AssertionError("a 2-channel image was answered")
except RuntimeError as e:
    assert "observation/image" in str(e), str(e)

# An observation over the server's message limit (8 MiB by default): refused unread, with the
# reason in the error frame, then close 1009.
huge = libero_obs(0)
huge["observation/image"] = np.zeros((1800, 1800, 3), dtype=np.uint8)  # 9.7 MB
try:
    wcp.WebsocketClientPolicy(host=host, port=port).infer(huge)
    raise AssertionError("a 9.7 MB observation was answered")
except RuntimeError as e:
    assert "over this server's limit of 8388608 bytes" in str(e), str(e)
    assert "--max-message-mib" in str(e), str(e)

# A fresh client still gets served.
client2 = wcp.WebsocketClientPolicy(host=host, port=port)
out = client2.infer(libero_obs(1))
assert out["actions"].shape == (horizon, action_dim)

lat = np.array(latencies[1:])
print(
    json.dumps(
        {
            "ok": True,
            "metadata": meta,
            "requests": len(latencies) + 1 + 1 + 2 + 1,
            "latency_ms": {
                "median": float(np.median(lat)),
                "p90": float(np.percentile(lat, 90)),
                "min": float(lat.min()),
            },
        }
    )
)
