#!/usr/bin/env bash
# The recipe of the shipped model, end to end: data generation, training (1200 steps of shipped-v1, then
# 2000 steps of shipped-v2 started from its weights, then 12000 steps of the pose network behind random
# sampling: shipped-v3-pose; then, on clouds cropped to the bin's cavity, 8000 more of those
# (shipped-v4-pose), 300 steps of the whole network with shipped-v2's learned sampler in front
# (shipped-v4-join) and the pose network behind that sampler frozen: shipped-v4), ONNX export with parity
# check, evaluation on the held-out hard test splits, and the model card. Every figure of the model card
# and of benchmarks/model/README.md comes from this script. (v0.3 stopped after a join of
# shipped-v3-pose with shipped-v2's sampler: STEPS="join3" below, configs/shipped-v3.json.)
#
#   bash benchmarks/model/ship_model.sh            # all steps
#   STEPS="export eval" bash benchmarks/model/ship_model.sh   # some steps (data/runs already there)
set -euo pipefail
cd "$(dirname "$0")/../.."
SLPRNET=${SLPRNET:-.venv/bin/slprnet}
OBJECTS=${OBJECTS:-bunny,candlestick,gear,brick,bracket}
BASE_RUN=${BASE_RUN:-runs/shipped-v1}
BASE_CONFIG=${BASE_CONFIG:-configs/shipped-v1.json}
V2_RUN=${V2_RUN:-runs/shipped-v2}
V2_CONFIG=${V2_CONFIG:-configs/shipped-v2.json}
POSE_RUN=${POSE_RUN:-runs/shipped-v3-pose}
POSE_CONFIG=${POSE_CONFIG:-configs/shipped-v3-pose.json}
V3_RUN=${V3_RUN:-runs/shipped-v3}
V3_CONFIG=${V3_CONFIG:-configs/shipped-v3.json}
CROP_RUN=${CROP_RUN:-runs/shipped-v4-pose}
CROP_CONFIG=${CROP_CONFIG:-configs/shipped-v4-pose.json}
JOIN_RUN=${JOIN_RUN:-runs/shipped-v4-join}
JOIN_CONFIG=${JOIN_CONFIG:-configs/shipped-v4-join.json}
RUN=${RUN:-runs/shipped-v4}
CONFIG=${CONFIG:-configs/shipped-v4.json}
VERSION=${VERSION:-0.4.0}
STEPS=${STEPS:-"data train finetune pose crop join frozen export eval"}
ART=model_export/artifacts
# Parity tolerance of the continuous outputs (relative to their largest value). The rotation output is
# Gram-Schmidt of the 6-D head output, which amplifies float32 rounding where the first column is short:
# v0.4's worst entry differs by 3.0e-4 (0.02 degrees), its instance poses by 8e-6 (R) and 2e-7 m (t).
RTOL=${RTOL:-5e-4}
REPORTS=benchmarks/model/reports

has() { [[ " $STEPS " == *" $1 "* ]]; }

if has data; then
  gen() { "$SLPRNET" data generate --objects "$OBJECTS" --preset hard --seed 1 --workers 2 --no-progress "$@"; }
  gen --out data/train_mixed --scenes 300 --mode mixed --split train
  gen --out data/train_single --scenes 300 --mode single --split train
  "$SLPRNET" data merge data/train_single data/train_mixed --out data/train
  gen --out data/val_mixed --scenes 30 --mode mixed --split val
  gen --out data/test_single --scenes 50 --mode single --split test
  gen --out data/test_mixed --scenes 30 --mode mixed --split test
fi

if has train; then
  # Resumable: rerun with --resume after an interruption.
  "$SLPRNET" train --data data/train --val-data data/val_mixed --out "$BASE_RUN" --config "$BASE_CONFIG" \
    --threads 2 --no-progress --json > "$BASE_RUN.summary.json"
fi

if has finetune; then
  # A fresh cosine schedule from the base run's weights (also resumable with --resume).
  "$SLPRNET" train --data data/train --val-data data/val_mixed --out "$V2_RUN" --config "$V2_CONFIG" \
    --init "$BASE_RUN/checkpoints/last.pt" --threads 2 --no-progress --json > "$V2_RUN.summary.json"
fi

if has pose; then
  # The pose network alone behind random sampling: a step costs ~1/17 of one behind the learned sampler
  # (whose encoder and matching see all N points), so 12000 steps fit in ~55 min here.
  "$SLPRNET" train --data data/train --val-data data/val_mixed --out "$POSE_RUN" --config "$POSE_CONFIG" \
    --init "$V2_RUN/checkpoints/best.pt" --threads 2 --no-progress --json > "$POSE_RUN.summary.json"
fi

if has join3; then
  # v0.3: shipped-v3-pose behind shipped-v2's learned sampler, the whole network fine-tuned together.
  "$SLPRNET" train --data data/train --val-data data/val_mixed --out "$V3_RUN" --config "$V3_CONFIG" \
    --init "$POSE_RUN/checkpoints/last.pt" --init-sampler "$V2_RUN/checkpoints/best.pt" --threads 2 \
    --no-progress --json > "$V3_RUN.summary.json"
fi
if has crop; then
  # The same pose network on clouds cropped to the bin's cavity (data.roi "bin"): the floor and walls,
  # 50-70 % of a hard-preset cloud, no longer take the network's points, so each part gets ~2.7x more.
  "$SLPRNET" train --data data/train --val-data data/val_mixed --out "$CROP_RUN" --config "$CROP_CONFIG" \
    --init "$POSE_RUN/checkpoints/last.pt" --threads 2 --no-progress --json > "$CROP_RUN.summary.json"
fi
if has join; then
  # That pose network behind shipped-v2's learned sampler, the whole network trained together (Eq. 11),
  # so the sampler learns the cropped clouds.
  "$SLPRNET" train --data data/train --val-data data/val_mixed --out "$JOIN_RUN" --config "$JOIN_CONFIG" \
    --init "$CROP_RUN/checkpoints/last.pt" --init-sampler "$V2_RUN/checkpoints/best.pt" --threads 2 \
    --no-progress --json > "$JOIN_RUN.summary.json"
fi
if has frozen; then
  # The pose network alone behind the joined sampler, frozen (train.freeze_sampler): it learns on the
  # points it will be fed at inference, at a fraction of a joint step's cost.
  "$SLPRNET" train --data data/train --val-data data/val_mixed --out "$RUN" --config "$CONFIG" \
    --init "$JOIN_RUN/checkpoints/last.pt" --threads 2 --no-progress --json > "$RUN.summary.json"
fi
if has export; then
  "$SLPRNET" export --checkpoint "$RUN/checkpoints/last.pt" --out "$ART/slprnet.onnx" --version "$VERSION" \
    --check-data data/test_single --train-data data/train --threads 2 --overwrite --rtol "$RTOL"
fi

if has eval; then
  for split in test_single test_mixed; do
    "$SLPRNET" eval --model "$ART/slprnet.onnx" --data "data/$split" --out "$REPORTS/slprnet_$split" \
      --threads 2 --limit "${LIMIT:-20}"
  done
  # The card carries the metrics of the single-class hard split (Siléane style, one object per bin).
  "$SLPRNET" export --checkpoint "$RUN/checkpoints/last.pt" --out "$ART/slprnet.onnx" --version "$VERSION" \
    --check-data data/test_single --train-data data/train --threads 2 --overwrite --rtol "$RTOL" \
    --train-summary "$RUN.summary.json" --eval-report "$REPORTS/slprnet_test_single/report.json"
fi
