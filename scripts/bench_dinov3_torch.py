#!/usr/bin/env python3
"""PyTorch/transformers reference timing for the DINOv3 teacher (what benches/teacher.rs compares to).

Builds `DINOv3ViTModel(config)` with random weights (no hub access), runs it under
`torch.inference_mode()` with sdpa attention in float32 on CPU: 1 warm-up, then --runs timed
forwards of a [batch, 3, size, size] batch. Prints ONE JSON line:

  {"torch": "...", "transformers": "...", "threads": 2, "batch": 8, "batch_s": [...],
   "median_batch_s": ..., "imgs_per_s": ..., "ms_per_image": ..., "peak_rss_mb": ...}

or {"error": "..."} with exit code 2 when torch/transformers are not importable.

Run:  python3 scripts/bench_dinov3_torch.py --config tests/fixtures/dinov3/vitb16_config.json
"""
import argparse
import json
import sys
import time


def peak_rss_mb():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True, help="HF config.json of the model (e.g. vitb16_config.json)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0 = torch default)")
    a = ap.parse_args()
    try:
        import torch
        import transformers
        from transformers import DINOv3ViTConfig, DINOv3ViTModel
    except Exception as e:  # noqa: BLE001 - any import failure means "no reference"
        print(json.dumps({"error": f"torch/transformers not importable: {e}"}))
        sys.exit(2)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    with open(a.config) as f:
        cfg = json.load(f)
    config = DINOv3ViTConfig(**{k: v for k, v in cfg.items() if k not in ("architectures", "transformers_version", "dtype", "torch_dtype", "model_type")})
    torch.manual_seed(0)
    model = DINOv3ViTModel._from_config(config, attn_implementation="sdpa").eval()
    pv = torch.randn(a.batch, 3, a.size, a.size)
    times = []
    with torch.inference_mode():
        model(pixel_values=pv)  # warm-up
        for _ in range(a.runs):
            t0 = time.perf_counter()
            model(pixel_values=pv)
            times.append(time.perf_counter() - t0)
    med = sorted(times)[len(times) // 2]
    print(json.dumps({
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "attn_implementation": model.config._attn_implementation,
        "threads": torch.get_num_threads(),
        "batch": a.batch,
        "batch_s": [round(t, 4) for t in times],
        "median_batch_s": round(med, 4),
        "imgs_per_s": round(a.batch / med, 4),
        "ms_per_image": round(1000 * med / a.batch, 2),
        "peak_rss_mb": round(peak_rss_mb(), 1),
    }))


if __name__ == "__main__":
    main()
