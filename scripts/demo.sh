#!/usr/bin/env bash
# The whole Robust-WAM pipeline on the embedded default, in a few minutes on a 2-core CPU:
# extract-targets (tiny DINOv3 teacher) → finetune (tiny FastWAM, configs/robust_tiny.yaml)
# → export (pruned inference checkpoint) → predict (an action chunk for a dataset frame).
# Everything goes under runs/demo/ (re-running redoes the demo run there).
set -euo pipefail
BIN=${BIN:-./target/release/robust-wam}
OUT=${OUT:-runs/demo}
STEPS=${STEPS:-40}
DATASET=tests/fixtures/datasets/mw-v30-image
mkdir -p "$OUT"

echo "== 1/4 extract-targets: DINOv3 CLS of every frame of every camera"
"$BIN" extract-targets --dataset "$DATASET" --teacher tests/fixtures/dinov3/tiny_a \
    --out "$OUT/targets"

echo "== 2/4 finetune: L_WAM + 0.1 L_align, $STEPS steps"
"$BIN" finetune --config configs/robust_tiny.yaml --overwrite \
    --set "data.targets=$OUT/targets" --set "train.output_dir=$OUT/run" \
    --set "train.steps=$STEPS" --set train.log_every=10 --set train.save_every=20

echo "== 3/4 export: WAM + queries, without the alignment head and training state"
rm -rf "$OUT/export"
"$BIN" export --checkpoint "$OUT/run/checkpoints/last" --out "$OUT/export"

echo "== 4/4 predict: an action chunk for episode 1, frame 10"
"$BIN" predict --checkpoint "$OUT/export" --dataset "$DATASET" --episode 1 --frame 10 \
    --out "$OUT/prediction.json"

cat <<MSG

artifacts:
  targets        $OUT/targets            (manifest.json + one safetensors per episode)
  run            $OUT/run                (config.yaml, policy.json, metrics.jsonl, loss_curve.png, checkpoints/)
  export         $OUT/export             (model.safetensors, robust_wam.json, policy.json, model_config.yaml, vae.safetensors, README.md, config.json)
  prediction     $OUT/prediction.json
MSG
