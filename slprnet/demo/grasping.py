"""Grasp candidates for a parallel-jaw gripper from an object pose and the catalog's grasp hints.

Conventions: metres; poses are 4x4 ``T_world_frame``; the gripper's ``tcp`` frame has z along the
approach (towards the part) and x along the closing direction of the fingers, origin between the pads
(:mod:`slprnet.demo.robot_model`). A catalog :class:`~slprnet.objects.catalog.GraspHint` gives, in the object
frame, a grasp centre, an approach and a closing direction and the part's width between the pads.

Symmetry: for a part with symmetry group ``G`` the poses ``T`` and ``T @ g`` look the same, so an
estimate may be any of them. Every hint is therefore expanded over the group (a revolution is sampled
every ``360 / n_revolution`` degrees about its axis); each expanded grasp is a valid grasp of the same
physical part whichever equivalent pose the estimator returned. A parallel-jaw grasp is also the same
grasp turned 180 degrees about its approach axis. Candidates are ordered most top-down first.

The finger clearance test (:func:`finger_clearance`) counts points of the observed depth cloud inside the
volumes the open fingers sweep while approaching: a grasp whose fingers would land on a neighbour is
rejected before any motion is planned.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, Self

import numpy as np
import numpy.typing as npt

from slprnet.geometry.rotations import axis_angle_to_matrix
from slprnet.geometry.symmetry import Symmetry

__all__ = [
    "FingerGeometry",
    "GraspCandidate",
    "ToolPose",
    "finger_clearance",
    "grasp_candidates",
    "symmetry_rotations",
]

FloatArray = npt.NDArray[np.float64]


@dataclasses.dataclass(frozen=True)
class FingerGeometry:
    """Boxes (tcp frame, metres) that bound the Robotiq 2F-85's fingers and palm.

    Measured on the airo-models URDF: pads 22 mm wide (y) and 6.4 mm thick, reaching 9 mm below the tcp
    and 28 mm above it; the fingers' linkage rises behind the pads up to the palm, whose bottom is 46 mm
    above the tcp: a body of about 85 mm diameter, 100 mm tall.
    """

    pad_thickness_m: float = 0.0064
    pad_top_m: float = 0.028
    lower_depth_m: float = 0.02  # pad and finger, outwards from the pad's inner face
    upper_depth_m: float = 0.035  # the finger linkage above the pad, slanting outwards
    finger_half_width_m: float = 0.012
    tip_below_tcp_m: float = 0.010
    finger_top_m: float = 0.046
    palm_radius_m: float = 0.043
    palm_height_m: float = 0.1

    def boxes(self, opening_m: float) -> list[tuple[FloatArray, FloatArray]]:
        """``(lo (3,), hi (3,))`` boxes of the two fingers at ``opening_m`` (pad level, then linkage), tcp
        frame; the tcp's z points into the part, so "above the tcp" is negative z."""
        half = opening_m / 2.0
        w = self.finger_half_width_m
        out = []
        for side in (-1.0, 1.0):
            for depth, z_lo, z_hi in (
                (self.lower_depth_m, -self.pad_top_m, self.tip_below_tcp_m),
                (self.upper_depth_m, -self.finger_top_m, -self.pad_top_m),
            ):
                x0, x1 = sorted((side * half, side * (half + depth)))
                out.append((np.array([x0, -w, z_lo]), np.array([x1, w, z_hi])))
        return out

    def palm(self) -> tuple[float, float, float]:
        """The palm as a cylinder about the tcp's z axis: ``(radius, z_lo, z_hi)``, tcp frame."""
        return self.palm_radius_m, -self.finger_top_m - self.palm_height_m, -self.finger_top_m


@dataclasses.dataclass(frozen=True)
class ToolPose:
    """Where a tool takes a part: the pose its ``tcp`` must reach, for any tool.

    Attributes:
        T_world_tcp: ``(4, 4)`` pose the tcp must reach.
        hint: index of the catalog hint (fingers) or of the mesh's site (suction) it came from.
        top_down: cosine of the angle between the approach and straight down (1 = vertical).
    """

    T_world_tcp: FloatArray
    hint: int
    top_down: float

    @property
    def approach(self) -> FloatArray:
        return self.T_world_tcp[:3, 2]

    def shifted(self, back_m: float) -> Self:
        """The same grasp with the tcp ``back_m`` metres back along the approach (a shallower grasp)."""
        return dataclasses.replace(self, T_world_tcp=self.retreat(back_m))

    def retreat(self, distance_m: float) -> FloatArray:
        """``(4, 4)`` pose ``distance_m`` back along the approach (the pre-grasp)."""
        T = self.T_world_tcp.copy()
        T[:3, 3] -= distance_m * T[:3, 2]
        return T

    def describe(self) -> dict[str, Any]:
        """The grasp for a report."""
        tilt = float(np.degrees(np.arccos(np.clip(self.top_down, -1.0, 1.0))))
        return {"hint": self.hint, "tilt_deg": round(tilt, 1)}


@dataclasses.dataclass(frozen=True)
class GraspCandidate(ToolPose):
    """A parallel-jaw grasp of one part: ``width_m`` between the pads, ``depth_m`` along the approach."""

    width_m: float = 0.0
    depth_m: float = 0.0

    def describe(self) -> dict[str, Any]:
        out = super().describe()
        out["width_mm"] = round(self.width_m * 1000.0, 1)
        return out


def symmetry_rotations(symmetry: Symmetry, n_revolution: int = 12) -> FloatArray:
    """``(G, 3, 3)`` rotations ``g`` (object frame) that map the part onto itself.

    A finite group is returned as it is; a revolution is sampled every ``2 pi / n_revolution`` about its
    axis, times the flip when it has one.
    """
    if symmetry.kind != "revolution":
        return np.asarray(symmetry.group, dtype=np.float64)
    angles = np.arange(n_revolution) * (2.0 * np.pi / n_revolution)
    turns = axis_angle_to_matrix(angles[:, None] * np.asarray(symmetry.axis, dtype=np.float64)[None])
    flips = np.asarray(symmetry.group, dtype=np.float64)  # [I] or [I, F]
    return (turns[:, None] @ flips[None]).reshape(-1, 3, 3)


def _frame(approach: FloatArray, closing: FloatArray) -> FloatArray:
    z = approach / np.linalg.norm(approach)
    x = closing - z * float(closing @ z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def grasp_candidates(
    hints: Sequence[object],
    symmetry: Symmetry,
    extents_m: npt.ArrayLike,
    T_world_object: npt.ArrayLike,
    max_width_m: float,
    min_top_down: float = 0.5,
    n_revolution: int = 12,
    palm_clearance_m: float = 0.04,
    max_swing_rad: float = np.pi / 3,
) -> list[GraspCandidate]:
    """Grasps of a part at ``T_world_object``, most top-down first.

    Args:
        hints: the object's catalog grasp hints (``ObjectSpec.grasps``).
        symmetry: the object's symmetry.
        extents_m: ``(3,)`` object-frame bounding-box size (``ObjectSpec.extents_m``).
        T_world_object: ``(4, 4)`` the (estimated) pose.
        max_width_m: widest part the gripper opens around (less a margin).
        min_top_down: drop approaches tilted more than ``arccos(min_top_down)`` from vertical.
        n_revolution: samples of a revolution symmetry.
        palm_clearance_m: how far above the tcp the part may reach before it would hit the palm; deeper
            parts are grasped shallower (the tcp moves back along the approach).
        max_swing_rad: largest turn of a hint about its closing axis towards a vertical approach.

    Returns:
        The candidates (possibly none).
    """
    T = np.asarray(T_world_object, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_object must have shape (4, 4), got {T.shape}")
    ext = np.asarray(extents_m, dtype=np.float64).reshape(3)
    R_wo, t_wo = T[:3, :3], T[:3, 3]
    group = symmetry_rotations(symmetry, n_revolution)
    down = np.array([0.0, 0.0, -1.0])
    out: list[GraspCandidate] = []
    for index, hint in enumerate(hints):
        width = float(hint.width_m)  # type: ignore[attr-defined]
        if width > max_width_m:
            continue
        a = np.asarray(hint.approach, dtype=np.float64)  # type: ignore[attr-defined]
        c = np.asarray(hint.closing, dtype=np.float64)  # type: ignore[attr-defined]
        position = np.asarray(hint.position, dtype=np.float64)  # type: ignore[attr-defined]
        R_oh = _frame(a, c)
        for g in group:
            R_hint = R_wo @ g @ R_oh
            centre = R_wo @ (g @ position) + t_wo
            for R in _swings(R_hint, down, max_swing_rad):
                top = float(R[:, 2] @ down)
                if top < min_top_down:
                    continue
                # Depth of the part along this approach (bounding box, object frame), for the palm.
                depth = float(np.abs((R_wo @ g).T @ R[:, 2]) @ ext)
                back = max(0.0, depth / 2.0 - palm_clearance_m)
                for flip in (np.eye(3), np.diag([-1.0, -1.0, 1.0])):
                    Tg = np.eye(4)
                    Tg[:3, :3] = R @ flip
                    Tg[:3, 3] = centre - back * R[:, 2]
                    out.append(GraspCandidate(Tg, index, top, width_m=width, depth_m=depth))
    out.sort(key=lambda gc: -gc.top_down)
    return _dedupe(out)


def _swings(R: FloatArray, down: FloatArray, max_swing_rad: float) -> list[FloatArray]:
    """``R`` turned about its closing axis (x): not at all, to the most vertical approach, and 20 and
    40 degrees either side of that (tilted away from a wall, one of them may clear it).

    Turning a parallel-jaw grasp about the line through its two contacts keeps the pads on the same two
    faces of the part; only the approach changes. Turns are limited to ``max_swing_rad``.
    """
    c, a = R[:, 0], R[:, 2]
    want = down - c * float(down @ c)
    norm = float(np.linalg.norm(want))
    if norm < 1e-3 or max_swing_rad <= 0:
        return [R]
    want /= norm
    best = float(np.arctan2(np.cross(a, want) @ c, a @ want))
    angles = {0.0}
    for offset in (0.0, -0.35, 0.35, -0.7, 0.7):
        angles.add(round(float(np.clip(best + offset, -max_swing_rad, max_swing_rad)), 6))
    return [axis_angle_to_matrix(angle * c) @ R if angle else R for angle in sorted(angles, key=abs)]


def _dedupe(candidates: list[GraspCandidate], decimals: int = 6) -> list[GraspCandidate]:
    """Drop exact duplicates (group elements that map a hint onto another hint)."""
    seen: set[bytes] = set()
    kept: list[GraspCandidate] = []
    for gc in candidates:
        key = (np.round(gc.T_world_tcp, decimals) + 0.0).tobytes()
        if key not in seen:
            seen.add(key)
            kept.append(gc)
    return kept


def finger_clearance(
    points_world: npt.ArrayLike,
    T_world_tcp: npt.ArrayLike,
    opening_m: float,
    approach_m: float,
    geometry: FingerGeometry,
) -> int:
    """Observed points inside the volumes the open gripper sweeps on its way to ``T_world_tcp``.

    Args:
        points_world: ``(P, 3)`` depth-cloud points, the target's own points removed.
        T_world_tcp: ``(4, 4)`` the grasp.
        opening_m: finger opening during the approach.
        approach_m: distance travelled along the approach.
        geometry: the gripper's boxes.

    Returns:
        The number of points in the way.
    """
    pts = np.asarray(points_world, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_world must have shape (P, 3), got {pts.shape}")
    T = np.asarray(T_world_tcp, dtype=np.float64)
    local = (pts - T[:3, 3]) @ T[:3, :3]
    count = 0
    for lo, hi in geometry.boxes(opening_m):
        lo = lo.copy()
        lo[2] -= approach_m  # swept from approach_m back along z
        inside = np.all((local >= lo) & (local <= hi), axis=1)
        count += int(np.count_nonzero(inside))
    radius, z_lo, z_hi = geometry.palm()
    in_palm = (
        (np.hypot(local[:, 0], local[:, 1]) <= radius)
        & (local[:, 2] >= z_lo - approach_m)
        & (local[:, 2] <= z_hi)
    )
    return count + int(np.count_nonzero(in_palm))
