#!/usr/bin/env python3
"""Closed-loop evaluation of a running `robust-wam serve` in the MetaWorld simulator.

The harness is an ordinary openpi client: it talks to the server with the stock
`openpi_client.websocket_client_policy.WebsocketClientPolicy` (the same client openpi's LIBERO
example uses), renders MetaWorld 3.1.1 (MuJoCo 3.3.0) headless the way the committed MetaWorld
datasets were rendered (shared/datasets/README.md, "Reproducing the simulator side"), executes
the returned action chunks, and reports the success rate per task and condition.

    make metaworld-venv
    robust-wam serve --checkpoint EXPORT --port 8765 &
    MUJOCO_GL=egl .venv-metaworld/bin/python scripts/eval_metaworld.py --port 8765 --out runs/mw_eval

Conventions (each checked against the dataset's reference frames, see docs/eval.md):
- the environment of episode e of a task is `metaworld.MT1(task, seed=--seed)` with
  `set_task(train_tasks[(--task-offset + e) % 50])`; the datasets used seed 0 and train tasks
  0, 1, 2 (so with the defaults episodes 0-2 start from the dataset's own layouts);
- camera `observation.images.corner` <- MetaWorld camera `corner`, rows flipped (it renders upside
  down); `observation.images.gripper` <- camera `gripperPOV`, as rendered; both rendered at
  --render-size (96) with `mujoco.Renderer` and resized to --image-size (64) with PIL bilinear;
- state = the first 18 entries of the 39-D observation; actions = 4-D, clipped to [-1, 1];
- an episode ends at the first `info["success"]` or after --max-steps steps.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import dataclass, field

# Headless rendering: EGL unless the caller chose (MUJOCO_GL=osmesa is the slower fallback).
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

TASK_TEXT = {
    "reach-v3": "reach the goal position with the gripper",
    "push-v3": "push the puck to the goal",
    "pick-place-v3": "pick up the puck and place it at the goal",
}

# Dataset camera key -> (MetaWorld camera, flip rows?)
CAMERAS = {
    "observation.images.corner": ("corner", True),
    "observation.images.gripper": ("gripperPOV", False),
}

STATE_DIM = 18
ACTION_DIM = 4
FPS = 20
NUM_TRAIN_TASKS = 50  # MT1 builds 50 train tasks (object/goal layouts) per environment

VENV_HINT = (
    "run `make metaworld-venv` (creates .venv-metaworld with metaworld==3.1.1, mujoco==3.3.0, "
    "openpi-client==0.1.2) and start this script with .venv-metaworld/bin/python; headless "
    "rendering needs the Debian packages libegl1 libosmesa6 libgl1"
)


# --------------------------------------------------------------------------------------------
# Perturbations. Each is a small function of (env or image, rng, severity 1..5). Model-side ones
# change the MuJoCo model in place; `ModelSnapshot` restores it before every episode.
# --------------------------------------------------------------------------------------------


def perturb_lighting(env, rng, s):
    """Scene lights: each light's diffuse × a factor in [1 − 0.12·s, 1 + 0.12·s] (drawn once
    for all lights: darker or brighter) and tinted by a random colour (each channel × 1 − α·u,
    u ~ U(0, 1), α = 0.1·s); the headlight's diffuse and ambient get the same factor and tint."""
    m = env.model
    factor = 1.0 + rng.uniform(-1.0, 1.0) * 0.12 * s
    tint = 1.0 - 0.1 * s * rng.uniform(0.0, 1.0, size=3)
    m.light_diffuse[:] = m.light_diffuse * factor * tint
    m.vis.headlight.diffuse[:] = m.vis.headlight.diffuse * factor * tint
    m.vis.headlight.ambient[:] = m.vis.headlight.ambient * factor * tint
    return {"factor": float(factor), "tint": tint.round(4).tolist()}


def perturb_table_color(env, rng, s):
    """Table and floor colour: the RGB of the materials `table_wood` and `basic_floor` (which
    multiply their textures) move from white towards a random colour c ~ U(0.2, 1)^3 by α = 0.15·s."""
    m = env.model
    out = {}
    for name in ("table_wood", "basic_floor"):
        mid = m.material(name).id
        c = rng.uniform(0.2, 1.0, size=3)
        a = min(1.0, 0.15 * s)
        m.mat_rgba[mid, :3] = (1 - a) * m.mat_rgba[mid, :3] + a * c
        out[name] = m.mat_rgba[mid, :3].round(4).tolist()
    return out


def _quat_mul(a, b):
    import numpy as np

    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def perturb_camera(env, rng, s):
    """Camera pose jitter, both cameras: position moved by 0.01·s m in a random direction
    (`model.cam_pos`, in the camera's parent frame) and orientation rotated by 1.5·s degrees about
    a random axis (`model.cam_quat`)."""
    import numpy as np

    m = env.model
    out = {}
    for cam, _ in CAMERAS.values():
        cid = m.camera(cam).id
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        m.cam_pos[cid] = m.cam_pos[cid] + 0.01 * s * d
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        ang = np.deg2rad(1.5 * s)
        q = np.concatenate([[np.cos(ang / 2)], np.sin(ang / 2) * axis])
        m.cam_quat[cid] = _quat_mul(m.cam_quat[cid], q)
        m.cam_quat[cid] /= np.linalg.norm(m.cam_quat[cid])
        out[cam] = {"dpos_m": (0.01 * s * d).round(4).tolist(), "rot_deg": 1.5 * s}
    return out


def perturb_layout(env, rng, s):
    """Object layout: the task's reset vector (object and goal positions, `_last_rand_vec`) moves
    a fraction 0.2·s of the way to a point drawn uniformly from the task's own reset space
    (`_random_reset_space`); at s = 5 it is a fresh layout from MetaWorld's distribution."""
    import numpy as np

    space = env._random_reset_space
    nominal = np.asarray(env._last_rand_vec)
    a = min(1.0, 0.2 * s)
    for _ in range(1000):
        v = (1 - a) * nominal + a * rng.uniform(space.low, space.high)
        # push/pick-place's reset loops forever on a frozen vector whose object and goal are
        # closer than 0.15 m in xy (MetaWorld resamples there); draw again instead
        if len(v) != 6 or np.linalg.norm(v[:2] - v[3:5]) >= 0.15:
            break
    else:
        raise RuntimeError("perturb_layout: no layout with object and goal 0.15 m apart in 1000 draws")
    env._last_rand_vec = v
    return {"rand_vec": v.round(4).tolist()}


def perturb_hand_init(env, rng, s):
    """Initial hand position: `hand_init_pos` (where reset drives the mocap) moved by 0.02·s m
    in a random direction (x, y, z), clipped to the mocap bounds."""
    import numpy as np

    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    p = np.clip(np.asarray(env.hand_init_pos) + 0.02 * s * d, env.mocap_low, env.mocap_high)
    env.hand_init_pos = p
    return {"hand_init_pos": p.round(4).tolist()}


def perturb_image_noise(img, rng, s):
    """Image noise: adds N(0, (6·s)²) per channel and pixel to the uint8 image sent to the
    server (after resizing), rounded and clipped to 0..255 (as `robust-wam eval`'s
    gaussian_noise)."""
    import numpy as np

    noisy = img.astype(np.float32) + rng.normal(0.0, 6.0 * s, size=img.shape)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


MODEL_PERTURBATIONS = {  # applied before reset
    "lighting": perturb_lighting,
    "table_color": perturb_table_color,
    "camera": perturb_camera,
    "layout": perturb_layout,
    "hand_init": perturb_hand_init,
}
IMAGE_PERTURBATIONS = {"image_noise": perturb_image_noise}
KINDS = ["ind", *MODEL_PERTURBATIONS, *IMAGE_PERTURBATIONS]
DEFAULT_CONDITIONS = "ind,lighting:3,table_color:3,camera:3,layout:3,hand_init:3,image_noise:3"


class ModelSnapshot:
    """The model fields and env attributes the perturbations touch, restored before each episode."""

    FIELDS = ("light_diffuse", "mat_rgba", "cam_pos", "cam_quat")

    def __init__(self, env):
        import numpy as np

        m = env.model
        self.arrays = {f: np.copy(getattr(m, f)) for f in self.FIELDS}
        self.head = (np.copy(m.vis.headlight.diffuse), np.copy(m.vis.headlight.ambient))
        self.hand_init_pos = np.copy(env.hand_init_pos)

    def restore(self, env, rand_vec):
        import numpy as np

        m = env.model
        for f, v in self.arrays.items():
            getattr(m, f)[:] = v
        m.vis.headlight.diffuse[:] = self.head[0]
        m.vis.headlight.ambient[:] = self.head[1]
        env.hand_init_pos = np.copy(self.hand_init_pos)
        env._last_rand_vec = np.copy(rand_vec)


@dataclass
class Condition:
    kind: str
    severity: int

    @property
    def name(self):
        return "ind" if self.kind == "ind" else f"{self.kind}:{self.severity}"


def parse_conditions(text):
    out = []
    for tok in [t.strip() for t in text.split(",") if t.strip()]:
        kind, _, sev = tok.partition(":")
        if kind not in KINDS:
            raise SystemExit(f"error: --conditions: unknown condition `{kind}` in `{tok}`; "
                             f"known: {', '.join(KINDS)} (e.g. --conditions ind,lighting:3)")
        if kind == "ind":
            if sev:
                raise SystemExit(f"error: --conditions: `ind` takes no severity (got `{tok}`)")
            out.append(Condition("ind", 0))
            continue
        try:
            s = int(sev) if sev else 3
        except ValueError:
            s = -1
        if not 1 <= s <= 5:
            raise SystemExit(f"error: --conditions: severity of `{tok}` must be an integer 1..5 "
                             f"(e.g. {kind}:3)")
        out.append(Condition(kind, s))
    if not out:
        raise SystemExit("error: --conditions is empty; e.g. --conditions ind,lighting:3")
    names = [c.name for c in out]
    if len(set(names)) != len(names):
        raise SystemExit(f"error: --conditions lists a condition twice: {names}")
    return out


def episode_rng(seed, task, cond, episode):
    """A numpy Generator seeded by SHA-256 of seed/task/condition/episode: the same perturbation
    for every checkpoint evaluated with the same --seed."""
    import numpy as np

    h = hashlib.sha256(f"{seed}/{task}/{cond}/{episode}".encode()).digest()
    return np.random.default_rng(int.from_bytes(h[:8], "little"))


# --------------------------------------------------------------------------------------------
# Simulator
# --------------------------------------------------------------------------------------------


class TaskEnv:
    """One MetaWorld MT1 environment and a renderer for the dataset's cameras."""

    def __init__(self, task, seed, render_size, image_size, cameras):
        import metaworld
        import mujoco

        self.task = task
        self.mt1 = metaworld.MT1(task, seed=seed)
        self.env = self.mt1.train_classes[task]()
        self.env.set_task(self.mt1.train_tasks[0])
        self.snapshot = ModelSnapshot(self.env)
        self.render_size = render_size
        self.image_size = image_size
        self.cameras = cameras
        try:
            self.renderer = mujoco.Renderer(self.env.model, render_size, render_size)
        except Exception as e:  # noqa: BLE001 - the GL backends raise many kinds
            raise SystemExit(
                f"error: could not open a headless MuJoCo renderer (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): "
                f"{type(e).__name__}: {e}\nInstall libegl1 libosmesa6 libgl1 (apt-get install -y "
                "libegl1 libosmesa6 libgl1), or try MUJOCO_GL=osmesa") from e

    def close(self):
        self.renderer.close()

    def expert(self):
        from metaworld.policies import ENV_POLICY_MAP

        return ENV_POLICY_MAP[self.task]()

    def set_layout(self, index):
        self.env.set_task(self.mt1.train_tasks[index % len(self.mt1.train_tasks)])
        return self.env._last_rand_vec.copy()

    def render(self):
        import numpy as np
        from PIL import Image

        out = {}
        for key in self.cameras:
            cam, flip = CAMERAS[key]
            self.renderer.update_scene(self.env.data, camera=cam)
            img = self.renderer.render()
            if flip:
                img = img[::-1]
            if self.image_size != self.render_size:
                img = np.asarray(Image.fromarray(img).resize((self.image_size, self.image_size),
                                                             Image.BILINEAR))
            out[key] = np.ascontiguousarray(img)
        return out


@dataclass
class EpisodeResult:
    task: str
    condition: str
    episode: int
    train_task: int
    success: bool
    length: int
    queries: int
    seconds: float
    infer_ms_mean: float
    perturbation: dict = field(default_factory=dict)
    first_success_step: int | None = None
    hand_start: list = field(default_factory=list)  # state[0:3] after reset, m
    hand_end: list = field(default_factory=list)
    action_abs_mean: float = 0.0  # mean |a| of the executed (clipped) actions
    clipped_frac: float = 0.0  # fraction of action values the clip to [-1, 1] changed


def save_first_frames(out, task, cond, imgs):
    """OUT/frames/TASK__CONDITION.png: the first observation of episode 0, cameras side by side."""
    import numpy as np
    from PIL import Image

    os.makedirs(os.path.join(out, "frames"), exist_ok=True)
    row = np.concatenate([imgs[k] for k in sorted(imgs)], axis=1)
    Image.fromarray(row).save(os.path.join(out, "frames", f"{task}__{cond.replace(':', '_s')}.png"))


def run_episode(client, meta, tenv, cond, episode, args):
    import numpy as np

    env = tenv.env
    layout = (args.task_offset + episode) % NUM_TRAIN_TASKS
    rand_vec = tenv.set_layout(layout)
    tenv.snapshot.restore(env, rand_vec)
    rng = episode_rng(args.seed, tenv.task, cond.name, episode)
    info_p = {}
    if cond.kind in MODEL_PERTURBATIONS:
        info_p = MODEL_PERTURBATIONS[cond.kind](env, rng, cond.severity)
    obs, _ = env.reset(seed=args.seed * 1000 + episode)
    hand_start = obs[:3].round(4).tolist()
    executed, clipped = [], 0

    image_keys = meta["image_keys"]
    state_keys = meta["state_keys"]
    prompt = TASK_TEXT[tenv.task]
    expert = tenv.expert() if client is None else None
    chunk = []
    queries = 0
    infer_ms = []
    success = False
    first_success = None
    t0 = time.perf_counter()
    steps = 0
    for t in range(args.max_steps):
        if not chunk:
            if client is None and not (queries == 0 and episode == 0 and args.save_frames):
                # the expert reads the 39-D observation only: skip the (software-GL, ~0.1-0.2 s) renders
                actions = np.asarray([expert.get_action(obs)], dtype=np.float32)
                queries += 1
                chunk = list(actions)
                imgs = None
        if not chunk:
            imgs = tenv.render()
            if cond.kind in IMAGE_PERTURBATIONS:
                imgs = {k: IMAGE_PERTURBATIONS[cond.kind](v, rng, cond.severity) for k, v in imgs.items()}
            if queries == 0 and episode == 0 and args.save_frames:
                save_first_frames(args.out, tenv.task, cond.name, imgs)
            request = {image_keys[i]: imgs[cam] for i, cam in enumerate(tenv.cameras)}
            request[state_keys[0]] = np.asarray(obs[:STATE_DIM], dtype=np.float32)
            request[meta["prompt_key"]] = prompt
            t_q = time.perf_counter()
            if client is None:  # --policy expert: MetaWorld's scripted expert on the full 39-D obs
                actions = np.asarray([expert.get_action(obs)], dtype=np.float32)
            else:
                actions = np.asarray(client.infer(request)["actions"], dtype=np.float32)
            infer_ms.append((time.perf_counter() - t_q) * 1e3)
            queries += 1
            if actions.ndim != 2 or actions.shape[1] != ACTION_DIM:
                raise SystemExit(f"error: the server answered actions of shape {actions.shape}; "
                                 f"MetaWorld needs [L, {ACTION_DIM}]")
            if not np.isfinite(actions).all():
                raise SystemExit("error: the server answered non-finite actions")
            n = actions.shape[0] if args.replan is None else min(args.replan, actions.shape[0])
            chunk = list(actions[:n])
        raw = chunk.pop(0)
        a = np.clip(raw, -1.0, 1.0)
        clipped += int(np.sum(a != raw))
        executed.append(np.abs(a))
        obs, _r, _term, trunc, info = env.step(a)
        steps = t + 1
        if info.get("success", 0.0) > 0.5:
            success = True
            first_success = steps
            break
        if trunc:
            break
    return EpisodeResult(
        task=tenv.task, condition=cond.name, episode=episode, train_task=layout, success=success,
        length=steps, queries=queries, seconds=time.perf_counter() - t0,
        infer_ms_mean=float(np.mean(infer_ms)) if infer_ms else 0.0,
        perturbation=info_p, first_success_step=first_success, hand_start=hand_start,
        hand_end=obs[:3].round(4).tolist(), action_abs_mean=float(np.mean(executed)),
        clipped_frac=clipped / (ACTION_DIM * max(1, len(executed))))


# --------------------------------------------------------------------------------------------
# Reports
# --------------------------------------------------------------------------------------------


def summary_table(results, tasks, conditions):
    def cell(rs):
        if not rs:
            return "–"
        sr = sum(r.success for r in rs) / len(rs)
        ln = sum(r.length for r in rs) / len(rs)
        return f"{100 * sr:.0f} % (len {ln:.0f})"

    lines = ["| condition | " + " | ".join(tasks) + " | mean |",
             "|---" * (len(tasks) + 2) + "|"]
    for c in conditions:
        row = [cell([r for r in results if r.task == t and r.condition == c.name]) for t in tasks]
        row.append(cell([r for r in results if r.condition == c.name]))
        lines.append(f"| {c.name} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(
        description="Closed-loop MetaWorld evaluation of a running `robust-wam serve` through the "
        "stock openpi-client. Success rate and mean episode length per task × condition.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="conditions: ind, or KIND:SEVERITY (1..5) with KIND one of "
        + ", ".join(KINDS[1:]) + f"\ndefault: {DEFAULT_CONDITIONS}\n"
        + "".join(f"  {k}: {' '.join(f.__doc__.split())}\n"
                  for k, f in {**MODEL_PERTURBATIONS, **IMAGE_PERTURBATIONS}.items()) + "\n"
        "example:\n  robust-wam serve --checkpoint runs/x/export --port 8765 &\n"
        "  .venv-metaworld/bin/python scripts/eval_metaworld.py --port 8765 --episodes 2 --out runs/mw_eval\n")
    p.add_argument("--policy", choices=["server", "expert"], default="server",
                   help="server (default): query the robust-wam server; expert: no server, MetaWorld's "
                   "scripted expert (which sees the full 39-D observation) acts every step — a check "
                   "of the harness, its success detection and that every perturbation stays solvable")
    p.add_argument("--host", default="127.0.0.1", help="server host (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="server port (default 8000)")
    p.add_argument("--api-key", default=os.environ.get("ROBUST_WAM_API_KEY"),
                   help="the server's --api-key (default: $ROBUST_WAM_API_KEY)")
    p.add_argument("--tasks", default="reach-v3,push-v3,pick-place-v3",
                   help="comma-separated MetaWorld tasks (default: reach-v3,push-v3,pick-place-v3)")
    p.add_argument("--conditions", default=DEFAULT_CONDITIONS, help="comma-separated conditions (below)")
    p.add_argument("--episodes", type=int, default=5, help="episodes per task and condition (default 5)")
    p.add_argument("--seed", type=int, default=0,
                   help="MT1 seed (the datasets used 0) and seed of the perturbations (default 0)")
    p.add_argument("--task-offset", type=int, default=0,
                   help="episode e uses MT1 train task (offset + e) %% 50 (default 0: the datasets' "
                   "episodes used train tasks 0, 1, 2)")
    p.add_argument("--out", required=True, help="output directory (created): results.json, summary.md")
    p.add_argument("--max-steps", type=int, default=120, help="steps per episode at most (default 120, as the datasets)")
    p.add_argument("--replan", type=int, default=None,
                   help="execute the first N actions of each chunk, then query again (default: the whole chunk)")
    p.add_argument("--image-size", type=int, default=64,
                   help="side of the images sent (default 64: mw-v30-image; 96 for the video sets)")
    p.add_argument("--save-frames", action="store_true",
                   help="write the first observation of episode 0 of every task × condition to OUT/frames/")
    p.add_argument("--render-size", type=int, default=96,
                   help="side MetaWorld renders at before the bilinear resize (default 96, as the datasets)")
    args = p.parse_args(argv)

    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    for t in tasks:
        if t not in TASK_TEXT:
            raise SystemExit(f"error: --tasks: unknown task `{t}`; known: {', '.join(TASK_TEXT)}")
    conditions = parse_conditions(args.conditions)
    for flag, v, lo in [("--episodes", args.episodes, 1), ("--max-steps", args.max_steps, 1),
                        ("--image-size", args.image_size, 8), ("--render-size", args.render_size, 8)]:
        if v < lo:
            raise SystemExit(f"error: {flag} must be at least {lo}, got {v}")
    if args.replan is not None and args.replan < 1:
        raise SystemExit(f"error: --replan must be at least 1, got {args.replan}")

    try:
        import numpy as np  # noqa: F401
        import metaworld  # noqa: F401
        import mujoco
        from openpi_client import websocket_client_policy
    except ImportError as e:
        raise SystemExit(f"error: {e}. {VENV_HINT}") from e
    if not (metaworld_version() == "3.1.1" and mujoco.__version__ == "3.3.0"):
        print(f"warning: metaworld {metaworld_version()} / mujoco {mujoco.__version__}; the datasets "
              "were rendered with metaworld 3.1.1 / mujoco 3.3.0 (make metaworld-venv)", file=sys.stderr)

    uri = f"ws://{args.host}:{args.port}"
    if args.policy == "expert":
        client = None
        meta = {"server": "none", "model": "metaworld scripted expert", "checkpoint": "expert",
                "cameras": list(CAMERAS), "image_keys": ["observation/image", "observation/wrist_image"],
                "state_keys": ["observation/state"], "prompt_key": "prompt", "state_dim": STATE_DIM,
                "action_dim": ACTION_DIM, "action_horizon": 1}
    else:
        client, meta = connect(args, uri, websocket_client_policy)
    cameras = list(meta.get("cameras", []))
    run_all(args, client, meta, cameras, tasks, conditions, uri)


def connect(args, uri, websocket_client_policy):
    try:
        client = websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port,
                                                               api_key=args.api_key)
    except Exception as e:  # noqa: BLE001 - refused, reset, handshake errors
        raise SystemExit(
            f"error: no robust-wam server at {uri} (--host {args.host} --port {args.port}): "
            f"{type(e).__name__}: {e}\nStart one first, e.g.\n  robust-wam serve --checkpoint "
            f"EXPORT_DIR --port {args.port}\n(docs/serve.md), then rerun this script.") from e
    meta = client.get_server_metadata()
    cameras = list(meta.get("cameras", []))
    print(f"server {uri}: {meta.get('server')} {meta.get('model')} {meta.get('checkpoint')!r}, cameras "
          f"{cameras} <- {meta.get('image_keys')}, state[{meta.get('state_dim')}] <- "
          f"{meta.get('state_keys')}, actions [{meta.get('action_horizon')}, {meta.get('action_dim')}], "
          f"model image size {meta.get('image_size')}")
    unknown = [c for c in cameras if c not in CAMERAS]
    if unknown or not cameras:
        raise SystemExit(f"error: the served policy's cameras {cameras} are not MetaWorld dataset "
                         f"cameras ({', '.join(CAMERAS)}); serve a checkpoint trained on a MetaWorld set")
    if meta.get("state_dim") != STATE_DIM or meta.get("action_dim") != ACTION_DIM:
        raise SystemExit(f"error: the served policy has state_dim {meta.get('state_dim')} and action_dim "
                         f"{meta.get('action_dim')}; MetaWorld's dataset convention is {STATE_DIM} and {ACTION_DIM}")
    if len(meta.get("state_keys", [])) != 1:
        raise SystemExit(f"error: the server maps the state from {meta.get('state_keys')}; this harness "
                         "sends the 18-D state under one key (serve with the default --state-key)")
    return client, meta


def run_all(args, client, meta, cameras, tasks, conditions, uri):

    os.makedirs(args.out, exist_ok=True)
    results = []
    total = len(tasks) * len(conditions) * args.episodes
    done = 0
    t_all = time.perf_counter()
    for task in tasks:
        t_env = time.perf_counter()
        tenv = TaskEnv(task, args.seed, args.render_size, args.image_size, cameras)
        print(f"[{task}] environment ready in {time.perf_counter() - t_env:.1f} s", flush=True)
        for cond in conditions:
            for ep in range(args.episodes):
                try:
                    r = run_episode(client, meta, tenv, cond, ep, args)
                except RuntimeError as e:
                    raise SystemExit(f"error: the server refused a request: {e}") from e
                results.append(r)
                done += 1
                print(f"[{done}/{total}] {task} {cond.name} ep {ep} (layout {r.train_task}): "
                      f"{'SUCCESS' if r.success else 'fail'} after {r.length} steps, {r.queries} "
                      f"queries ({r.infer_ms_mean:.0f} ms each), {r.seconds:.1f} s; hand moved "
                      f"{hand_moved(r):.3f} m, mean |a| {r.action_abs_mean:.2f}, clipped {100 * r.clipped_frac:.0f} %",
                      flush=True)
                write_outputs(args, meta, tasks, conditions, results, time.perf_counter() - t_all)
        tenv.close()
    table = write_outputs(args, meta, tasks, conditions, results, time.perf_counter() - t_all)
    if client is not None:
        client._ws.close()  # openpi-client has no close(); a close frame, not a dropped socket
    print()
    print(table)
    print(f"\n{len(results)} episodes in {time.perf_counter() - t_all:.0f} s; written "
          f"{os.path.join(args.out, 'summary.md')} and {os.path.join(args.out, 'results.json')}")


def hand_moved(r):
    import numpy as np

    return float(np.linalg.norm(np.subtract(r.hand_end, r.hand_start)))


def metaworld_version():
    try:
        from importlib.metadata import version

        return version("metaworld")
    except Exception:  # noqa: BLE001
        return "unknown"


def write_outputs(args, meta, tasks, conditions, results, seconds):
    import mujoco

    table = summary_table(results, tasks, conditions)
    header = (f"# MetaWorld closed loop: {meta.get('checkpoint')}\n\n"
              f"success rate (mean episode length in steps), {args.episodes} episodes per cell, "
              f"max {args.max_steps} steps, replan {args.replan or 'whole chunk'}, seed {args.seed}\n\n")
    tmp = os.path.join(args.out, "summary.md.tmp")
    with open(tmp, "w") as f:
        f.write(header + table + "\n")
    os.replace(tmp, os.path.join(args.out, "summary.md"))
    doc = {
        "server": {k: meta.get(k) for k in ("server", "version", "model", "checkpoint", "cameras",
                                            "image_keys", "state_keys", "prompt_key", "action_horizon",
                                            "action_dim", "image_size", "seed")},
        "simulator": {"metaworld": metaworld_version(), "mujoco": mujoco.__version__,
                      "MUJOCO_GL": os.environ.get("MUJOCO_GL")},
        "args": {k: v for k, v in vars(args).items() if k != "api_key"},
        "tasks": tasks,
        "conditions": [c.name for c in conditions],
        "seconds": seconds,
        "summary": {
            c.name: {t: cell_stats([r for r in results if r.task == t and r.condition == c.name])
                     for t in tasks} | {"mean": cell_stats([r for r in results if r.condition == c.name])}
            for c in conditions},
        "episodes": [r.__dict__ for r in results],
    }
    tmp = os.path.join(args.out, "results.json.tmp")
    with open(tmp, "w") as f:
        json.dump(doc, f, indent=1)
    os.replace(tmp, os.path.join(args.out, "results.json"))
    return table


def cell_stats(rs):
    if not rs:
        return None
    return {"episodes": len(rs), "success_rate": sum(r.success for r in rs) / len(rs),
            "mean_length": sum(r.length for r in rs) / len(rs)}


if __name__ == "__main__":
    main()
