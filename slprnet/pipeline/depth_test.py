"""The depth test that judges a pose: what of the model's visible side the depth data confirms.

Conventions: camera frame with the camera at the origin, metres.

The depth test is the classic one of depth-based pose verification: a model point the camera should see is
an *inlier* when the scene has a point at the same depth on its ray, *occluded* when the scene is nearer
(something lies in front: no evidence either way), and a *violation* when the scene is farther (the camera
sees through the place the model claims to fill). Rays are matched by direction, so it works for any cloud,
with or without camera intrinsics.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["DepthSupport", "RayIndex", "depth_support", "depth_supports"]

# Scene rays compared with each model sample in the depth test.
_NEIGHBOUR_RAYS = 4


@dataclass(frozen=True)
class DepthSupport:
    """Outcome of the depth test of one pose: counts of camera-facing model samples."""

    inliers: int
    occluded: int
    violations: int
    unseen: int  # no scene ray near the sample's ray (outside the crop or a hole in the depth data)

    @property
    def facing(self) -> int:
        return self.inliers + self.occluded + self.violations + self.unseen

    def score(self, violation_weight: float, samples: int) -> float:
        """Inliers minus weighted violations, per model sample.

        A count, not a fraction of the facing samples: a fraction would prefer a part turned edge-on (few
        facing samples, all of them inliers) to the true pose that explains the whole visible face.
        """
        return (self.inliers - violation_weight * self.violations) / float(max(samples, 1))

    def confirmed_fraction(self, violation_weight: float, min_facing: float = 0.0) -> float:
        """Share of the samples the camera should see that the depth data confirms, in ``[0, 1]``, less
        the weighted violations: 1 for a fully visible, exactly placed part; occlusion lowers it, which
        is what a robot choosing the next pick wants to know. The share is taken over at least
        ``min_facing`` samples (see ``IcpConfig.score_view_fraction``)."""
        net = self.inliers - violation_weight * self.violations
        return float(np.clip(net / max(self.facing, min_facing, 1), 0.0, 1.0))


class RayIndex:
    """Scene points indexed by their ray direction from the camera, for :func:`depth_support`.

    Args:
        points: ``(P, 3)`` scene points, camera frame, metres (a crop around one instance is enough).
        angle_factor: two rays match when their angle is below this times the median angle between
            neighbouring scene rays (the angular point spacing; 2 tolerates holes of one missing pixel).
    """

    def __init__(self, points: np.ndarray, angle_factor: float = 2.0) -> None:
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (P, 3), got {pts.shape}")
        self.ranges = np.linalg.norm(pts, axis=1)
        keep = self.ranges > 0
        self.ranges = self.ranges[keep]
        dirs = pts[keep] / self.ranges[:, None]
        self.tree = cKDTree(dirs)
        if len(dirs) >= 2:
            spacing, _ = self.tree.query(dirs, k=2)
            self.max_chord = float(angle_factor * np.median(spacing[:, 1]))
        else:
            self.max_chord = 0.0

    def __len__(self) -> int:
        return len(self.ranges)


def depth_support(rays: RayIndex, model_points_camera: np.ndarray, tolerance_m: float) -> DepthSupport:
    """The depth test of camera-facing model samples against the scene.

    Args:
        rays: the scene near the instance.
        model_points_camera: ``(S, 3)`` camera-facing model samples under the pose, camera frame.
        tolerance_m: depth difference still counted as the same surface (sensor noise plus model error).

    Returns:
        :class:`DepthSupport` counts.
    """
    return depth_supports(rays, [model_points_camera], tolerance_m)[0]


def depth_supports(
    rays: RayIndex, model_points_camera: Sequence[np.ndarray], tolerance_m: float
) -> list[DepthSupport]:
    """:func:`depth_support` of several poses' samples, with one query of the scene's rays for all.

    Args:
        rays: the scene near the instance.
        model_points_camera: per pose, ``(S_i, 3)`` camera-facing model samples, camera frame.
        tolerance_m: as for :func:`depth_support`.

    Returns:
        One :class:`DepthSupport` per pose, in order.
    """
    for pts in model_points_camera:
        if np.ndim(pts) != 2 or np.shape(pts)[1] != 3:
            raise ValueError(f"model_points_camera must have shape (S, 3), got {np.shape(pts)}")
    sizes = np.array([len(pts) for pts in model_points_camera], dtype=np.int64)
    if len(rays) == 0 or sizes.sum() == 0:
        return [DepthSupport(0, 0, 0, int(n)) for n in sizes]
    pts = np.concatenate([np.asarray(p, dtype=np.float64) for p in model_points_camera])
    rng = np.linalg.norm(pts, axis=1)
    # The few nearest rays, not the nearest one: along a silhouette the nearest ray may pass the part and
    # hit the floor behind, which would read as a violation of an exactly placed pose.
    k = min(_NEIGHBOUR_RAYS, len(rays))
    chord, idx = rays.tree.query(pts / rng[:, None], k=k, distance_upper_bound=rays.max_chord)
    chord, idx = chord.reshape(len(pts), k), idx.reshape(len(pts), k)
    valid = np.isfinite(chord)
    diff = np.where(valid, rays.ranges[np.minimum(idx, len(rays) - 1)] - rng[:, None], np.nan)
    seen = valid.any(axis=1)
    with np.errstate(invalid="ignore"):
        match = (np.abs(diff) <= tolerance_m).any(axis=1)
        nearer = (diff < -tolerance_m).any(axis=1)
    pose = np.repeat(np.arange(len(sizes)), sizes)

    def count(flags: Any) -> np.ndarray:
        return np.bincount(pose[np.asarray(flags, dtype=bool)], minlength=len(sizes))

    inliers = count(match)
    occluded = count(seen & ~match & nearer)
    violations = count(seen & ~match & ~nearer)
    unseen = count(~seen)
    return [
        DepthSupport(int(a), int(b), int(c), int(d))
        for a, b, c, d in zip(inliers, occluded, violations, unseen, strict=True)
    ]
