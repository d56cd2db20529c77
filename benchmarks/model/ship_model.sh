#!/usr/bin/env bash
# The recipe of the shipped model, end to end: data generation, training (1200 steps of shipped-v1, then
# 2000 steps of shipped-v2 started from its weights), ONNX export with parity check, evaluation on the
# held-out hard test splits, and the model card. Every figure of the model card and of
# benchmarks/model/README.md comes from this script.
#
#   bash benchmarks/model/ship_model.sh            # all steps
#   STEPS="export eval" bash benchmarks/model/ship_model.sh   # some steps (data/runs already there)
set -euo pipefail
cd "$(dirname "$0")/../.."
SLPRNET=${SLPRNET:-.venv/bin/slprnet}
OBJECTS=${OBJECTS:-bunny,candlestick,gear,brick,bracket}
BASE_RUN=${BASE_RUN:-runs/shipped-v1}
BASE_CONFIG=${BASE_CONFIG:-configs/shipped-v1.json}
RUN=${RUN:-runs/shipped-v2}
CONFIG=${CONFIG:-configs/shipped-v2.json}
VERSION=${VERSION:-0.2.0}
STEPS=${STEPS:-"data train finetune export eval"}
ART=model_export/artifacts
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
  "$SLPRNET" train --data data/train --val-data data/val_mixed --out "$RUN" --config "$CONFIG" \
    --init "$BASE_RUN/checkpoints/last.pt" --threads 2 --no-progress --json > "$RUN.summary.json"
fi

if has export; then
  "$SLPRNET" export --checkpoint "$RUN/checkpoints/last.pt" --out "$ART/slprnet.onnx" --version "$VERSION" \
    --check-data data/test_single --train-data data/train --threads 2 --overwrite --rtol 2e-4
fi

if has eval; then
  for split in test_single test_mixed; do
    "$SLPRNET" eval --model "$ART/slprnet.onnx" --data "data/$split" --out "$REPORTS/slprnet_$split" \
      --threads 2 --limit "${LIMIT:-20}"
  done
  # The card carries the metrics of the single-class hard split (Siléane style, one object per bin).
  "$SLPRNET" export --checkpoint "$RUN/checkpoints/last.pt" --out "$ART/slprnet.onnx" --version "$VERSION" \
    --check-data data/test_single --train-data data/train --threads 2 --overwrite --rtol 2e-4 \
    --train-summary "$RUN.summary.json" --eval-report "$REPORTS/slprnet_test_single/report.json"
fi
