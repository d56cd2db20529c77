"""Finite groups of rotations: the named groups of the symmetry spec, and the checks and look-ups on them.

:class:`~slprnet.geometry.symmetry.Symmetry` is built on these; they live apart so that module reads as
the symmetry type and its spec strings, and this one as the group algebra underneath.

Conventions are those stated in :mod:`slprnet.geometry.symmetry` (a group is a ``(G, 3, 3)`` stack of
proper rotations with the identity first; the flip axis of a coordinate axis is the next one, x->y, y->z,
z->x) and in :mod:`slprnet.geometry.rotations` (matrices act on column vectors, axis-angle is
``axis * angle``).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial.distance import cdist

from slprnet.geometry.rotations import FloatArray, axis_angle_to_matrix, matrix_to_axis_angle

__all__ = [
    "AXIS_NAMES",
    "GROUP_TOL",
    "NEXT_AXIS",
    "box_group",
    "canonical_sign",
    "check_group",
    "check_rotations",
    "coordinate_axis",
    "cyclic_group",
    "dihedral_group",
    "highest_order_axis",
    "match_rotations",
    "orthogonal_unit",
    "reverses_axis",
    "same_rotation_set",
    "turn",
]

AXIS_NAMES = ("x", "y", "z")
NEXT_AXIS = {"x": "y", "y": "z", "z": "x"}
# Frobenius tolerance for "same rotation" and "is a rotation"; loose enough for matrices stored in JSON
# with ~7 significant digits, far below the distance between distinct elements of any practical group.
GROUP_TOL = 1e-5


def coordinate_axis(name: str) -> FloatArray:
    """The ``(3,)`` unit vector of the coordinate axis ``name`` (one of ``x, y, z``)."""
    vec = np.zeros(3)
    vec[AXIS_NAMES.index(name)] = 1.0
    return vec


def turn(axis: FloatArray, angle: float) -> FloatArray:
    """``(3, 3)`` rotation by ``angle`` radians about the unit ``axis`` ``(3,)``."""
    return axis_angle_to_matrix(np.asarray(axis, dtype=np.float64) * angle)


def orthogonal_unit(axis: FloatArray) -> FloatArray:
    """The flip axis used for ``axis``: the next coordinate axis for x, y, z, otherwise any orthogonal one."""
    for name in AXIS_NAMES:
        if np.allclose(np.abs(axis), coordinate_axis(name), atol=1e-12):
            return coordinate_axis(NEXT_AXIS[name])
    helper = coordinate_axis(AXIS_NAMES[int(np.argmin(np.abs(axis)))])
    perp = np.cross(axis, helper)
    return perp / np.linalg.norm(perp)


def canonical_sign(axis: FloatArray) -> FloatArray:
    """``axis`` or ``-axis``, whichever has its largest-magnitude component positive."""
    return axis if axis[int(np.argmax(np.abs(axis)))] >= 0 else -axis


def cyclic_group(axis: FloatArray, n: int) -> FloatArray:
    """``(n, 3, 3)`` turns by ``2 pi k / n`` about the unit ``axis`` ``(3,)``, identity first."""
    return np.stack([turn(axis, 2.0 * np.pi * k / n) for k in range(n)])


def dihedral_group(axis: FloatArray, n: int) -> FloatArray:
    """``(2 n, 3, 3)``: the cyclic group about ``axis`` ``(3,)``, then it times the flip about
    :func:`orthogonal_unit` of ``axis``."""
    cyc = cyclic_group(axis, n)
    flip = turn(orthogonal_unit(axis), np.pi)
    return np.concatenate([cyc, cyc @ flip])


def box_group() -> FloatArray:
    """``(4, 3, 3)``: the identity and the 180° turns about x, y and z."""
    return np.stack([np.eye(3)] + [turn(coordinate_axis(a), np.pi) for a in AXIS_NAMES])


def match_rotations(query: FloatArray, group: FloatArray) -> npt.NDArray[np.intp]:
    """Index in ``group`` (G,3,3) of each matrix of ``query`` (Q,3,3), -1 where none is within GROUP_TOL."""
    dist = cdist(query.reshape(-1, 9), group.reshape(-1, 9))
    idx = np.argmin(dist, axis=1)
    return np.where(dist[np.arange(len(query)), idx] < GROUP_TOL, idx, -1)


def same_rotation_set(a: FloatArray, b: FloatArray) -> bool:
    """Whether ``a`` (A,3,3) and ``b`` (B,3,3) hold the same rotations, in any order."""
    return (
        len(a) == len(b)
        and bool(np.all(match_rotations(a, b) >= 0))
        and bool(np.all(match_rotations(b, a) >= 0))
    )


def check_rotations(mats: FloatArray, name: str) -> None:
    """ValueError naming the first matrix of ``mats`` (G,3,3) that is not a proper rotation."""
    gram = np.swapaxes(mats, -1, -2) @ mats
    err = np.linalg.norm(gram - np.eye(3), axis=(-2, -1))
    bad = np.flatnonzero((err > GROUP_TOL) | (np.linalg.det(mats) <= 0))
    if bad.size:
        raise ValueError(
            f"{name}[{int(bad[0])}] is not a proper rotation (orthonormal with det +1): "
            f"{np.array2string(mats[bad[0]], precision=4)}"
        )


def check_group(group: FloatArray, name: str) -> None:
    """Identity first, no duplicates, closed under multiplication; ValueError otherwise."""
    if np.linalg.norm(group[0] - np.eye(3)) > GROUP_TOL:
        raise ValueError(f"{name}[0] must be the identity")
    pair = cdist(group.reshape(-1, 9), group.reshape(-1, 9))
    np.fill_diagonal(pair, np.inf)
    if np.any(pair < GROUP_TOL):
        i, j = np.argwhere(pair < GROUP_TOL)[0]
        raise ValueError(f"{name} lists the same rotation twice (elements {i} and {j})")
    # One row of products at a time keeps memory at G^2 even for large cyclic groups.
    for i in range(len(group)):
        missing = np.flatnonzero(match_rotations(group[i] @ group, group) < 0)
        if missing.size:
            raise ValueError(
                f"{name} is not closed under multiplication: element {i} @ element {int(missing[0])} "
                "is not in the group"
            )


def highest_order_axis(group: FloatArray) -> FloatArray:
    """Unique axis of highest rotational order of a finite group, or zeros when several axes tie."""
    axes: list[FloatArray] = []
    counts: list[int] = []
    for vec in matrix_to_axis_angle(group[1:]):
        u = canonical_sign(vec / np.linalg.norm(vec))
        for k, known in enumerate(axes):
            if abs(float(known @ u)) > 1.0 - 1e-8:
                counts[k] += 1
                break
        else:
            axes.append(u)
            counts.append(1)
    if not axes:
        return np.zeros(3)
    best = max(counts)
    if counts.count(best) > 1:
        return np.zeros(3)
    return axes[counts.index(best)]


def reverses_axis(group: FloatArray, axis: FloatArray) -> bool:
    """Whether some rotation of ``group`` (G,3,3) maps ``axis`` (3,) to ``-axis``."""
    return bool(np.any(np.linalg.norm(group @ axis + axis, axis=-1) < GROUP_TOL))
