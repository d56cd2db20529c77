"""Export of the rotation stage: ``slprnet_rotation.onnx`` beside the first stage's graph.

The graph takes a batch of crops (``crop_points [M, P, 3]``, ``crop_view [M, 3]``, ``crop_class [M]``,
dynamic ``M``) and gives ``rotation_logits [M, G]`` (:mod:`slprnet.pipeline.rotation_stage`). Its
``metadata_props`` name the classes (the first stage's, in its order: the two are one model), ``G``,
``P``, the version and the training provenance. The parity check runs torch and onnxruntime on stored
crops and compares the logits and the top-1 grid rotation; the file is written to a temporary name and
renamed only once the check passed, so a failed export leaves nothing that looks valid.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model_export.errors import ExportError
from model_export.metadata import set_metadata
from model_export.model_card import carried_section
from model_export.stage_export import (
    check_classes,
    provenance,
    stage_target,
    torch_against_onnx,
    trace_stage,
    write_card_section,
    write_checked,
)
from slprnet.pipeline.rotation_stage import INPUT_NAMES, OUTPUT_NAME, STAGE_FILENAME, onnx_rotation_network
from slprnet.training.rotation_crops import CropSet
from slprnet.training.rotation_loop import (
    RotationTrainConfig,
    load_rotation_checkpoint,
    make_batch,
    network_from_checkpoint,
)

# Relative tolerance of the logits against their range; the top-1 rotation must agree on nearly all crops
# (ties between two neighbouring grid rotations can swap under float rounding).
LOGIT_RTOL = 1e-3
TOP1_AGREEMENT = 0.995


class RotationExportError(Exception):
    """The exporter failed or the parity check did not pass."""


def parity(
    net: torch.nn.Module, onnx_path: Path, crops: CropSet, config: RotationTrainConfig, limit: int = 2048
) -> dict[str, Any]:
    """Torch against onnxruntime on up to ``limit`` stored crops: the largest logit difference relative to
    the logits' range, and the share of crops whose top-1 grid rotation agrees."""
    runtime = onnx_rotation_network(onnx_path)
    idx = np.arange(min(limit, len(crops)))
    batch = make_batch(crops, idx, config.crop_points, np.random.default_rng(0), False, 0.0)
    want, got, diff = torch_against_onnx(net, runtime, batch)
    return {
        "crops": len(idx),
        "max_rel_diff": diff,
        "top1_agreement": float(np.mean(got.argmax(1) == want.argmax(1))),
    }


def export_rotation_stage(
    checkpoint: str | os.PathLike[str],
    first_stage: str | os.PathLike[str],
    check_crops: str | os.PathLike[str],
    version: str | None = None,
    overwrite: bool = False,
    card_context: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Export a trained stage beside the first stage's graph ``first_stage`` (as ``slprnet_rotation.onnx``,
    which :func:`slprnet.pipeline.loading.load_model` finds there).

    The first stage's model card (``<stem>.card.json`` beside it), when there is one, gets the stage's
    section (:func:`card_section`) with ``card_context`` (training summary, crop counts, reports).

    Returns:
        The export record (path, sha256, parity, metadata), which the model card carries.

    Raises:
        FileNotFoundError: no checkpoint, first stage or crops.
        FileExistsError: the stage exists and ``overwrite`` is false.
        ValueError: the checkpoint's classes are not the first stage's.
        RotationExportError: the exporter failed or parity did not pass.
    """
    first, target, first_meta = stage_target(first_stage, STAGE_FILENAME, overwrite)
    payload = load_rotation_checkpoint(checkpoint)
    first_names = check_classes(payload["class_names"], first_meta)
    crops = CropSet.load(check_crops)
    config = RotationTrainConfig.from_dict(payload["config"])
    net = network_from_checkpoint(payload)
    try:
        proto = trace_stage(net, config.crop_points, len(first_names), INPUT_NAMES, OUTPUT_NAME)
    except ExportError as exc:
        raise RotationExportError(str(exc)) from None
    metadata = {
        "class_names": json.dumps(first_names),
        "symmetries": json.dumps(payload["symmetries"]),
        "grid_size": str(config.grid_size),
        "crop_points": str(config.crop_points),
        "grid": "super-Fibonacci (slprnet.geometry.rotations.super_fibonacci_rotations)",
        "version": version or first_meta.get("version", ""),
        **provenance(payload),
    }
    set_metadata(proto, metadata)
    record = write_checked(
        proto,
        target,
        lambda path: parity(net, path, crops, config),
        lambda r: r["max_rel_diff"] <= LOGIT_RTOL and r["top1_agreement"] >= TOP1_AGREEMENT,
        RotationExportError,
    )
    record["metadata"] = metadata
    card = write_card_section(first, "rotation_stage", card_section(record, payload, card_context or {}))
    if card is not None:
        record["card"] = str(card)
    return record


def refresh_card_section(first_stage: str | os.PathLike[str], card_context: dict[str, Any]) -> dict[str, Any]:
    """Write the stage's rotation error and the pipeline's evaluations (``card_context``: ``stage_report``,
    ``eval_reports``) into the card of ``first_stage`` without re-exporting the stage: for a stage kept
    behind a new first stage.

    Raises:
        FileNotFoundError: no card beside the first stage.
        ValueError: the card has no section for the stage file beside it (or that file changed).
    """
    first = Path(first_stage)
    card = first.with_name(f"{first.stem}.card.json")
    if not card.is_file():
        raise FileNotFoundError(f"no model card at {card}")
    section = carried_section(card, first.parent)
    if section is None:
        raise ValueError(f"{card} has no rotation_stage section for an unchanged {STAGE_FILENAME} beside it")
    section["rotation_error"] = card_context.get("stage_report")
    section["evaluations"] = [
        {k: report.get(k) for k in _EVAL_KEYS} for report in card_context.get("eval_reports", [])
    ]
    write_card_section(first, "rotation_stage", section)
    return section


# The parts of an evaluation report the card keeps per split.
_EVAL_KEYS = (
    "dataset",
    "scenes",
    "mean_ap",
    "objects",
    "seconds_per_scene",
    "seconds_per_scene_mean",
    "occlusion",
)


def card_section(record: dict[str, Any], payload: dict[str, Any], context: dict[str, Any]) -> dict[str, Any]:
    """The model card's ``rotation_stage`` section: the file, its interface and metadata, the parity check,
    the training (config, steps, wall time, crops) and, when given, the stage's rotation error per class
    (``benchmarks/model/rotation_stage.py``) and the AP of the served pipeline per test split."""
    section: dict[str, Any] = {
        "file": record["file"],
        "sha256": record["sha256"],
        "bytes": record["bytes"],
        "inputs": {
            "crop_points": "float32 [M, P, 3]",
            "crop_view": "float32 [M, 3]",
            "crop_class": "int64 [M]",
        },
        "outputs": {OUTPUT_NAME: "float32 [M, G]"},
        "metadata": record["metadata"],
        "parity": record["parity"],
        "training": {
            "config": payload["config"],
            "steps": int(payload["step"]),
            "wall_time_s": round(float(payload["wall_s"]), 1),
            "summary": context.get("train_summary"),
            "crops": context.get("crops_summary"),
        },
        "rotation_error": context.get("stage_report"),
        "evaluations": [{k: report.get(k) for k in _EVAL_KEYS} for report in context.get("eval_reports", [])],
    }
    return section
