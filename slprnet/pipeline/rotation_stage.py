"""The rotation stage: rotation hypotheses for each detected instance, from the instance's own points.

Why a second stage: the first network regresses a part's rotation at each sampled point from scene-level
features that mix neighbouring parts, and a part gets only a few dozen of the K samples; for asymmetric
parts with ambiguous partial views (a bunny, an L bracket) that regression stays near chance. A small
network that sees one instance's points alone (its *segment*), and classifies its rotation over a fixed
grid instead of regressing one, learns them; the grid's modes are several hypotheses, which is what a
partial view allows (a bracket seen from one side looks like its flip). ICP starts from those hypotheses
and the depth test ranks them (:mod:`~slprnet.pipeline.hypotheses`).

Conventions (stated once; training, export and inference all use the functions here):

- A *segment* is the instance's share of the full-resolution scene cloud: every scene point takes the
  instance of its nearest sampled point (its cluster's votes, grown by :func:`grow_members`;
  :func:`segment_labels`), so the segment is as dense as the cloud although the first stage labels only K
  points; a model with a segment stage gives it a learned mask instead
  (:mod:`~slprnet.pipeline.segment_stage`).
- A *crop* is a segment resampled to ``crop_points`` points (without replacement when it has enough),
  centred on the segment's centroid and divided by the class's diameter; its axes are the camera's. The
  crop's *view* is the unit direction from the camera to that centroid (a crop alone cannot tell where the
  camera is).
- The network's output is ``rotation_logits [M, G]`` over the grid :func:`rotation_grid` (``G``
  super-Fibonacci rotations); a grid rotation is the ``R`` of ``T_camera_object``.
- Hypotheses are the grid's modes: the most probable rotation, then the most probable one at least
  ``separation`` away from every rotation already taken (symmetry-aware), and so on.

The ONNX graph (``slprnet_rotation.onnx`` beside ``slprnet.onnx``) takes ``crop_points [M, P, 3]``,
``crop_view [M, 3]`` float32 and ``crop_class [M]`` int64 (1..C); its ``metadata_props`` name the classes,
``G``, ``P`` and the version (:class:`RotationStageInfo`).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from slprnet.geometry.rotations import super_fibonacci_rotations
from slprnet.geometry.symmetry import Symmetry, symmetric_angles
from slprnet.pipeline.onnx_stage import OnnxStageNetwork

INPUT_NAMES = ("crop_points", "crop_view", "crop_class")
OUTPUT_NAME = "rotation_logits"
# The file of the stage beside the first stage's graph.
STAGE_FILENAME = "slprnet_rotation.onnx"
_MODE_CANDIDATES = 256


@functools.lru_cache(maxsize=4)
def rotation_grid(size: int) -> np.ndarray:
    """The ``(size, 3, 3)`` rotations the stage classifies over (read-only; same on every machine)."""
    grid = super_fibonacci_rotations(size)
    grid.setflags(write=False)
    return grid


def segment_labels(
    scene_points: np.ndarray, sample_points: np.ndarray, sample_owner: np.ndarray
) -> np.ndarray:
    """The instance of every scene point: that of its nearest sampled point.

    Args:
        scene_points: ``(M, 3)`` the full-resolution cloud.
        sample_points: ``(S, 3)`` the points the first stage labelled.
        sample_owner: ``(S,)`` int, each sample's instance (``-1``: none).

    Returns:
        ``(M,)`` int64 instance per scene point (``-1``: none).
    """
    scene = np.asarray(scene_points, dtype=np.float64)
    samples = np.asarray(sample_points, dtype=np.float64)
    owner = np.asarray(sample_owner, dtype=np.int64)
    if scene.ndim != 2 or scene.shape[1] != 3:
        raise ValueError(f"scene_points must have shape (M, 3), got {scene.shape}")
    if samples.ndim != 2 or samples.shape[1] != 3 or owner.shape != (len(samples),):
        raise ValueError(
            f"sample_points must be (S, 3) and sample_owner (S,), got {samples.shape} and {owner.shape}"
        )
    if len(samples) == 0:
        return np.full(len(scene), -1, dtype=np.int64)
    _, nearest = cKDTree(samples).query(scene)
    return owner[nearest]


def grow_members(
    sample_points: np.ndarray,
    sample_class: np.ndarray,
    members: Sequence[np.ndarray],
    instance_class: Sequence[int],
    centres: np.ndarray,
    reach_m: Sequence[float],
) -> list[np.ndarray]:
    """Each instance's samples for its segment: its cluster's votes and the unclaimed samples of its class
    that lie on it.

    Why: a cluster holds the votes that agree on a centre and were predicted visible enough; the rest of a
    part's samples (an L bracket's other leg, whose centre votes stray) label no instance, so the segment
    would be one leg of the L, a view that leaves the rotation ambiguous. A sample of class ``c`` that no
    cluster claimed joins the nearest instance of class ``c`` whose centre lies within that instance's reach
    of it (the part's radius about its origin plus a margin for the centre's error).

    Args:
        sample_points: ``(S, 3)`` the sampled points.
        sample_class: ``(S,)`` int, each sample's predicted class (0: background).
        members: per instance, the indices of its cluster's votes (the first instance listing an index
            keeps it).
        instance_class: per instance, its class.
        centres: ``(I, 3)`` the instances' centres.
        reach_m: per instance, the farthest a point of it lies from its centre.

    Returns:
        Per instance, ``(M_i,)`` int64 sample indices: its members first, then the samples it gained.
    """
    samples = np.asarray(sample_points, dtype=np.float64)
    labels = np.asarray(sample_class, dtype=np.int64)
    centre = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    reach = np.asarray(reach_m, dtype=np.float64)
    classes = np.asarray(instance_class, dtype=np.int64)
    count = len(members)
    if samples.ndim != 2 or samples.shape[1] != 3 or labels.shape != (len(samples),):
        raise ValueError(
            f"sample_points must be (S, 3) and sample_class (S,), got {samples.shape} and {labels.shape}"
        )
    if centre.shape != (count, 3) or reach.shape != (count,) or classes.shape != (count,):
        raise ValueError(
            f"{count} instances need centres ({count}, 3), reach ({count},) and classes ({count},), got "
            f"{centre.shape}, {reach.shape} and {classes.shape}"
        )
    out = [np.asarray(m, dtype=np.int64) for m in members]
    if count == 0 or len(samples) == 0:
        return out
    claimed = np.zeros(len(samples), dtype=bool)
    for m in out:
        claimed[m] = True
    free = np.flatnonzero(~claimed & (labels > 0))
    if len(free) == 0:
        return out
    distance = np.linalg.norm(samples[free, None, :] - centre[None, :, :], axis=2)
    allowed = (labels[free, None] == classes[None, :]) & (distance <= reach[None, :])
    distance[~allowed] = np.inf
    nearest = np.argmin(distance, axis=1)
    reached = np.isfinite(distance[np.arange(len(free)), nearest])
    for i in range(count):
        gained = free[reached & (nearest == i)]
        if len(gained):
            out[i] = np.concatenate([out[i], gained])
    return out


def instance_segments(
    scene_points: np.ndarray, sample_points: np.ndarray, members: Sequence[np.ndarray]
) -> list[np.ndarray]:
    """Each instance's segment of the scene (:func:`segment_labels`).

    Args:
        scene_points: ``(M, 3)`` the full-resolution cloud.
        sample_points: ``(S, 3)`` the sampled points.
        members: per instance, the indices (into ``sample_points``) of its samples (its cluster's votes);
            an index listed by two instances counts for the first.

    Returns:
        Per instance, ``(M_i, 3)`` float64 points (at least its own samples' positions).
    """
    samples = np.asarray(sample_points, dtype=np.float64)
    owner = np.full(len(samples), -1, dtype=np.int64)
    for i in reversed(range(len(members))):
        owner[np.asarray(members[i], dtype=np.int64)] = i
    labels = segment_labels(scene_points, samples, owner)
    scene = np.asarray(scene_points, dtype=np.float64)
    out = []
    for i, idx in enumerate(members):
        seg = scene[labels == i]
        out.append(seg if len(seg) else samples[np.asarray(idx, dtype=np.int64)])
    return out


def crop_input(
    segment: np.ndarray, diameter_m: float, crop_points: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """One crop of the stage's input (see the module's conventions).

    Args:
        segment: ``(M_i, 3)`` camera-frame points, ``M_i >= 1``.
        diameter_m: the class's diameter, ``> 0``.
        crop_points: P, points per crop.
        rng: resampling randomness (a fixed seed at inference).

    Returns:
        ``(points (P, 3) float32, view (3,) float32)``.
    """
    seg = np.asarray(segment, dtype=np.float64)
    if seg.ndim != 2 or seg.shape[1] != 3 or len(seg) == 0:
        raise ValueError(f"segment must have shape (M, 3) with M >= 1, got {seg.shape}")
    if not diameter_m > 0:
        raise ValueError(f"diameter_m must be positive, got {diameter_m}")
    pick = rng.choice(len(seg), size=crop_points, replace=len(seg) < crop_points)
    chosen = seg[pick]
    centre = seg.mean(axis=0)
    norm = float(np.linalg.norm(centre))
    view = centre / norm if norm > 0 else np.array([0.0, 0.0, 1.0])
    return ((chosen - centre) / diameter_m).astype(np.float32), view.astype(np.float32)


def rotation_modes(
    probabilities: np.ndarray,
    grid: np.ndarray,
    symmetry: Symmetry,
    count: int,
    separation_rad: float,
    min_ratio: float = 0.0,
) -> np.ndarray:
    """Indices of up to ``count`` modes of a distribution over the grid, most probable first.

    A mode is the most probable grid rotation farther than ``separation_rad`` (under ``symmetry``) from
    every mode before it; so two hypotheses never start ICP in the same basin. A mode whose probability is
    below ``min_ratio`` times the first's is not taken (nor any after it): a view the stage is sure of needs
    one ICP search, not ``count``.

    Args:
        probabilities: ``(G,)``.
        grid: ``(G, 3, 3)``.
        symmetry: the class's symmetry.
        count: the most modes, ``>= 1``.
        separation_rad: the least angle between two modes.
        min_ratio: in ``[0, 1]``; 0 takes ``count`` modes wherever there are that many.

    Returns:
        ``(H,)`` int64 grid indices, ``1 <= H <= count``.
    """
    probs = np.asarray(probabilities, dtype=np.float64)
    if probs.ndim != 1 or grid.shape != (len(probs), 3, 3):
        raise ValueError(f"probabilities must be (G,) and grid (G, 3, 3), got {probs.shape} and {grid.shape}")
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    if not 0.0 <= min_ratio <= 1.0:
        raise ValueError(f"min_ratio must lie in [0, 1], got {min_ratio}")
    # Modes are looked for among the most probable rotations only: the rest carry no mass worth an ICP.
    candidates = np.argsort(-probs, kind="stable")[: min(len(probs), _MODE_CANDIDATES)]
    alive = np.ones(len(candidates), dtype=bool)
    modes: list[int] = []
    while len(modes) < count and alive.any():
        best = int(candidates[np.flatnonzero(alive)[0]])
        if modes and probs[best] < min_ratio * probs[modes[0]]:
            break
        modes.append(best)
        alive &= symmetric_angles(grid[candidates], grid[best], symmetry) > separation_rad
    return np.asarray(modes, dtype=np.int64)


@dataclass(frozen=True)
class RotationStageInfo:
    """What the pipeline reads from the stage's metadata.

    Attributes:
        class_names: the classes it was trained on, in the first stage's order (index ``i + 1``).
        grid_size: G.
        crop_points: P.
        version: the stage's version string.
    """

    class_names: tuple[str, ...]
    grid_size: int
    crop_points: int
    version: str = ""

    @classmethod
    def from_metadata(cls, metadata: Mapping[str, str]) -> RotationStageInfo:
        """Parse ``metadata_props``; ValueError naming a missing or malformed key."""
        import json

        try:
            names = tuple(json.loads(metadata["class_names"]))
            grid = int(metadata["grid_size"])
            points = int(metadata["crop_points"])
        except KeyError as exc:
            raise ValueError(f"rotation stage metadata lacks {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise ValueError(f"rotation stage metadata is malformed: {exc}") from None
        if not names or grid < 1 or points < 1:
            raise ValueError(f"rotation stage metadata: classes {names}, grid {grid}, points {points}")
        return cls(names, grid, points, metadata.get("version", ""))


@dataclass(frozen=True)
class Hypotheses:
    """One instance's rotation hypotheses: ``rotations (H, 3, 3)``, their ``probabilities (H,)``."""

    rotations: np.ndarray
    probabilities: np.ndarray


class RotationStage:
    """Rotation hypotheses for instances from their segments.

    Args:
        network: callable ``(points [M, P, 3] float32, view [M, 3] float32, class [M] int64) -> logits
            [M, G]`` (the onnxruntime graph in production, the torch module in training).
        info: G, P and the classes.
        class_names: the first stage's classes; the stage must know each of them.
        seed: the crops' resampling seed (fixed, so one cloud gives one answer).

    Raises:
        ValueError: a class of the first stage the stage was not trained on.
    """

    def __init__(
        self, network: Any, info: RotationStageInfo, class_names: Sequence[str], seed: int = 0
    ) -> None:
        missing = [name for name in class_names if name not in info.class_names]
        if missing:
            raise ValueError(f"the rotation stage was trained on {list(info.class_names)}, not on {missing}")
        self.network = network
        self.info = info
        # First-stage class index -> the stage's class index.
        self._class_map = {i + 1: info.class_names.index(name) + 1 for i, name in enumerate(class_names)}
        self.grid = rotation_grid(info.grid_size)
        self.seed = seed

    def probabilities(
        self, segments: Sequence[np.ndarray], class_indices: Sequence[int], diameters: Sequence[float]
    ) -> np.ndarray:
        """``(M, G)`` softmax of the network over the grid, one row per segment (first-stage classes)."""
        if not (len(segments) == len(class_indices) == len(diameters)):
            raise ValueError(
                f"got {len(segments)} segments, {len(class_indices)} classes, {len(diameters)} diameters"
            )
        if not segments:
            return np.zeros((0, self.info.grid_size))
        points = np.empty((len(segments), self.info.crop_points, 3), dtype=np.float32)
        views = np.empty((len(segments), 3), dtype=np.float32)
        for i, (seg, diam) in enumerate(zip(segments, diameters, strict=True)):
            points[i], views[i] = crop_input(
                seg, diam, self.info.crop_points, np.random.default_rng(self.seed)
            )
        classes = np.asarray([self._class_map[int(c)] for c in class_indices], dtype=np.int64)
        logits = np.asarray(self.network(points, views, classes), dtype=np.float64)
        if logits.shape != (len(segments), self.info.grid_size):
            raise ValueError(
                f"rotation stage output must be ({len(segments)}, {self.info.grid_size}), got {logits.shape}"
            )
        logits -= logits.max(axis=1, keepdims=True)
        e = np.exp(logits)
        return e / e.sum(axis=1, keepdims=True)

    def hypotheses(
        self,
        segments: Sequence[np.ndarray],
        class_indices: Sequence[int],
        diameters: Sequence[float],
        symmetries: Sequence[Symmetry],
        count: int,
        separation_rad: float,
        min_ratio: float = 0.0,
    ) -> list[Hypotheses]:
        """Per segment, up to ``count`` rotation modes (:func:`rotation_modes`)."""
        probs = self.probabilities(segments, class_indices, diameters)
        out = []
        for row, symmetry in zip(probs, symmetries, strict=True):
            idx = rotation_modes(row, self.grid, symmetry, count, separation_rad, min_ratio)
            out.append(Hypotheses(self.grid[idx].copy(), row[idx]))
        return out


def onnx_rotation_network(path: str | Path, intra_op_threads: int = 1) -> OnnxStageNetwork[RotationStageInfo]:
    """The stage's ONNX graph under onnxruntime: the ``network`` of the stage (FileNotFoundError: no such
    file; ValueError: not the stage's graph)."""
    return OnnxStageNetwork(
        path, INPUT_NAMES, OUTPUT_NAME, "rotation stage", RotationStageInfo.from_metadata, intra_op_threads
    )


def load_rotation_stage(
    path: str | Path, class_names: Sequence[str], intra_op_threads: int = 1
) -> RotationStage:
    """The stage in an ONNX file, for a first stage with ``class_names`` (see :class:`RotationStage`)."""
    network = onnx_rotation_network(path, intra_op_threads)
    return RotationStage(network, network.info, class_names)
