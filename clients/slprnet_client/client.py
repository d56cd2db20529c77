"""``PoseClient`` (blocking) and ``AsyncPoseClient``: one API over HTTP or gRPC.

The transport follows the URL's scheme: ``http://host:8000`` (or ``https://``) talks to the HTTP API,
``grpc://host:50051`` (or ``grpcs://``) to ``slprnet.v1.PoseEstimation``. Every method exists for both;
:meth:`PoseClient.stream` is gRPC's bidirectional stream (latest frame wins under backpressure) and, over
HTTP, a sequence of plain requests.

Failures raise :class:`~slprnet_client.errors.PoseServiceError`. Unary calls that failed because the
server was not ready, overloaded or unreachable (HTTP 503, gRPC UNAVAILABLE, RESOURCE_EXHAUSTED with a
``retry-after``, connection refused) are retried ``retries`` times with exponential backoff, never sooner
than the server's ``Retry-After``; timeouts and bad requests are not retried. Estimation is a pure
function of the input, so a retried request is safe.

Conventions of the results: see :mod:`slprnet_client.results`.
"""

from __future__ import annotations

import asyncio
import dataclasses
import hashlib
import math
import time
import uuid
from collections.abc import AsyncIterable, AsyncIterator, Iterable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from slprnet_client import __version__
from slprnet_client._common import (
    EstimateOptions,
    Intrinsics,
    RetryPolicy,
    check_depth_scale,
    encode_cloud,
    encode_depth,
    parse_endpoint,
)
from slprnet_client.errors import PoseServiceError
from slprnet_client.results import Frame, Health, ModelInfo, PoseResult, StreamResult

__all__ = ["AsyncPoseClient", "PoseClient"]

USER_AGENT = f"slprnet-client/{__version__}"


class _Prepared:
    """An encoded request, transport-neutral: a cloud ``(data, n)`` or a depth image."""

    def __init__(
        self,
        options: EstimateOptions,
        cloud: tuple[bytes, int] | None = None,
        depth: tuple[bytes, Intrinsics, float] | None = None,
    ) -> None:
        self.options = options
        self.cloud = cloud
        self.depth = depth


def _prepare_cloud(points: Any, options: EstimateOptions) -> _Prepared:
    return _Prepared(options, cloud=encode_cloud(points))


def _prepare_depth(depth: Any, intrinsics: Any, depth_scale: Any, options: EstimateOptions) -> _Prepared:
    data, shape = encode_depth(depth)
    if depth_scale is None:
        raise ValueError("depth_scale (metres per depth unit, e.g. 0.001 for millimetres) is required")
    return _Prepared(
        options, depth=(data, Intrinsics.coerce(intrinsics, shape), check_depth_scale(depth_scale))
    )


def _prepare_frame(
    frame: Any, index: int, intrinsics: Any, depth_scale: Any, options: EstimateOptions
) -> _Prepared:
    """One stream frame: a :class:`Frame`, a ``(frame_id, array)`` pair, or a bare array.

    A bare ``(N, 3)`` array is a point cloud, any other 2-D array a depth image.
    """
    frame_id = None
    if isinstance(frame, tuple) and len(frame) == 2 and isinstance(frame[0], str):
        frame_id, frame = frame
    if isinstance(frame, Frame):
        if (frame.points is None) == (frame.depth is None):
            raise ValueError(f"stream frame {index}: a Frame needs exactly one of points or depth")
        opts = EstimateOptions.build(
            **{**_option_dict(options), "frame_id": frame.frame_id or options.frame_id}
        )
        if frame.points is not None:
            return _prepare_cloud(frame.points, opts)
        return _prepare_depth(
            frame.depth,
            frame.intrinsics if frame.intrinsics is not None else intrinsics,
            frame.depth_scale if frame.depth_scale is not None else depth_scale,
            opts,
        )
    array = np.asarray(frame)
    opts = (
        options
        if frame_id is None
        else EstimateOptions.build(**{**_option_dict(options), "frame_id": frame_id})
    )
    if array.ndim == 2 and array.shape[1] == 3 and array.dtype != np.uint16:
        return _prepare_cloud(array, opts)
    try:
        return _prepare_depth(array, intrinsics, depth_scale, opts)
    except ValueError as exc:
        raise ValueError(f"stream frame {index}: {exc}") from None


def _option_dict(options: EstimateOptions) -> dict[str, Any]:
    return {
        "frame_id": options.frame_id,
        "roi": options.roi,
        "classes": options.classes,
        "max_instances": options.max_instances,
        "min_score": options.min_score,
        "max_depth": options.max_depth,
        "icp": options.icp,
        "stop_early": options.stop_early,
        "track": options.track,
        "track_id": options.track_id,
        "passes": options.passes,
    }


def _http_stream_options(options: EstimateOptions, stream_key: str) -> EstimateOptions:
    """A frame of a stream sent over HTTP, one request per frame: tracked as a gRPC stream's frame is
    (per stream and frame_id) through a ``track_id`` of its own, unless the stream asked not to track."""
    if options.track is False:
        return options
    camera = hashlib.sha1(options.frame_id.encode("utf-8", "surrogateescape")).hexdigest()[:12]
    return dataclasses.replace(options, track_id=f"sdk-stream-{stream_key}-{camera}")


class _ClientBase:
    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        timeout: float = 120.0,
        retries: int = 3,
        backoff: float = 0.25,
        max_backoff: float = 8.0,
    ) -> None:
        self.endpoint = parse_endpoint(url)
        self.url = url
        if not (math.isfinite(float(timeout)) and timeout > 0):
            raise ValueError(f"timeout must be a positive number of seconds, got {timeout!r}")
        self.timeout = float(timeout)
        self.policy = RetryPolicy(
            retries=int(retries), backoff=float(backoff), max_backoff=float(max_backoff)
        )
        self.api_key = api_key or None

    @property
    def transport(self) -> str:
        """``"http"`` or ``"grpc"``."""
        return self.endpoint.transport

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.url!r})"


class PoseClient(_ClientBase):
    """Blocking client of the SLPRNet pose service.

    Args:
        url: ``http://host:port``, ``https://host:port``, ``grpc://host:port`` or ``grpcs://host:port``.
        api_key: sent as ``X-API-Key`` (HTTP) / ``x-api-key`` metadata (gRPC) when the server needs one.
        timeout: seconds one attempt of a call may take.
        retries: retries of a call that failed for a retryable reason (0 = none).
        backoff: first retry delay in seconds; doubles with every retry.
        max_backoff: cap of the exponential delay (a longer ``Retry-After`` still wins).

    Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        timeout: float = 120.0,
        retries: int = 3,
        backoff: float = 0.25,
        max_backoff: float = 8.0,
    ) -> None:
        super().__init__(url, api_key, timeout, retries, backoff, max_backoff)
        if self.transport == "http":
            from slprnet_client._http import HttpTransport

            self._t: Any = HttpTransport(self.endpoint, self.api_key, self.timeout, self.policy, USER_AGENT)
        else:
            from slprnet_client._grpc import GrpcTransport

            self._t = GrpcTransport(self.endpoint, self.api_key, self.timeout, self.policy, USER_AGENT)

    def close(self) -> None:
        """Close the connection pool / channel."""
        self._t.close()

    def __enter__(self) -> PoseClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def estimate(
        self,
        points: Any,
        *,
        frame_id: str = "camera",
        roi: Any = None,
        classes: Sequence[str] | str | None = None,
        max_instances: int | None = None,
        min_score: float | None = None,
        max_depth: float | None = None,
        icp: bool | None = None,
        stop_early: bool = False,
        track_id: str | None = None,
        passes: int | None = None,
        timeout: float | None = None,
    ) -> PoseResult:
        """Poses of the instances in a point cloud.

        Args:
            points: ``(N, 3)`` camera-frame points in metres (NaN / Inf points are dropped by the server).
            frame_id: echoed in the result.
            roi: ``(6,)`` box ``xmin, ymin, zmin, xmax, ymax, zmax`` (camera frame, metres).
            classes: report only these classes.
            max_instances: at most this many detections, best score first.
            min_score: drop detections below this score.
            max_depth: ignore points farther than this z (metres).
            icp: ICP refinement on / off (default: on).
            stop_early: stop once ``max_instances`` parts score at least ``min_score``, searching them in
                the network's order (a pick request's next parts, fast; see ``EstimateOptions``).
            track_id: a name for a camera that stays put between requests: the server starts from the
                poses of its newest answer with the same ``track_id``, refining the parts that stayed put
                instead of searching them (``Detection.tracked``). Leave it out for a moving camera.
            passes: network passes, 1 to 16 (default: the server's, 3): 1 halves a tracked pick
                request's time but finds fewer parts of a whole frame.
            timeout: seconds for this call (default: the client's).

        Raises:
            ValueError: malformed input (before anything is sent).
            PoseServiceError: the server refused the request or could not be reached.
        """
        options = EstimateOptions.build(
            frame_id,
            roi,
            classes,
            max_instances,
            min_score,
            max_depth,
            icp,
            stop_early,
            track_id=track_id,
            passes=passes,
        )
        data, n = encode_cloud(points)
        result: PoseResult = self._t.estimate_cloud(data, n, options, timeout)
        return result

    def estimate_depth(
        self,
        depth: Any,
        intrinsics: Mapping[str, float] | Any,
        depth_scale: float,
        *,
        frame_id: str = "camera",
        roi: Any = None,
        classes: Sequence[str] | str | None = None,
        max_instances: int | None = None,
        min_score: float | None = None,
        max_depth: float | None = None,
        icp: bool | None = None,
        stop_early: bool = False,
        track_id: str | None = None,
        passes: int | None = None,
        timeout: float | None = None,
    ) -> PoseResult:
        """Poses of the instances in a depth image.

        Args:
            depth: ``(H, W)`` uint16 or float depth in depth units; 0 = no measurement.
            intrinsics: ``fx, fy, cx, cy`` in pixels (``width``, ``height`` optional, checked against
                the image) as a mapping, or an object with those attributes.
            depth_scale: metres per depth unit (0.001 for millimetres; 1.0 for a float image in metres).
            Other arguments: as :meth:`estimate`.

        Raises:
            ValueError: malformed input (before anything is sent).
            PoseServiceError: the server refused the request or could not be reached.
        """
        options = EstimateOptions.build(
            frame_id,
            roi,
            classes,
            max_instances,
            min_score,
            max_depth,
            icp,
            stop_early,
            track_id=track_id,
            passes=passes,
        )
        prepared = _prepare_depth(depth, intrinsics, depth_scale, options)
        assert prepared.depth is not None
        data, k, scale = prepared.depth
        result: PoseResult = self._t.estimate_depth(data, k, scale, options, timeout)
        return result

    def model_info(self, timeout: float | None = None) -> ModelInfo:
        """The served model: classes, symmetries, diameters, N, K, version."""
        info: ModelInfo = self._t.model_info(timeout)
        return info

    def health(self, timeout: float | None = None) -> Health:
        """Liveness and readiness; never raises (an unreachable server is ``live=False``)."""
        health: Health = self._t.health(timeout)
        return health

    def wait_ready(self, timeout: float = 60.0, interval: float = 0.25) -> Health:
        """Poll :meth:`health` until the server is ready.

        Raises:
            PoseServiceError: not ready within ``timeout`` seconds (code ``DEADLINE_EXCEEDED``).
        """
        deadline = time.monotonic() + timeout
        while True:
            health = self.health(timeout=min(self.timeout, max(0.5, timeout)))
            if health.ready:
                return health
            if time.monotonic() >= deadline:
                raise PoseServiceError(
                    f"server {self.url} not ready within {timeout:g} s: {health.detail}",
                    code="DEADLINE_EXCEEDED",
                )
            time.sleep(interval)

    def stream(
        self,
        frames: Iterable[Any],
        *,
        intrinsics: Mapping[str, float] | Any = None,
        depth_scale: float | None = None,
        frame_id: str = "camera",
        roi: Any = None,
        classes: Sequence[str] | str | None = None,
        max_instances: int | None = None,
        min_score: float | None = None,
        max_depth: float | None = None,
        icp: bool | None = None,
        stop_early: bool = False,
        track: bool | None = None,
        passes: int | None = None,
    ) -> Iterator[StreamResult]:
        """Send frames and yield one :class:`StreamResult` per answered frame, as results arrive.

        Over gRPC the frames go out as fast as ``frames`` yields them; when they come faster than the
        server estimates, it answers the newest one and skips older waiting ones (``frames_dropped``).
        A bad frame yields a result with ``error`` set and the stream goes on. Over HTTP each frame is
        one request, in order, none dropped. Streams are not retried.

        Args:
            frames: :class:`Frame` objects, ``(frame_id, array)`` pairs or bare arrays (an ``(N, 3)``
                float array is a cloud, any other 2-D array a depth image).
            intrinsics, depth_scale: for depth frames that do not carry their own.
            track: each frame starts from the poses of the stream's last answer for the same
                ``frame_id``, so parts that stayed put are refined instead of searched (None: on, over
                gRPC the server's default; False for a camera that moves between frames). Over HTTP the
                frames of one stream share a ``track_id`` of their own.
            Other arguments: options applied to every frame, as :meth:`estimate`.

        Raises:
            ValueError: a malformed frame (the message names its index).
            PoseServiceError: the stream itself failed (e.g. the server went away).
        """
        options = EstimateOptions.build(
            frame_id, roi, classes, max_instances, min_score, max_depth, icp, stop_early, track, passes=passes
        )
        prepared = (_prepare_frame(f, i, intrinsics, depth_scale, options) for i, f in enumerate(frames))
        if self.transport == "grpc":
            from slprnet_client._grpc import cloud_request, depth_request

            # grpc pulls requests on its own thread and would turn an exception there into a cancelled
            # call: a malformed frame ends the requests instead, and its ValueError is raised here.
            bad: list[ValueError] = []

            def requests() -> Iterator[Any]:
                try:
                    for p in prepared:
                        if p.cloud is not None:
                            yield cloud_request(p.cloud[0], p.cloud[1], p.options)
                        else:
                            assert p.depth is not None
                            yield depth_request(*p.depth, p.options)
                except ValueError as exc:
                    bad.append(exc)

            try:
                yield from self._t.stream(requests())
            except PoseServiceError:
                if bad:
                    raise bad[0] from None
                raise
            if bad:
                raise bad[0]
            return
        stream_key = uuid.uuid4().hex[:16]
        for index, p in enumerate(prepared):
            opts = _http_stream_options(p.options, stream_key)
            try:
                if p.cloud is not None:
                    result = self._t.estimate_cloud(p.cloud[0], p.cloud[1], opts, None)
                else:
                    assert p.depth is not None
                    result = self._t.estimate_depth(*p.depth, opts, None)
                error = None
            except PoseServiceError as exc:
                if exc.retryable:
                    raise
                result, error = None, exc
            yield StreamResult(p.options.frame_id, index, index + 1, 0, result, error)


class AsyncPoseClient(_ClientBase):
    """The asyncio client: the same methods as :class:`PoseClient`, as coroutines.

    ``stream`` is an async generator and accepts an iterable or an async iterable of frames. Use as
    ``async with AsyncPoseClient(url) as client:``, or await :meth:`close`.
    """

    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        timeout: float = 120.0,
        retries: int = 3,
        backoff: float = 0.25,
        max_backoff: float = 8.0,
    ) -> None:
        super().__init__(url, api_key, timeout, retries, backoff, max_backoff)
        if self.transport == "http":
            from slprnet_client._http import AsyncHttpTransport

            self._t: Any = AsyncHttpTransport(
                self.endpoint, self.api_key, self.timeout, self.policy, USER_AGENT
            )
        else:
            from slprnet_client._grpc import AsyncGrpcTransport

            self._t = AsyncGrpcTransport(self.endpoint, self.api_key, self.timeout, self.policy, USER_AGENT)

    async def close(self) -> None:
        await self._t.close()

    async def __aenter__(self) -> AsyncPoseClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def estimate(
        self,
        points: Any,
        *,
        frame_id: str = "camera",
        roi: Any = None,
        classes: Sequence[str] | str | None = None,
        max_instances: int | None = None,
        min_score: float | None = None,
        max_depth: float | None = None,
        icp: bool | None = None,
        stop_early: bool = False,
        track_id: str | None = None,
        passes: int | None = None,
        timeout: float | None = None,
    ) -> PoseResult:
        """See :meth:`PoseClient.estimate`."""
        options = EstimateOptions.build(
            frame_id,
            roi,
            classes,
            max_instances,
            min_score,
            max_depth,
            icp,
            stop_early,
            track_id=track_id,
            passes=passes,
        )
        data, n = encode_cloud(points)
        result: PoseResult = await self._t.estimate_cloud(data, n, options, timeout)
        return result

    async def estimate_depth(
        self,
        depth: Any,
        intrinsics: Mapping[str, float] | Any,
        depth_scale: float,
        *,
        frame_id: str = "camera",
        roi: Any = None,
        classes: Sequence[str] | str | None = None,
        max_instances: int | None = None,
        min_score: float | None = None,
        max_depth: float | None = None,
        icp: bool | None = None,
        stop_early: bool = False,
        track_id: str | None = None,
        passes: int | None = None,
        timeout: float | None = None,
    ) -> PoseResult:
        """See :meth:`PoseClient.estimate_depth`."""
        options = EstimateOptions.build(
            frame_id,
            roi,
            classes,
            max_instances,
            min_score,
            max_depth,
            icp,
            stop_early,
            track_id=track_id,
            passes=passes,
        )
        prepared = _prepare_depth(depth, intrinsics, depth_scale, options)
        assert prepared.depth is not None
        data, k, scale = prepared.depth
        result: PoseResult = await self._t.estimate_depth(data, k, scale, options, timeout)
        return result

    async def model_info(self, timeout: float | None = None) -> ModelInfo:
        info: ModelInfo = await self._t.model_info(timeout)
        return info

    async def health(self, timeout: float | None = None) -> Health:
        health: Health = await self._t.health(timeout)
        return health

    async def wait_ready(self, timeout: float = 60.0, interval: float = 0.25) -> Health:
        """See :meth:`PoseClient.wait_ready`."""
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
        *,
        intrinsics: Mapping[str, float] | Any = None,
        depth_scale: float | None = None,
        frame_id: str = "camera",
        roi: Any = None,
        classes: Sequence[str] | str | None = None,
        max_instances: int | None = None,
        min_score: float | None = None,
        max_depth: float | None = None,
        icp: bool | None = None,
        stop_early: bool = False,
        track: bool | None = None,
        passes: int | None = None,
    ) -> AsyncIterator[StreamResult]:
        """See :meth:`PoseClient.stream`."""
        options = EstimateOptions.build(
            frame_id, roi, classes, max_instances, min_score, max_depth, icp, stop_early, track, passes=passes
        )

        async def prepared() -> AsyncIterator[_Prepared]:
            index = 0
            if isinstance(frames, AsyncIterable):
                async for f in frames:
                    yield _prepare_frame(f, index, intrinsics, depth_scale, options)
                    index += 1
            else:
                for f in frames:
                    yield _prepare_frame(f, index, intrinsics, depth_scale, options)
                    index += 1

        if self.transport == "grpc":
            from slprnet_client._grpc import cloud_request, depth_request

            bad: list[ValueError] = []

            async def requests() -> AsyncIterator[Any]:
                try:
                    async for p in prepared():
                        if p.cloud is not None:
                            yield cloud_request(p.cloud[0], p.cloud[1], p.options)
                        else:
                            assert p.depth is not None
                            yield depth_request(*p.depth, p.options)
                except ValueError as exc:
                    bad.append(exc)

            try:
                async for item in self._t.stream(requests()):
                    yield item
            except PoseServiceError:
                if bad:
                    raise bad[0] from None
                raise
            if bad:
                raise bad[0]
            return
        index = 0
        stream_key = uuid.uuid4().hex[:16]
        async for p in prepared():
            opts = _http_stream_options(p.options, stream_key)
            try:
                if p.cloud is not None:
                    result = await self._t.estimate_cloud(p.cloud[0], p.cloud[1], opts, None)
                else:
                    assert p.depth is not None
                    result = await self._t.estimate_depth(*p.depth, opts, None)
                error = None
            except PoseServiceError as exc:
                if exc.retryable:
                    raise
                result, error = None, exc
            yield StreamResult(p.options.frame_id, index, index + 1, 0, result, error)
            index += 1
