"""The evidence a searched pose is scored on (:class:`~slprnet.pipeline.types.ScoreFeatures`).

Conventions: camera frame with the camera at the origin, metres; lengths are taken per diameter of the
part, so the same thresholds serve a 3 cm gear and a 12 cm candlestick.

The search's fit (the share of the part's visible side the depth confirms) ranks poses of one part, but a
pose can fit a surface well without being a part: a brick or a bracket fitted to a flat face of a box, a
tray or another part's side is confirmed everywhere. What tells them apart is around the pose: a real part
ends where its outline does (the scene steps down to what it lies on, or up to what covers it), a face of
something larger runs on beyond it at the same depth. :func:`score_features` measures that continuation
as an area ratio, with the scene's own point spacing, so it does not depend on the camera's resolution or
distance; and how much of the instance's segment the posed model explains.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from slprnet.pipeline.model_surface import ModelSurface
from slprnet.pipeline.refine import SceneCloud
from slprnet.pipeline.types import Instance, ScoreFeatures

__all__ = ["BAND", "ON_SURFACE", "score_features"]

# A scene point within this distance (x diameter) of the posed model's surface lies on the part.
ON_SURFACE = 0.03
# The band around the part's visible side that is searched for continuing surface (x diameter).
BAND = 0.2


def score_features(
    inst: Instance, surface: ModelSurface, scene: SceneCloud, diameter_m: float, cos_min: float = 0.0
) -> ScoreFeatures:
    """The :class:`ScoreFeatures` of ``inst``'s pose ``(R, t)`` with score ``inst.score`` (the fit).

    Args:
        inst: the searched instance (its ``score`` is the fit, its ``segment`` the points gathered for it).
        surface: its class's model samples.
        scene: the full-resolution scene.
        diameter_m: the class's diameter.
        cos_min: the facing threshold of the model's visible side (:attr:`IcpConfig.facing_cos`).
    """
    if not diameter_m > 0:
        raise ValueError(f"diameter_m must be positive, got {diameter_m}")
    on_surface = ON_SURFACE * diameter_m
    posed = surface.points @ np.asarray(inst.R, dtype=np.float64).T + np.asarray(inst.t, dtype=np.float64)
    seen = surface.visible(inst.R, inst.t, cos_min)
    rmse = inst.refinement.inlier_rmse_m
    explained = 0.0
    segment = inst.segment
    if segment is not None and len(segment):
        distance, _ = cKDTree(posed).query(np.asarray(segment, dtype=np.float64))
        explained = float(np.mean(distance < on_surface))
    continuation = 0.0
    if np.any(seen):
        visible = posed[seen]
        reach = float(np.max(np.linalg.norm(visible - inst.t, axis=1))) + BAND * diameter_m
        near = scene.crop(np.asarray(inst.t, dtype=np.float64), reach)
        if len(near) >= 2:
            distance, nearest = cKDTree(visible).query(near)
            # Beyond the outline and on the tangent plane of the nearest visible model point: the face goes
            # on. The floor beside a part's upright side meets it at its foot but leaves that side's plane.
            normals = surface.normals[seen] @ np.asarray(inst.R, dtype=np.float64).T
            off_plane = np.einsum("ij,ij->i", near - visible[nearest], normals[nearest])
            beyond = ~surface.in_silhouette(inst.R, inst.t, near)
            running_on = beyond & (distance < BAND * diameter_m) & (np.abs(off_plane) < on_surface)
            # Each scene point stands for spacing^2 of surface (the median gap to its nearest neighbour).
            gaps, _ = cKDTree(near).query(near, k=2)
            spacing = float(np.median(gaps[:, 1]))
            visible_area = surface.area_per_sample_m2 * int(seen.sum())
            continuation = float(running_on.sum()) * spacing**2 / max(visible_area, 1e-12)
    return ScoreFeatures(
        fit=float(inst.score),
        continuation=continuation,
        explained=explained,
        rmse=0.0 if rmse is None else float(rmse) / diameter_m,
    )
