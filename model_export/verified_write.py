"""Writing an exported ONNX model and its model card, only once the graph is known to be good.

The graph goes to a temporary file beside the target, :func:`model_export.parity.check_parity` compares it
with torch eager, and only then are the model card and the model renamed into place (the model last, so a
model under its final name means a finished export). A failed check leaves neither behind.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import onnx

from model_export.errors import ExportError, ParityError
from model_export.model_card import build_card, card_path_for, carried_section, json_safe
from model_export.parity import ParityReport, ParityTolerance, check_parity, synthetic_clouds
from slprnet.pipeline.calibration import CALIBRATION_FILENAME
from slprnet.pipeline.calibration import card_section as calibration_section

if TYPE_CHECKING:
    from slprnet.network.checkpoint import Checkpoint

__all__ = ["ExportResult", "check_target", "sha256_file", "write_verified"]


@dataclass
class ExportResult:
    """What :func:`model_export.export.export_checkpoint` wrote."""

    path: Path
    card_path: Path
    sha256: str
    size_bytes: int
    metadata: dict[str, str]
    parity: ParityReport | None
    rewrites: dict[str, int] = field(default_factory=dict)
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "card": str(self.card_path),
            "sha256": self.sha256,
            "size_bytes": self.size_bytes,
            "metadata": dict(self.metadata),
            "parity": None if self.parity is None else self.parity.to_dict(),
            "rewrites": dict(self.rewrites),
            "seconds": round(self.seconds, 3),
        }


def sha256_file(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _temp_beside(target: Path, suffix: str) -> Path:
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=suffix, dir=target.parent)
    os.close(fd)
    # mkstemp makes the file private (0600); the model is an artifact to share, so take the usual mode.
    os.chmod(tmp, 0o666 & ~_umask())
    return Path(tmp)


def _write_bytes(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def write_verified(
    proto: onnx.ModelProto,
    out: str | os.PathLike[str],
    checkpoint: Checkpoint,
    clouds: Sequence[np.ndarray] | None,
    *,
    tolerance: ParityTolerance | None = None,
    skip_parity: bool = False,
    threads: int = 1,
    card_context: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> ExportResult:
    """Write ``proto`` to ``out`` (and its model card beside it) only if it passes the parity check.

    Args:
        proto: the graph with its metadata.
        out: target ``.onnx`` path.
        checkpoint: the checkpoint the graph was exported from (the torch side of the parity check).
        clouds: parity clouds (default: :func:`synthetic_clouds`).
        tolerance: parity thresholds.
        skip_parity: write without checking (the card says so).
        threads: onnxruntime threads of the check.
        card_context: extra sections for :func:`model_export.model_card.build_card`.
        overwrite: replace an existing ``out``.

    Raises:
        ExportError: a bad target; ParityError: the check failed. Nothing is left at ``out`` or beside
        it in either case (an existing file stays as it was).
    """
    start = time.perf_counter()
    target = Path(out)
    check_target(target, overwrite)
    card_target = card_path_for(target)
    created = _make_parents(target.parent)
    tmp_model = _temp_beside(target, ".onnx.tmp")
    tmp_card = _temp_beside(card_target, ".json.tmp")
    done = False
    try:
        data = proto.SerializeToString()
        _write_bytes(tmp_model, data)
        report: ParityReport | None = None
        if not skip_parity:
            check = (
                list(clouds)
                if clouds is not None
                else synthetic_clouds(6, checkpoint.model_config.num_points)
            )
            try:
                report = check_parity(checkpoint, tmp_model, check, tolerance=tolerance, threads=threads)
            except (ValueError, RuntimeError) as exc:  # onnxruntime cannot load or run it, bad clouds
                raise ExportError(f"the parity check could not run: {exc}") from None
            if not report.passed:
                raise ParityError(report)
        digest = hashlib.sha256(data).hexdigest()
        metadata = {p.key: p.value for p in proto.metadata_props}
        card = build_card(
            checkpoint=checkpoint,
            model_file=target.name,
            sha256=digest,
            size_bytes=len(data),
            metadata=metadata,
            parity=None if report is None else report.to_dict(),
            context=dict(card_context or {}),
        )
        # A first stage re-exported beside an unchanged rotation stage keeps that stage's section (and
        # its segment stage's).
        carried = carried_section(card_target, target.parent)
        if carried is not None:
            card["rotation_stage"] = carried
        segment = carried_section(card_target, target.parent, "segment_stage")
        if segment is not None:
            card["segment_stage"] = segment
        calibration = target.parent / CALIBRATION_FILENAME
        if calibration.is_file():
            card["score_calibration"] = calibration_section(calibration)
        _write_bytes(
            tmp_card, (json.dumps(json_safe(card), indent=1, allow_nan=False) + "\n").encode("utf-8")
        )
        os.replace(tmp_card, card_target)
        os.replace(tmp_model, target)  # last: a model under its final name means a finished export
        done = True
    finally:
        for tmp in (tmp_model, tmp_card):
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        if not done:
            for directory in created:  # innermost first; only the ones this call made, if still empty
                with contextlib.suppress(OSError):
                    directory.rmdir()
    return ExportResult(
        path=target,
        card_path=card_target,
        sha256=digest,
        size_bytes=len(data),
        metadata=metadata,
        parity=report,
        seconds=time.perf_counter() - start,
    )


def check_target(target: Path, overwrite: bool) -> None:
    if target.suffix != ".onnx":
        raise ExportError(f"--out must name a .onnx file, got {target}")
    if target.is_dir():
        raise ExportError(f"--out {target} is a directory")
    if target.exists() and not overwrite:
        raise ExportError(f"{target} exists; pass --overwrite to replace it")
    for parent in target.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ExportError(f"cannot write {target}: {parent} is not a directory")
            break


def _make_parents(directory: Path) -> list[Path]:
    """Create ``directory`` and its missing parents; returns the ones created, innermost first."""
    missing = []
    for d in (directory, *directory.parents):
        if d.exists():
            break
        missing.append(d)
    directory.mkdir(parents=True, exist_ok=True)
    return missing
