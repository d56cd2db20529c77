"""ICP refinement of instance poses against the visible side of the object model (``docs/ARCHITECTURE.md``).

Conventions: poses are ``T_camera_object`` (``p_camera = R @ p_object + t``), metres; the camera sits at the
origin of the scene cloud's frame. Model surface samples are in the object frame with outward unit normals.

Per instance: the full-resolution scene points within 0.6 diameters of the network's centre are cropped
(scipy KD-tree, built once per cloud), thinned to a ~1 mm voxel grid for dense depth input, and given
normals (Open3D, oriented toward the camera). The model is sampled once per object (2000 points with
normals, cached). Coarse-to-fine stages follow with maximum correspondence distances of 0.2 / 0.1 / 0.05
diameters (2 / 1 / 0.5 cm for a 10 cm part); before each, only the model samples the camera would see under
the current pose are kept: normal facing the camera *and* not hidden by the rest of the model (a ray cast
against the model mesh, which matters for concave parts such as bowls and mugs). A result is kept only if
it explains enough of the visible model and did not move far (symmetry-aware); otherwise the network pose is
returned with ``converged=False``. The reported fitness and RMSE always describe the returned pose.

Why the visible side: a depth camera sees one side of a part. Matching the whole model surface lets back side
model points pair with visible scene points and drags the pose away by millimetres. Why generalized ICP by
default (plane-to-plane, Open3D ``registration_generalized_icp``) rather than point-to-plane: point-to-plane
solves a 6x6 system that is singular when the matched normals do not span every direction — a brick face on
the floor, a gear seen face-on — and Open3D does not damp it, so the step explodes (from the *true* pose, half
the catalog objects were thrown metres away); generalized ICP keeps a weak point-to-point term in the tangent
directions. On every catalog object, alone above a floor and started 1 cm / 5° off, the visible side with
generalized ICP reaches sub-millimetre, sub-degree poses most often of the four combinations of model side and
method (``docs/tuning.md``); its remaining failures are data-limited: the 8 mm pin's position along its axis,
the mug's turn about its near-axis with the handle hidden.
"""

from __future__ import annotations

import threading

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from slprnet.geometry.symmetry import Symmetry, rotation_error_deg
from slprnet.geometry.transforms import make_transform
from slprnet.pipeline.config import IcpConfig
from slprnet.pipeline.model_surface import ModelSurface
from slprnet.pipeline.types import Refinement

# IcpConfig.method -> Refinement.method.
METHODS = {"generalized": "icp_generalized", "point_to_plane": "icp_point_to_plane"}
_REG = o3d.pipelines.registration
# Fewer camera-facing model points than this cannot constrain 6 degrees of freedom reliably.
_MIN_SOURCE_POINTS = 10


class SceneCloud:
    """Full-resolution scene points (camera frame) with a KD-tree built on first use (once, also when
    several threads crop at the same time)."""

    def __init__(self, points: np.ndarray) -> None:
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"scene points must have shape (M, 3), got {pts.shape}")
        self.points = pts
        self._tree: cKDTree | None = None
        self._tree_lock = threading.Lock()

    @property
    def tree(self) -> cKDTree:
        """The KD-tree of :attr:`points` (built on first use)."""
        with self._tree_lock:
            if self._tree is None:
                self._tree = cKDTree(self.points)
            return self._tree

    def crop(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """(P, 3) scene points within ``radius`` of ``centre`` (3,)."""
        idx = self.tree.query_ball_point(np.asarray(centre, dtype=np.float64), float(radius))
        return self.points[np.asarray(idx, dtype=np.int64)]


def point_cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    """An Open3D cloud of (P, 3) points, with (P, 3) unit normals if given."""
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    if normals is not None:
        if np.shape(normals) != np.shape(points):
            raise ValueError(
                f"normals must have the shape of points {np.shape(points)}, got {np.shape(normals)}"
            )
        pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    return pcd


def scene_target(
    crop: np.ndarray, diameter_m: float, voxel_factor: float, config: IcpConfig, normals: bool = True
) -> o3d.geometry.PointCloud:
    """Scene points ``crop`` (P, 3) as an ICP target: thinned to a voxel of ``voxel_factor`` diameters (0
    keeps every point), with normals oriented towards the camera unless ``normals`` is False (the
    point-to-point ICP of the pose search needs none)."""
    target = point_cloud(crop)
    if voxel_factor > 0:
        target = target.voxel_down_sample(voxel_factor * diameter_m)
    if not normals:
        return target
    target.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(
            radius=config.normal_radius_factor * diameter_m, max_nn=config.normal_max_nn
        )
    )
    target.orient_normals_towards_camera_location(np.zeros(3))
    return target


def _source(
    surface: ModelSurface, T: np.ndarray, visible_only: bool, cos_min: float, with_normals: bool = False
) -> o3d.geometry.PointCloud:
    """The model samples ICP matches under pose ``T`` (4, 4), as an object-frame cloud."""
    keep = surface.visible(T[:3, :3], T[:3, 3], cos_min) if visible_only else slice(None)
    # Generalized ICP builds each point's covariance from its normal when the cloud has one; otherwise it
    # estimates the normals from 20 neighbours first (see IcpConfig.source_normals for which is better).
    return point_cloud(surface.points[keep], surface.normals[keep] if with_normals else None)


def _stage(
    source: o3d.geometry.PointCloud,
    target: o3d.geometry.PointCloud,
    distance: float,
    T: np.ndarray,
    config: IcpConfig,
) -> np.ndarray:
    """One ICP stage from ``T``; returns the new (4, 4) pose."""
    criteria = _REG.ICPConvergenceCriteria(
        config.convergence_tolerance, config.convergence_tolerance, config.max_iterations
    )
    if config.method == "generalized":
        result = _REG.registration_generalized_icp(
            source, target, distance, T, _REG.TransformationEstimationForGeneralizedICP(), criteria
        )
        return np.asarray(result.transformation)
    # Point-to-plane solves a 6x6 system that is singular when the matched normals do not span all
    # directions (a flat face on the floor, a disc seen face-on); Open3D does not damp it and the step
    # explodes. A stage that moved farther than its own correspondence distance is redone point-to-point.
    estimation = _REG.TransformationEstimationPointToPlane(_REG.TukeyLoss(k=distance))
    result = _REG.registration_icp(source, target, distance, T, estimation, criteria)
    T_new = np.asarray(result.transformation)
    if np.linalg.norm(T_new[:3, 3] - T[:3, 3]) > distance:
        result = _REG.registration_icp(
            source, target, distance, T, _REG.TransformationEstimationPointToPoint(), criteria
        )
        T_new = np.asarray(result.transformation)
    return T_new


def refine_pose(
    scene: SceneCloud,
    R: np.ndarray,
    t: np.ndarray,
    surface: ModelSurface,
    diameter_m: float,
    symmetry: Symmetry,
    config: IcpConfig,
    visible_only: bool = True,
) -> tuple[np.ndarray, np.ndarray, Refinement]:
    """Refine one instance pose with coarse-to-fine ICP against the visible side of the model.

    Args:
        scene: full-resolution scene points.
        R: (3, 3), t: (3,) initial ``T_camera_object`` (the network's estimate).
        surface: the object's model samples (see :class:`SurfaceCache`).
        diameter_m: object diameter; every distance in ``config`` is a factor of it.
        symmetry: object symmetry, to judge how far ICP turned the pose.
        config: ICP method and thresholds.
        visible_only: match only the model samples the camera sees (the default, unbiased); False
            matches the whole model surface (kept to measure the bias it causes).

    Returns:
        ``(R, t, refinement)``: the refined pose, or the initial pose with ``converged=False`` when ICP
        lacked points or diverged.
    """
    method = METHODS[config.method]
    R0 = np.asarray(R, dtype=np.float64)
    t0 = np.asarray(t, dtype=np.float64)
    T0 = make_transform(R0, t0)
    final_dist = max(config.distance_factors[-1] * diameter_m, config.min_distance_m)
    crop = scene.crop(t0, config.crop_radius_factor * diameter_m)
    if len(crop) < config.min_crop_points:
        return R0, t0, Refinement(method, 0.0, None, False)
    target = scene_target(crop, diameter_m, config.target_voxel_factor, config)
    if len(target.points) < config.min_crop_points:
        return R0, t0, Refinement(method, 0.0, None, False)

    T = T0
    ok = True
    for factor in config.distance_factors:
        source = _source(surface, T, visible_only, config.facing_cos, config.source_normals)
        if len(source.points) < _MIN_SOURCE_POINTS:
            ok = False
            break
        T = _stage(source, target, max(factor * diameter_m, config.min_distance_m), T, config)

    def evaluate(pose: np.ndarray) -> tuple[float, float | None]:
        source = _source(surface, pose, visible_only, config.facing_cos)
        if len(source.points) == 0:
            return 0.0, None
        ev = _REG.evaluate_registration(source, target, final_dist, pose)
        return float(ev.fitness), (float(ev.inlier_rmse) if ev.fitness > 0 else None)

    if ok:
        fitness, rmse = evaluate(T)
        moved = float(np.linalg.norm(T[:3, 3] - t0))
        turned = rotation_error_deg(T[:3, :3], R0, symmetry)
        ok = (
            bool(np.all(np.isfinite(T)))
            and fitness >= config.min_fitness
            and moved <= config.max_translation_factor * diameter_m
            and turned <= config.max_rotation_deg
        )
    if not ok:
        fitness, rmse = evaluate(T0)
        return R0, t0, Refinement(method, fitness, rmse, False)
    return T[:3, :3].copy(), T[:3, 3].copy(), Refinement(method, fitness, rmse, True)
