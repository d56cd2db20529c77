"""What the exports of the per-instance stages share (the rotation stage, the segment stage): tracing the
network to ONNX with a dynamic batch of instances, and writing the graph only once its parity check passed.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch

from model_export.errors import ExportError
from model_export.export import quiet_onnx_export
from model_export.metadata import get_metadata

OPSET = 18


def trace_stage(
    net: torch.nn.Module,
    points_per_instance: int,
    num_classes: int,
    input_names: Sequence[str],
    output_name: str,
) -> onnx.ModelProto:
    """The ONNX graph of a stage network ``(points [M, P, 3], view [M, 3], class [M]) -> output``, dynamic
    ``M``.

    Raises:
        ExportError: the exporter failed.
    """
    m = torch.export.Dim("instances", min=1, max=65536)
    example = (
        torch.zeros(3, points_per_instance, 3),
        torch.nn.functional.normalize(torch.ones(3, 3), dim=1),
        torch.ones(3, dtype=torch.int64).clamp_max(num_classes),
    )
    program = quiet_onnx_export(
        net,
        example,
        input_names=list(input_names),
        output_names=[output_name],
        dynamic_shapes=({0: m}, {0: m}, {0: m}),
        opset_version=OPSET,
    )
    if program is None:
        raise ExportError("torch.onnx.export returned no program")
    return program.model_proto


def write_checked(
    proto: onnx.ModelProto,
    target: Path,
    check: Callable[[Path], dict[str, Any]],
    passed: Callable[[dict[str, Any]], bool],
    failure: type[Exception],
) -> dict[str, Any]:
    """Save ``proto`` under a temporary name, run ``check`` on that file, and rename it to ``target`` only
    when ``passed`` accepts the check's report; otherwise remove it and raise ``failure``.

    Returns:
        ``{path, file, sha256, bytes, parity}`` of the written file.
    """
    tmp = target.with_name(target.name + ".partial")
    try:
        onnx.save(proto, str(tmp))
        report = check(tmp)
        if not passed(report):
            raise failure(f"parity failed: {report}")
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()
    return {
        "path": str(target),
        "file": target.name,
        "sha256": hashlib.sha256(target.read_bytes()).hexdigest(),
        "bytes": target.stat().st_size,
        "parity": report,
    }


def stage_target(
    first_stage: str | os.PathLike[str], filename: str, overwrite: bool
) -> tuple[Path, Path, dict[str, str]]:
    """The first stage's graph, the stage's file beside it and the first stage's metadata.

    Raises:
        FileNotFoundError: no first stage.
        FileExistsError: the stage's file exists and ``overwrite`` is false.
    """
    first = Path(first_stage)
    if not first.is_file():
        raise FileNotFoundError(f"no first stage at {first}")
    target = first.parent / filename
    if target.exists() and not overwrite:
        raise FileExistsError(f"{target} exists (pass overwrite to replace it)")
    return first, target, get_metadata(onnx.load(str(first), load_external_data=False))


def check_classes(stage_classes: Sequence[str], first_meta: dict[str, str]) -> list[str]:
    """The first stage's classes; ValueError when the stage was trained on others (or another order)."""
    first_names = list(json.loads(first_meta["class_names"]))
    if list(stage_classes) != first_names:
        raise ValueError(f"the stage's classes {list(stage_classes)} are not the first stage's {first_names}")
    return first_names


def provenance(payload: dict[str, Any]) -> dict[str, str]:
    """The training and export fields of a stage's ``metadata_props`` (from its checkpoint ``payload``)."""
    return {
        "training_steps": str(int(payload["step"])),
        "training_wall_s": str(round(float(payload["wall_s"]), 1)),
        "config": json.dumps(payload["config"], sort_keys=True),
        "torch_version": torch.__version__,
        "exported_at": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "opset": str(OPSET),
    }


def write_card_section(first: Path, name: str, section: dict[str, Any]) -> Path | None:
    """Set the section ``name`` of the model card beside ``first`` (atomically); None when there is none."""
    card = first.with_name(f"{first.stem}.card.json")
    if not card.is_file():
        return None
    data = json.loads(card.read_text())
    data[name] = section
    tmp = card.with_name(card.name + ".partial")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, card)
    return card


def torch_against_onnx(
    net: torch.nn.Module, runtime: Callable[..., np.ndarray], batch: Mapping[str, torch.Tensor]
) -> tuple[np.ndarray, np.ndarray, float]:
    """The outputs of ``net`` (torch) and ``runtime`` (onnxruntime) on one batch (``points``, ``view``,
    ``classes``), and the largest difference between them relative to the torch output's range."""
    with torch.no_grad():
        want = net(batch["points"], batch["view"], batch["classes"]).numpy()
    got = runtime(batch["points"].numpy(), batch["view"].numpy(), batch["classes"].numpy())
    scale = float(np.ptp(want)) or 1.0
    return want, got, float(np.abs(got - want).max() / scale)
