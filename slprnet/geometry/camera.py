"""The pinhole depth camera: intrinsics, depth scaling, back-projection and projection (numpy only).

Conventions (once, for the whole project):

- Metres. The camera frame is OpenCV optical: x right, y down, z forward (the viewing direction).
- Pixel ``(u, v)`` is column ``u``, row ``v``; its centre sits at integer coordinates, so the ray through
  pixel ``(u, v)`` has direction ``((u - cx) / fx, (v - cy) / fy, 1)`` in the camera frame. No distortion
  (synthetic images need none; a real camera's images are undistorted before they get here).
- A depth image holds the *z coordinate* of the surface point seen by each pixel (not the distance along
  the ray), so back-projection is ``p = ((u - cx) z / fx, (v - cy) z / fy, z)``.
- A raw depth image holds integer (or float) units; ``z = offset + scale * raw`` metres
  (:class:`DepthEncoding`: ``scale`` is the usual ``depth_scale``; ``offset`` is a camera's or dataset's
  near clip, e.g. ``clip_start`` of an encoding ``clip_start + (clip_end - clip_start) * v / 65535``). The
  encoding's ``invalid`` raw values (``0`` unless told otherwise; e.g. ``65535``), non-finite values and
  any ``z <= 0`` mean *no data*: :func:`depth_to_metres` writes them as ``0``, and back-projection skips
  them.
- Images are ``(H, W)`` arrays, row-major; flat pixel index ``i = v * W + u``.

Every function raises ``ValueError`` naming the offending shape or value.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

__all__ = [
    "CameraIntrinsics",
    "DepthEncoding",
    "backproject",
    "check_depth_image",
    "depth_to_metres",
    "depth_to_points",
    "pixel_directions",
    "project",
]


def _check_positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value}")


@dataclasses.dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of a depth camera (pixels) and the size of its images.

    Attributes:
        fx, fy: focal lengths, pixels (positive, finite).
        cx, cy: principal point, pixels, inside the image: ``0 <= cx <= width - 1``,
            ``0 <= cy <= height - 1``.
        width, height: image size ``W``, ``H`` in pixels (positive).

    Raises:
        ValueError: a value outside those ranges (the message names it).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        _check_positive("fx", self.fx)
        _check_positive("fy", self.fy)
        for name, value, size, dim in (
            ("cx", self.cx, self.width, "width"),
            ("cy", self.cy, self.height, "height"),
        ):
            if not math.isfinite(value) or value < 0 or value > size - 1:
                raise ValueError(
                    f"{name}={value} lies outside the image ({dim} {size}: expected 0..{size - 1})"
                )

    @classmethod
    def for_image(
        cls, depth: npt.NDArray[Any], fx: float, fy: float, cx: float, cy: float
    ) -> CameraIntrinsics:
        """The camera of a depth image, its size the image's (the image checked first, by
        :func:`check_depth_image`)."""
        check_depth_image(depth)
        height, width = depth.shape
        return cls(fx=fx, fy=fy, cx=cx, cy=cy, width=int(width), height=int(height))

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``, the shape of this camera's images."""
        return (self.height, self.width)

    @property
    def vector(self) -> FloatArray:
        """``(4,)`` float64 ``fx, fy, cx, cy`` (the shard's ``intrinsics`` array)."""
        return np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float64)

    @property
    def image_size(self) -> npt.NDArray[np.int32]:
        """``(2,)`` int32 ``width, height`` (the shard's ``image_size`` array)."""
        return np.array([self.width, self.height], dtype=np.int32)

    def to_dict(self) -> dict[str, Any]:
        """``{width, height, fx, fy, cx, cy}``, in the order manifests and configurations store."""
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CameraIntrinsics:
        return cls(
            fx=float(data["fx"]),
            fy=float(data["fy"]),
            cx=float(data["cx"]),
            cy=float(data["cy"]),
            width=int(data["width"]),
            height=int(data["height"]),
        )

    @classmethod
    def from_arrays(cls, intrinsics: npt.ArrayLike, image_size: npt.ArrayLike) -> CameraIntrinsics:
        """From the shard arrays ``intrinsics`` (4,) ``fx, fy, cx, cy`` and ``image_size`` (2,) ``W, H``."""
        k = np.asarray(intrinsics, dtype=np.float64)
        s = np.asarray(image_size)
        if k.shape != (4,) or s.shape != (2,):
            raise ValueError(f"expected intrinsics (4,) and image_size (2,), got {k.shape} and {s.shape}")
        return cls(
            fx=float(k[0]), fy=float(k[1]), cx=float(k[2]), cy=float(k[3]), width=int(s[0]), height=int(s[1])
        )


def check_depth_image(depth: object) -> None:
    """Check that ``depth`` is a non-empty ``(H, W)`` unsigned-integer or floating numpy array.

    Raises:
        ValueError: not an array, wrong shape, signed-integer/bool/other dtype, or empty.
    """
    if not isinstance(depth, np.ndarray):
        raise ValueError(f"depth must be a numpy array, got {type(depth).__name__}")
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    if not (np.issubdtype(depth.dtype, np.unsignedinteger) or np.issubdtype(depth.dtype, np.floating)):
        raise ValueError(f"depth must be an unsigned-integer (e.g. uint16) or float image, got {depth.dtype}")
    if depth.shape[0] == 0 or depth.shape[1] == 0:
        raise ValueError(f"depth image is empty: shape {depth.shape}")


@dataclasses.dataclass(frozen=True)
class DepthEncoding:
    """How a raw depth image's values become metres: ``z = offset + scale * raw``.

    Attributes:
        scale: metres per depth unit (0.001 for millimetres; 1.0 for an image in metres), positive.
        offset: metres added to every value (the near clip of a range encoding), finite.
        invalid: raw values that mean no measurement (finite; non-finite values always do).

    Raises:
        ValueError: a scale that is not positive and finite, a non-finite offset or invalid value.
    """

    scale: float
    offset: float = 0.0
    invalid: tuple[float, ...] = (0.0,)

    def __post_init__(self) -> None:
        _check_positive("depth_scale", self.scale)
        if not math.isfinite(self.offset):
            raise ValueError(f"depth_offset must be a finite number of metres, got {self.offset}")
        bad = [v for v in self.invalid if not math.isfinite(v)]
        if bad:
            raise ValueError(f"depth_invalid values must be finite (NaN is always no data), got {bad}")

    @classmethod
    def of(cls, value: DepthEncoding | float) -> DepthEncoding:
        """``value`` itself, or the scale-only encoding of a number (0 = no data)."""
        return value if isinstance(value, DepthEncoding) else cls(float(value))

    def to_metres(self, depth: npt.ArrayLike) -> FloatArray:
        """``(H, W)`` float64 metres of a raw image; no-data pixels ``0``."""
        raw = np.asarray(depth).astype(np.float64)
        z = self.offset + raw * self.scale
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(z) & (z > 0)
            for value in self.invalid:
                valid &= raw != value
        if not valid.all():
            z = np.where(valid, z, 0.0)
        return z


def depth_to_metres(depth: npt.ArrayLike, encoding: DepthEncoding | float) -> FloatArray:
    """Raw depth values to metres: ``z = offset + scale * raw`` (a number is the scale, 0 = no data).

    Args:
        depth: ``(H, W)`` raw depth (e.g. uint16 in ``scale`` units, or float metres with scale 1).
        encoding: a :class:`DepthEncoding`, or metres per depth unit (0.001 for millimetres).

    Returns:
        ``(H, W)`` float64 metres; no-data pixels (invalid raw values, non-finite or ``z <= 0``) are ``0``.

    Raises:
        ValueError: a scale that is not positive and finite.
    """
    return DepthEncoding.of(encoding).to_metres(depth)


def _check_stride(stride: int) -> None:
    if isinstance(stride, bool) or not isinstance(stride, int | np.integer) or stride < 1:
        raise ValueError(f"stride must be an integer >= 1, got {stride!r}")


def backproject(
    depth_m: npt.ArrayLike, intrinsics: CameraIntrinsics, stride: int = 1
) -> tuple[FloatArray, npt.NDArray[np.int64]]:
    """Camera-frame points of the valid pixels of a depth image in metres.

    Args:
        depth_m: ``(H, W)`` depth (z) in metres; ``0``, negative or non-finite values mean no data.
        intrinsics: the camera, with ``H, W`` matching ``depth_m``.
        stride: keep every ``stride``-th row and column (>= 1), for a cheaper, coarser cloud.

    Returns:
        ``points`` ``(P, 3)`` float64 in the camera frame and ``pixel_index`` ``(P,)`` int64 flat indices
        ``v * W + u`` of the valid pixels, in increasing (row-major) order.

    Raises:
        ValueError: ``depth_m`` does not have the camera's shape, or a bad ``stride``.
    """
    depth = np.asarray(depth_m, dtype=np.float64)
    if depth.shape != intrinsics.shape:
        raise ValueError(
            f"depth has shape {depth.shape}, camera is {intrinsics.height}x{intrinsics.width} (H x W)"
        )
    _check_stride(stride)
    width = intrinsics.width
    if stride == 1:
        flat = depth.reshape(-1)
        with np.errstate(invalid="ignore"):
            pixel_index = np.flatnonzero(np.isfinite(flat) & (flat > 0)).astype(np.int64)
        z = flat[pixel_index]
        v, u = np.divmod(pixel_index, width)
    else:
        v, u = np.mgrid[0 : intrinsics.height : stride, 0:width:stride]
        z = depth[::stride, ::stride]
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(z) & (z > 0)
        z, u, v = z[valid], u[valid], v[valid]
        pixel_index = (v * width + u).astype(np.int64)
    k = intrinsics
    points = np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=1)
    return points, pixel_index


def depth_to_points(
    depth: npt.NDArray[Any],
    intrinsics: CameraIntrinsics,
    encoding: DepthEncoding | float,
    stride: int = 1,
) -> FloatArray:
    """Back-project a raw depth image to a camera-frame point cloud (metres).

    No-data pixels (the encoding's invalid values, NaN, Inf, ``z <= 0``) are skipped.

    Args:
        depth: ``(H, W)`` unsigned-integer (e.g. uint16 in ``scale`` units) or floating array.
        intrinsics: the camera, with ``H, W`` matching ``depth``.
        encoding: a :class:`DepthEncoding`, or metres per depth unit (0.001 for millimetres; 1.0 for a
            float image in metres).
        stride: keep every ``stride``-th row and column (>= 1).

    Returns:
        ``(P, 3)`` float64 points, row-major pixel order (v then u).

    Raises:
        ValueError: bad depth shape/dtype, a camera of another size, a bad encoding or ``stride``.
    """
    check_depth_image(depth)
    if depth.shape != intrinsics.shape:
        raise ValueError(
            f"depth has shape {depth.shape}, camera is {intrinsics.height}x{intrinsics.width} (H x W)"
        )
    metres = depth_to_metres(depth, encoding)
    _check_stride(stride)
    points, _ = backproject(metres, intrinsics, stride)
    return points


def pixel_directions(intrinsics: CameraIntrinsics) -> npt.NDArray[np.float32]:
    """Ray directions through every pixel centre, scaled to unit z.

    Because the z component is 1, a ray parameter ``t`` along such a direction *is* the depth (z) of the
    point it reaches.

    Returns:
        ``(H * W, 3)`` float32, flat pixel order ``v * W + u``.
    """
    u, v = np.meshgrid(np.arange(intrinsics.width), np.arange(intrinsics.height))
    d = np.empty((intrinsics.height, intrinsics.width, 3), dtype=np.float32)
    d[..., 0] = (u - intrinsics.cx) / intrinsics.fx
    d[..., 1] = (v - intrinsics.cy) / intrinsics.fy
    d[..., 2] = 1.0
    return d.reshape(-1, 3)


def project(points: npt.ArrayLike, intrinsics: CameraIntrinsics) -> FloatArray:
    """Pixel coordinates of camera-frame points (no visibility or bounds check).

    Args:
        points: ``(N, 3)`` camera-frame points with ``z > 0``.
        intrinsics: the camera.

    Returns:
        ``(N, 2)`` float64 ``u, v``.

    Raises:
        ValueError: ``points`` not of shape ``(N, 3)``.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    return np.stack(
        [
            p[:, 0] / p[:, 2] * intrinsics.fx + intrinsics.cx,
            p[:, 1] / p[:, 2] * intrinsics.fy + intrinsics.cy,
        ],
        axis=1,
    )
