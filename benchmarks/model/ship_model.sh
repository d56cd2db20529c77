#!/usr/bin/env bash
# The recipe of the shipped model from nothing, end to end: data generation, three training stages, ONNX
# export with parity check, evaluation on the held-out hard test splits, and the model card. Every figure
# of the model card and of benchmarks/model/README.md comes from this script. Besides the ONNX graph and
# its card it writes model_export/artifacts/slprnet.pt, the same weights without training state, so a
# later recipe can fine-tune the shipped model (`slprnet train --init model_export/artifacts/slprnet.pt`).
#
#   pose    the pose network from scratch behind random sampling, on clouds cropped to the bin's cavity
#           (a step behind RS costs ~1/5 of one behind the learned sampler, whose encoder and matching see
#           all N points): configs/shipped-v5-pose.json
#   join    that pose network with a fresh learned sampler in front, trained together (Eq. 11), so the
#           sampler learns the cropped clouds: configs/shipped-v5-join.json
#   frozen  the pose network alone behind that sampler, frozen (train.freeze_sampler): it learns on the
#           points it will be fed at inference: configs/shipped-v5.json
#
# Not in the default steps: `cycle`, a second and lower cosine cycle behind the frozen sampler from the
# frozen stage's end (configs/shipped-v6.json; STEPS=cycle, then RUN=runs/shipped-v6 STEPS="export eval").
# Measured on 2026-12-18 against v0.6.0 on the same bins: AP 0.770 / 0.674 (single / mixed) vs 0.783 /
# 0.697, so it is not shipped (benchmarks/model/README.md).
#
#   bash benchmarks/model/ship_model.sh            # all steps
#   STEPS="export eval" bash benchmarks/model/ship_model.sh   # some steps (data/runs already there)
#
# Every training stage resumes: rerun the same stage with RESUME=1 after an interruption. v0.1-v0.4 came
# from longer chains that started on uncropped clouds (configs/shipped-v1 ... shipped-v4); their script is
# in git history: `git show 5a8d16a:benchmarks/model/ship_model.sh`.
set -euo pipefail
cd "$(dirname "$0")/../.."
SLPRNET=${SLPRNET:-.venv/bin/slprnet}
OBJECTS=${OBJECTS:-bunny,candlestick,gear,brick,bracket}
POSE_RUN=${POSE_RUN:-runs/shipped-v5-pose}
POSE_CONFIG=${POSE_CONFIG:-configs/shipped-v5-pose.json}
JOIN_RUN=${JOIN_RUN:-runs/shipped-v5-join}
JOIN_CONFIG=${JOIN_CONFIG:-configs/shipped-v5-join.json}
RUN=${RUN:-runs/shipped-v5}
CONFIG=${CONFIG:-configs/shipped-v5.json}
CYCLE_RUN=${CYCLE_RUN:-runs/shipped-v6}
CYCLE_CONFIG=${CYCLE_CONFIG:-configs/shipped-v6.json}
VERSION=${VERSION:-0.6.2}
STEPS=${STEPS:-"data pose join frozen export eval"}
ART=model_export/artifacts
# Parity tolerance of the continuous outputs (relative to their largest value). The rotation output is
# Gram-Schmidt of the 6-D head output, which amplifies float32 rounding where the first column is short:
# v0.4's worst entry differs by 3.0e-4 (0.02 degrees), its instance poses by 8e-6 (R) and 2e-7 m (t).
RTOL=${RTOL:-5e-4}
REPORTS=benchmarks/model/reports

has() { [[ " $STEPS " == *" $1 "* ]]; }
train() {
  local out=$1
  shift
  local resume=()
  if [[ -n "${RESUME:-}" ]]; then resume=(--resume); fi
  mkdir -p "$(dirname "$out")"
  "$SLPRNET" train --data data/train --val-data data/val_mixed --out "$out" --threads 2 --no-progress --json \
    "${resume[@]}" "$@" > "$out.summary.json"
}

if has data; then
  gen() { "$SLPRNET" data generate --objects "$OBJECTS" --preset hard --seed 1 --workers 2 --no-progress "$@"; }
  gen --out data/train_mixed --scenes 300 --mode mixed --split train
  gen --out data/train_single --scenes 300 --mode single --split train
  "$SLPRNET" data merge data/train_single data/train_mixed --out data/train
  gen --out data/val_mixed --scenes 30 --mode mixed --split val
  gen --out data/test_single --scenes 50 --mode single --split test
  gen --out data/test_mixed --scenes 30 --mode mixed --split test
fi

if has pose; then
  train "$POSE_RUN" --config "$POSE_CONFIG"
fi
if has join; then
  # --init loads every tensor the two models share: the pose network; the sampler starts afresh.
  train "$JOIN_RUN" --config "$JOIN_CONFIG" --init "$POSE_RUN/checkpoints/last.pt"
fi
if has frozen; then
  # v0.5.0 shipped this stage after 1000 of its 1500 steps (the session's time ran short); v0.6.0 after all
  # 1500 (resumed with --stop-after 500). FROZEN_STOP_AFTER=N stops after N steps of the same schedule.
  stop=()
  if [[ -n "${FROZEN_STOP_AFTER:-}" ]]; then stop=(--stop-after "$FROZEN_STOP_AFTER"); fi
  train "$RUN" --config "$CONFIG" --init "$JOIN_RUN/checkpoints/last.pt" "${stop[@]}"
fi
if has cycle; then
  train "$CYCLE_RUN" --config "$CYCLE_CONFIG" --init "$RUN/checkpoints/last.pt"
fi

if has export; then
  "$SLPRNET" export --checkpoint "$RUN/checkpoints/last.pt" --out "$ART/slprnet.onnx" --version "$VERSION" \
    --check-data data/test_single --train-data data/train --threads 2 --overwrite --rtol "$RTOL"
fi

if has eval; then
  # Every bin of each split (50 single-class, 30 mixed) unless LIMIT says fewer; up to v0.6.1 the figures
  # were of the first 20 bins (LIMIT=20 reproduces them).
  for split in test_single test_mixed; do
    "$SLPRNET" eval --model "$ART/slprnet.onnx" --data "data/$split" --out "$REPORTS/slprnet_$split" \
      --threads 2 --limit "${LIMIT:-50}"
  done
  # With each bin's part class as the request's class filter (a cell that knows its bin): the Siléane
  # one-object setting, and what passing `classes` buys an integrator.
  "$SLPRNET" eval --model "$ART/slprnet.onnx" --data data/test_single --out "$REPORTS/slprnet_test_single_known" \
    --threads 2 --limit "${LIMIT:-50}" --known-classes
  # The card carries the metrics of the single-class hard split (Siléane style, one object per bin).
  "$SLPRNET" export --checkpoint "$RUN/checkpoints/last.pt" --out "$ART/slprnet.onnx" --version "$VERSION" \
    --check-data data/test_single --train-data data/train --threads 2 --overwrite --rtol "$RTOL" \
    --train-summary "$RUN.summary.json" --eval-report "$REPORTS/slprnet_test_single/report.json" \
    --weights-out "$ART/slprnet.pt"
fi
