"""``AsyncPoseClient`` (asyncio) and ``PoseClient`` (blocking): one API over HTTP or gRPC.

The transport follows the URL's scheme: ``http://host:8000`` (or ``https://``) talks to the HTTP API,
``grpc://host:50051`` (or ``grpcs://``) to ``slprnet.v1.PoseEstimation``. Every method exists for both;
:meth:`PoseClient.stream` is gRPC's bidirectional stream (latest frame wins under backpressure) and, over
HTTP, a sequence of plain requests. Request options are one :class:`~slprnet_client.options.EstimateOptions`
and/or its fields as keyword arguments.

The client is written once, for asyncio (:class:`AsyncPoseClient`, in
:mod:`slprnet_client._async_client`, over the transports of :mod:`slprnet_client._http` and
:mod:`slprnet_client._grpc`); :class:`PoseClient`, here, runs one on an event loop of its own, in a
background thread, and waits for its answers.

Failures raise :class:`~slprnet_client.errors.PoseServiceError`. Unary calls that failed because the
server was not ready, overloaded or unreachable (HTTP 503, gRPC UNAVAILABLE, RESOURCE_EXHAUSTED with a
``retry-after``, connection refused) are retried ``retries`` times with exponential backoff, never sooner
than the server's ``Retry-After``; timeouts and bad requests are not retried. Estimation is a pure
function of the input, so a retried request is safe.

Conventions of the results: see :mod:`slprnet_client.results`.
"""

from __future__ import annotations

import asyncio
import functools
import threading
import weakref
from collections.abc import AsyncIterator, Callable, Coroutine, Iterable, Iterator, Mapping, Sequence
from typing import Any, Concatenate, ParamSpec, TypeVar

from slprnet_client._async_client import AsyncPoseClient, _ClientBase
from slprnet_client._common import ClientConfig
from slprnet_client.options import EstimateOptions
from slprnet_client.results import StreamResult

__all__ = ["AsyncPoseClient", "PoseClient"]

T = TypeVar("T")
P = ParamSpec("P")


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
