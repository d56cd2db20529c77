"""Training and evaluation crops of the rotation stage, from shard datasets.

Per scene, two kinds of crop per instance (both the segment of :mod:`slprnet.pipeline.rotation_stage`):

- ``true``: the instance's own points of the stored cloud inside the bin's cavity (the ground-truth mask);
- ``predicted``: the segment the first stage gives at inference (the service's own
  :class:`~slprnet.pipeline.estimator.PoseEstimator`, network and clustering, no ICP), matched to the
  ground-truth instance most of its points belong to, kept when the first stage's class is that
  instance's and at least half its points are.

A crop is stored as ``STORED_POINTS`` points resampled from the segment plus the segment's centroid, so
training can draw the stage's ``P`` points and centre them exactly as :func:`crop_input` does at inference.

File format (``.npz``, written to a temporary name then renamed): ``points (M, S, 3) float32`` camera frame,
``centre (M, 3)``, ``R (M, 3, 3)`` ground truth, ``class_index (M,)`` in ``class_names`` order (1..C),
``diameter (M,)``, ``occlusion (M,)``, ``segment_points (M,)``, ``purity (M,)``, ``predicted (M,)`` bool,
``scene (M,)``, and ``class_names`` / ``symmetries`` (JSON strings).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from slprnet.pipeline.preprocess import roi_mask
from slprnet.pipeline.types import EstimateOptions
from slprnet.scenes.container import dataset_bin_roi
from slprnet.scenes.shard import load_dataset

STORED_POINTS = 256
_KEYS = ("points", "class_id", "instance_id", "inst_R", "inst_class", "inst_occlusion")
_FIELDS = (
    "points",
    "centre",
    "R",
    "class_index",
    "diameter",
    "occlusion",
    "segment_points",
    "purity",
    "predicted",
    "scene",
)


@dataclass
class CropSet:
    """Crops in memory (the arrays of the file format); ``class_names`` / ``symmetries`` of the classes."""

    arrays: dict[str, np.ndarray]
    class_names: list[str]
    symmetries: list[str]

    def __len__(self) -> int:
        return len(self.arrays["class_index"])

    def subset(self, mask: np.ndarray) -> CropSet:
        return CropSet({k: v[mask] for k, v in self.arrays.items()}, self.class_names, self.symmetries)

    def save(self, path: str | os.PathLike[str]) -> None:
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".partial.npz")
        payload: dict[str, Any] = {
            "class_names": json.dumps(self.class_names),
            "symmetries": json.dumps(self.symmetries),
            **self.arrays,
        }
        np.savez(tmp, **payload)
        os.replace(tmp, target)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> CropSet:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in _FIELDS if k not in data]
            if missing:
                raise ValueError(f"{path} is not a crop file: it lacks {missing}")
            arrays = {k: data[k] for k in _FIELDS}
            return cls(arrays, json.loads(str(data["class_names"])), json.loads(str(data["symmetries"])))

    @classmethod
    def concatenate(cls, parts: Sequence[CropSet]) -> CropSet:
        if not parts:
            raise ValueError("no crop sets to concatenate")
        names = parts[0].class_names
        for p in parts[1:]:
            if p.class_names != names:
                raise ValueError(f"crop sets of different classes: {names} and {p.class_names}")
        arrays = {k: np.concatenate([p.arrays[k] for p in parts]) for k in _FIELDS}
        return cls(arrays, names, parts[0].symmetries)


def _stored(segment: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    pick = rng.choice(len(segment), size=STORED_POINTS, replace=len(segment) < STORED_POINTS)
    return segment[pick].astype(np.float32), segment.mean(axis=0).astype(np.float32)


def match_segment(segment: np.ndarray, tree: cKDTree, instance_id: np.ndarray) -> tuple[int, float]:
    """The ground-truth instance most of a segment's points belong to, and that share (its purity).

    Args:
        segment: ``(M_i, 3)`` points of the scene cloud (each lies on a stored point).
        tree: KD-tree of the scene's stored points.
        instance_id: ``(N,)`` the stored points' instances (``-1``: background).

    Returns:
        ``(instance, purity)``; ``(-1, 0.0)`` when no point lies on an instance.
    """
    _, nearest = tree.query(segment)
    owners = instance_id[nearest]
    owners = owners[owners >= 0]
    if len(owners) == 0:
        return -1, 0.0
    counts = np.bincount(owners)
    j = int(np.argmax(counts))
    return j, float(counts[j]) / len(segment)


def build_crops(
    dataset_dir: str | os.PathLike[str],
    class_names: Sequence[str],
    symmetries: Sequence[str],
    diameters: Sequence[float],
    estimator: Any | None = None,
    min_points: int = 16,
    seed: int = 0,
    limit: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> CropSet:
    """The crops of every scene of a dataset.

    Args:
        dataset_dir: a shard dataset (``slprnet data generate``).
        class_names: the classes, in the first stage's order; scenes' classes are mapped by name.
        symmetries: their symmetry specs; diameters: their diameters, metres.
        estimator: the first stage (a :class:`~slprnet.pipeline.estimator.PoseEstimator`) for predicted
            crops, or None for true crops only.
        min_points: the fewest segment points a crop needs.
        seed: resampling seed.
        limit: the first ``limit`` scenes only.
        progress: called with (scenes done, scenes) after each scene.
    """
    ds = load_dataset(dataset_dir)
    roi = dataset_bin_roi(ds.manifest)
    scene_names = list(ds.object_names)
    to_index = {}
    for i, name in enumerate(scene_names, start=1):
        if name in class_names:
            to_index[i] = list(class_names).index(name) + 1
    rng = np.random.default_rng(seed)
    rows: dict[str, list[Any]] = {k: [] for k in _FIELDS}

    def add(
        seg: np.ndarray, j: int, arrays: dict[str, np.ndarray], purity: float, predicted: bool, s: int
    ) -> None:
        c = to_index[int(arrays["inst_class"][j])]
        pts, centre = _stored(seg, rng)
        for key, value in (
            ("points", pts),
            ("centre", centre),
            ("R", arrays["inst_R"][j].astype(np.float32)),
            ("class_index", c),
            ("diameter", float(diameters[c - 1])),
            ("occlusion", float(arrays["inst_occlusion"][j])),
            ("segment_points", len(seg)),
            ("purity", purity),
            ("predicted", predicted),
            ("scene", s),
        ):
            rows[key].append(value)

    n = len(ds) if limit is None else min(limit, len(ds))
    for s in range(n):
        arrays = ds.read_arrays(s, _KEYS)
        pts = arrays["points"].astype(np.float64)
        inside = roi_mask(pts, roi)
        inst = arrays["instance_id"]
        known = [j for j in range(len(arrays["inst_R"])) if int(arrays["inst_class"][j]) in to_index]
        for j in known:
            seg = pts[inside & (inst == j)]
            if len(seg) >= min_points:
                add(seg, j, arrays, 1.0, False, s)
        if estimator is not None:
            tree = cKDTree(pts)
            # The dataset's own cavity, as the scene's true crops are cut (the model's default crop is
            # its training cell's, which another cell's bins need not share).
            result = estimator.estimate(pts.astype(np.float32), EstimateOptions(icp=False, roi=roi))
            for found in result.instances:
                seg = found.segment
                if seg is None or len(seg) < min_points:
                    continue
                j, purity = match_segment(seg, tree, inst)
                if j not in known or purity < 0.5:
                    continue
                if to_index[int(arrays["inst_class"][j])] != list(class_names).index(found.class_name) + 1:
                    continue
                add(seg, j, arrays, purity, True, s)
        if progress is not None:
            progress(s + 1, n)
    if not rows["class_index"]:
        raise ValueError(f"{dataset_dir}: no instance of the classes {list(class_names)} with enough points")
    out = {
        "points": np.stack(rows["points"]),
        "centre": np.stack(rows["centre"]),
        "R": np.stack(rows["R"]),
        "class_index": np.asarray(rows["class_index"], dtype=np.int64),
        "diameter": np.asarray(rows["diameter"], dtype=np.float32),
        "occlusion": np.asarray(rows["occlusion"], dtype=np.float32),
        "segment_points": np.asarray(rows["segment_points"], dtype=np.int32),
        "purity": np.asarray(rows["purity"], dtype=np.float32),
        "predicted": np.asarray(rows["predicted"], dtype=bool),
        "scene": np.asarray(rows["scene"], dtype=np.int32),
    }
    return CropSet(out, list(class_names), list(symmetries))
