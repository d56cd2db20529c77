"""Bin removal for the classical baselines: the planes of the bin found in a cloud, and the points off them.

Conventions: metres; the camera frame is OpenCV's optical frame with the camera at the origin; a plane is
``n . p + d = 0`` with the unit normal ``n`` pointing to the camera's side (``d > 0``).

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

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from slprnet.evaluation.baselines.clouds import point_cloud

__all__ = ["BinRemovalConfig", "Plane", "find_bin_planes", "remove_bin"]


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
