"""``AsyncPoseClient``: the client's one implementation, for asyncio, over the HTTP or gRPC transport.

Every method of the SDK is written here once, as a coroutine, over the transports of
:mod:`slprnet_client._http` and :mod:`slprnet_client._grpc` (the URL's scheme picks one);
:class:`~slprnet_client.client.PoseClient` runs these same coroutines on a loop of its own, so the two
clients cannot drift apart. :class:`_ClientBase`, the constructor both share, checks its arguments before
anything opens. The API, its transports and its retries are described in :mod:`slprnet_client.client`.
"""

from __future__ import annotations

import asyncio
import dataclasses
import hashlib
import os
import time
import uuid
from collections.abc import AsyncIterable, AsyncIterator, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from slprnet_client._common import (
    ClientConfig,
    DepthFormat,
    Prepared,
    prepare_cloud,
    prepare_depth,
    prepare_frame,
)
from slprnet_client.errors import PoseServiceError
from slprnet_client.options import EstimateOptions, resolve
from slprnet_client.results import Health, ModelInfo, PoseResult, StreamResult

__all__ = ["AsyncPoseClient"]


def _http_stream_options(options: EstimateOptions, stream_key: str) -> EstimateOptions:
    """A frame of a stream sent over HTTP, one request per frame: tracked as a gRPC stream's frame is
    (per stream and frame_id) through a ``track_id`` of its own, unless the stream asked not to track."""
    if options.track is False:
        return options
    camera = hashlib.sha1(options.frame_id.encode("utf-8", "surrogateescape")).hexdigest()[:12]
    return dataclasses.replace(options, track_id=f"sdk-stream-{stream_key}-{camera}")


class _ClientBase:
    """What both clients are made with (see :class:`PoseClient`), checked before anything opens."""

    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        timeout: float = 120.0,
        retries: int = 3,
        backoff: float = 0.25,
        max_backoff: float = 8.0,
        ca_bundle: str | os.PathLike[str] | None = None,
        client_cert: tuple[str | os.PathLike[str], str | os.PathLike[str]] | None = None,
    ) -> None:
        self._open(
            ClientConfig.parse(url, api_key, timeout, retries, backoff, max_backoff, ca_bundle, client_cert)
        )

    config: ClientConfig

    def _open(self, config: ClientConfig) -> None:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.config.url!r})"


class AsyncPoseClient(_ClientBase):
    """The client, for asyncio: every method a coroutine; :class:`PoseClient` runs the same ones, blocking.

    ``stream`` is an async generator and accepts an iterable or an async iterable of frames. Use as
    ``async with AsyncPoseClient(url) as client:``, or await :meth:`close`.
    """

    def _open(self, config: ClientConfig) -> None:
        self.config = config
        self.url, self.endpoint, self.timeout = config.url, config.endpoint, config.timeout
        if self.transport == "http":
            from slprnet_client._http import HttpTransport as Transport
        else:
            from slprnet_client._grpc import GrpcTransport as Transport  # type: ignore[assignment]
        self._t: Any = Transport(config)

    @property
    def transport(self) -> str:
        """``"http"`` or ``"grpc"``."""
        return self.endpoint.transport

    async def close(self) -> None:
        await self._t.close()

    async def __aenter__(self) -> AsyncPoseClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def estimate(
        self,
        points: Any,
        options: EstimateOptions | None = None,
        *,
        timeout: float | None = None,
        **option_values: Any,
    ) -> PoseResult:
        """Poses of the instances in a point cloud.

        Args:
            points: ``(N, 3)`` camera-frame points in metres (NaN / Inf points are dropped by the server).
            options: the request's :class:`~slprnet_client.options.EstimateOptions` (``frame_id``,
                ``roi``, ``classes``, ``max_instances``, ``min_score``, ``max_depth``, ``icp``,
                ``stop_early``, ``track_id``, ``passes``: see there); default: the server's.
            timeout: seconds for this call (default: the client's).
            option_values: options as keyword arguments, over those of ``options``
                (``client.estimate(points, max_instances=2)``).

        Raises:
            TypeError: a keyword argument that is no option of a single request (``track`` is a stream's).
            ValueError: malformed input or options (before anything is sent).
            PoseServiceError: the server refused the request or could not be reached.
        """
        opts = resolve(options, option_values, stream=False, method="estimate")
        return await self._t.estimate(prepare_cloud(points, opts), timeout)

    async def estimate_depth(
        self,
        depth: Any,
        intrinsics: Mapping[str, float] | Any,
        depth_scale: float,
        options: EstimateOptions | None = None,
        *,
        depth_offset: float = 0.0,
        depth_invalid: Sequence[float] = (),
        timeout: float | None = None,
        **option_values: Any,
    ) -> PoseResult:
        """Poses of the instances in a depth image.

        Args:
            depth: ``(H, W)`` uint16 or float depth in depth units; 0 = no measurement (unless
                ``depth_invalid`` says otherwise). Or the bytes of a 16-bit single-channel PNG file, sent
                as they are.
            intrinsics: ``fx, fy, cx, cy`` in pixels (``width``, ``height`` optional, checked against
                the image) as a mapping, or an object with those attributes.
            depth_scale: metres per depth unit (0.001 for millimetres; 1.0 for a float image in metres).
            depth_offset: metres added to every value: ``z = depth_offset + depth_scale * value`` (a
                range encoding's near clip).
            depth_invalid: raw values that mean no measurement, e.g. ``(65535,)`` (none given: 0).
            Other arguments: as :meth:`estimate`.

        Raises:
            ValueError: malformed input (before anything is sent).
            PoseServiceError: the server refused the request or could not be reached.
        """
        opts = resolve(options, option_values, stream=False, method="estimate_depth")
        encoding = DepthFormat(depth_scale, depth_offset, tuple(depth_invalid))
        return await self._t.estimate(prepare_depth(depth, intrinsics, encoding, opts), timeout)

    async def model_info(self, timeout: float | None = None) -> ModelInfo:
        """The served model: classes, symmetries, diameters, N, K, version."""
        return await self._t.model_info(timeout)

    async def overlay(self, result: PoseResult | str, timeout: float | None = None) -> bytes:
        """A PNG of one of the server's recent answers (a result, or its ``request_id``) drawn over its
        frame: each detection's outline, axes, class and score. HTTP only.

        Raises:
            ValueError: a gRPC client (the picture is served over HTTP).
            PoseServiceError: the server no longer keeps that answer (404: it keeps its last
                ``SLPRNET_OVERLAY_REQUESTS``).
        """
        request_id = result if isinstance(result, str) else result.request_id
        return await self._t.overlay(request_id, timeout)

    async def save_overlay(
        self, result: PoseResult | str, path: str | os.PathLike[str], timeout: float | None = None
    ) -> Path:
        """:meth:`overlay` written to ``path`` (a PNG file); returns the path."""
        data = await self.overlay(result, timeout)
        target = Path(path)
        target.write_bytes(data)
        return target

    async def health(self, timeout: float | None = None) -> Health:
        """Liveness and readiness; never raises (an unreachable server is ``live=False``)."""
        return await self._t.health(timeout)

    async def wait_ready(self, timeout: float = 60.0, interval: float = 0.25) -> Health:
        """Poll :meth:`health` until the server is ready.

        Raises:
            PoseServiceError: not ready within ``timeout`` seconds (code ``DEADLINE_EXCEEDED``).
        """
        deadline = time.monotonic() + timeout
        while True:
            health = await self.health(timeout=min(self.timeout, max(0.5, timeout)))
            if health.ready:
                return health
            if time.monotonic() >= deadline:
                raise PoseServiceError(
                    f"server {self.url} not ready within {timeout:g} s: {health.detail}",
                    code="DEADLINE_EXCEEDED",
                )
            await asyncio.sleep(interval)

    async def stream(
        self,
        frames: Iterable[Any] | AsyncIterable[Any],
        options: EstimateOptions | None = None,
        *,
        intrinsics: Mapping[str, float] | Any = None,
        depth_scale: float | None = None,
        depth_offset: float = 0.0,
        depth_invalid: Sequence[float] = (),
        **option_values: Any,
    ) -> AsyncIterator[StreamResult]:
        """See :meth:`PoseClient.stream`."""
        opts = resolve(options, option_values, stream=True, method="stream")
        encoding = DepthFormat(depth_scale, depth_offset, tuple(depth_invalid))

        async def prepared() -> AsyncIterator[Prepared]:
            index = 0
            if isinstance(frames, AsyncIterable):
                async for f in frames:
                    yield prepare_frame(f, index, intrinsics, encoding, opts)
                    index += 1
            else:
                for f in frames:
                    yield prepare_frame(f, index, intrinsics, encoding, opts)
                    index += 1

        if self.transport == "http":
            index = 0
            stream_key = uuid.uuid4().hex[:16]
            async for p in prepared():
                try:
                    one = dataclasses.replace(p, options=_http_stream_options(p.options, stream_key))
                    result, error = await self._t.estimate(one, None), None
                except PoseServiceError as exc:
                    if exc.retryable:
                        raise
                    result, error = None, exc
                yield StreamResult(p.options.frame_id, index, index + 1, 0, result, error)
                index += 1
            return
        # grpc pulls the requests on a task of its own and would turn an exception there into a cancelled
        # call: a malformed frame ends the requests instead, and its ValueError is raised here.
        bad: list[ValueError] = []

        async def guarded() -> AsyncIterator[Prepared]:
            try:
                async for p in prepared():
                    yield p
            except ValueError as exc:
                bad.append(exc)

        try:
            async for item in self._t.stream(guarded()):
                yield item
        except PoseServiceError:
            if bad:
                raise bad[0] from None
            raise
        if bad:
            raise bad[0]
