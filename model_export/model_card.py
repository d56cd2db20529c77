"""The model card: a JSON file beside the ONNX model, ``<stem>.card.json`` (``slprnet.onnx`` ->
``slprnet.card.json``).

Format ``slprnet-model-card`` version 1, sections:

- ``model``: name, version, file name, sha256 and size of the ``.onnx`` file, input and outputs, the
  ``metadata_props``;
- ``classes``: index (1..C), name, symmetry spec, Lambda, diameter (m) of every class;
- ``architecture``: the ``SLPRNetConfig`` of the network;
- ``training``: config name and hash, the complete training config, steps, epochs, best metric, plus
  what the run recorded (the last train / validation records of ``metrics.jsonl``; wall time and time per
  step from a ``slprnet train --json`` summary when given), ``null`` for what was not recorded;
- ``data``: the training dataset's manifest summary (path, scenes, seed, split) when known, and which
  clouds the parity check ran on;
- ``metrics``: the evaluation report (``slprnet eval``'s ``report.json``) when given, else ``null``;
- ``parity``: the :class:`model_export.parity.ParityReport`, or ``{"skipped": true}``;
- ``export``: time, command, checkpoint and its sha256, opset and tool versions, graph rewrites.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from slprnet.network.checkpoint import Checkpoint

FORMAT = "slprnet-model-card"
VERSION = 1
# The parts of an evaluation report (slprnet.evaluation.runner.evaluate) copied into the card.
EVAL_KEYS = (
    "method",
    "method_params",
    "mean_ap",
    "objects",
    "seconds_per_scene",
    "seconds_per_scene_mean",
    "scenes",
    "protocol",
    "occlusion",
    "dataset",
    "model",
    "command",
)


def card_path_for(model_path: str | os.PathLike[str]) -> Path:
    """``<dir>/<stem>.card.json`` for ``<dir>/<stem>.onnx``."""
    p = Path(model_path)
    return p.with_name(f"{p.stem}.card.json")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _read_json(path: Path, what: str) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{what} {path} is not JSON ({exc})") from None


def eval_metrics(report_path: str | os.PathLike[str]) -> dict[str, Any]:
    """The card's ``metrics`` section from an ``slprnet eval`` ``report.json``.

    Raises:
        FileNotFoundError: no such file; ValueError: not JSON, or not an evaluation report.
    """
    path = Path(report_path)
    report = _read_json(path, "evaluation report")
    if not isinstance(report, dict) or "mean_ap" not in report or not isinstance(report.get("objects"), dict):
        raise ValueError(f"{path} is not an slprnet evaluation report (no mean_ap / objects)")
    out = {key: report[key] for key in EVAL_KEYS if key in report}
    out["report"] = str(path)
    out["report_sha256"] = _sha256(path)
    return out


def training_summary(summary_path: str | os.PathLike[str]) -> dict[str, Any]:
    """What an ``slprnet train --json`` summary adds to the ``training`` section.

    Raises:
        FileNotFoundError: no such file; ValueError: not JSON or not a training summary.
    """
    path = Path(summary_path)
    summary = _read_json(path, "training summary")
    if not isinstance(summary, dict) or "steps" not in summary:
        raise ValueError(f"{path} is not an slprnet train --json summary (no steps)")
    keys = ("wall_time_s", "s_per_step", "first_train_loss", "final_train_loss", "final_val", "run_dir")
    out = {key: summary.get(key) for key in keys}
    out["summary_steps"] = summary.get("steps")
    out["summary_config_hash"] = summary.get("config_hash")
    return out


def dataset_summary(dataset_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """A dataset manifest's provenance: path, scene count, seeds, split, points, classes, generator.

    Raises:
        FileNotFoundError: no manifest; ValueError: not a scene dataset manifest.
    """
    root = Path(dataset_dir)
    manifest = _read_json(root / "manifest.json", "dataset manifest")
    if not isinstance(manifest, dict) or manifest.get("format") != "slprnet-scenes":
        raise ValueError(f"{root} is not an slprnet scene dataset (manifest format)")
    raw_generator = manifest.get("generator")
    generator: dict[str, Any] = raw_generator if isinstance(raw_generator, dict) else {}
    return {
        "path": str(root),
        "scenes": manifest.get("num_scenes", len(manifest.get("scenes", []))),
        "seed": manifest.get("seed"),
        "base_seed": manifest.get("base_seed"),
        "split": manifest.get("split"),
        "n_points": manifest.get("n_points"),
        "class_names": manifest.get("class_names"),
        "created_by": manifest.get("created_by"),
        "generator": {
            key: generator.get(key)
            for key in ("preset", "mode", "min_objects", "max_objects", "noise", "bin", "camera_height_m")
            if key in generator
        },
    }


def _run_records(checkpoint: Checkpoint) -> dict[str, Any]:
    """The last ``train`` and ``val`` records of the run's ``metrics.jsonl`` (``RUN/checkpoints/x.pt``)."""
    if checkpoint.path is None or checkpoint.path.parent.name != "checkpoints":
        return {}
    run = checkpoint.path.parent.parent
    metrics = run / "metrics.jsonl"
    out: dict[str, Any] = {"run_dir": str(run)}
    run_config = run / "config.json"
    if run_config.is_file():
        try:
            recorded = json.loads(run_config.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            recorded = {}
        # A fine-tuned run names the checkpoint its weights started from (slprnet train --init), and the
        # one its learned sampler came from when that was another (--init-sampler).
        out["init_from"] = recorded.get("init_from")
        out["init_sampler_from"] = recorded.get("init_sampler_from")
    if not metrics.is_file():
        return out
    last: dict[str, dict[str, Any]] = {}
    for line in metrics.read_text(encoding="utf-8").splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by an interrupted run
        if isinstance(rec, dict) and rec.get("kind") in ("train", "val"):
            last[str(rec["kind"])] = rec
    out["last_train_record"] = last.get("train")
    out["last_val_record"] = last.get("val")
    return out


def build_card(
    *,
    checkpoint: Checkpoint,
    model_file: str,
    sha256: str,
    size_bytes: int,
    metadata: Mapping[str, str],
    parity: Mapping[str, Any] | None,
    context: Mapping[str, Any],
) -> dict[str, Any]:
    """The model card dict (see the module docstring).

    Args:
        checkpoint: the exported checkpoint.
        model_file: the ``.onnx`` file name (relative to the card).
        sha256, size_bytes: of the ``.onnx`` file.
        metadata: its ``metadata_props``.
        parity: ``ParityReport.to_dict()``, or None when skipped.
        context: optional sections ``training`` (merged into the checkpoint's), ``data``, ``metrics``,
            ``export``.
    """
    from model_export.metadata import symmetry_specs

    cfg = checkpoint.model_config
    specs = symmetry_specs(checkpoint.symmetries)
    config = checkpoint.config if isinstance(checkpoint.config, Mapping) else {}
    training: dict[str, Any] = {
        "config_name": config.get("name"),
        "config_hash": checkpoint.config_hash,
        "steps": checkpoint.step,
        "epochs": checkpoint.epoch,
        "best_metric": checkpoint.best_metric if _finite(checkpoint.best_metric) else None,
        "slprnet_version": checkpoint.slprnet_version,
        "command": None,
        "wall_time_s": None,
        "config": dict(config),
    }
    training.update(_run_records(checkpoint))
    training.update(dict(context.get("training", {})))
    data = {"train": None, "parity_check": None}
    data.update(dict(context.get("data", {})))
    k, c = cfg.num_samples, len(checkpoint.class_names)
    return {
        "format": FORMAT,
        "version": VERSION,
        "model": {
            "name": metadata.get("name"),
            "version": metadata.get("version"),
            "file": model_file,
            "sha256": sha256,
            "size_bytes": int(size_bytes),
            "units": "m",
            "input": {"name": "points", "dtype": "float32", "shape": ["batch", cfg.num_points, 3]},
            "outputs": [
                {"name": "sample_index", "dtype": "int64", "shape": ["batch", k]},
                {"name": "class_logits", "dtype": "float32", "shape": ["batch", k, c + 1]},
                {"name": "center", "dtype": "float32", "shape": ["batch", k, 3]},
                {"name": "rotation", "dtype": "float32", "shape": ["batch", k, 3, 3]},
                {"name": "visibility", "dtype": "float32", "shape": ["batch", k]},
            ],
            "metadata": dict(metadata),
        },
        "classes": [
            {
                "index": i + 1,
                "name": name,
                "symmetry": specs[i],
                "Lambda": [float(v) for v in checkpoint.Lambda[i]],
                "diameter_m": float(checkpoint.diameters[i]),
            }
            for i, name in enumerate(checkpoint.class_names)
        ],
        "architecture": cfg.to_dict(),
        "training": training,
        "data": data,
        "metrics": context.get("metrics"),
        "parity": dict(parity) if parity is not None else {"skipped": True},
        "export": dict(context.get("export", {})),
    }


def _finite(value: float) -> bool:
    return math.isfinite(value)


def json_safe(value: Any) -> Any:
    """``value`` with NaN / infinite floats replaced by None (JSON has no such numbers)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def read_card(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load a model card; ValueError when it is not one."""
    card = _read_json(Path(path), "model card")
    if not isinstance(card, dict) or card.get("format") != FORMAT:
        raise ValueError(f"{path} is not an slprnet model card")
    return card


def carried_section(
    card: str | os.PathLike[str], folder: str | os.PathLike[str], name: str = "rotation_stage"
) -> dict[str, Any] | None:
    """The section ``name`` (``rotation_stage``, ``segment_stage``) of the model card at ``card`` when the
    stage file it describes lies unchanged (same sha256) in ``folder``, for a first stage re-exported
    beside the same stage; None otherwise. The measurements it holds (the rotation error, evaluations) are
    left out: they were measured behind the first stage being replaced (:func:`refresh_card_section`
    measures them anew)."""
    path = Path(card)
    if not path.is_file():
        return None
    try:
        section = json.loads(path.read_text()).get(name)
    except (OSError, ValueError, AttributeError):
        return None
    if not isinstance(section, dict) or "file" not in section:
        return None
    stage = Path(folder) / str(section["file"])
    if not stage.is_file() or hashlib.sha256(stage.read_bytes()).hexdigest() != section.get("sha256"):
        return None
    measured: dict[str, Any] = {"rotation_error": None, "evaluations": []}
    return {**section, **{k: v for k, v in measured.items() if k in section}}
