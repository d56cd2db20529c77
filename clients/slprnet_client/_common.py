"""What both transports share: input checks and encodings, the encoded request, the retry loop.

Inputs are checked here, before anything is sent, so that a wrong shape fails with a ``ValueError``
naming it rather than as a server's 422 after a round trip. Clouds travel as packed little-endian
float32 ``x, y, z`` (12 bytes a point), depth images as ``.npy`` (uint16 or float, loaded by the server
without pickle) or, given as a 16-bit PNG file's bytes, as that PNG, as the API asks. Request options:
:mod:`slprnet_client.options`.
"""

from __future__ import annotations

import asyncio
import dataclasses
import io
import math
import os
import random
import ssl
from collections.abc import Awaitable, Callable, Mapping
from typing import Any, TypeVar
from urllib.parse import urlsplit

import numpy as np

from slprnet_client.errors import PoseServiceError
from slprnet_client.options import EstimateOptions
from slprnet_client.results import Frame

__all__ = [
    "ClientConfig",
    "Endpoint",
    "Intrinsics",
    "Prepared",
    "RetryPolicy",
    "TlsConfig",
    "encode_cloud",
    "encode_depth",
    "parse_endpoint",
    "prepare_cloud",
    "prepare_depth",
    "prepare_frame",
    "retrying",
]

MAX_MESSAGE_BYTES = 64 * 1024 * 1024
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
T = TypeVar("T")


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


def encode_depth(depth: Any) -> tuple[bytes, str, tuple[int, int]]:
    """``(H, W)`` uint16 or float depth -> (``.npy`` bytes, ``"npy"``, ``(H, W)``); the bytes of a PNG file
    -> (those bytes, ``"png"``, ``(H, W)`` from its header), sent as they are.

    Raises:
        ValueError: not 2-D, empty, or of another dtype.
    """
    if isinstance(depth, (bytes, bytearray, memoryview)):
        data = bytes(depth)
        if not (data.startswith(PNG_SIGNATURE) and len(data) >= 24 and data[12:16] == b"IHDR"):
            raise ValueError("depth given as bytes must be a PNG file (a 16-bit single-channel image)")
        width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        return data, "png", (height, width)
    array = np.asarray(depth)
    if array.ndim != 2 or array.size == 0:
        raise ValueError(f"depth must be a non-empty 2-D (H, W) image, got shape {array.shape}")
    if array.dtype != np.uint16 and not np.issubdtype(array.dtype, np.floating):
        raise ValueError(f"depth must be uint16 or float, got dtype {array.dtype}")
    if array.dtype == np.float16:
        array = array.astype(np.float32)
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(array), allow_pickle=False)
    return buf.getvalue(), "npy", (int(array.shape[0]), int(array.shape[1]))


@dataclasses.dataclass(frozen=True)
class DepthFormat:
    """How the service reads a depth image's values: ``z = offset + scale * value`` metres; the
    ``invalid`` values (none given: 0) mean no measurement. ``scale`` None: not given (yet)."""

    scale: float | None
    offset: float = 0.0
    invalid: tuple[float, ...] = ()

    def checked(self) -> DepthFormat:
        """This format, its numbers checked.

        Raises:
            ValueError: no scale, a scale that is not positive, a non-finite offset or invalid value.
        """
        if self.scale is None:
            raise ValueError("depth_scale (metres per depth unit, e.g. 0.001 for millimetres) is required")
        scale = float(self.scale)
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(
                f"depth_scale must be a positive number of metres per depth unit, got {self.scale!r}"
            )
        offset = float(self.offset)
        if not math.isfinite(offset):
            raise ValueError(f"depth_offset must be a finite number of metres, got {self.offset!r}")
        invalid = tuple(float(v) for v in self.invalid)
        if not all(math.isfinite(v) for v in invalid):
            raise ValueError(f"depth_invalid values must be finite numbers, got {list(self.invalid)}")
        return DepthFormat(scale, offset, invalid)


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


async def retrying(policy: RetryPolicy, attempt: Callable[[], Awaitable[T]]) -> T:
    """``await attempt()``, again after :meth:`RetryPolicy.delay` while it raises a retryable
    :class:`PoseServiceError` and retries are left; the error raised says how many attempts were made."""
    attempts = policy.retries + 1
    for n in range(attempts):
        try:
            return await attempt()
        except PoseServiceError as error:
            if not error.retryable or n + 1 >= attempts:
                raise error.with_attempts(n + 1) from None
            wait = policy.delay(n, error.retry_after)
        await asyncio.sleep(wait)
    raise AssertionError("unreachable")


@dataclasses.dataclass(frozen=True)
class TlsConfig:
    """The PEM files of a TLS connection, read once (gRPC takes bytes, ``ssl`` takes paths).

    Attributes:
        ca_bundle: the CAs the server's certificate must chain to (None: the system's trust store).
        client_cert, client_key: the client's certificate chain and key for mutual TLS, or None.
    """

    ca_bundle: str | None = None
    client_cert: str | None = None
    client_key: str | None = None

    @staticmethod
    def _read(what: str, path: str | None) -> bytes | None:
        if path is None:
            return None
        try:
            with open(path, "rb") as f:
                return f.read()
        except OSError as exc:
            raise ValueError(f"cannot read the {what} {path}: {exc.strerror or exc}") from None

    def pem(self) -> tuple[bytes | None, bytes | None, bytes | None]:
        """``(ca_bundle, client_cert, client_key)`` as bytes (None where not given)."""
        return (
            self._read("CA bundle", self.ca_bundle),
            self._read("client certificate", self.client_cert),
            self._read("client key", self.client_key),
        )

    def ssl_context(self) -> ssl.SSLContext:
        """A client context that verifies the server against ``ca_bundle`` and presents the client
        certificate, if any."""
        self.pem()  # unreadable files fail here with the path, not inside ssl
        context = ssl.create_default_context(cafile=self.ca_bundle)
        if self.client_cert is not None:
            try:
                context.load_cert_chain(self.client_cert, self.client_key)
            except ssl.SSLError as exc:
                raise ValueError(
                    f"the client key {self.client_key} does not match the client certificate "
                    f"{self.client_cert}, or one of them is malformed ({exc.reason or exc})"
                ) from None
        return context


@dataclasses.dataclass(frozen=True)
class ClientConfig:
    """What a client was made with, checked: the transports are built from it."""

    url: str
    endpoint: Endpoint
    api_key: str | None
    timeout: float
    policy: RetryPolicy
    user_agent: str
    tls: TlsConfig = TlsConfig()

    @classmethod
    def parse(
        cls,
        url: str,
        api_key: str | None,
        timeout: float,
        retries: int,
        backoff: float,
        max_backoff: float,
        ca_bundle: str | os.PathLike[str] | None = None,
        client_cert: tuple[str | os.PathLike[str], str | os.PathLike[str]] | None = None,
    ) -> ClientConfig:
        from slprnet_client import __version__

        endpoint = parse_endpoint(url)
        if not (math.isfinite(float(timeout)) and timeout > 0):
            raise ValueError(f"timeout must be a positive number of seconds, got {timeout!r}")
        policy = RetryPolicy(retries=int(retries), backoff=float(backoff), max_backoff=float(max_backoff))
        if (ca_bundle is not None or client_cert is not None) and not endpoint.secure:
            raise ValueError(f"ca_bundle and client_cert are for TLS: use https:// or grpcs://, not {url!r}")
        if client_cert is not None and (not isinstance(client_cert, tuple) or len(client_cert) != 2):
            raise ValueError(f"client_cert must be a (certificate, key) pair of paths, got {client_cert!r}")
        tls = TlsConfig(
            None if ca_bundle is None else os.fspath(ca_bundle),
            None if client_cert is None else os.fspath(client_cert[0]),
            None if client_cert is None else os.fspath(client_cert[1]),
        )
        tls.pem()  # a wrong path fails when the client is made, naming it
        return cls(
            url, endpoint, api_key or None, float(timeout), policy, f"slprnet-client/{__version__}", tls
        )


@dataclasses.dataclass(frozen=True)
class Prepared:
    """An encoded request, transport-neutral: a cloud (``data``, ``n`` points) or a depth image (``data``
    in ``encoding``, ``intrinsics``, ``depth``)."""

    options: EstimateOptions
    data: bytes
    n: int = 0
    encoding: str | None = None  # a depth image's: "npy" or "png"; None: a cloud
    intrinsics: Intrinsics | None = None
    depth: DepthFormat | None = None


def prepare_cloud(points: Any, options: EstimateOptions) -> Prepared:
    data, n = encode_cloud(points)
    return Prepared(options, data, n=n)


def prepare_depth(depth: Any, intrinsics: Any, fmt: DepthFormat, options: EstimateOptions) -> Prepared:
    data, encoding, shape = encode_depth(depth)
    checked = fmt.checked()
    k = Intrinsics.coerce(intrinsics, shape)
    return Prepared(options, data, encoding=encoding, intrinsics=k, depth=checked)


def prepare_frame(
    frame: Any, index: int, intrinsics: Any, fmt: DepthFormat, options: EstimateOptions
) -> Prepared:
    """One stream frame: a :class:`Frame`, a ``(frame_id, data)`` pair, or bare data.

    Bare data is a point cloud when it is an ``(N, 3)`` float array, else a depth image (a 2-D array or
    a PNG file's bytes).
    """
    try:
        if isinstance(frame, tuple) and len(frame) == 2 and isinstance(frame[0], str):
            options = dataclasses.replace(options, frame_id=frame[0])
            frame = frame[1]
        if isinstance(frame, Frame):
            if (frame.points is None) == (frame.depth is None):
                raise ValueError("a Frame needs exactly one of points or depth")
            options = dataclasses.replace(options, frame_id=frame.frame_id or options.frame_id)
            if frame.points is not None:
                return prepare_cloud(frame.points, options)
            own = DepthFormat(
                frame.depth_scale if frame.depth_scale is not None else fmt.scale,
                frame.depth_offset if frame.depth_offset is not None else fmt.offset,
                tuple(frame.depth_invalid) if frame.depth_invalid is not None else fmt.invalid,
            )
            return prepare_depth(
                frame.depth, frame.intrinsics if frame.intrinsics is not None else intrinsics, own, options
            )
        if isinstance(frame, (bytes, bytearray, memoryview)):
            return prepare_depth(frame, intrinsics, fmt, options)
        array = np.asarray(frame)
        if array.ndim == 2 and array.shape[1] == 3 and array.dtype != np.uint16:
            return prepare_cloud(array, options)
        return prepare_depth(array, intrinsics, fmt, options)
    except ValueError as exc:
        raise ValueError(f"stream frame {index}: {exc}") from None
