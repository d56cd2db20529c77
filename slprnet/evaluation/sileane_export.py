"""Evaluation results in the Siléane layout, so the public Siléane tools can score the files we score.

Conventions: as :mod:`slprnet.scenes.sileane` — metres; poses in the layout are in the *world* frame (the
bin frame of our data, ``p_world = T_world_camera @ p_camera``) of the object's inertial frame (our mesh
frame); detections in memory are ``T_camera_object`` (:class:`~slprnet.evaluation.runner.Detection`).

Layout written under ``REPORT_DIR/sileane/``, one folder per object, by
:func:`slprnet.scenes.sileane.export_sileane` (camera_params.txt, mesh.ply, poseutils.json, depth/,
segmentation/, gt/) for the evaluated scenes, plus::

    <object>/results/<scene>.json   [{"R": 3x3, "t": [x, y, z], "score": s}, ...]   (world frame)

A results file is written for every scene that has a ground-truth file in the folder (the scenes holding
that object; an empty list when nothing was detected). Detections of an object in a scene without it are
not written: the protocol scores a scene only for the objects it contains. Scene names are the dataset's
scene indices, zero-padded to six digits, as in the scene export.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from slprnet.evaluation.runner import Detection
from slprnet.geometry.transforms import invert_transform
from slprnet.scenes.shard import Dataset
from slprnet.scenes.shard_writer import write_json_atomic
from slprnet.scenes.sileane import export_sileane, read_camera_params

__all__ = ["SILEANE_DIR", "export_results", "read_results"]

SILEANE_DIR = "sileane"


def _first_scenes(dataset: Dataset, n: int) -> Dataset:
    """The same dataset restricted to its first ``n`` scenes (what an evaluation with ``limit`` saw)."""
    manifest = dict(dataset.manifest)
    manifest["scenes"] = list(dataset.manifest["scenes"][:n])
    manifest["num_scenes"] = n
    return Dataset(dataset.root, manifest)


def _pose_json(T_world_camera: np.ndarray, det: Detection) -> dict[str, Any]:
    T = np.eye(4)
    T[:3, :3] = np.asarray(det.R, dtype=np.float64)
    T[:3, 3] = np.asarray(det.t, dtype=np.float64)
    W = T_world_camera @ T
    return {"R": W[:3, :3].tolist(), "t": W[:3, 3].tolist(), "score": float(det.score)}


def export_results(
    report_dir: str | os.PathLike[str],
    dataset: Dataset,
    detections_per_scene: Sequence[Sequence[Detection]],
    overwrite: bool = True,
) -> dict[str, Any]:
    """Write ground truth and detections of the evaluated scenes in the Siléane layout.

    Args:
        report_dir: the report directory; files go to ``report_dir/sileane/``.
        dataset: the evaluated dataset.
        detections_per_scene: the detections of scenes ``0..n-1`` (scene ``i`` at position ``i``: the
            evaluation runs the first ``n`` scenes), poses ``T_camera_object``.
        overwrite: replace object folders left by an earlier export.

    Returns:
        ``{"out": path, "objects": {name: scenes}, "results": {name: detections written}}``.

    Raises:
        ValueError: more detection lists than scenes, or a detection of an object the dataset lacks.
    """
    n = len(detections_per_scene)
    if n > len(dataset):
        raise ValueError(f"detections for {n} scenes, but the dataset has {len(dataset)}")
    names = dataset.object_names
    for i, dets in enumerate(detections_per_scene):
        unknown = sorted({d.class_name for d in dets} - set(names))
        if unknown:
            raise ValueError(f"scene {i}: detections of {unknown}, not objects of this dataset ({names})")
    out = Path(report_dir) / SILEANE_DIR
    out.mkdir(parents=True, exist_ok=True)
    summary = export_sileane(_first_scenes(dataset, n), out, overwrite=overwrite)
    written = dict.fromkeys(names, 0)
    for name in names:
        folder = out / name
        (folder / "results").mkdir(exist_ok=True)
        for gt_file in sorted((folder / "gt").glob("*.json")):
            index = int(gt_file.stem)
            T_world_camera = np.asarray(dataset.read_arrays(index, ("T_world_camera",))["T_world_camera"])
            dets = [d for d in detections_per_scene[index] if d.class_name == name]
            dets.sort(key=lambda d: -float(d.score))
            write_json_atomic(
                folder / "results" / gt_file.name, [_pose_json(T_world_camera, d) for d in dets]
            )
            written[name] += len(dets)
    return {"out": summary["out"], "objects": summary["objects"], "results": written}


def read_results(report_dir: str | os.PathLike[str]) -> dict[str, dict[str, list[Detection]]]:
    """Read back :func:`export_results`' detections: ``{object: {scene name: [Detection, ...]}}``, poses
    converted to ``T_camera_object`` with each folder's ``camera_params.txt``.

    Raises:
        ValueError: no ``sileane/`` export under ``report_dir``, or a malformed results file.
    """
    root = Path(report_dir) / SILEANE_DIR
    if not root.is_dir():
        raise ValueError(f"{root}: no Siléane export here")
    out: dict[str, dict[str, list[Detection]]] = {}
    for folder in sorted(p for p in root.iterdir() if (p / "results").is_dir()):
        T_camera_world = invert_transform(read_camera_params(folder / "camera_params.txt").T_world_camera)
        scenes: dict[str, list[Detection]] = {}
        for path in sorted((folder / "results").glob("*.json")):
            scenes[path.stem] = [
                _detection(folder.name, T_camera_world, entry, path) for entry in _json_list(path)
            ]
        out[folder.name] = scenes
    return out


def _json_list(path: Path) -> list[Mapping[str, Any]]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: unreadable results file ({exc})") from None
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a list of {{R, t, score}}, got {type(data).__name__}")
    return data


def _detection(name: str, T_camera_world: np.ndarray, entry: Mapping[str, Any], path: Path) -> Detection:
    try:
        R = np.asarray(entry["R"], dtype=np.float64)
        t = np.asarray(entry["t"], dtype=np.float64)
        score = float(entry["score"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: a result needs R (3x3), t (3) and score ({exc})") from None
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"{path}: R must be 3x3 and t of length 3, got {R.shape} and {t.shape}")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    C = T_camera_world @ T
    return Detection(name, C[:3, :3].copy(), C[:3, 3].copy(), score)
