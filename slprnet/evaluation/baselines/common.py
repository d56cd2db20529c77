"""What the classical baselines share: the per-scene detector flow, time caps, instance bookkeeping.

Conventions: metres; the camera frame is OpenCV's optical frame with the camera at the origin; poses are
``T_camera_object`` (``p_camera = R @ p_object + t``).

:class:`BaselineDetector` runs a scene: its points (:mod:`~slprnet.evaluation.baselines.clouds`), bin
removal (:mod:`~slprnet.evaluation.baselines.bin_removal`), a search per class under a share of the time
cap (:class:`Deadline`), then one detection per part (:func:`add_or_replace`, :func:`suppress_overlaps`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from slprnet.evaluation.baselines.bin_removal import BinRemovalConfig, remove_bin
from slprnet.evaluation.baselines.clouds import point_cloud, scene_points
from slprnet.evaluation.runner import Detection
from slprnet.geometry.pose_distance import pose_distance_matrix
from slprnet.objects.catalog import Catalog, ObjectSpec, load_catalog
from slprnet.pipeline.config import IcpConfig
from slprnet.pipeline.model_surface import ModelSurface, SurfaceCache
from slprnet.pipeline.refine import SceneCloud, refine_pose
from slprnet.scenes.shard import Scene

__all__ = [
    "BaselineDetector",
    "Candidate",
    "Deadline",
    "add_or_replace",
    "claim_points",
    "duplicate_index",
    "suppress_overlaps",
]


def claim_points(
    tree: cKDTree, model_points: np.ndarray, R: np.ndarray, t: np.ndarray, radius: float
) -> np.ndarray:
    """Indices of the scene points (the KD-tree's) within ``radius`` of the model (S, 3) posed by
    ``(R (3,3), t (3,))``: the points a detected instance explains, removed before the next search."""
    posed = np.asarray(model_points, dtype=np.float64) @ np.asarray(R).T + np.asarray(t)
    hits = tree.query_ball_point(posed, float(radius))
    if len(hits) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.unique(np.concatenate([np.asarray(h, dtype=np.int64) for h in hits]))


class Deadline:
    """A time cap: ``expired()`` once ``seconds`` have passed since construction (None: never)."""

    def __init__(self, seconds: float | None) -> None:
        self.seconds = seconds
        self.start = time.perf_counter()
        self.hit = False

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def remaining(self) -> float | None:
        return None if self.seconds is None else max(0.0, self.seconds - self.elapsed())

    def expired(self) -> bool:
        if self.seconds is not None and self.elapsed() >= self.seconds:
            self.hit = True
        return self.hit

    def share(self, parts_left: int) -> Deadline:
        """A cap for the next of ``parts_left`` parts of the work: an equal share of what is left, so that
        the last class of a scene gets searched too (time a part leaves unused goes to the next)."""
        left = self.remaining()
        return Deadline(None if left is None else left / max(1, parts_left))


@dataclass(frozen=True)
class Candidate:
    """A detection with what overlap suppression needs: the object's diameter and model samples."""

    detection: Detection
    diameter_m: float
    surface: ModelSurface
    fitness: float


def suppress_overlaps(
    candidates: list[Candidate],
    points: np.ndarray,
    claim_factor: float = 0.05,
    max_overlap: float = 0.5,
    voxel_m: float = 0.003,
) -> list[Candidate]:
    """One detection per part: drop detections that mostly explain scene points a better one explains.

    Each candidate claims the (thinned) scene points within ``claim_factor`` x its diameter of its posed,
    camera-facing model samples. Candidates are taken by decreasing fitness; one is dropped when more than
    ``max_overlap`` of its claimed points were claimed by a kept one — of another class (a gear and a
    candlestick seen base-first on the same disc) or of its own (a near-copy ICP left apart, beyond the
    protocol's pose distance). Two parts' visible sides share no pixel, so real neighbours overlap only
    along their borders. Weighting fitness by the number of claimed points was tried and is worse: a
    large part whose visible side is one face claims a small flat part and wins by its size.

    Args:
        candidates: detections of one or several classes.
        points: (M, 3) scene points without the bin.
        claim_factor, max_overlap, voxel_m: see above.

    Returns:
        The kept candidates, in their input order.
    """
    if len(candidates) < 2 or len(points) == 0:
        return list(candidates)
    thin = np.asarray(point_cloud(points).voxel_down_sample(voxel_m).points)
    tree = cKDTree(thin)
    claims = []
    for c in candidates:
        R, t = c.detection.R, c.detection.t
        seen = c.surface.points[c.surface.visible(R, t)]
        claims.append(claim_points(tree, seen, R, t, claim_factor * c.diameter_m))
    owned = np.zeros(len(thin), dtype=bool)
    kept = np.zeros(len(candidates), dtype=bool)
    for i in np.argsort(-np.array([c.fitness for c in candidates]), kind="stable"):
        claim = claims[i]
        if len(claim) and np.mean(owned[claim]) > max_overlap:
            continue
        owned[claim] = True
        kept[i] = True
    return [c for c, k in zip(candidates, kept, strict=True) if k]


def duplicate_index(
    R: np.ndarray, t: np.ndarray, found: list[Candidate], spec: ObjectSpec, factor: float
) -> int | None:
    """Index of the detection in ``found`` (one class) nearest to pose ``(R (3,3), t (3,))``, if its Brégier
    pose distance is below ``factor`` x the diameter; else None."""
    if not found:
        return None
    dist = pose_distance_matrix(
        np.asarray(R)[None],
        np.asarray(t)[None],
        np.stack([c.detection.R for c in found]),
        np.stack([c.detection.t for c in found]),
        spec.Lambda,
        spec.symmetry,
    )[0]
    j = int(np.argmin(dist))
    return j if dist[j] < factor * spec.diameter_m else None


def add_or_replace(found: list[Candidate], candidate: Candidate, spec: ObjectSpec, factor: float) -> None:
    """Add ``candidate`` to ``found`` unless it duplicates one (:func:`duplicate_index`); of two
    duplicates the better fitness stays (the other would be a false positive)."""
    det = candidate.detection
    twin = duplicate_index(det.R, det.t, found, spec, factor)
    if twin is None:
        found.append(candidate)
    elif candidate.fitness > found[twin].fitness:
        found[twin] = candidate


class BaselineDetector:
    """What the baselines share: the per-scene flow around a per-class search.

    ``detect`` back-projects the depth image, removes the bin once, then searches each class with an equal
    share of the per-scene time cap, refines with the pipeline's ICP, and keeps one detection per part
    (:func:`suppress_overlaps`). Subclasses implement :meth:`search`.

    Args:
        icp: refine every hypothesis with :func:`slprnet.pipeline.refine.refine_pose` (False: report the
            method's raw poses).
        icp_config: ICP thresholds; the default is the SLPRNet estimator's default, so both are refined
            identically.
        bin_removal: bin-plane removal parameters.
        catalog: where the object meshes come from (default: :func:`load_catalog`).
        time_budget_s: per-scene cap on the search (None: none); scenes cut short are counted in
            ``stats["capped_scenes"]``.
    """

    name = "baseline"

    def __init__(
        self,
        icp: bool = True,
        icp_config: IcpConfig | None = None,
        bin_removal: BinRemovalConfig | None = None,
        catalog: Catalog | None = None,
        time_budget_s: float | None = None,
    ) -> None:
        if time_budget_s is not None and not time_budget_s > 0:
            raise ValueError(f"time_budget_s must be positive or None, got {time_budget_s}")
        self.icp = icp
        self.icp_config = icp_config or IcpConfig()
        self.bin_removal = bin_removal or BinRemovalConfig()
        self.catalog = catalog
        self.time_budget_s = time_budget_s
        self.surfaces = SurfaceCache(self.icp_config.model_points, seed=0)
        self.stats: dict[str, float] = {"scenes": 0, "capped_scenes": 0, "hypotheses": 0, "icp_runs": 0}

    def spec(self, name: str) -> ObjectSpec:
        """The catalog object ``name`` (KeyError naming the known ones)."""
        if self.catalog is None:
            self.catalog = load_catalog()
        return self.catalog.get(name)

    def parameters(self) -> dict[str, Any]:
        """The method's own parameters (for :meth:`describe`)."""
        return {}

    def describe(self) -> dict[str, Any]:
        """Parameters and counters for a report (``capped_scenes``: scenes the time cap cut short)."""
        return {
            "method": self.name,
            "parameters": self.parameters(),
            "time_budget_s": self.time_budget_s,
            "icp": dataclasses.asdict(self.icp_config) if self.icp else None,
            "bin_removal": dataclasses.asdict(self.bin_removal),
            "stats": dict(self.stats),
        }

    def refine(
        self, full: SceneCloud, spec: ObjectSpec, R: np.ndarray, t: np.ndarray, raw_score: float
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """The shared ICP from ``(R (3,3), t (3,))``; returns the pose and its score (the ICP fitness,
        or ``raw_score`` without ICP)."""
        if not self.icp:
            return np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64), float(raw_score)
        self.stats["icp_runs"] += 1
        surface = self.surfaces.get(spec)
        R2, t2, refinement = refine_pose(full, R, t, surface, spec.diameter_m, spec.symmetry, self.icp_config)
        return R2, t2, float(refinement.fitness or 0.0)

    def candidate(self, spec: ObjectSpec, R: np.ndarray, t: np.ndarray, score: float) -> Candidate:
        return Candidate(Detection(spec.name, R, t, score), spec.diameter_m, self.surfaces.get(spec), score)

    def detect(self, scene: Scene, class_names: Sequence[str]) -> list[Detection]:
        """Detections of ``class_names`` in a scene's depth image."""
        return self.detect_points(scene_points(scene), class_names)

    def detect_points(self, points: np.ndarray, class_names: Sequence[str]) -> list[Detection]:
        """Detections in a full-resolution (M, 3) camera-frame cloud (bin included)."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (M, 3), got {pts.shape}")
        # Open3D prints warnings (RANSAC's mutual-filter fallback, per hypothesis) to stdout, which would
        # corrupt a command's JSON output.
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            return self._detect(pts, class_names)

    def _detect(self, pts: np.ndarray, class_names: Sequence[str]) -> list[Detection]:
        deadline = Deadline(self.time_budget_s)
        self.stats["scenes"] += 1
        specs = [self.spec(n) for n in class_names]
        if not specs or len(pts) == 0:
            return []
        keep, _ = remove_bin(pts, max(s.diameter_m for s in specs), self.bin_removal)
        objects = pts[keep]
        full = SceneCloud(pts)
        candidates: list[Candidate] = []
        capped = False
        for k, spec in enumerate(specs):
            share = deadline.share(len(specs) - k)
            if len(objects):
                candidates.extend(self.search(spec, objects, full, share))
            capped |= share.hit
        self.stats["capped_scenes"] += int(capped)
        return [c.detection for c in suppress_overlaps(candidates, objects)]

    def search(
        self, spec: ObjectSpec, objects: np.ndarray, full: SceneCloud, deadline: Deadline
    ) -> list[Candidate]:
        """Instances of one object among the (P, 3) points left after bin removal.

        Args:
            spec: the object.
            objects: (P, 3) camera-frame points, bin removed.
            full: the whole full-resolution cloud, for ICP.
            deadline: stop searching once it expires.
        """
        raise NotImplementedError
