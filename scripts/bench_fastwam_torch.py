#!/usr/bin/env python3
"""PyTorch reference timing for FastWAM (what benches/fastwam.rs compares to).

Builds the reference's own classes from a FastWAM checkout (github.com/yuantianyuan01/FastWAM,
path given by --ref; nothing of it is copied here): `WanVideoDiT`, `ActionDiT`, `MoT` and
`FastWAM`, at the config and batch geometry of the --spec JSON that the Rust bench writes, with
random weights drawn like our `FastWam::random` (modulation N(0,1)/sqrt(D), matrices
N(0,1)/sqrt(fan_in), 1-D weights 1+0.2N, biases 0.05N), float32 on CPU, eager, no gradient
checkpointing (`mot_checkpoint_mixed_attn=False`, `use_gradient_checkpointing=False`: the same
work as our plain training step).

The frozen VAE is outside both timings, as in ours: `_encode_video_latents` /
`_encode_input_image_latents_tensor` return the given latents (the pixel tensor passed to
`training_loss` only satisfies its shape checks), and `vae.temporal_downsample_factor` is 4.

Times (1 warm-up, then --runs):
- training step: `model.training_loss(sample)` (its own randn/rand draws, the noising, the MoT
  forward, both losses with the pad masks) + `loss_total.backward()`, grads set to None before;
- sampler: `model.infer_action(..., num_inference_steps=10)` (B=1, video KV cache).
Wall and CPU time (time.process_time, all threads) per run. Peak RSS per phase: VmHWM after resetting it through /proc/self/clear_refs.

Prints ONE JSON line (or {"error": ...} with exit code 2 when the imports fail).

Run: FASTWAM_REF=/path/to/FastWAM FASTWAM_BENCH_PYTHON=python3 cargo bench --bench fastwam
"""
import argparse
import inspect
import json
import math
import os
import sys
import time


def status_mb(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def reset_peak():
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass
    return status_mb("VmRSS:")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", required=True, help="JSON written by benches/fastwam.rs")
    ap.add_argument("--ref", default=os.environ.get("FASTWAM_REF"), help="FastWAM checkout")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0)
    a = ap.parse_args()
    if not a.ref or not os.path.isdir(os.path.join(a.ref, "src", "fastwam")):
        print(json.dumps({"error": f"no FastWAM checkout at {a.ref!r} (expected src/fastwam/)"}))
        sys.exit(2)
    sys.path.insert(0, os.path.join(a.ref, "src"))
    try:
        import torch
        from fastwam.models.wan22.action_dit import ActionDiT
        from fastwam.models.wan22.fastwam import FastWAM
        from fastwam.models.wan22.mot import MoT
        from fastwam.models.wan22.wan_video_dit import WanVideoDiT
    except Exception as e:  # noqa: BLE001 - any import failure means "no reference"
        print(json.dumps({"error": f"reference not importable: {type(e).__name__}: {e}"}))
        sys.exit(2)
    import logging

    logging.disable(logging.WARNING)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    with open(a.spec) as f:
        spec = json.load(f)
    m = spec["model"]

    def ctor_args(cls, cfg):
        names = set(inspect.signature(cls.__init__).parameters) - {"self"}
        return {k: v for k, v in cfg.items() if k in names}

    vcfg = dict(m["video_dit_config"], use_gradient_checkpointing=False)
    vcfg.setdefault("action_group_causal_mask_mode", "group_diagonal")  # the reference's yaml
    acfg = dict(m["action_dit_config"], use_gradient_checkpointing=False)
    video = WanVideoDiT(**ctor_args(WanVideoDiT, vcfg))
    action = ActionDiT(**ctor_args(ActionDiT, acfg))
    mot = MoT(mixtures={"video": video, "action": action}, mot_checkpoint_mixed_attn=False)

    class LatentVae(torch.nn.Module):
        """Stands in for the frozen VAE (outside the timings, as in the Rust bench)."""

        temporal_downsample_factor = 4

    s = m["schedulers_and_loss"]
    model = FastWAM(
        video_expert=video,
        action_expert=action,
        mot=mot,
        vae=LatentVae(),
        text_dim=vcfg["text_dim"],
        proprio_dim=m["proprio_dim"],
        device="cpu",
        torch_dtype=torch.float32,
        video_train_shift=s["video_train_shift"],
        video_infer_shift=s["video_infer_shift"],
        video_num_train_timesteps=s["video_num_train_timesteps"],
        action_train_shift=s["action_train_shift"],
        action_infer_shift=s["action_infer_shift"],
        action_num_train_timesteps=s["action_num_train_timesteps"],
        loss_lambda_video=s["loss_lambda_video"],
        loss_lambda_action=s["loss_lambda_action"],
    )
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, p in sorted(model.mot.named_parameters()) + sorted(
            ("proprio_encoder." + n, p) for n, p in model.proprio_encoder.named_parameters()
        ):
            z = torch.randn(p.shape, generator=g)
            if name.endswith("modulation"):
                p.copy_(z / math.sqrt(p.shape[-1]))
            elif p.ndim >= 2:
                p.copy_(z / math.sqrt(p[0].numel()))
            elif name.endswith("weight"):
                p.copy_(1 + 0.2 * z)
            else:
                p.copy_(0.05 * z)
    n_params = sum(p.numel() for p in model.mot.parameters()) + sum(
        p.numel() for p in model.proprio_encoder.parameters()
    )

    b, f, h, w = spec["batch"], spec["latent_frames"], spec["latent_h"], spec["latent_w"]
    t = m["action_horizon"]
    adim = acfg["action_dim"]
    pdim = m["proprio_dim"]
    ltxt = spec["text_len"]
    pix = 4 * (f - 1) + 1
    latents = torch.randn(b, 48, f, h, w, generator=g)
    sample = {
        # pixel-shaped placeholder for build_inputs' shape checks; the VAE is bypassed below
        "video": torch.zeros(b, 3, pix, 16 * h, 16 * w),
        "context": torch.randn(b, ltxt, vcfg["text_dim"], generator=g),
        "context_mask": torch.ones(b, ltxt, dtype=torch.bool),
        "proprio": torch.randn(b, t, pdim, generator=g),
        "action": torch.randn(b, t, adim, generator=g),
        "action_is_pad": torch.zeros(b, t, dtype=torch.bool),
        "image_is_pad": torch.zeros(b, pix, dtype=torch.bool),
    }
    model._encode_video_latents = lambda video, tiled=False, **kw: latents
    first = latents[:1, :, :1].contiguous()
    model._encode_input_image_latents_tensor = lambda input_image, tiled=False, **kw: first

    model.eval()
    model.dit.train()
    model.proprio_encoder.train()

    def step():
        model.zero_grad(set_to_none=True)
        t0, c0 = time.perf_counter(), time.process_time()
        loss, _ = model.training_loss(sample)
        loss.backward()
        el = (time.perf_counter() - t0, time.process_time() - c0)
        assert math.isfinite(loss.item())
        return el

    rss0 = reset_peak()
    step()  # warm-up = memory phase
    step_peak = status_mb("VmHWM:")
    step_times, step_cpu = zip(*[step() for _ in range(a.runs)])
    model.zero_grad(set_to_none=True)

    def infer():
        t0, c0 = time.perf_counter(), time.process_time()
        out = model.infer_action(
            prompt=None,
            input_image=torch.zeros(1, 3, 16 * h, 16 * w),
            action_horizon=t,
            proprio=sample["proprio"][:1, 0],
            context=sample["context"][:1],
            context_mask=sample["context_mask"][:1],
            num_inference_steps=spec["sampler_steps"],
            seed=0,
        )
        el = (time.perf_counter() - t0, time.process_time() - c0)
        assert tuple(out["action"].shape) == (t, adim)
        return el

    rss1 = reset_peak()
    infer()
    sample_peak = status_mb("VmHWM:")
    sample_times, sample_cpu = zip(*[infer() for _ in range(max(a.runs, 3))])

    def med(xs):
        return sorted(xs)[len(xs) // 2]

    print(json.dumps({
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "params": n_params,
        "step_ms": [round(1000 * x, 1) for x in step_times],
        "median_step_ms": round(1000 * med(step_times), 2),
        "median_step_cpu_ms": round(1000 * med(step_cpu), 2),
        "step_peak_rss_mb": round(step_peak, 1),
        "step_rss_growth_mb": round(step_peak - rss0, 1),
        "sample_ms": [round(1000 * x, 1) for x in sample_times],
        "median_sample_ms": round(1000 * med(sample_times), 2),
        "median_sample_cpu_ms": round(1000 * med(sample_cpu), 2),
        "sample_peak_rss_mb": round(sample_peak, 1),
        "sample_rss_growth_mb": round(sample_peak - rss1, 1),
    }))


if __name__ == "__main__":
    main()
