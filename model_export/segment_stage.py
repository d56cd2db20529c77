"""Export of the segment stage: ``slprnet_segment.onnx`` beside the first stage's graph.

The graph takes a batch of balls (``ball_points [M, P, 3]``, ``ball_view [M, 3]``, ``ball_class [M]``,
dynamic ``M``) and gives ``mask_logits [M, P]`` (:mod:`slprnet.pipeline.segment_stage`). Its
``metadata_props`` name the classes (the first stage's, in its order), ``P``, the reach's margin, the
version and the training provenance. The parity check runs torch and onnxruntime on stored balls and
compares the logits and the masks; the file is written to a temporary name and renamed only once the
check passed, so a failed export leaves nothing that looks valid. The model card beside the first stage
gets a ``segment_stage`` section.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model_export.errors import ExportError
from model_export.metadata import set_metadata
from model_export.stage_export import (
    check_classes,
    provenance,
    stage_target,
    torch_against_onnx,
    trace_stage,
    write_card_section,
    write_checked,
)
from slprnet.pipeline.segment_stage import (
    INPUT_NAMES,
    OUTPUT_NAME,
    SEGMENT_FILENAME,
    SegmentStageInfo,
    onnx_segment_network,
)
from slprnet.training.segment_balls import BallSet
from slprnet.training.segment_loop import (
    SegmentTrainConfig,
    load_segment_checkpoint,
    make_batch,
    network_from_checkpoint,
)

# The masks must agree on nearly every point (a logit within rounding of 0 can flip). The logits' own
# tolerance is looser than the rotation stage's: the edge convolution's nearest neighbours are chosen on
# float32 distances, and a neighbour at a tie swaps between torch and onnxruntime, moving that point's
# logit by ~1e-3 of the range (measured on the shipped stage's validation balls).
LOGIT_RTOL = 1e-2
MASK_AGREEMENT = 0.999


class SegmentExportError(Exception):
    """The exporter failed or the parity check did not pass."""


def parity(
    net: torch.nn.Module, onnx_path: Path, balls: BallSet, config: SegmentTrainConfig, limit: int = 1024
) -> dict[str, Any]:
    """Torch against onnxruntime on up to ``limit`` stored balls: the largest logit difference relative to
    the logits' range, and the share of points whose mask agrees."""
    runtime = onnx_segment_network(onnx_path)
    idx = np.arange(min(limit, len(balls)))
    batch = make_batch(balls, idx, config.ball_points, np.random.default_rng(0), False, 0.0)
    want, got, diff = torch_against_onnx(net, runtime, batch)
    return {
        "balls": len(idx),
        "max_rel_diff": diff,
        "mask_agreement": float(np.mean((got > 0) == (want > 0))),
    }


def export_segment_stage(
    checkpoint: str | os.PathLike[str],
    first_stage: str | os.PathLike[str],
    check_balls: str | os.PathLike[str],
    version: str | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Export a trained stage beside the first stage's graph ``first_stage`` (as ``slprnet_segment.onnx``,
    which :func:`slprnet.pipeline.loading.load_model` finds there); the model card beside it, when there
    is one, gets its ``segment_stage`` section.

    Returns:
        The export record (path, sha256, parity, metadata), which the model card carries.

    Raises:
        FileNotFoundError: no checkpoint, first stage or balls.
        FileExistsError: the stage exists and ``overwrite`` is false.
        ValueError: the checkpoint's classes are not the first stage's.
        SegmentExportError: the exporter failed or parity did not pass.
    """
    first, target, first_meta = stage_target(first_stage, SEGMENT_FILENAME, overwrite)
    payload = load_segment_checkpoint(checkpoint)
    names = check_classes(payload["class_names"], first_meta)
    balls = BallSet.load(check_balls)
    config = SegmentTrainConfig.from_dict(payload["config"])
    net = network_from_checkpoint(payload)
    try:
        proto = trace_stage(net, config.ball_points, len(names), INPUT_NAMES, OUTPUT_NAME)
    except ExportError as exc:
        raise SegmentExportError(str(exc)) from None
    info = SegmentStageInfo(
        tuple(names), config.ball_points, config.margin_factor, version or first_meta.get("version", "")
    )
    metadata = {**info.metadata(), **provenance(payload)}
    set_metadata(proto, metadata)
    record = write_checked(
        proto,
        target,
        lambda path: parity(net, path, balls, config),
        lambda r: r["max_rel_diff"] <= LOGIT_RTOL and r["mask_agreement"] >= MASK_AGREEMENT,
        SegmentExportError,
    )
    record["metadata"] = metadata
    section = {
        **{k: record[k] for k in ("file", "sha256", "bytes", "parity")},
        "ball_points": config.ball_points,
        "margin_factor": config.margin_factor,
        "training": {"steps": int(payload["step"]), "wall_s": round(float(payload["wall_s"]), 1)},
    }
    card = write_card_section(first, "segment_stage", section)
    if card is not None:
        record["card"] = str(card)
    return record
