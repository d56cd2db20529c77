"""``AsyncPoseClient`` (asyncio) and ``PoseClient`` (blocking): one API over HTTP or gRPC.

The transport follows the URL's scheme: ``http://host:8000`` (or ``https://``) talks to the HTTP API,
``grpc://host:50051`` (or ``grpcs://``) to ``slprnet.v1.PoseEstimation``. Every method exists for both;
:meth:`PoseClient.stream` is gRPC's bidirectional stream (latest frame wins under backpressure) and, over
HTTP, a sequence of plain requests. Request options are one :class:`~slprnet_client.options.EstimateOptions`
and/or its fields as keyword arguments.

The client is written once, for asyncio (:class:`AsyncPoseClient`, over the transports of
:mod:`slprnet_client._http` and :mod:`slprnet_client._grpc`); :class:`PoseClient` runs one on an event loop
of its own, in a background thread, and waits for its answers.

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
import functools
import hashlib
import os
import threading
import time
import uuid
import weakref
from collections.abc import (
    AsyncIterable,
    AsyncIterator,
    Callable,
    Coroutine,
    Iterable,
    Iterator,
    Mapping,
    Sequence,
)
from pathlib import Path
from typing import Any, Concatenate, ParamSpec, TypeVar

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

__all__ = ["AsyncPoseClient", "PoseClient"]

T = TypeVar("T")
P = ParamSpec("P")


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


def _stop(loop: asyncio.AbstractEventLoop) -> None:
    if not loop.is_closed():
        loop.call_soon_threadsafe(loop.stop)


def _blocking(
    method: Callable[Concatenate[AsyncPoseClient, P], Coroutine[Any, Any, T]],
) -> Callable[Concatenate[PoseClient, P], T]:
    """A method of :class:`PoseClient`: the :class:`AsyncPoseClient` coroutine of the same name, run on
    the client's loop and waited for."""

    @functools.wraps(method)
    def blocking(self: PoseClient, *args: P.args, **kwargs: P.kwargs) -> T:
        return self._run(method(self._core, *args, **kwargs))

    return blocking


async def _construct(config: ClientConfig) -> AsyncPoseClient:
    core = AsyncPoseClient.__new__(AsyncPoseClient)
    core._open(config)  # on the loop: a grpc.aio channel belongs to the loop it is made on
    return core


async def _next(items: AsyncIterator[T], end: Any) -> T | Any:
    try:
        return await items.__anext__()
    except StopAsyncIteration:
        return end


async def _pulled(frames: Iterable[Any]) -> AsyncIterator[Any]:
    """A blocking iterable as an async one: each item is taken in a worker thread, so an iterable that
    waits (for a camera, or for the previous answer) never stalls the loop that answers it."""
    loop = asyncio.get_running_loop()
    items, end = iter(frames), object()
    while (item := await loop.run_in_executor(None, next, items, end)) is not end:
        yield item


class PoseClient(_ClientBase):
    """Blocking client of the SLPRNet pose service: an :class:`AsyncPoseClient` on a loop of its own.

    Args:
        url: ``http://host:port``, ``https://host:port``, ``grpc://host:port`` or ``grpcs://host:port``.
        api_key: sent as ``X-API-Key`` (HTTP) / ``x-api-key`` metadata (gRPC) when the server needs one.
        timeout: seconds one attempt of a call may take.
        retries: retries of a call that failed for a retryable reason (0 = none).
        backoff: first retry delay in seconds; doubles with every retry.
        max_backoff: cap of the exponential delay (a longer ``Retry-After`` still wins).
        ca_bundle: PEM file of the CAs the server's certificate must chain to (``https://`` and
            ``grpcs://``; default: the system's trust store).
        client_cert: ``(certificate, key)`` PEM files for a server that requires client certificates.

    Use as a context manager, or call :meth:`close`. One client may be used from several threads.
    """

    def _open(self, config: ClientConfig) -> None:
        self.config = config
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="slprnet-client", daemon=True)
        self._thread.start()
        # An unclosed client's loop stops when the client is collected.
        self._finalizer = weakref.finalize(self, _stop, self._loop)
        try:
            self._core = self._run(_construct(config))
        except BaseException:
            self._shutdown()
            raise

    def _run(self, call: Coroutine[Any, Any, T]) -> T:
        future = asyncio.run_coroutine_threadsafe(call, self._loop)
        try:
            return future.result()
        except BaseException:  # also an interrupt while waiting: the call must not go on unseen
            future.cancel()
            raise

    def _shutdown(self) -> None:
        self._finalizer()
        self._thread.join(10)
        if not self._thread.is_alive():
            self._loop.close()

    @property
    def transport(self) -> str:
        """``"http"`` or ``"grpc"``."""
        return self.config.endpoint.transport

    @property
    def url(self) -> str:
        return self.config.url

    @property
    def timeout(self) -> float:
        return self.config.timeout

    def close(self) -> None:
        """Close the connection pool / channel."""
        if self._loop.is_closed():
            return
        try:
            self._run(self._core.close())
        finally:
            self._shutdown()

    def __enter__(self) -> PoseClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    estimate = _blocking(AsyncPoseClient.estimate)
    estimate_depth = _blocking(AsyncPoseClient.estimate_depth)
    model_info = _blocking(AsyncPoseClient.model_info)
    overlay = _blocking(AsyncPoseClient.overlay)
    save_overlay = _blocking(AsyncPoseClient.save_overlay)
    health = _blocking(AsyncPoseClient.health)
    wait_ready = _blocking(AsyncPoseClient.wait_ready)

    def stream(
        self,
        frames: Iterable[Any],
        options: EstimateOptions | None = None,
        *,
        intrinsics: Mapping[str, float] | Any = None,
        depth_scale: float | None = None,
        depth_offset: float = 0.0,
        depth_invalid: Sequence[float] = (),
        **option_values: Any,
    ) -> Iterator[StreamResult]:
        """Send frames and yield one :class:`StreamResult` per answered frame, as results arrive.

        Over gRPC the frames go out as fast as ``frames`` yields them; when they come faster than the
        server estimates, it answers the newest one and skips older waiting ones (``frames_dropped``).
        A bad frame yields a result with ``error`` set and the stream goes on. Over HTTP each frame is
        one request, in order, none dropped. Streams are not retried.

        Args:
            frames: :class:`Frame` objects, ``(frame_id, data)`` pairs or bare data (an ``(N, 3)``
                float array is a cloud, any other 2-D array or a PNG file's bytes a depth image).
            options: applied to every frame (a frame's own ``frame_id`` aside); its ``track`` (None: on,
                over gRPC the server's default; False for a camera that moves between frames) starts each
                frame from the poses of the stream's last answer for the same ``frame_id``, so parts that
                stayed put are refined instead of searched. Over HTTP the frames of one stream share a
                ``track_id`` of their own. A stream takes no ``track_id``.
            intrinsics, depth_scale, depth_offset, depth_invalid: for depth frames that do not carry their
                own (as :meth:`estimate_depth`).
            option_values: options as keyword arguments, over those of ``options``.

        Raises:
            ValueError: a malformed frame (the message names its index).
            PoseServiceError: the stream itself failed (e.g. the server went away).
        """
        items: Any = self._core.stream(
            _pulled(frames),
            options,
            intrinsics=intrinsics,
            depth_scale=depth_scale,
            depth_offset=depth_offset,
            depth_invalid=depth_invalid,
            **option_values,
        )
        end = object()
        try:
            while (item := self._run(_next(items, end))) is not end:
                yield item
        finally:
            if not self._loop.is_closed():
                self._run(items.aclose())
