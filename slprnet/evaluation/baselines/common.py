"""What the classical baselines share: scene points, bin removal, oriented normals, instance bookkeeping.

Conventions: metres; the camera frame is OpenCV's optical frame with the camera at the origin; poses are
``T_camera_object`` (``p_camera = R @ p_object + t``); a plane is ``n . p + d = 0`` with the unit normal
``n`` pointing to the camera's side (``d > 0``).

Bin removal (both baselines need it: matching features against floor and walls wastes hypotheses and
makes false ones): planes are found with Open3D's RANSAC ``segment_plane`` on a thinned copy of the cloud,
one after another, each time without the previous plane's inliers. A plane is taken for part of the bin
when it is parallel or perpendicular to the bin planes found before it (a box's faces are) and the largest
connected patch of its inliers spans more than the largest object diameter and 15 cm (no single part has
a planar patch wider than its own diameter, so such a plane is the floor, a wall or the rim). The points
within ``distance_m`` of a bin plane are dropped; so is everything *behind* it (seen from the camera), when
hardly anything lies there: behind the floor there is nothing, and behind a wall's inner face only that
wall's rim (within its thickness), while behind the rim plane lies the whole pile, so the rim only loses
its inliers. In a pile the floor shows only in small gaps between parts, never as one wide patch: once
two perpendicular walls give the vertical, the floor is fitted to the lowest 2 cm of what is left and
taken if it is level with nothing behind it. This uses no knowledge of the bin (size, pose) and no
ground truth; it assumes, as every bin-picking set-up does, a camera above the bin looking into it.

Measured on the first 20 scenes of the hard single-class test split (512 x 424 camera 0.8 m above a 25 cm
bin, 20-45 parts): the bin makes 52-83 % of the valid pixels (walls and rim; the floor 0-17 %); the removal
leaves 0-36 of its 19-29k points and keeps 94-99.8 % of the parts' points, in 0.3-1.3 s.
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

from slprnet.evaluation.runner import Detection
from slprnet.geometry.camera import depth_to_points
from slprnet.geometry.pose_distance import pose_distance_matrix
from slprnet.objects.catalog import Catalog, ObjectSpec, load_catalog
from slprnet.pipeline.config import IcpConfig
from slprnet.pipeline.refine import ModelSurface, SceneCloud, SurfaceCache, refine_pose
from slprnet.scenes.shard import Scene

__all__ = [
    "BaselineDetector",
    "BinRemovalConfig",
    "Candidate",
    "Deadline",
    "Plane",
    "add_or_replace",
    "claim_points",
    "duplicate_index",
    "find_bin_planes",
    "oriented_normals",
    "point_cloud",
    "remove_bin",
    "scene_points",
    "suppress_overlaps",
]


@dataclass(frozen=True)
class BinRemovalConfig:
    """Parameters of :func:`remove_bin`.

    Attributes:
        voxel_m: the plane search runs on the cloud thinned to this voxel (4 mm: 10-15k points for a
            25 cm bin seen from 0.8 m; 3 mm took twice as long for the same planes).
        distance_m: plane inlier distance; 4 mm is about 3 sigma of the axial noise of a Kinect-like
            sensor at 0.5-0.8 m (1.2-1.5 mm) plus the quantisation.
        ransac_iterations: RANSAC iterations of ``segment_plane`` per plane.
        max_planes: planes tried at most (floor, four walls, rim).
        min_inlier_fraction: a candidate plane needs this fraction of the thinned cloud.
        cluster_eps_m: inliers closer than this are connected (DBSCAN); the largest connected patch is
            what must be wide (a plane through a pile collects many small separate patches).
        min_extent_factor, min_extent_m: a bin plane's largest patch spans more than this x the largest
            object diameter and more than ``min_extent_m`` (2nd to 98th percentile along its main in-plane
            direction). The absolute floor is there because flat parts lying side by side in a layer do
            form coplanar patches wider than one part (measured: 11 cm for 7.6 cm bricks, against 18-25 cm
            for the walls of a 25 cm bin).
        max_behind_fraction, behind_margin_m: the half-space behind a bin plane is dropped only when at
            most this fraction of the remaining points lie more than ``behind_margin_m`` behind it (a
            wall's rim lies within its thickness behind the inner face; the pile lies far behind the rim).
        align_deg: bin planes are parallel or perpendicular to each other within this angle.
        floor_band_m, min_floor_points: the floor is looked for among the lowest ``floor_band_m`` of the
            points left (along the up axis given by two walls), and needs this many inliers.
        seed: Open3D's random seed for the RANSAC (reproducible removal).
    """

    voxel_m: float = 0.004
    distance_m: float = 0.004
    ransac_iterations: int = 500
    max_planes: int = 10
    min_inlier_fraction: float = 0.02
    cluster_eps_m: float = 0.008
    min_extent_factor: float = 1.2
    min_extent_m: float = 0.15
    max_behind_fraction: float = 0.03
    behind_margin_m: float = 0.03
    align_deg: float = 5.0
    floor_band_m: float = 0.02
    min_floor_points: int = 30
    seed: int = 0


@dataclass(frozen=True)
class Plane:
    """A plane of the bin: unit normal (3,) towards the camera, offset ``d`` (``n . p + d = 0``), whether
    the half-space behind it was dropped, and its inlier count on the full cloud."""

    normal: np.ndarray
    offset: float
    behind_dropped: bool
    inliers: int


def scene_points(scene: Scene) -> np.ndarray:
    """(M, 3) float64 camera-frame points of every valid pixel of the scene's stored depth image, by the
    pipeline's own back-projection (the same cloud the service builds from a camera frame)."""
    return depth_to_points(scene.depth, scene.camera, float(scene.depth_scale))


def point_cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    """An Open3D cloud of (N, 3) points and optional (N, 3) normals."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.ascontiguousarray(pts))
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float64)
        if nrm.shape != pts.shape:
            raise ValueError(f"normals must have the points' shape {pts.shape}, got {nrm.shape}")
        pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(nrm))
    return pcd


def oriented_normals(points: np.ndarray, radius: float, max_nn: int = 30) -> np.ndarray:
    """(N, 3) unit normals of (N, 3) camera-frame points, oriented towards the camera at the origin.

    A depth camera only sees surfaces facing it, so the camera side is the outward side; object models
    carry outward normals, so features and point-pair angles of scene and model agree in sign.
    """
    pcd = point_cloud(points)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=int(max_nn)))
    pcd.orient_normals_towards_camera_location(np.zeros(3))
    return np.asarray(pcd.normals)


def _in_plane_extent(points: np.ndarray, normal: np.ndarray) -> float:
    """Width (2nd-98th percentile) of (P, 3) points along their main direction within the plane."""
    centred = points - points.mean(axis=0)
    flat = centred - np.outer(centred @ normal, normal)
    _, _, vt = np.linalg.svd(flat[:: max(1, len(flat) // 5000)], full_matrices=False)
    coord = flat @ vt[0]
    lo, hi = np.percentile(coord, [2.0, 98.0])
    return float(hi - lo)


def _largest_patch_extent(points: np.ndarray, normal: np.ndarray, config: BinRemovalConfig) -> float:
    """In-plane width of the largest connected patch of a plane's (P, 3) inliers."""
    labels = np.asarray(point_cloud(points).cluster_dbscan(eps=config.cluster_eps_m, min_points=5))
    if not np.any(labels >= 0):
        return 0.0
    biggest = int(np.bincount(labels[labels >= 0]).argmax())
    return _in_plane_extent(points[labels == biggest], normal)


def _fit_plane(
    pool: np.ndarray, config: BinRemovalConfig, iterations: int
) -> tuple[np.ndarray, float, np.ndarray]:
    """RANSAC plane of (P, 3) points: unit normal towards the camera, offset, inlier indices."""
    model, idx = point_cloud(pool).segment_plane(
        distance_threshold=config.distance_m, ransac_n=3, num_iterations=int(iterations)
    )
    normal = np.asarray(model[:3], dtype=np.float64)
    scale = float(np.linalg.norm(normal))
    normal, offset = normal / scale, float(model[3]) / scale
    if offset < 0:
        normal, offset = -normal, -offset
    return normal, offset, np.asarray(idx, dtype=np.int64)


def _aligned(normal: np.ndarray, planes: list[Plane], tol_deg: float) -> bool:
    """Whether ``normal`` is parallel or perpendicular (within ``tol_deg``) to every accepted plane."""
    s = np.sin(np.deg2rad(tol_deg))
    for plane in planes:
        c = abs(float(normal @ plane.normal))
        if not (c >= np.sqrt(1.0 - s * s) or c <= s):
            return False
    return True


def _up_direction(planes: list[Plane], tol_deg: float) -> np.ndarray | None:
    """The bin's vertical axis (either sign) from two perpendicular walls, or None."""
    s = np.sin(np.deg2rad(tol_deg))
    for i, a in enumerate(planes):
        for b in planes[i + 1 :]:
            if abs(float(a.normal @ b.normal)) <= s:
                up = np.cross(a.normal, b.normal)
                return up / np.linalg.norm(up)
    return None


class _Remover:
    """Accepts bin planes one by one and tracks which full-resolution points are left."""

    def __init__(self, points: np.ndarray, config: BinRemovalConfig) -> None:
        self.points = points
        self.config = config
        self.remaining = np.ones(len(points), dtype=bool)
        self.planes: list[Plane] = []

    def accept(self, normal: np.ndarray, offset: float, require_empty_behind: bool = False) -> bool:
        cfg = self.config
        signed = self.points @ normal + offset
        on = self.remaining & (np.abs(signed) <= cfg.distance_m)
        behind = self.remaining & (signed < -cfg.distance_m)
        far_behind = self.remaining & (signed < -cfg.behind_margin_m)
        empty_behind = bool(
            np.sum(far_behind) <= cfg.max_behind_fraction * max(1, int(np.sum(self.remaining)))
        )
        if require_empty_behind and not empty_behind:
            return False
        self.remaining &= ~on
        if empty_behind:
            self.remaining &= ~behind
        self.planes.append(Plane(normal, offset, empty_behind, int(np.sum(on))))
        return True


def find_bin_planes(points: np.ndarray, largest_diameter_m: float, config: BinRemovalConfig) -> list[Plane]:
    """The planes of the bin seen in a cloud (see the module docstring).

    Args:
        points: (M, 3) camera-frame points.
        largest_diameter_m: the largest diameter of the objects looked for.
        config: thresholds.

    Returns:
        The accepted planes, in the order found.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3), got {pts.shape}")
    if len(pts) < 3:
        return []
    pool = np.asarray(point_cloud(pts).voxel_down_sample(config.voxel_m).points)
    min_inliers = max(3, int(config.min_inlier_fraction * len(pool)))
    min_extent = max(config.min_extent_factor * largest_diameter_m, config.min_extent_m)
    remover = _Remover(pts, config)
    o3d.utility.random.seed(config.seed)
    for _ in range(config.max_planes):
        if len(pool) < min_inliers:
            break
        normal, offset, idx = _fit_plane(pool, config, config.ransac_iterations)
        if len(idx) < min_inliers:
            break
        inliers = pool[idx]
        pool = np.delete(pool, idx, axis=0)
        # A box's faces are parallel or perpendicular; a plane through the pile rarely is.
        if not _aligned(normal, remover.planes, config.align_deg):
            continue
        if _largest_patch_extent(inliers, normal, config) <= min_extent:
            continue  # patches of parts, not the bin
        remover.accept(normal, offset)
    _find_floor(remover, config)
    return remover.planes


def _find_floor(remover: _Remover, config: BinRemovalConfig) -> None:
    """The floor between the parts of a pile: seldom one wide patch, but the lowest plane of the bin.

    With two perpendicular walls known, the up axis is known; the floor is then fitted to the lowest
    ``floor_band_m`` of the remaining points, and taken when it is level and nothing lies below it.
    """
    tol = np.sin(np.deg2rad(config.align_deg))
    up = _up_direction(remover.planes, config.align_deg)
    if up is None:
        return
    pts = remover.points[remover.remaining]
    if len(pts) < config.min_floor_points:
        return
    # Orient up towards the camera (the origin), which looks down into the bin.
    if float(np.median(pts @ up)) > 0:
        up = -up
    if any(p.behind_dropped and abs(float(p.normal @ up)) >= np.sqrt(1 - tol * tol) for p in remover.planes):
        return  # a level plane with nothing behind it already: the floor
    height = pts @ up
    low = pts[height <= np.percentile(height, 0.5) + config.floor_band_m]
    if len(low) < config.min_floor_points:
        return
    normal, offset, idx = _fit_plane(low, config, config.ransac_iterations)
    if len(idx) < config.min_floor_points or abs(float(normal @ up)) < np.sqrt(1 - tol * tol):
        return
    remover.accept(normal, offset, require_empty_behind=True)


def remove_bin(
    points: np.ndarray, largest_diameter_m: float, config: BinRemovalConfig | None = None
) -> tuple[np.ndarray, list[Plane]]:
    """Which points are not the bin.

    Args:
        points: (M, 3) camera-frame points.
        largest_diameter_m: the largest diameter of the objects looked for.
        config: thresholds (defaults: :class:`BinRemovalConfig`).

    Returns:
        ``(keep, planes)``: keep (M,) bool, and the bin planes found.
    """
    cfg = config or BinRemovalConfig()
    pts = np.asarray(points, dtype=np.float64)
    planes = find_bin_planes(pts, largest_diameter_m, cfg)
    keep = np.ones(len(pts), dtype=bool)
    for plane in planes:
        signed = pts @ plane.normal + plane.offset
        keep &= np.abs(signed) > cfg.distance_m
        if plane.behind_dropped:
            keep &= signed > -cfg.distance_m
    return keep, planes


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
