"""The segment stage: each detected instance's own points, for the rotation stage.

Why a learned mask: the first stage labels only its K samples, and in a mixed bin it confuses classes
(half of a bracket's samples are called brick or candlestick) and splits a part into several clusters (an L
bracket's legs vote for centres apart); a segment built from a cluster's votes then holds one leg of the
L, a view whose rotation is ambiguous. With the ground-truth masks instead, the rotation stage is within
30 degrees for nearly every visible part. A small network that sees the scene points around an instance's
centre and marks those of the part nearest that centre gives the rotation stage such masks.

Conventions (training, export and inference all use the functions here):

- A *ball* is the scene's full-resolution points within ``reach`` of the instance's centre (the first
  stage's), ``reach`` being the part's radius about its origin plus a margin for the centre's error;
  resampled to ``ball_points`` points (without replacement when it has enough), centred on the instance
  centre and divided by the class's diameter, camera axes. Its *view* is the unit direction from the
  camera to the centre.
- The network's output is ``mask_logits [M, P]``: positive where a ball point belongs to the instance.
- The instance's segment is every scene point of the ball whose nearest resampled point is marked
  (:func:`~slprnet.pipeline.rotation_stage.segment_labels`), so it is as dense as the cloud.

The ONNX graph (``slprnet_segment.onnx`` beside ``slprnet.onnx``) takes ``ball_points [M, P, 3]``,
``ball_view [M, 3]`` float32 and ``ball_class [M]`` int64 (1..C); its ``metadata_props`` name the classes,
``P``, the margin and the version (:class:`SegmentStageInfo`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from slprnet.pipeline.onnx_stage import OnnxStageNetwork
from slprnet.pipeline.rotation_stage import segment_labels

INPUT_NAMES = ("ball_points", "ball_view", "ball_class")
OUTPUT_NAME = "mask_logits"
# The file of the stage beside the first stage's graph.
SEGMENT_FILENAME = "slprnet_segment.onnx"


def ball_indices(tree: cKDTree, centre: np.ndarray, reach_m: float) -> np.ndarray:
    """Indices of the scene points (``tree``'s) within ``reach_m`` of ``centre (3,)``, ascending."""
    if not reach_m > 0:
        raise ValueError(f"reach_m must be positive, got {reach_m}")
    centre = np.asarray(centre, dtype=np.float64)
    if centre.shape != (3,):
        raise ValueError(f"centre must have shape (3,), got {centre.shape}")
    return np.sort(np.asarray(tree.query_ball_point(centre, float(reach_m)), dtype=np.int64))


def ball_input(
    points: np.ndarray, centre: np.ndarray, diameter_m: float, ball_points: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One ball of the stage's input (see the module's conventions).

    Args:
        points: ``(B, 3)`` the ball's scene points, camera frame, ``B >= 1``.
        centre: ``(3,)`` the instance's centre.
        diameter_m: the class's diameter, ``> 0``.
        ball_points: P.
        rng: resampling randomness (a fixed seed at inference).

    Returns:
        ``(points (P, 3) float32, view (3,) float32, pick (P,) int64)``, ``pick`` the rows of ``points``
        resampled.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"points must have shape (B, 3) with B >= 1, got {pts.shape}")
    if not diameter_m > 0:
        raise ValueError(f"diameter_m must be positive, got {diameter_m}")
    c = np.asarray(centre, dtype=np.float64)
    if c.shape != (3,):
        raise ValueError(f"centre must have shape (3,), got {c.shape}")
    pick = rng.choice(len(pts), size=ball_points, replace=len(pts) < ball_points)
    norm = float(np.linalg.norm(c))
    view = c / norm if norm > 0 else np.array([0.0, 0.0, 1.0])
    return ((pts[pick] - c) / diameter_m).astype(np.float32), view.astype(np.float32), pick.astype(np.int64)


@dataclass(frozen=True)
class SegmentStageInfo:
    """What the pipeline reads from the stage's metadata: its classes (the first stage's order), P, the
    reach's margin (x diameter) and its version."""

    class_names: tuple[str, ...]
    ball_points: int
    margin_factor: float
    version: str = ""

    @classmethod
    def from_metadata(cls, metadata: Mapping[str, str]) -> SegmentStageInfo:
        """Parse ``metadata_props``; ValueError naming a missing or malformed key."""
        try:
            names = tuple(json.loads(metadata["class_names"]))
            points = int(metadata["ball_points"])
            margin = float(metadata["margin_factor"])
        except KeyError as exc:
            raise ValueError(f"segment stage metadata lacks {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise ValueError(f"segment stage metadata is malformed: {exc}") from None
        if not names or points < 1 or not margin >= 0:
            raise ValueError(f"segment stage metadata: classes {names}, points {points}, margin {margin}")
        return cls(names, points, margin, metadata.get("version", ""))

    def metadata(self) -> dict[str, str]:
        """The ``metadata_props`` that :meth:`from_metadata` reads."""
        return {
            "class_names": json.dumps(list(self.class_names)),
            "ball_points": str(self.ball_points),
            "margin_factor": repr(self.margin_factor),
            "version": self.version,
        }


class SegmentStage:
    """Instance segments from the scene points around each instance's centre.

    Args:
        network: callable ``(points [M, P, 3] float32, view [M, 3] float32, class [M] int64) -> mask
            logits [M, P]`` (the onnxruntime graph in production, the torch module in training).
        info: P, the margin and the classes.
        class_names: the first stage's classes; the stage must know each of them.
        seed: the balls' resampling seed (fixed, so one cloud gives one answer).
        min_points: a segment of fewer marked points than this is not one (the caller keeps its own).

    Raises:
        ValueError: a class of the first stage the stage was not trained on.
    """

    def __init__(
        self,
        network: Any,
        info: SegmentStageInfo,
        class_names: Sequence[str],
        seed: int = 0,
        min_points: int = 16,
    ) -> None:
        missing = [name for name in class_names if name not in info.class_names]
        if missing:
            raise ValueError(f"the segment stage was trained on {list(info.class_names)}, not on {missing}")
        self.network = network
        self.info = info
        self._class_map = {i + 1: info.class_names.index(name) + 1 for i, name in enumerate(class_names)}
        self.seed = seed
        self.min_points = min_points

    def segments(
        self,
        scene: np.ndarray,
        centres: np.ndarray,
        class_indices: Sequence[int],
        diameters: Sequence[float],
        radii: Sequence[float],
        tree: cKDTree | None = None,
    ) -> list[np.ndarray | None]:
        """Per instance, its ``(M_i, 3)`` segment of ``scene (N, 3)``, or None where the stage marked fewer
        than ``min_points`` points (or the ball is empty).

        Args:
            scene: the full-resolution cloud.
            centres: ``(I, 3)`` the instances' centres.
            class_indices: their first-stage classes (1..C).
            diameters, radii: their classes' diameters and radii about the origin, metres.
            tree: a KD-tree of ``scene`` when the caller has one.
        """
        pts = np.asarray(scene, dtype=np.float64)
        centre = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        count = len(centre)
        if not (len(class_indices) == len(diameters) == len(radii) == count):
            raise ValueError(
                f"got {count} centres, {len(class_indices)} classes, {len(diameters)} diameters and "
                f"{len(radii)} radii"
            )
        out: list[np.ndarray | None] = [None] * count
        if count == 0 or len(pts) == 0:
            return out
        tree = tree if tree is not None else cKDTree(pts)
        p = self.info.ball_points
        balls = np.zeros((count, p, 3), dtype=np.float32)
        views = np.zeros((count, 3), dtype=np.float32)
        members: list[np.ndarray] = []
        picks: list[np.ndarray] = []
        for i in range(count):
            reach = float(radii[i]) + self.info.margin_factor * float(diameters[i])
            idx = ball_indices(tree, centre[i], reach)
            members.append(idx)
            if len(idx) == 0:
                picks.append(np.zeros(0, dtype=np.int64))
                continue
            balls[i], views[i], pick = ball_input(
                pts[idx], centre[i], float(diameters[i]), p, np.random.default_rng(self.seed)
            )
            picks.append(pick)
        classes = np.asarray([self._class_map[int(c)] for c in class_indices], dtype=np.int64)
        logits = np.asarray(self.network(balls, views, classes), dtype=np.float64)
        if logits.shape != (count, p):
            raise ValueError(f"segment stage output must be ({count}, {p}), got {logits.shape}")
        for i in range(count):
            idx, pick = members[i], picks[i]
            if len(idx) == 0:
                continue
            marked = logits[i] > 0
            if int(np.count_nonzero(marked)) < self.min_points:
                continue
            sampled = pts[idx[pick]]
            labels = segment_labels(pts[idx], sampled, np.where(marked, 0, -1))
            out[i] = pts[idx[labels == 0]]
        return out


def onnx_segment_network(path: str | Path, intra_op_threads: int = 1) -> OnnxStageNetwork[SegmentStageInfo]:
    """The stage's ONNX graph under onnxruntime: the ``network`` of the stage (FileNotFoundError: no such
    file; ValueError: not the stage's graph)."""
    return OnnxStageNetwork(
        path, INPUT_NAMES, OUTPUT_NAME, "segment stage", SegmentStageInfo.from_metadata, intra_op_threads
    )


def load_segment_stage(
    path: str | Path, class_names: Sequence[str], intra_op_threads: int = 1
) -> SegmentStage:
    """The stage in an ONNX file, for a first stage with ``class_names`` (see :class:`SegmentStage`)."""
    network = onnx_segment_network(path, intra_op_threads)
    return SegmentStage(network, network.info, class_names)
