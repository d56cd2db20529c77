#!/usr/bin/env bash
# The recipe of the shipped model: data generation, the first stage (SLPRNet, sampler fused in), the
# segment stage that cuts each detected part's points, the rotation stage on those segments, ONNX export of
# the three with parity checks, the score calibration, evaluation on the held-out hard test splits, and the
# one model card describing them. Every figure of the card comes from this script.
#
# v0.9.0 kept v0.8.0's first stage and trained the two later stages behind it (about 1.5 h on the 2-core
# machine: segment stage 40 min, rotation stage 22 min, data, balls and crops 15 min, calibration and
# evaluation 25 min):
#   STEPS="data celldata balls segment crops rotation export calibrate eval" KEEP_FIRST=1 VERSION=0.9.0 \
#     bash benchmarks/model/ship_model.sh
#
# The steps (the default: "data stagedata balls segment crops rotation export eval"):
#
#   data            the hard-preset bins (train 300 mixed + 300 single, val 30 mixed, test 50 single + 30 mixed)
#   stagedata       more training bins for the later stages (500 mixed + 500 single of 20-45 parts) and
#                   sparse bins of 1-10 parts in the same bin (train 300, val 30, test 30)
#   balls           the segment stage's balls of the training and validation bins ($BALL_TRAIN, $BALL_VAL):
#                   around the first stage's detections and the true centres (slprnet segment balls), cut
#                   with the segment config's margin
#   segment         the segment stage on those balls: configs/segment-stage.json (slprnet segment train),
#                   exported beside a copy of the first stage and the current rotation stage ($SEGMENT_MODEL)
#                   so that the crops are cut with it
#   crops           per-instance crops of the training and validation bins: true segments and the first
#                   stage's own predicted ones (slprnet rotation crops; with the segment stage's masks once
#                   it is trained)
#   rotation        the rotation stage on those crops: configs/rotation-stage.json (slprnet rotation train)
#   export          the first stage again under this VERSION (same weights, parity-checked; KEEP_FIRST=1 keeps
#                   the shipped file) and the rotation and segment stages beside it (parity-checked); all
#                   written only once every check passed
#   eval            Siléane AP of the served pipeline on both test splits and the cell split, the
#                   rotation-stage error per class, and the card (model_export/artifacts/slprnet.card.json)
#
# The real-cell steps (v0.8.0) fine-tune the first stage on bins with distractors and a structured-light
# sensor's artefacts and fit the score calibration, keeping the rotation stage beside it:
#   celldata        cell-preset bins (train 150 mixed + 150 single, val 30 mixed, test 30 mixed)
#   finetune        the shipped first stage fine-tuned on the clean and cell training bins together
#                   (configs/cell-finetune.json; FIRST becomes its last checkpoint)
#   calibrate       the score calibration on the clean, cell and sparse validation bins (slprnet calibrate)
#   STEPS="data celldata finetune export calibrate eval" bash benchmarks/model/ship_model.sh
# Without a rotation-stage checkpoint ($STAGE_RUN) the stage already beside the model is kept: export and
# eval then only measure it anew for the card (slprnet rotation card).
#
# The first stage from nothing (2 h 15 min more) takes the steps `pose join frozen` before `crops`:
#   pose    the pose network behind random sampling, on clouds cropped to the bin's cavity: configs/shipped-v5-pose.json
#   join    with a fresh learned sampler in front, trained together (Eq. 11): configs/shipped-v5-join.json
#   frozen  the pose network alone behind that sampler, frozen: configs/shipped-v5.json
#   STEPS="data pose join frozen crops rotation export eval" FIRST=runs/shipped-v5/checkpoints/last.pt bash benchmarks/model/ship_model.sh
#
#   bash benchmarks/model/ship_model.sh                      # the default steps
#   STEPS="export eval" bash benchmarks/model/ship_model.sh  # some steps (data and runs already there)
#
# Every training stage resumes: rerun the same step with RESUME=1 after an interruption.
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
VERSION=${VERSION:-0.7.0}
STEPS=${STEPS:-"data stagedata balls segment crops rotation export eval"}
ART=model_export/artifacts
# The first stage's weights: the shipped ones unless the recipe trains them (FIRST=$RUN/checkpoints/last.pt).
FIRST=${FIRST:-$ART/slprnet.pt}
STAGE_RUN=${STAGE_RUN:-runs/rotation/stage}
CELL_RUN=${CELL_RUN:-runs/cell-finetune}
# The training bins the card describes: data/train, or the merge of clean and cell bins once fine-tuned.
TRAIN_DATA=${TRAIN_DATA:-data/train}
CELL_CONFIG=${CELL_CONFIG:-configs/cell-finetune.json}
STAGE_CONFIG=${STAGE_CONFIG:-configs/rotation-stage.json}
CROPS=${CROPS:-runs/rotation}
# The rotation stage's training bins (the clean ones and the sparse ones; the cell bins can be added).
CROP_TRAIN=${CROP_TRAIN:-"data/train_mixed data/train_single data/stage_train_mixed data/stage_train_single data/sparse_train_mixed"}
SEGMENT_RUN=${SEGMENT_RUN:-runs/segment/stage}
SEGMENT_CONFIG=${SEGMENT_CONFIG:-configs/segment-stage.json}
BALLS=${BALLS:-runs/segment}
# The segment stage's bins (the shipped stage's: the clean ones; the cell bins can be added).
BALL_TRAIN=${BALL_TRAIN:-"data/train_mixed data/train_single"}
BALL_VAL=${BALL_VAL:-"data/val_mixed"}
# The first stage with the rotation stage and the freshly trained segment stage beside it: what the crops
# are cut with.
SEGMENT_MODEL=${SEGMENT_MODEL:-runs/segment/model}
# The first stage's graph the crops are cut with: the shipped one, or the one this recipe trained.
FIRST_ONNX=${FIRST_ONNX:-$ART/slprnet.onnx}
# Parity tolerance of the continuous outputs (relative to their largest value). The rotation output is
# Gram-Schmidt of the 6-D head output, which amplifies float32 rounding where the first column is short:
# v0.4's worst entry differs by 3.0e-4 (0.02 degrees), its instance poses by 8e-6 (R) and 2e-7 m (t).
RTOL=${RTOL:-5e-4}
REPORTS=${REPORTS:-benchmarks/out/model}

mkdir -p "$REPORTS"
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

if has stagedata; then
  # More bins for the later stages than the first stage trains on (the rotation stage's crops are cheap to
  # cut and it overfits 600 bins' crops), and sparse bins of 1-10 parts like the end of a bin's emptying.
  gen() { "$SLPRNET" data generate --objects "$OBJECTS" --preset hard --workers 2 --no-progress "$@"; }
  gen --out data/stage_train_mixed --scenes 500 --mode mixed --split train --seed 2
  gen --out data/stage_train_single --scenes 500 --mode single --split train --seed 2
  sparse=(--mode mixed --seed 3 --min-objects 1 --max-objects 10 --bin 0.25,0.25,0.3)
  gen --out data/sparse_train_mixed --scenes 300 --split train "${sparse[@]}"
  gen --out data/sparse_val_mixed --scenes 30 --split val "${sparse[@]}"
  gen --out data/sparse_test_mixed --scenes 30 --split test "${sparse[@]}"
fi

if has celldata; then
  cell() { "$SLPRNET" data generate --objects "$OBJECTS" --preset cell --seed 1 --workers 2 --no-progress "$@"; }
  cell --out data/cell_train_mixed --scenes 150 --mode mixed --split train
  cell --out data/cell_train_single --scenes 150 --mode single --split train
  cell --out data/cell_val_mixed --scenes 30 --mode mixed --split val
  cell --out data/cell_test_mixed --scenes 30 --mode mixed --split test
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
if has frozen && [[ "$FIRST" == "$ART/slprnet.pt" ]]; then
  # The crops must come from the first stage that ships: export the new one before cutting them.
  FIRST="$RUN/checkpoints/last.pt"
  FIRST_ONNX="$RUN/slprnet.onnx"
  "$SLPRNET" export --checkpoint "$FIRST" --out "$FIRST_ONNX" --version "$VERSION" \
    --check-data data/test_single --train-data data/train --threads 2 --overwrite --rtol "$RTOL"
fi

if has finetune; then
  if [[ ! -f data/train_all/manifest.json ]]; then
    "$SLPRNET" data merge data/train_single data/train_mixed data/cell_train_single data/cell_train_mixed \
      --out data/train_all
  fi
  resume=(--init "$FIRST")
  if [[ -n "${RESUME:-}" ]]; then resume=(--resume); fi
  mkdir -p "$(dirname "$CELL_RUN")"
  "$SLPRNET" train --data data/train_all --val-data data/cell_val_mixed --out "$CELL_RUN" --config "$CELL_CONFIG" \
    --threads 2 --no-progress --json "${resume[@]}" > "$CELL_RUN.summary.json"
fi
if [[ -f "$CELL_RUN/checkpoints/last.pt" ]] && { has finetune || [[ -n "${CELL:-}" ]]; }; then
  RUN=$CELL_RUN
  FIRST="$CELL_RUN/checkpoints/last.pt"
  TRAIN_DATA=data/train_all
fi

if has balls; then
  mkdir -p "$BALLS"
  # The balls are cut with the reach the stage is trained and exported with: the config's margin.
  margin=$(.venv/bin/python -c 'import json, sys; print(json.load(open(sys.argv[1]))["margin_factor"])' "$SEGMENT_CONFIG")
  ball_data=()
  for d in $BALL_TRAIN; do ball_data+=(--data "$d"); done
  "$SLPRNET" segment balls "${ball_data[@]}" --model "$FIRST_ONNX" --margin "$margin" \
    --out "$BALLS/balls_train.npz" --threads 2 --no-progress > "$BALLS/balls_train.json"
  ball_data=()
  for d in $BALL_VAL; do ball_data+=(--data "$d"); done
  "$SLPRNET" segment balls "${ball_data[@]}" --model "$FIRST_ONNX" --margin "$margin" \
    --out "$BALLS/balls_val.npz" --threads 2 --no-progress > "$BALLS/balls_val.json"
fi

if has segment; then
  if [[ -n "${RESUME:-}" ]]; then
    seg=(--resume)
  else
    seg=(--config "$SEGMENT_CONFIG")
  fi
  "$SLPRNET" segment train --train "$BALLS/balls_train.npz" --val "$BALLS/balls_val.npz" --out "$SEGMENT_RUN" \
    --threads 2 --quiet "${seg[@]}" > "$SEGMENT_RUN.summary.json"
  rm -rf "$SEGMENT_MODEL" && mkdir -p "$SEGMENT_MODEL"
  cp "$FIRST_ONNX" "$SEGMENT_MODEL/slprnet.onnx"
  cp "$(dirname "$FIRST_ONNX")/slprnet_rotation.onnx" "$SEGMENT_MODEL/"
  "$SLPRNET" segment export --checkpoint "$SEGMENT_RUN/checkpoints/last.pt" --model "$SEGMENT_MODEL/slprnet.onnx" \
    --check-balls "$BALLS/balls_val.npz" --version "$VERSION" > "$SEGMENT_MODEL/segment_export.json"
fi
if [[ -f "$SEGMENT_MODEL/slprnet_segment.onnx" ]]; then
  CROPS_ONNX="$SEGMENT_MODEL/slprnet.onnx"
else
  CROPS_ONNX="$FIRST_ONNX"
fi

if has crops; then
  mkdir -p "$CROPS"
  crop_data=()
  for d in $CROP_TRAIN; do crop_data+=(--data "$d"); done
  "$SLPRNET" rotation crops "${crop_data[@]}" --model "$CROPS_ONNX" \
    --out "$CROPS/crops_train.npz" --threads 2 > "$CROPS/crops_train.json"
  "$SLPRNET" rotation crops --data data/val_mixed --model "$CROPS_ONNX" --out "$CROPS/crops_val.npz" \
    --threads 2 > "$CROPS/crops_val.json"
fi

if has rotation; then
  if [[ -n "${RESUME:-}" ]]; then
    stage=(--resume)
  else
    stage=(--config "$STAGE_CONFIG")
  fi
  "$SLPRNET" rotation train --train "$CROPS/crops_train.npz" --val "$CROPS/crops_val.npz" --out "$STAGE_RUN" \
    --threads 2 "${stage[@]}" > "$STAGE_RUN.summary.json"
fi

if has export; then
  # Export to a staging folder first: the shipped files are replaced only once every check passed.
  # KEEP_FIRST=1 keeps the shipped first stage (its file and its card sections) and exports the later
  # stages beside a copy of it.
  STAGING=runs/export-staging
  rm -rf "$STAGING" && mkdir -p "$STAGING"
  if [[ -n "${KEEP_FIRST:-}" ]]; then
    cp "$ART/slprnet.onnx" "$STAGING/"
    shipped=()
  else
    "$SLPRNET" export --checkpoint "$FIRST" --out "$STAGING/slprnet.onnx" --version "$VERSION" \
      --check-data data/test_single --train-data "$TRAIN_DATA" --threads 2 --overwrite --rtol "$RTOL" \
      --weights-out "$STAGING/slprnet.pt"
    shipped=("$STAGING/slprnet.onnx" "$STAGING/slprnet.pt")
  fi
  if [[ -f "$STAGE_RUN/checkpoints/last.pt" ]]; then
    "$SLPRNET" rotation export --checkpoint "$STAGE_RUN/checkpoints/last.pt" --model "$STAGING/slprnet.onnx" \
      --check-crops "$CROPS/crops_val.npz" --version "$VERSION" --overwrite > "$STAGING/rotation_export.json"
    shipped+=("$STAGING/slprnet_rotation.onnx")
  fi
  if [[ -f "$SEGMENT_RUN/checkpoints/last.pt" ]]; then
    "$SLPRNET" segment export --checkpoint "$SEGMENT_RUN/checkpoints/last.pt" --model "$STAGING/slprnet.onnx" \
      --check-balls "$BALLS/balls_val.npz" --version "$VERSION" --overwrite > "$STAGING/segment_export.json"
    shipped+=("$STAGING/slprnet_segment.onnx")
  fi
  # The model's calibration was fitted behind the stages being replaced: it goes with them.
  rm -f "$ART/slprnet_calibration.json"
  cp "${shipped[@]}" "$ART/"
fi

if has calibrate; then
  "$SLPRNET" calibrate --model "$ART/slprnet.onnx" --data data/val_mixed --data data/cell_val_mixed \
    --data data/sparse_val_mixed --out "$ART/slprnet_calibration.json" --card "$ART/slprnet.card.json" \
    --overwrite --threads 2 --json > "$REPORTS/calibration.json"
fi

if has eval; then
  # The segment stage beside the model first (its card section too): the evaluations run with it.
  if [[ -f "$SEGMENT_RUN/checkpoints/last.pt" ]]; then
    "$SLPRNET" segment export --checkpoint "$SEGMENT_RUN/checkpoints/last.pt" --model "$ART/slprnet.onnx" \
      --check-balls "$BALLS/balls_val.npz" --version "$VERSION" --overwrite > /dev/null
  fi
  # Every bin of each split (50 single-class, 30 mixed) unless LIMIT says fewer.
  for split in test_single test_mixed cell_test_mixed sparse_test_mixed; do
    "$SLPRNET" eval --model "$ART/slprnet.onnx" --data "data/$split" --out "$REPORTS/slprnet_$split" \
      --threads 2 --limit "${LIMIT:-50}"
  done
  # With each bin's part class as the request's class filter (a cell that knows its bin): the Siléane
  # one-object setting, and what passing `classes` buys an integrator.
  "$SLPRNET" eval --model "$ART/slprnet.onnx" --data data/test_single --out "$REPORTS/slprnet_test_single_known" \
    --threads 2 --limit "${LIMIT:-50}" --known-classes
  .venv/bin/python benchmarks/model/rotation_stage.py --model "$ART/slprnet.onnx" --data data/test_single \
    --data data/test_mixed --out "$REPORTS/rotation_stage/report.json" > /dev/null
  # The card: the first stage's sections with the single-class split's metrics (Siléane style, one object
  # per bin), then the rotation stage's section with its error per class and both splits' AP.
  # KEEP_FIRST=1 leaves the first stage's file and its sections of the card as they are (a model whose
  # later stages changed, the first stage's training run no longer at hand).
  if [[ -z "${KEEP_FIRST:-}" ]]; then
    summary=()
    if [[ -f "$RUN.summary.json" && "$FIRST" == "$RUN/checkpoints/last.pt" ]]; then summary=(--train-summary "$RUN.summary.json"); fi
    "$SLPRNET" export --checkpoint "$FIRST" --out "$ART/slprnet.onnx" --version "$VERSION" \
      --check-data data/test_single --train-data "$TRAIN_DATA" --threads 2 --overwrite --rtol "$RTOL" \
      --eval-report "$REPORTS/slprnet_test_single/report.json" "${summary[@]}" --weights-out "$ART/slprnet.pt"
  fi
  evals=(--eval-report "$REPORTS/slprnet_test_single/report.json" --eval-report "$REPORTS/slprnet_test_mixed/report.json"
    --eval-report "$REPORTS/slprnet_cell_test_mixed/report.json" --eval-report "$REPORTS/slprnet_sparse_test_mixed/report.json")
  if [[ -f "$STAGE_RUN/checkpoints/last.pt" ]]; then
    "$SLPRNET" rotation export --checkpoint "$STAGE_RUN/checkpoints/last.pt" --model "$ART/slprnet.onnx" \
      --check-crops "$CROPS/crops_val.npz" --version "$VERSION" --overwrite \
      --train-summary "$STAGE_RUN.summary.json" --crops-summary "$CROPS/crops_train.json" \
      --stage-report "$REPORTS/rotation_stage/report.json" "${evals[@]}" > /dev/null
  else
    "$SLPRNET" rotation card --model "$ART/slprnet.onnx" --stage-report "$REPORTS/rotation_stage/report.json" \
      "${evals[@]}" > /dev/null
  fi
fi
