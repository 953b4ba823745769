#!/usr/bin/env python3
"""Generate tests/fixtures/fastwam/training_loss_bf16.{safetensors,json}: the FastWAM reference's
own training step in bf16, the way its trainer runs it (`mixed_precision: bf16`: the model built
in torch.bfloat16 by `create_fastwam(model_dtype=bf16)`, `training_loss` under
`accelerator.autocast()`, i.e. torch.autocast(bf16) on this device, then `backward`), at the
tiny fixture config with the weights and every input/draw of `training_loss.safetensors`.

It also re-runs the same call in float32 and checks it reproduces `training_loss.safetensors`
(so the set-up is the fixture's), then records the reference's own bf16-vs-f32 gap of the loss
and of every gradient in the JSON: the tolerance of our bf16 parity test is stated relative to it.

Usage (torch CPU, einops, safetensors, numpy; the reference at commit 45d8e14 unpacked at REF):

    python3 -m venv .venv-ref && .venv-ref/bin/pip install torch einops safetensors numpy
    git -C <FastWAM mirror> archive 45d8e14 | tar -x -C /tmp/fastwam_ref
    .venv-ref/bin/python scripts/gen_bf16_training_loss.py --ref /tmp/fastwam_ref

Deterministic: two runs write identical files.
"""

import argparse
import json
import logging
import sys
import types
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

FIX = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "fastwam"


def import_reference(ref: Path):
    """Import FastWAM's model classes without its training-only dependencies (rich, hydra,
    transformers, PIL): only the logger and the pretrained loader are stubbed; the model code
    is the reference's own."""
    sys.path.insert(0, str(ref / "src"))
    lc = types.ModuleType("fastwam.utils.logging_config")
    lc.get_logger = logging.getLogger
    utils = types.ModuleType("fastwam.utils")
    utils.__path__ = []
    sys.modules["fastwam.utils"] = utils
    sys.modules["fastwam.utils.logging_config"] = lc
    loader = types.ModuleType("fastwam.models.wan22.helpers.loader")
    loader.load_wan22_ti2v_5b_components = None  # pretrained loading is not used here
    sys.modules["fastwam.models.wan22.helpers.loader"] = loader
    try:
        import PIL.Image  # noqa: F401
    except ImportError:
        pil = types.ModuleType("PIL")
        pil.Image = types.ModuleType("PIL.Image")
        sys.modules["PIL"] = pil
        sys.modules["PIL.Image"] = pil.Image
    from fastwam.models.wan22.action_dit import ActionDiT
    from fastwam.models.wan22.fastwam import FastWAM
    from fastwam.models.wan22.mot import MoT
    from fastwam.models.wan22.wan_video_dit import WanVideoDiT

    return FastWAM, WanVideoDiT, ActionDiT, MoT


def build(classes, cfg, weights, dtype):
    FastWAM, WanVideoDiT, ActionDiT, MoT = classes
    video = WanVideoDiT(**cfg["video_dit_config"])
    action = ActionDiT(**cfg["action_dit_config"])
    mot = MoT(mixtures={"video": video, "action": action}, mot_checkpoint_mixed_attn=False)
    s = cfg["schedulers_and_loss"]
    vae = torch.nn.Module()  # bypassed: only its temporal factor is read by the video loss
    vae.temporal_downsample_factor = 4
    model = FastWAM(
        video_expert=video,
        action_expert=action,
        mot=mot,
        vae=vae,
        text_dim=cfg["video_dit_config"]["text_dim"],
        proprio_dim=cfg["proprio_dim"],
        device="cpu",
        torch_dtype=torch.float32,
        **s,
    )
    mot_sd = {k[len("mot."):]: v for k, v in weights.items() if k.startswith("mot.")}
    pe_sd = {k[len("proprio_encoder."):]: v for k, v in weights.items() if k.startswith("proprio_encoder.")}
    model.mot.load_state_dict(mot_sd, strict=True)
    model.proprio_encoder.load_state_dict(pe_sd, strict=True)
    # the reference builds the model in the training dtype (create_fastwam(model_dtype=...))
    model.to(dtype=dtype)
    model.torch_dtype = dtype
    # trainer train mode
    model.eval()
    model.dit.train()
    model.proprio_encoder.train()
    return model


def named_trainables(model):
    out = [("mot." + k, p) for k, p in model.mot.named_parameters()]
    out += [("proprio_encoder." + k, p) for k, p in model.proprio_encoder.named_parameters()]
    return out


def run(model, inp, dtype, autocast):
    """FastWAM.training_loss(sample) + backward with the fixture's draws."""
    clean = inp["input.clean_latents"]
    model._encode_video_latents = lambda video, tiled=False: clean.to(dtype)
    noises = [inp["input.noise_video"], inp["input.noise_action"]]
    us = [inp["input.u_video"], inp["input.u_action"]]
    real_randn_like, real_rand = torch.randn_like, torch.rand

    def randn_like(x, *a, **k):
        n = noises.pop(0)
        assert tuple(n.shape) == tuple(x.shape)
        return n.to(dtype=x.dtype)

    def rand(*a, **k):
        u = us.pop(0)
        return u.to(dtype=k.get("dtype", torch.float32))

    b, _, f = clean.shape[:3]
    sample = {
        "video": torch.zeros(b, 3, 4 * (f - 1) + 1, clean.shape[3] * 16, clean.shape[4] * 16),
        "context": inp["input.context"],
        "context_mask": inp["input.context_mask"].bool(),
        "proprio": inp["input.proprio"],
        "action": inp["input.action"],
        "action_is_pad": inp["input.action_is_pad"].bool(),
        "image_is_pad": inp["input.image_is_pad"].bool(),
    }
    model.zero_grad(set_to_none=True)
    torch.randn_like, torch.rand = randn_like, rand
    try:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            loss, loss_dict = model.training_loss(sample)
        loss.backward()
    finally:
        torch.randn_like, torch.rand = real_randn_like, real_rand
    assert not noises and not us
    grads = {"grad." + k: p.grad.detach().clone() for k, p in named_trainables(model)}
    return loss.detach(), loss_dict, grads


def gap(a, b):
    """max |a − b| and ‖a − b‖ / ‖b‖ (in float64)."""
    a, b = a.double(), b.double()
    d = (a - b).abs().max().item()
    r = ((a - b).norm() / b.norm().clamp(min=1e-30)).item()
    return d, r


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--ref", required=True, type=Path, help="the reference source tree (45d8e14)")
    args = ap.parse_args()
    torch.manual_seed(0)
    torch.use_deterministic_algorithms(True)
    classes = import_reference(args.ref)
    cfg = json.loads((FIX / "training_loss.json").read_text())
    weights = load_file(str(FIX / "fastwam_weights.safetensors"))
    fx = load_file(str(FIX / "training_loss.safetensors"))
    inp = {k: v for k, v in fx.items() if k.startswith("input.")}

    # 1. f32 as the fixture: must reproduce training_loss.safetensors
    m32 = build(classes, cfg, weights, torch.float32)
    l32, d32, g32 = run(m32, inp, torch.float32, autocast=False)
    repro = max(
        [gap(l32, fx["output.loss_total"])[0]]
        + [gap(g32[k], fx[k])[0] for k in g32]
    )
    assert repro < 1e-5, f"the f32 set-up does not reproduce training_loss.safetensors: {repro}"

    # 2. bf16 the way the trainer runs it: bf16 model + bf16 autocast
    m16 = build(classes, cfg, weights, torch.bfloat16)
    l16, d16, g16 = run(m16, inp, torch.bfloat16, autocast=True)

    out = {
        "output.loss_total": l16.float().reshape(()),
        "output.loss_video": torch.tensor(d16["loss_video"], dtype=torch.float32),
        "output.loss_action": torch.tensor(d16["loss_action"], dtype=torch.float32),
    }
    tensors = {
        "output.loss_total": {"shape": [], "dtype": str(l16.dtype).replace("torch.", ""),
                              "meaning": "λ_v·L_video + λ_a·L_action of the bf16 step (stored as f32)"},
        "output.loss_video": {"shape": [], "dtype": "float32", "meaning": "loss_dict['loss_video']"},
        "output.loss_action": {"shape": [], "dtype": "float32", "meaning": "loss_dict['loss_action']"},
    }
    per = {}
    all_d, all_n, all_ref = 0.0, 0.0, 0.0
    for k in sorted(g16):
        g = g16[k]
        assert g.dtype == torch.bfloat16, (k, g.dtype)
        out[k] = g.contiguous()
        d, r = gap(g, g32[k])
        per[k] = {"max_abs": d, "rel_l2": r}
        all_d = max(all_d, d)
        all_n += (g.double() - g32[k].double()).pow(2).sum().item()
        all_ref += g32[k].double().pow(2).sum().item()
    tensors["grad.<param>"] = {
        "shape": "the parameter's", "dtype": "bfloat16",
        "meaning": "the .grad of every trainable parameter after loss_total.backward() (bf16, as the bf16 model holds it)",
    }
    lgap = {
        "loss_total": abs(l16.double().item() - l32.double().item()),
        "loss_video": abs(d16["loss_video"] - d32["loss_video"]),
        "loss_action": abs(d16["loss_action"] - d32["loss_action"]),
    }
    meta = {
        "fixture": "training_loss_bf16",
        "reference_repo": "github.com/yuantianyuan01/FastWAM",
        "reference_commit": cfg["reference_commit"],
        "torch_version": torch.__version__,
        "device": "cpu",
        "inputs": "every input.* and the weights of training_loss.safetensors / fastwam_weights.safetensors (not repeated here)",
        "call": (
            "the reference's mixed_precision: bf16 recipe: the model (MoT + proprio_encoder) cast to "
            "torch.bfloat16 after loading the fixture weights (create_fastwam(model_dtype=bf16)), "
            "FastWAM.training_loss(sample) under torch.autocast('cpu', dtype=torch.bfloat16) (what "
            "accelerator.autocast() enters on this device), then loss_total.backward(). Draws and "
            "VAE bypass as in training_loss.json (noise cast to the latents' dtype by randn_like)."
        ),
        "f32_reproduces_training_loss": repro,
        "tensors": tensors,
        "reference_bf16_vs_f32_gap": {
            "what": "the reference's own bf16 step against its f32 step (training_loss.safetensors)",
            "loss_abs": lgap,
            "grad_max_abs": all_d,
            "grad_rel_l2_global": (all_n / all_ref) ** 0.5,
            "grad_rel_l2_max_param": max(v["rel_l2"] for v in per.values()),
            "per_param": per,
        },
    }
    save_file(out, str(FIX / "training_loss_bf16.safetensors"))
    (FIX / "training_loss_bf16.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"f32 reproduces the fixture to {repro:.2e}")
    print(f"reference bf16 vs f32: loss |Δ| {lgap['loss_total']:.3e}, grad rel L2 (global) "
          f"{meta['reference_bf16_vs_f32_gap']['grad_rel_l2_global']:.3e}, max abs {all_d:.3e}")


if __name__ == "__main__":
    main()
