#!/usr/bin/env python3
"""PyTorch reference timing for GE-Act (what benches/geact.rs compares to).

Builds the reference's own `LTXVideoTransformer3DModel` with its action expert from a
Genie-Envisioner checkout (github.com/AgibotTech/Genie-Envisioner, commit 7e007c7; path given by
--ref; nothing of it is copied here) at the config of the --spec JSON that the Rust bench
writes (the `dit:` of the model YAML, action-expert settings included), with random weights
drawn like our `GeAct::random` (scale_shift_table N(0,1)/sqrt(D), view_embed N(0,1), matrices
N(0,1)/sqrt(fan_in), 1-D weights 1+0.2N, biases 0.05N), float32 on CPU, eager, no gradient
checkpointing (the same work as our plain training step; the LIBERO recipe turns it on).

Times (1 warm-up, then --runs):
- training step: the body of `runner/ge_trainer.py::Trainer.train` for the LIBERO recipe
  (`train_mode: action_full`, `return_action`, `noisy_video`, `add_state`,
  `pixel_wise_timestep`, `flow_weighting_scheme: none`) from the latents on, with the reference's
  own helpers: caption-dropout draw and swap, `compute_density_for_timestep_sampling`, σ and
  t_a from the scheduler levels, `randn_tensor` action noise, `gen_noise_from_condition_frame_latent`
  (memory noise r·noise_to_first_frame, pure-noise future frames), `forward_pass(...,
  return_video=True, return_action=True)`, the weighted action MSE, `loss.backward()`; grads set
  to None before. The frozen VAE and T5 are outside the timing, as in ours (`get_latents` and
  `get_text_conditions` are replaced by given latents and text states);
- sampler: `models/pipeline/custom_pipeline.py::CustomPipeline.infer(..., return_action=True,
  return_video=False, num_inference_steps=10, guidance_scale=1.0, noise_seed=42)` (B=1): step 0
  runs the full model with `store_buffer=True`, steps 1..9 the action expert against the
  cached block outputs. The VAE is a stub whose `encode` returns the given memory latents
  (latents_mean 0, latents_std 1), so its time is outside, as in ours.
Wall and CPU time (time.process_time, all threads) per run. Peak RSS per phase: VmHWM after
resetting it through /proc/self/clear_refs.

Import shims (the code paths used do not touch them): diffusers 0.32.0's pipeline_utils imports
`transformers.utils.FLAX_WEIGHTS_NAME`, which transformers 5 dropped; it is set to its old value
when absent.

Prints ONE JSON line (or {"error": ...} with exit code 2 when the imports fail).

Run: GEACT_REF=/path/to/Genie-Envisioner GEACT_BENCH_PYTHON=python3 cargo bench --bench geact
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
    ap.add_argument("--spec", required=True, help="JSON written by benches/geact.rs")
    ap.add_argument("--ref", default=os.environ.get("GEACT_REF"), help="Genie-Envisioner checkout")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0)
    a = ap.parse_args()
    if not a.ref or not os.path.isfile(
        os.path.join(a.ref, "models", "ltx_models", "transformer_ltx_multiview.py")
    ):
        print(json.dumps({"error": f"no Genie-Envisioner checkout at {a.ref!r} "
                                   "(expected models/ltx_models/transformer_ltx_multiview.py)"}))
        sys.exit(2)
    sys.path.insert(0, a.ref)
    try:
        import torch
        import diffusers
        import transformers.utils as tu

        if not hasattr(tu, "FLAX_WEIGHTS_NAME"):
            tu.FLAX_WEIGHTS_NAME = "flax_model.msgpack"
        from diffusers.schedulers import FlowMatchEulerDiscreteScheduler
        from diffusers.training_utils import (
            compute_density_for_timestep_sampling,
            compute_loss_weighting_for_sd3,
        )
        from diffusers.utils.torch_utils import randn_tensor
        from einops import rearrange
        from models.ltx_models.transformer_ltx_multiview import LTXVideoTransformer3DModel
        from models.pipeline.custom_pipeline import CustomPipeline
        from utils.data_utils import gen_noise_from_condition_frame_latent
        from utils.model_utils import forward_pass
    except Exception as e:  # noqa: BLE001 - any import failure means "no reference"
        print(json.dumps({"error": f"reference not importable: {type(e).__name__}: {e}"}))
        sys.exit(2)
    import logging

    logging.disable(logging.WARNING)
    diffusers.utils.logging.set_verbosity_error()
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    with open(a.spec) as f:
        spec = json.load(f)
    m = spec["model"]
    dit = m["dit"]

    # the constructor's named args plus the action-expert kwargs (`add_action_expert`)
    names = set(inspect.signature(LTXVideoTransformer3DModel.__init__).parameters) - {"self", "kwargs"}
    kw = {k: v for k, v in dit.items() if k in names}
    kw.setdefault("action_expert", True)
    for k in ("action_in_channels", "action_out_channels",
              "action_num_attention_heads", "action_attention_head_dim"):
        if dit.get(k) is not None:
            kw[k] = dit[k]
    model = LTXVideoTransformer3DModel(**kw)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, p in sorted(model.named_parameters()):
            z = torch.randn(p.shape, generator=g)
            if name.endswith("scale_shift_table"):
                p.copy_(z / math.sqrt(p.shape[-1]))
            elif name == "view_embed":
                p.copy_(z)
            elif p.ndim >= 2:
                p.copy_(z / math.sqrt(p[0].numel()))
            elif name.endswith("weight"):
                p.copy_(1 + 0.2 * z)
            else:
                p.copy_(0.05 * z)
    n_params = sum(p.numel() for p in model.parameters())

    b = spec["batch"]
    v = m["num_views"]
    P = m["n_previous"]
    fut = (m["chunk"] - 1) // 8 + 1
    F = P + fut
    h, w = m["latent_grid"]
    C = dit["in_channels"]
    T = m["action_chunk"]
    adim = dit["action_in_channels"]
    lt, ct = m["text_len"], dit["caption_channels"]
    noise_to_first_frame = m["noise_to_first_frame"]
    caption_dropout_p = m["caption_dropout_p"]

    # given latents [(B V), C, F, h, w] (memory + future, normalised) and T5 states, as after
    # get_latents / get_text_conditions
    latents5 = torch.randn(b * v, C, F, h, w, generator=g)
    mem_latents = latents5[:, :, :P].contiguous()
    latents = rearrange(latents5, "bv c f h w -> bv (f h w) c")
    text = torch.randn(b, lt, ct, generator=g)
    text_mask = torch.ones(b, lt, dtype=torch.bool)
    uncond_prompt_embeds = torch.zeros(1, lt, ct)
    actions_all = torch.randn(b, T, adim, generator=g)
    state = torch.randn(b, 1, adim, generator=g)

    scheduler = FlowMatchEulerDiscreteScheduler()
    weight_dtype = torch.float32
    scheduler_sigmas = scheduler.sigmas.clone().to(dtype=weight_dtype)
    num_train = scheduler.config.num_train_timesteps

    model.train()

    def train_step():
        """`Trainer.train`'s step body (ge_trainer.py L551-L690) from the latents on."""
        batch_size, n_view = b, v
        dropout_factor = torch.rand(batch_size).to(dtype=weight_dtype)
        dropout_mask_prompt = (dropout_factor < caption_dropout_p).unsqueeze(1).unsqueeze(2)
        prompt_embeds = uncond_prompt_embeds.repeat(batch_size, 1, 1) * dropout_mask_prompt + \
            text * ~dropout_mask_prompt
        action_weights = compute_density_for_timestep_sampling(
            weighting_scheme="none", batch_size=batch_size,
            logit_mean=0.0, logit_std=1.0, mode_scale=1.29,
        )
        action_indices = (action_weights * num_train).long()
        action_sigmas = scheduler_sigmas[action_indices]
        action_timesteps = (action_sigmas * 1000.0).long()
        # return_action and noisy_video: the video σ index is 0 (σ = 1)
        weights = torch.full_like(action_weights, 0.0).unsqueeze(1).repeat(1, n_view)
        weights = rearrange(weights, "b v -> (b v)")
        indices = (weights * num_train).long()
        sigmas = scheduler_sigmas[indices]
        timesteps = (sigmas * 1000.0).long()

        act_state = state.to(dtype=weight_dtype).contiguous()
        actions = actions_all[:, -T:].to(dtype=weight_dtype).contiguous()
        noise_actions = randn_tensor(actions.shape, device=torch.device("cpu"), dtype=weight_dtype)
        action_timesteps = action_timesteps.unsqueeze(-1).repeat(1, actions.shape[1])
        action_ss = action_sigmas.reshape(-1, 1, 1).repeat(1, 1, actions.shape[-1])
        noisy_actions = (1.0 - action_ss) * actions + action_ss * noise_actions
        action_w = compute_loss_weighting_for_sd3(
            weighting_scheme="none", sigmas=action_sigmas
        ).reshape(-1, 1, 1).repeat(1, 1, actions.size(-1))

        noise, conditioning_mask, cond_indicator = gen_noise_from_condition_frame_latent(
            mem_latents, F, h, w, noise_to_condition_frames=noise_to_first_frame
        )
        timesteps = timesteps.unsqueeze(-1) * (1 - conditioning_mask)  # pixel_wise_timestep
        ss = torch.full_like(sigmas.reshape(-1, 1, 1).repeat(1, 1, latents.size(-1)), 1.0)
        noisy_latents = (1.0 - ss) * latents + ss * noise

        pred_all = forward_pass(
            model=model,
            timesteps=timesteps,
            noisy_latents=noisy_latents,
            prompt_embeds=prompt_embeds,
            prompt_attention_mask=text_mask,
            num_frames=F,
            height=h,
            width=w,
            n_view=n_view,
            action_states=noisy_actions,
            action_timestep=action_timesteps,
            return_video=True,
            return_action=True,
            video_attention_mask=None,
            history_action_state=act_state,
            condition_mask=conditioning_mask,
        )["latents"]
        target_action = noise_actions - actions
        loss_action = action_w.float() * (pred_all["action"].float() - target_action.float()).pow(2)
        return 0.0 + 1.0 * loss_action.mean()

    def step():
        model.zero_grad(set_to_none=True)
        t0, c0 = time.perf_counter(), time.process_time()
        loss = train_step()
        loss.backward()
        el = (time.perf_counter() - t0, time.process_time() - c0)
        assert math.isfinite(loss.item())
        return el

    rss0 = reset_peak()
    step()  # warm-up = memory phase
    step_peak = status_mb("VmHWM:")
    step_times, step_cpu = zip(*[step() for _ in range(a.runs)])
    model.zero_grad(set_to_none=True)

    class LatentVae(torch.nn.Module):
        """Stands in for the frozen VAE (outside the timings, as in the Rust bench): `encode`
        returns the memory latents, one 1-frame latent per (b v, t) image."""

        spatial_compression_ratio = 32
        temporal_compression_ratio = 8

        def __init__(self, mem):
            super().__init__()
            self.register_buffer("latents_mean", torch.zeros(C))
            self.register_buffer("latents_std", torch.ones(C))
            self.out = type("Enc", (), {})()
            self.out.latents = rearrange(mem, "bv c t h w -> (bv t) c h w").unsqueeze(2)

        def encode(self, image):
            return self.out

        # DiffusionPipeline.device / .dtype read these from whichever module comes first
        device = torch.device("cpu")
        dtype = torch.float32

    pipe = CustomPipeline(FlowMatchEulerDiscreteScheduler(), LatentVae(mem_latents[:v]), None, None, model)

    def infer():
        t0, c0 = time.perf_counter(), time.process_time()
        out = pipe.infer(
            image=torch.zeros(v, 3, P, 32 * h, 32 * w),
            prompt=None,
            prompt_embeds=text[:1],
            prompt_attention_mask=text_mask[:1],
            num_inference_steps=spec["sampler_steps"],
            guidance_scale=1.0,
            height=32 * h,
            width=32 * w,
            n_view=v,
            return_action=True,
            return_video=False,
            n_prev=P,
            chunk=fut,
            noise_seed=42,
            action_chunk=T,
            action_dim=dit.get("action_out_channels") or adim,
            history_action_state=state[:1],
            pixel_wise_timestep=True,
            n_chunk=1,
        )
        el = (time.perf_counter() - t0, time.process_time() - c0)
        act = out[0]["action"] if isinstance(out, tuple) else out["action"]
        assert tuple(act.shape) == (1, T, dit.get("action_out_channels") or adim), act.shape
        return el

    rss1 = reset_peak()
    infer()
    sample_peak = status_mb("VmHWM:")
    sample_times, sample_cpu = zip(*[infer() for _ in range(max(a.runs, 3))])

    def med(xs):
        return sorted(xs)[len(xs) // 2]

    print(json.dumps({
        "torch": torch.__version__,
        "diffusers": diffusers.__version__,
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
