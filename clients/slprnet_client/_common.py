"""What both transports share: request options, input checks and encodings, the retry policy.

Inputs are checked here, before anything is sent, so that a wrong shape fails with a ``ValueError``
naming it rather than as a server's 422 after a round trip. Clouds travel as packed little-endian
float32 ``x, y, z`` (12 bytes a point), depth images as ``.npy`` (uint16 or float, loaded by the server
without pickle), as the API asks.
"""

from __future__ import annotations

import dataclasses
import io
import math
import random
import re
from collections.abc import Mapping, Sequence
from typing import Any
from urllib.parse import urlsplit

import numpy as np

__all__ = [
    "Endpoint",
    "EstimateOptions",
    "Intrinsics",
    "RetryPolicy",
    "encode_cloud",
    "encode_depth",
    "parse_endpoint",
]

MAX_MESSAGE_BYTES = 64 * 1024 * 1024
# The server's track ids (service.core.tracks.TRACK_ID_PATTERN), checked before sending; the SDK installs
# without the service, so the pattern is restated here.
_TRACK_ID = re.compile(r"^[A-Za-z0-9._:/@-]{1,128}$")
# The server's most network passes per request (slprnet.pipeline.types.MAX_PASSES), restated likewise.
MAX_PASSES = 16


@dataclasses.dataclass(frozen=True)
class Endpoint:
    """A parsed server address: ``transport`` is ``"http"`` or ``"grpc"``."""

    transport: str
    secure: bool
    host: str
    port: int

    @property
    def http_base(self) -> str:
        return f"{'https' if self.secure else 'http'}://{self.host_port}"

    @property
    def host_port(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{host}:{self.port}"


_SCHEMES = {"http": ("http", False, 80), "https": ("http", True, 443), "grpc": ("grpc", False, 50051)}
_SCHEMES["grpcs"] = ("grpc", True, 443)


def parse_endpoint(url: str) -> Endpoint:
    """``http://host:port``, ``https://…``, ``grpc://host:port`` or ``grpcs://…`` -> :class:`Endpoint`.

    Raises:
        ValueError: another scheme, no host, or a path (the API's paths are fixed).
    """
    parts = urlsplit(str(url).strip())
    scheme = parts.scheme.lower()
    if scheme not in _SCHEMES:
        raise ValueError(
            f"server URL must start with http://, https://, grpc:// or grpcs://, got {url!r} "
            "(e.g. http://localhost:8000 or grpc://localhost:50051)"
        )
    if not parts.hostname:
        raise ValueError(f"server URL {url!r} has no host")
    if parts.path not in ("", "/") or parts.query:
        raise ValueError(f"server URL {url!r} must not have a path or query: give scheme://host:port only")
    transport, secure, default_port = _SCHEMES[scheme]
    try:
        port = parts.port or default_port
    except ValueError:
        raise ValueError(f"server URL {url!r} has an invalid port") from None
    return Endpoint(transport, secure, parts.hostname, int(port))


@dataclasses.dataclass(frozen=True)
class EstimateOptions:
    """Per-request options, validated for form (the server checks them against its model).

    Attributes:
        frame_id: echoed in the result (ROS ``header.frame_id``).
        roi: ``(6,)`` ``xmin, ymin, zmin, xmax, ymax, zmax`` in the camera frame, metres; points outside
            are ignored.
        classes: report only these class names.
        max_instances: at most this many detections, best score first.
        min_score: drop detections scoring below this (0..1).
        max_depth: ignore points farther than this z, metres.
        icp: refine poses with ICP (None: the server's default, on).
        stop_early: search the parts in the network's order (least buried first) and stop once
            ``max_instances`` of them score at least ``min_score``: the next parts to pick in a fraction of
            the time of a whole frame, not necessarily the frame's best. Needs ``max_instances``.
        track: gRPC streams only: start each frame from the poses of the stream's last answer and search
            only the parts that moved or appeared (None: the server's default, on). Off for a camera that
            moves between frames.
        track_id: single requests only (HTTP, gRPC ``EstimatePoses``): a name for a camera that stays put
            between requests; each request starts from the poses of the server's newest answer to a request
            with the same ``track_id`` and searches only the parts that moved or appeared (1 to 128
            letters, digits and ``. _ : / @ -``; None: no tracking).
        passes: network passes, 1 to 16 (None: the server's, 3): 1 halves a tracked pick request's time
            but finds fewer parts of a whole frame.
    """

    frame_id: str = "camera"
    roi: tuple[float, ...] | None = None
    classes: tuple[str, ...] | None = None
    max_instances: int | None = None
    min_score: float | None = None
    max_depth: float | None = None
    icp: bool | None = None
    stop_early: bool = False
    track: bool | None = None
    track_id: str | None = None
    passes: int | None = None

    @classmethod
    def build(
        cls,
        frame_id: str = "camera",
        roi: Any = None,
        classes: Sequence[str] | str | None = None,
        max_instances: int | None = None,
        min_score: float | None = None,
        max_depth: float | None = None,
        icp: bool | None = None,
        stop_early: bool = False,
        track: bool | None = None,
        track_id: str | None = None,
        passes: int | None = None,
    ) -> EstimateOptions:
        """Check and normalise options.

        Raises:
            ValueError: a malformed option (the message names it).
        """
        box = None
        if roi is not None:
            values = np.asarray(roi, dtype=np.float64).reshape(-1)
            if values.shape != (6,) or not np.all(np.isfinite(values)):
                raise ValueError(
                    "roi must be 6 finite numbers xmin, ymin, zmin, xmax, ymax, zmax (or"
                    f" ((xmin, ymin, zmin), (xmax, ymax, zmax))), got shape {np.shape(roi)}"
                )
            box = tuple(float(v) for v in values)
        names = None
        if classes is not None:
            names = (classes,) if isinstance(classes, str) else tuple(str(c) for c in classes)
            if not names or any(not n for n in names):
                raise ValueError(f"classes must be non-empty class names, got {classes!r}")
        if max_instances is not None and (int(max_instances) != max_instances or max_instances < 1):
            raise ValueError(f"max_instances must be a positive integer, got {max_instances!r}")
        for name, value in (("min_score", min_score), ("max_depth", max_depth)):
            if value is not None and not math.isfinite(float(value)):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if not isinstance(stop_early, bool):
            raise ValueError(f"stop_early must be True or False, got {stop_early!r}")
        if stop_early and max_instances is None:
            raise ValueError("stop_early needs max_instances: the count of parts to stop at")
        if track is not None and not isinstance(track, bool):
            raise ValueError(f"track must be True, False or None, got {track!r}")
        if passes is not None and (
            isinstance(passes, bool) or not isinstance(passes, int) or not 1 <= passes <= MAX_PASSES
        ):
            raise ValueError(f"passes must be a whole number from 1 to {MAX_PASSES}, got {passes!r}")
        if track_id is not None and not (isinstance(track_id, str) and _TRACK_ID.fullmatch(track_id)):
            raise ValueError(
                f"track_id must be 1 to 128 characters of letters, digits and . _ : / @ -, got {track_id!r}"
            )
        return cls(
            frame_id=str(frame_id),
            roi=box,
            classes=names,
            max_instances=None if max_instances is None else int(max_instances),
            min_score=None if min_score is None else float(min_score),
            max_depth=None if max_depth is None else float(max_depth),
            icp=None if icp is None else bool(icp),
            stop_early=stop_early,
            track=track,
            track_id=track_id,
            passes=passes,
        )

    def query(self) -> dict[str, str]:
        """The HTTP query parameters."""
        params: dict[str, str] = {"frame_id": self.frame_id}
        if self.roi is not None:
            params["roi"] = ",".join(repr(v) for v in self.roi)
        if self.classes is not None:
            params["classes"] = ",".join(self.classes)
        if self.max_instances is not None:
            params["max_instances"] = str(self.max_instances)
        if self.min_score is not None:
            params["min_score"] = repr(self.min_score)
        if self.stop_early:
            params["stop_early"] = "true"
        if self.max_depth is not None:
            params["max_depth"] = repr(self.max_depth)
        if self.icp is not None:
            params["icp"] = "true" if self.icp else "false"
        if self.track_id is not None:
            params["track_id"] = self.track_id
        if self.passes is not None:
            params["passes"] = str(self.passes)
        return params


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth image (pixels); ``width``/``height`` 0 = not stated."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 0
    height: int = 0

    @classmethod
    def coerce(cls, value: Any, shape: tuple[int, ...]) -> Intrinsics:
        """From a mapping (or an object with attributes) holding ``fx, fy, cx, cy`` [, ``width, height``].

        Args:
            value: the intrinsics.
            shape: ``(H, W)`` of the depth image they belong to.

        Raises:
            ValueError: a missing or non-finite value, or a width / height that disagrees with ``shape``.
        """
        if value is None:
            raise ValueError("intrinsics are required for a depth image: a mapping with fx, fy, cx, cy")

        def get(key: str) -> Any:
            if isinstance(value, Mapping):
                return value.get(key)
            return getattr(value, key, None)

        numbers = {}
        for key in ("fx", "fy", "cx", "cy"):
            v = get(key)
            if v is None:
                raise ValueError(f"intrinsics lack {key!r}: give fx, fy, cx, cy (pixels)")
            if not math.isfinite(float(v)):
                raise ValueError(f"intrinsics {key}={v!r} is not a finite number")
            numbers[key] = float(v)
        if numbers["fx"] <= 0 or numbers["fy"] <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={numbers['fx']}, fy={numbers['fy']}")
        height, width = shape
        for key, actual in (("width", width), ("height", height)):
            stated = get(key)
            if stated not in (None, 0) and int(stated) != actual:
                raise ValueError(
                    f"intrinsics say {key}={stated} but the depth image is {height}x{width} (H x W)"
                )
        return cls(width=int(width), height=int(height), **numbers)


def encode_cloud(points: Any) -> tuple[bytes, int]:
    """``(N, 3)`` points -> (packed little-endian float32 bytes, N).

    Raises:
        ValueError: not ``(N, 3)``, empty, or not numeric.
    """
    try:
        array = np.asarray(points, dtype="<f4")
    except (TypeError, ValueError):
        raise ValueError("points must be a numeric (N, 3) array") from None
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {array.shape}")
    if array.shape[0] == 0:
        raise ValueError("points is empty: shape (0, 3)")
    return np.ascontiguousarray(array).tobytes(), int(array.shape[0])


def encode_depth(depth: Any) -> tuple[bytes, tuple[int, int]]:
    """``(H, W)`` uint16 or float depth -> (``.npy`` bytes, ``(H, W)``).

    Raises:
        ValueError: not 2-D, empty, or of another dtype.
    """
    array = np.asarray(depth)
    if array.ndim != 2 or array.size == 0:
        raise ValueError(f"depth must be a non-empty 2-D (H, W) image, got shape {array.shape}")
    if array.dtype != np.uint16 and not np.issubdtype(array.dtype, np.floating):
        raise ValueError(f"depth must be uint16 or float, got dtype {array.dtype}")
    if array.dtype == np.float16:
        array = array.astype(np.float32)
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue(), (int(array.shape[0]), int(array.shape[1]))


def check_depth_scale(depth_scale: Any) -> float:
    scale = float(depth_scale)
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(
            f"depth_scale must be a positive number of metres per depth unit, got {depth_scale!r}"
        )
    return scale


@dataclasses.dataclass(frozen=True)
class RetryPolicy:
    """Retries of retryable failures (503, UNAVAILABLE, overload, connection refused) with backoff.

    The ``n``-th retry waits ``backoff * 2**n`` seconds (at most ``max_backoff``, minus up to ``jitter``
    of it at random so that many clients do not retry in step), and never less than the server's
    ``Retry-After``.
    """

    retries: int = 3
    backoff: float = 0.25
    max_backoff: float = 8.0
    jitter: float = 0.1

    def __post_init__(self) -> None:
        if self.retries < 0:
            raise ValueError(f"retries must be >= 0, got {self.retries}")
        if self.backoff < 0 or self.max_backoff < 0:
            raise ValueError(f"backoff must be >= 0, got {self.backoff} (max {self.max_backoff})")
        if not 0 <= self.jitter < 1:
            raise ValueError(f"jitter must be in [0, 1), got {self.jitter}")

    def delay(self, retry: int, retry_after: float | None) -> float:
        """Seconds to wait before retry number ``retry`` (0-based)."""
        base = min(self.max_backoff, self.backoff * (2.0**retry))
        base *= 1.0 - self.jitter * random.random()
        return max(base, retry_after or 0.0)
