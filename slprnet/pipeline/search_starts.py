"""Where the pose search starts: rotations spread over an object's symmetry quotient and centres offset
around the network's.

Conventions are those of :mod:`slprnet.pipeline.hypotheses` (``T_camera_object``, metres, rotations acting
on column vectors). The sets are deterministic: one symmetry and count give one set on every machine, so a
frame gives one answer.
"""

from __future__ import annotations

import numpy as np

from slprnet.geometry.rotations import rotation_to_axis, super_fibonacci_rotations
from slprnet.geometry.symmetry import Symmetry


def fibonacci_directions(n: int, hemisphere: bool = False) -> np.ndarray:
    """Near-uniform unit vectors on the sphere (or the ``z >= 0`` hemisphere), golden-angle spiral.

    Args:
        n: number of directions, ``>= 1``.
        hemisphere: only the upper half (for axes whose sign does not matter).

    Returns:
        ``(n, 3)`` unit vectors.
    """
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    i = np.arange(int(n), dtype=np.float64) + 0.5
    z = 1.0 - i / n if hemisphere else 1.0 - 2.0 * i / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    theta = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(theta), r * np.sin(theta), z], axis=1)


def start_rotations(symmetry: Symmetry, n: int) -> np.ndarray:
    """Start rotations for a pose search, spread over the object's rotations up to its symmetry.

    ``n`` is the count for an asymmetric object. A finite group needs fewer (measured: 24 starts leave 95 %
    of box or 12-fold dihedral rotations within 46 and 38 degrees of a start, as 72 do for an asymmetric
    object), so it gets ``n // 3``; a revolution object only needs its axis direction, ``n // 4`` of them
    (over a hemisphere when the axis may flip).

    Args:
        symmetry: the object's symmetry.
        n: number of starts for an asymmetric object, ``>= 1``.

    Returns:
        ``(H, 3, 3)`` rotations, ``H >= 1``.
    """
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if symmetry.kind == "revolution":
        dirs = fibonacci_directions(max(n // 4, 1), hemisphere=symmetry.flip)
        return rotation_to_axis(symmetry.axis, dirs)
    if symmetry.kind == "finite" and len(symmetry.group) > 1:
        return super_fibonacci_rotations(max(n // 3, 1))
    return super_fibonacci_rotations(int(n))


def offset_centres(t: np.ndarray, offset_m: float) -> np.ndarray:
    """Six start centres around a predicted centre: ``offset_m`` either way along the camera ray through
    it and along two directions across that ray.

    Why: the network's centre of a part whose centroid lies off its surface (an L bracket, a flat brick
    seen on edge) is often a quarter of a diameter off, and ICP from there settles on a flipped pose
    whose centroid sits near the start (see :class:`~slprnet.pipeline.config.IcpConfig`).

    Args:
        t: ``(3,)`` centre, camera frame (the camera at the origin).
        offset_m: the shift, metres, ``> 0``.

    Returns:
        ``(6, 3)`` centres.
    """
    t = np.asarray(t, dtype=np.float64)
    if t.shape != (3,):
        raise ValueError(f"t must have shape (3,), got {t.shape}")
    if not offset_m > 0:
        raise ValueError(f"offset_m must be positive, got {offset_m}")
    norm = np.linalg.norm(t)
    ray = t / norm if norm > 0 else np.array([0.0, 0.0, 1.0])
    # Any vector not parallel to the ray gives the first direction across it.
    helper = np.array([1.0, 0.0, 0.0]) if abs(ray[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    across = np.cross(ray, helper)
    across /= np.linalg.norm(across)
    axes = np.stack([ray, across, np.cross(ray, across)])
    return t + offset_m * np.concatenate([axes, -axes])
