"""Training and evaluation balls of the segment stage (:mod:`slprnet.pipeline.segment_stage`), from shard
datasets.

Per scene, a ball around the centre of every instance the first stage detects (the service's own
:class:`~slprnet.pipeline.estimator.PoseEstimator`, network and clustering, no ICP), with its detected class
and centre, labelled by the ground-truth instance most of its segment belongs to; and a ball around each
visible part's true centre, moved by a random error of the size the first stage's centres have, with
its true class. The first kind teaches the masks the service needs (split clusters' centres between two
legs of a bracket, parts called by another class); the second adds every part the first stage missed.

A ball is stored as ``STORED_POINTS`` of its points (camera frame) with their labels, so training can
draw the stage's ``P`` points as :func:`~slprnet.pipeline.segment_stage.ball_input` does at inference.

File format (``.npz``, written to a temporary name then renamed): ``points (M, S, 3) float32``, ``mask
(M, S) bool``, ``centre (M, 3)``, ``class_index (M,)`` in ``class_names`` order (1..C), ``diameter (M,)``,
``detected (M,)`` bool, ``scene (M,)``, ``class_names`` (a JSON string) and ``margin_factor`` (the reach's
margin the balls were cut with, x diameter: the stage must be trained and exported with the same).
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
from slprnet.pipeline.segment_stage import ball_indices
from slprnet.pipeline.types import EstimateOptions
from slprnet.scenes.container import dataset_bin_roi
from slprnet.scenes.shard import load_dataset
from slprnet.training.rotation_crops import match_segment

STORED_POINTS = 1024
_KEYS = ("points", "instance_id", "inst_t", "inst_class", "inst_occlusion")
_FIELDS = ("points", "mask", "centre", "class_index", "diameter", "detected", "scene")


@dataclass
class BallSet:
    """Balls in memory (the arrays of the file format) and the ``class_names`` they index."""

    arrays: dict[str, np.ndarray]
    class_names: list[str]
    margin_factor: float

    def __len__(self) -> int:
        return len(self.arrays["class_index"])

    def save(self, path: str | os.PathLike[str]) -> None:
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".partial.npz")
        payload: dict[str, Any] = {
            "class_names": json.dumps(self.class_names),
            "margin_factor": np.float64(self.margin_factor),
            **self.arrays,
        }
        np.savez(tmp, **payload)
        os.replace(tmp, target)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> BallSet:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in (*_FIELDS, "class_names", "margin_factor") if k not in data]
            if missing:
                raise ValueError(f"{path} is not a ball file: it lacks {missing}")
            return cls(
                {k: data[k] for k in _FIELDS},
                json.loads(str(data["class_names"])),
                float(data["margin_factor"]),
            )

    @classmethod
    def concatenate(cls, parts: Sequence[BallSet]) -> BallSet:
        if not parts:
            raise ValueError("no ball sets to concatenate")
        names, margin = parts[0].class_names, parts[0].margin_factor
        for p in parts[1:]:
            if p.class_names != names:
                raise ValueError(f"ball sets of different classes: {names} and {p.class_names}")
            if p.margin_factor != margin:
                raise ValueError(f"ball sets cut with different margins: {margin} and {p.margin_factor}")
        return cls({k: np.concatenate([p.arrays[k] for p in parts]) for k in _FIELDS}, names, margin)


def build_balls(
    dataset_dir: str | os.PathLike[str],
    class_names: Sequence[str],
    diameters: Sequence[float],
    radii: Sequence[float],
    margin_factor: float,
    estimator: Any | None = None,
    centre_error_factor: float = 0.08,
    max_occlusion: float = 0.9,
    min_points: int = 16,
    seed: int = 0,
    limit: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> BallSet:
    """The balls of every scene of a dataset.

    Args:
        dataset_dir: a shard dataset (``slprnet data generate``).
        class_names: the classes, in the first stage's order; diameters, radii: theirs, metres.
        margin_factor: the reach's margin (x diameter), as the stage will be exported with.
        estimator: the first stage (a :class:`~slprnet.pipeline.estimator.PoseEstimator`) for balls
            around its detections, or None for balls around true centres only.
        centre_error_factor: the standard deviation (x diameter, per axis) of the error added to a true
            centre.
        max_occlusion: parts more occluded than this get no true-centre ball.
        min_points: the fewest points a ball needs.
        seed: randomness of the resampling and the centre errors.
        limit: the first ``limit`` scenes only.
        progress: called with (scenes done, scenes) after each scene.
    """
    ds = load_dataset(dataset_dir)
    roi = dataset_bin_roi(ds.manifest)
    to_index = {
        i: list(class_names).index(name) + 1
        for i, name in enumerate(ds.object_names, start=1)
        if name in class_names
    }
    rng = np.random.default_rng(seed)
    rows: dict[str, list[Any]] = {k: [] for k in _FIELDS}

    def add(
        scene: np.ndarray,
        owner: np.ndarray,
        tree: cKDTree,
        centre: np.ndarray,
        c: int,
        j: int,
        detected: bool,
        s: int,
    ) -> None:
        reach = radii[c - 1] + margin_factor * diameters[c - 1]
        idx = ball_indices(tree, centre, reach)
        if len(idx) < min_points:
            return
        pick = rng.choice(len(idx), size=STORED_POINTS, replace=len(idx) < STORED_POINTS)
        chosen = idx[pick]
        for key, value in (
            ("points", scene[chosen].astype(np.float32)),
            ("mask", owner[chosen] == j),
            ("centre", np.asarray(centre, dtype=np.float32)),
            ("class_index", c),
            ("diameter", float(diameters[c - 1])),
            ("detected", detected),
            ("scene", s),
        ):
            rows[key].append(value)

    n = len(ds) if limit is None else min(limit, len(ds))
    for s in range(n):
        arrays = ds.read_arrays(s, _KEYS)
        stored = arrays["points"].astype(np.float64)
        inside = roi_mask(stored, roi)
        scene = stored[inside]
        owner = arrays["instance_id"][inside]
        tree = cKDTree(scene)
        for j in range(len(arrays["inst_t"])):
            cls = int(arrays["inst_class"][j])
            if cls not in to_index or arrays["inst_occlusion"][j] > max_occlusion:
                continue
            c = to_index[cls]
            error = rng.normal(0.0, centre_error_factor * diameters[c - 1], 3)
            add(scene, owner, tree, arrays["inst_t"][j] + error, c, j, False, s)
        if estimator is not None:
            result = estimator.estimate(stored.astype(np.float32), EstimateOptions(icp=False, roi=roi))
            for found in result.instances:
                if found.segment is None or len(found.segment) < min_points:
                    continue
                j, purity = match_segment(found.segment, tree, owner)
                if j < 0 or purity < 0.3:
                    continue
                c = list(class_names).index(found.class_name) + 1
                add(scene, owner, tree, found.t, c, j, True, s)
        if progress is not None:
            progress(s + 1, n)
    if not rows["class_index"]:
        raise ValueError(f"{dataset_dir}: no ball of the classes {list(class_names)} with enough points")
    out = {
        "points": np.stack(rows["points"]),
        "mask": np.stack(rows["mask"]),
        "centre": np.stack(rows["centre"]),
        "class_index": np.asarray(rows["class_index"], dtype=np.int64),
        "diameter": np.asarray(rows["diameter"], dtype=np.float32),
        "detected": np.asarray(rows["detected"], dtype=bool),
        "scene": np.asarray(rows["scene"], dtype=np.int32),
    }
    return BallSet(out, list(class_names), float(margin_factor))
