"""Rotation conversions, batched over leading dimensions.

Conventions (the whole project uses these; see docs/ARCHITECTURE.md):

- Rotation matrices act on column vectors: ``p' = R @ p``. A matrix argument has shape ``(..., 3, 3)``;
  every function accepts any number of leading (batch) dimensions and keeps them.
- Quaternions are ``(x, y, z, w)`` (scalar last, ROS / scipy order). Outputs are unit quaternions with
  ``w >= 0`` (``q`` and ``-q`` are the same rotation; this picks one).
- Euler angles are the network's convention ``angles = (a, b, c)`` with

      R = Rx(a) @ Ry(b) @ Rz(c),

  where ``Rx(a)`` is the right-handed rotation by ``a`` radians about the x axis, and so on. Applied to a
  point, ``Rz`` acts first. Equivalently: start from the reference frame, turn by ``a`` about x, then by ``b``
  about the *new* y axis, then by ``c`` about the *newest* z axis — scipy's *intrinsic* ``"XYZ"`` sequence
  (upper case), which is also the extrinsic ``"zyx"`` sequence with the angles reversed.
  ``matrix_to_euler`` returns ``a, c`` in ``[-pi, pi]`` and ``b`` in ``[-pi/2, pi/2]``; at gimbal lock
  (``|b| = pi/2``) only ``a + c`` or ``a - c`` is defined and ``c`` is set to 0.
- Axis-angle vectors are ``axis * angle`` (radians, right-handed), shape ``(..., 3)``.

scipy.spatial.transform.Rotation does the numerical work; this module adds the project's names, the
batching over arbitrary leading dimensions (scipy < 1.15 only takes flat stacks) and shape checks that say
which argument was wrong.
"""

from __future__ import annotations

import warnings

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

FloatArray = npt.NDArray[np.float64]

__all__ = [
    "FloatArray",
    "axis_angle_to_matrix",
    "euler_to_matrix",
    "geodesic_angle",
    "matrix_to_axis_angle",
    "matrix_to_euler",
    "matrix_to_quaternion",
    "project_to_rotation",
    "quaternion_to_matrix",
    "random_rotations",
    "rotation_to_axis",
    "super_fibonacci_rotations",
]

# Intrinsic rotations about x, then the new y, then the new z: R = Rx(a) @ Ry(b) @ Rz(c).
_EULER_SEQUENCE = "XYZ"


def _as_float_array(value: npt.ArrayLike, trailing: tuple[int, ...], name: str) -> FloatArray:
    """``value`` as a float64 array whose last dimensions are ``trailing``; ValueError naming ``name``."""
    array = np.asarray(value, dtype=np.float64)
    n = len(trailing)
    if array.ndim < n or tuple(array.shape[array.ndim - n :]) != trailing:
        expected = "(..., " + ", ".join(str(d) for d in trailing) + ")"
        raise ValueError(f"{name} must have shape {expected}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return array


def quaternion_to_matrix(q: npt.ArrayLike) -> FloatArray:
    """Rotation matrices from quaternions.

    Args:
        q: ``(..., 4)`` quaternions ``(x, y, z, w)``; normalised here, must not be zero.

    Returns:
        ``(..., 3, 3)`` rotation matrices.
    """
    quat = _as_float_array(q, (4,), "q")
    norms = np.linalg.norm(quat, axis=-1)
    if np.any(norms < 1e-12):
        raise ValueError("q contains a zero quaternion, which is not a rotation")
    flat = Rotation.from_quat(quat.reshape(-1, 4)).as_matrix()
    return flat.reshape((*quat.shape[:-1], 3, 3))


def matrix_to_quaternion(R: npt.ArrayLike) -> FloatArray:
    """Quaternions from rotation matrices.

    Args:
        R: ``(..., 3, 3)`` rotation matrices. A slightly non-orthonormal matrix is treated as the nearest
            rotation (scipy's ``from_matrix``).

    Returns:
        ``(..., 4)`` unit quaternions ``(x, y, z, w)`` with ``w >= 0``.
    """
    mats = _as_float_array(R, (3, 3), "R")
    flat = Rotation.from_matrix(mats.reshape(-1, 3, 3)).as_quat(canonical=True)
    return flat.reshape((*mats.shape[:-2], 4))


def euler_to_matrix(angles: npt.ArrayLike) -> FloatArray:
    """Rotation matrices from the network's Euler angles, ``R = Rx(a) @ Ry(b) @ Rz(c)``.

    Args:
        angles: ``(..., 3)`` angles ``(a, b, c)`` in radians.

    Returns:
        ``(..., 3, 3)`` rotation matrices.
    """
    ang = _as_float_array(angles, (3,), "angles")
    flat = Rotation.from_euler(_EULER_SEQUENCE, ang.reshape(-1, 3)).as_matrix()
    return flat.reshape((*ang.shape[:-1], 3, 3))


def matrix_to_euler(R: npt.ArrayLike) -> FloatArray:
    """The network's Euler angles ``(a, b, c)`` with ``R = Rx(a) @ Ry(b) @ Rz(c)``.

    Args:
        R: ``(..., 3, 3)`` rotation matrices.

    Returns:
        ``(..., 3)`` angles in radians: ``a, c`` in ``[-pi, pi]``, ``b`` in ``[-pi/2, pi/2]``. At gimbal
        lock ``c = 0`` and ``a`` carries the whole remaining angle, so ``euler_to_matrix`` of the result is
        still ``R``.
    """
    mats = _as_float_array(R, (3, 3), "R")
    with warnings.catch_warnings():
        # Gimbal lock is documented above and handled by scipy (third angle 0); the warning is noise here.
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        flat = Rotation.from_matrix(mats.reshape(-1, 3, 3)).as_euler(_EULER_SEQUENCE)
    return flat.reshape((*mats.shape[:-2], 3))


def axis_angle_to_matrix(axis_angle: npt.ArrayLike) -> FloatArray:
    """Rotation matrices from axis-angle vectors.

    Args:
        axis_angle: ``(..., 3)`` vectors ``axis * angle`` (radians); the zero vector is the identity.

    Returns:
        ``(..., 3, 3)`` rotation matrices.
    """
    vec = _as_float_array(axis_angle, (3,), "axis_angle")
    flat = Rotation.from_rotvec(vec.reshape(-1, 3)).as_matrix()
    return flat.reshape((*vec.shape[:-1], 3, 3))


def matrix_to_axis_angle(R: npt.ArrayLike) -> FloatArray:
    """Axis-angle vectors from rotation matrices.

    Args:
        R: ``(..., 3, 3)`` rotation matrices.

    Returns:
        ``(..., 3)`` vectors ``axis * angle`` with the angle in ``[0, pi]``.
    """
    mats = _as_float_array(R, (3, 3), "R")
    flat = Rotation.from_matrix(mats.reshape(-1, 3, 3)).as_rotvec()
    return flat.reshape((*mats.shape[:-2], 3))


def random_rotations(n: int, rng: np.random.Generator) -> FloatArray:
    """Rotations drawn uniformly (Haar measure) on SO(3).

    Args:
        n: number of rotations, ``>= 0``.
        rng: the generator to draw from; the same seed gives the same rotations.

    Returns:
        ``(n, 3, 3)`` rotation matrices.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if int(n) != n or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    # A standard normal 4-vector has a uniformly distributed direction on S^3, and uniform unit quaternions
    # are Haar-uniform rotations. Drawing them here (not Rotation.random) keeps results identical across
    # scipy versions, whose random-state keyword changed.
    return quaternion_to_matrix(rng.standard_normal((int(n), 4)))


def super_fibonacci_rotations(n: int) -> FloatArray:
    """A deterministic, near-uniform set of rotations: the super-Fibonacci spiral of Alexa (CVPR 2022).

    Why not random rotations: a start set for a local search should cover SO(3) evenly with as few members
    as possible, and the same ``n`` must give the same set on every machine. Measured against 20000 uniform
    rotations: 72 members leave 95 % of them within 42 degrees of the set (none beyond 57), 120 members
    within 36 (44).

    Args:
        n: number of rotations, ``>= 1``.

    Returns:
        ``(n, 3, 3)`` rotation matrices.
    """
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    phi = np.sqrt(2.0)
    psi = 1.533751168755204288118041  # the real root of psi^4 = psi + 4 (Alexa 2022, Eq. 4)
    s = np.arange(int(n), dtype=np.float64) + 0.5
    r = np.sqrt(s / n)
    big_r = np.sqrt(1.0 - s / n)
    alpha = 2.0 * np.pi * s / phi
    beta = 2.0 * np.pi * s / psi
    quats = np.stack(
        [r * np.sin(alpha), r * np.cos(alpha), big_r * np.sin(beta), big_r * np.cos(beta)], axis=1
    )
    return quaternion_to_matrix(quats)


def rotation_to_axis(axis: npt.ArrayLike, directions: npt.ArrayLike) -> FloatArray:
    """Smallest rotations that turn the unit vector ``axis`` onto each of ``directions``.

    Args:
        axis: ``(3,)`` unit vector.
        directions: ``(..., 3)`` unit vectors.

    Returns:
        ``(..., 3, 3)`` rotations ``R`` with ``R @ axis = direction``; for a direction opposite ``axis``, a
        half turn about an axis orthogonal to it.
    """
    a = _as_float_array(axis, (3,), "axis")
    if a.shape != (3,):
        raise ValueError(f"axis must have shape (3,), got {a.shape}")
    d = _as_float_array(directions, (3,), "directions")
    lead = d.shape[:-1]
    flat = d.reshape(-1, 3)
    cross = np.cross(a, flat)
    sin = np.linalg.norm(cross, axis=1)
    cos = flat @ a
    angle = np.arctan2(sin, cos)
    unit = np.zeros_like(cross)
    ok = sin > 1e-9
    unit[ok] = cross[ok] / sin[ok, None]
    if np.any(~ok):
        # Parallel or opposite: any axis orthogonal to ``a`` gives the half turn (or the identity).
        ortho = np.cross(a, np.eye(3)[int(np.argmin(np.abs(a)))])
        unit[~ok] = ortho / np.linalg.norm(ortho)
    return axis_angle_to_matrix(unit * angle[:, None]).reshape((*lead, 3, 3))


def project_to_rotation(M: npt.ArrayLike) -> FloatArray:
    """Nearest proper rotation (in Frobenius norm) to each 3x3 matrix.

    Used to average rotations: the chordal mean of rotations ``R_i`` is ``project_to_rotation(mean(R_i))``.
    Solves ``argmax_R trace(M^T R)`` over SO(3) with the SVD ``M = U S V^T``: ``R = U diag(1, 1, d) V^T``
    with ``d = det(U V^T)``, so a reflection is never returned.

    Args:
        M: ``(..., 3, 3)`` arbitrary real matrices.

    Returns:
        ``(..., 3, 3)`` rotation matrices (``det = +1``).
    """
    mats = _as_float_array(M, (3, 3), "M")
    U, _, Vt = np.linalg.svd(mats)
    d = np.sign(np.linalg.det(U @ Vt))
    # det(U V^T) is +-1; a sign of exactly 0 cannot occur, but guard so the result is always a rotation.
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def geodesic_angle(R1: npt.ArrayLike, R2: npt.ArrayLike) -> FloatArray:
    """Angle (radians, in ``[0, pi]``) of the relative rotation ``R1^T R2``; batch dimensions broadcast.

    Computed from the chordal distance, ``angle = 2 asin(||R1 - R2||_F / sqrt(8))``, which unlike
    ``acos((trace - 1) / 2)`` stays accurate for small angles.

    Args:
        R1: ``(..., 3, 3)`` rotation matrices.
        R2: ``(..., 3, 3)`` rotation matrices.

    Returns:
        ``(...)`` angles.
    """
    a = _as_float_array(R1, (3, 3), "R1")
    b = _as_float_array(R2, (3, 3), "R2")
    chord = np.linalg.norm(a - b, axis=(-2, -1))
    return 2.0 * np.arcsin(np.clip(chord / np.sqrt(8.0), 0.0, 1.0))
