"""Input side of the inference pipeline: validation, cleaning, cropping and resampling of point clouds.

Conventions: points are ``(N, 3)`` in the camera frame (OpenCV optical: x right, y down, z forward), metres.
A region of interest (ROI) is an axis-aligned box ``(2, 3)`` — row 0 the minimum corner, row 1 the maximum —
in that same frame. Depth images are back-projected by the one camera model, :mod:`slprnet.geometry.camera`.

The network consumes exactly ``N`` points; :func:`preprocess_points` produces that resampled cloud and keeps
the full-resolution cleaned cloud beside it because ICP refinement wants every measured point.

Resampling is deterministic: the same cloud and seed give the same sample, so a service answers the same
request the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slprnet.geometry import camera
from slprnet.geometry.camera import CameraIntrinsics

# Fewer points than this cannot hold a single object instance worth estimating.
DEFAULT_MIN_POINTS = 32


@dataclass(frozen=True)
class PreprocessedCloud:
    """Result of :func:`preprocess_points`.

    Attributes:
        sampled: (n_points, 3) float32, the network input (one batch element).
        full: (M, 3) float64, every finite point that survived the crops (what ICP matches against).
        n_input: number of points received.
        n_finite: number of points left after dropping NaN/Inf.
    """

    sampled: np.ndarray
    full: np.ndarray
    n_input: int
    n_finite: int


def validate_points(points: np.ndarray) -> np.ndarray:
    """Check that ``points`` is a real-valued ``(N, 3)`` array; return it as float64.

    Args:
        points: (N, 3) array of a floating dtype (float16/32/64).

    Returns:
        (N, 3) float64 (a copy only where a conversion is needed).

    Raises:
        ValueError: wrong type, dtype or shape.
    """
    if not isinstance(points, np.ndarray):
        raise ValueError(f"points must be a numpy array, got {type(points).__name__}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if not np.issubdtype(points.dtype, np.floating):
        raise ValueError(f"points must be a floating-point array (metres), got dtype {points.dtype}")
    return points.astype(np.float64, copy=False)


def validate_roi(roi: np.ndarray | tuple | list) -> np.ndarray:
    """Normalise a region of interest to a ``(2, 3)`` float64 box ``[min_xyz, max_xyz]``.

    Args:
        roi: (2, 3) ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` or (6,)
            ``[xmin, ymin, zmin, xmax, ymax, zmax]``.

    Returns:
        (2, 3) float64.

    Raises:
        ValueError: wrong shape, non-finite value, or a minimum above its maximum.
    """
    box = np.asarray(roi, dtype=np.float64)
    if box.shape == (6,):
        box = box.reshape(2, 3)
    if box.shape != (2, 3):
        raise ValueError(f"roi must have shape (2, 3) [min_xyz, max_xyz] or (6,), got {box.shape}")
    if not np.all(np.isfinite(box)):
        raise ValueError(f"roi must be finite, got {box.tolist()}")
    if np.any(box[0] > box[1]):
        axes = [name for name, lo, hi in zip("xyz", box[0], box[1], strict=True) if lo > hi]
        raise ValueError(f"roi minimum exceeds maximum on axis {', '.join(axes)}: {box.tolist()}")
    return box


def roi_tuple(roi: object, what: str) -> tuple[float, ...]:
    """A ROI as the six floats ``(xmin, ymin, zmin, xmax, ymax, zmax)`` that configs and metadata store.

    Args:
        roi: anything :func:`validate_roi` takes.
        what: the field's name, for the message.

    Raises:
        ValueError: ``"<what>: <why>"``.
    """
    try:
        box = validate_roi(roi)  # type: ignore[arg-type]
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{what}: {exc}") from None
    return tuple(float(v) for v in box.reshape(-1))


def roi_mask(points: np.ndarray, roi: np.ndarray) -> np.ndarray:
    """Which points lie in ``roi`` (bounds inclusive).

    Args:
        points: (N, 3).
        roi: (2, 3) box ``[min_xyz, max_xyz]`` (see :func:`validate_roi`).

    Returns:
        (N,) bool.
    """
    return np.all((points >= roi[0]) & (points <= roi[1]), axis=1)


def clean_points(
    points: np.ndarray,
    roi: np.ndarray | None = None,
    max_depth: float | None = None,
) -> tuple[np.ndarray, int]:
    """Drop non-finite points, then points outside ``roi`` and beyond ``max_depth``.

    Args:
        points: (N, 3) float64 validated cloud.
        roi: optional (2, 3) box ``[min_xyz, max_xyz]`` (bounds inclusive).
        max_depth: optional maximum ``z`` in metres (inclusive).

    Returns:
        ``(kept, n_finite)``: kept (M, 3) float64 and the number of finite points before the crops.
    """
    finite = points[np.all(np.isfinite(points), axis=1)]
    keep = np.ones(len(finite), dtype=bool)
    if roi is not None:
        keep &= roi_mask(finite, roi)
    if max_depth is not None:
        keep &= finite[:, 2] <= max_depth
    return finite[keep], len(finite)


def resample_indices(n_available: int, n_points: int, seed: int) -> np.ndarray:
    """Indices that resample ``n_available`` points to exactly ``n_points``.

    With enough points: a random subset without replacement. With fewer: every point once plus random
    repeats (with replacement) to fill up, so no measured point is lost.

    Args:
        n_available: number of points to choose from (>= 1).
        n_points: number wanted (>= 1).
        seed: seed of the ``numpy.random.Generator``; the result depends only on the three arguments.

    Returns:
        (n_points,) int64 indices into the available points.
    """
    if n_available < 1:
        raise ValueError(f"cannot resample an empty cloud to {n_points} points")
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    rng = np.random.default_rng(seed)
    if n_available >= n_points:
        return np.sort(rng.choice(n_available, size=n_points, replace=False)).astype(np.int64)
    extra = rng.choice(n_available, size=n_points - n_available, replace=True)
    return np.concatenate([np.arange(n_available), extra]).astype(np.int64)


def preprocess_points(
    points: np.ndarray,
    n_points: int,
    roi: np.ndarray | tuple | list | None = None,
    max_depth: float | None = None,
    seed: int = 0,
    min_points: int = DEFAULT_MIN_POINTS,
) -> PreprocessedCloud:
    """Validate, clean, crop and resample a cloud for the network.

    Args:
        points: (N, 3) floating array, camera frame, metres. NaN/Inf rows are dropped (depth holes).
        n_points: the model's input size N.
        roi: optional box, see :func:`validate_roi`.
        max_depth: optional maximum ``z`` (metres); points farther away are dropped.
        seed: resampling seed (deterministic output for a given input).
        min_points: fewest points accepted after cleaning.

    Returns:
        :class:`PreprocessedCloud` with ``sampled`` (n_points, 3) float32 and ``full`` (M, 3) float64.

    Raises:
        ValueError: bad shape/dtype/ROI/max_depth, or fewer than ``min_points`` points left (the message
            says at which step they were lost).
    """
    pts = validate_points(points)
    box = validate_roi(roi) if roi is not None else None
    if max_depth is not None and not (np.isfinite(max_depth) and max_depth > 0):
        raise ValueError(f"max_depth must be a positive finite number of metres, got {max_depth}")
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    kept, n_finite = clean_points(pts, box, max_depth)
    if len(kept) < min_points:
        if n_finite < min_points:
            where = f"{n_finite} finite of {len(pts)} received"
        else:
            steps = " and ".join(
                s for s, on in (("roi", box is not None), ("max_depth", max_depth is not None)) if on
            )
            where = f"{len(kept)} of {n_finite} finite points left after the {steps} crop"
        raise ValueError(f"too few points: {where}, at least {min_points} needed")
    idx = resample_indices(len(kept), n_points, seed)
    return PreprocessedCloud(
        sampled=kept[idx].astype(np.float32),
        full=kept,
        n_input=len(pts),
        n_finite=n_finite,
    )


def depth_to_points(
    depth: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    encoding: camera.DepthEncoding | float,
    stride: int = 1,
) -> np.ndarray:
    """:func:`slprnet.geometry.camera.depth_to_points` with the intrinsics as four numbers, the image
    giving the size (for scripts and tests; the estimator takes a
    :class:`~slprnet.geometry.camera.CameraIntrinsics`).

    Raises:
        ValueError: bad depth shape/dtype, intrinsics (a principal point outside the image included),
            encoding or stride.
    """
    intrinsics = CameraIntrinsics.for_image(depth, fx, fy, cx, cy)
    return camera.depth_to_points(depth, intrinsics, encoding, stride=stride)
