"""The gRPC front end: ``slprnet.v1.PoseEstimation`` on grpc.aio, plus ``grpc.health.v1`` and reflection.

Requests are decoded in a worker thread (:mod:`service.core.decoding`) and estimated by the shared
:class:`~service.core.engine.InferenceEngine` (its admission control applies to HTTP and gRPC together).
Errors map to status codes through :class:`~service.core.errors.ServiceError`: bad input is
INVALID_ARGUMENT, too large RESOURCE_EXHAUSTED, overload RESOURCE_EXHAUSTED with a ``retry-after``
trailer, not ready UNAVAILABLE, a missing / wrong ``x-api-key`` UNAUTHENTICATED.

``StreamPoses`` reads frames into a per-stream :class:`~service.grpc_api.mailbox.LatestMailbox` while it
processes the previous one, so under backpressure the newest frame is answered and older waiting frames
are dropped (counted in every reply). With several estimator processes a stream has up to
``Settings.stream_frames_in_flight`` frames in flight, a further one only while a worker is idle, and its
replies keep the frames' order. A bad frame gets a reply with an ``error`` and the stream goes on.
With tracking (``Settings.stream_tracking`` or a frame's ``options.track``) a frame starts from the poses
of the stream's newest answer (:attr:`~slprnet.pipeline.estimator.EstimateOptions.priors`); a unary request
tracks across requests by its ``options.track_id`` (:mod:`service.core.tracks`), as HTTP does.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import hmac
import logging
import math
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1._async import HealthServicer
from grpc_reflection.v1alpha import reflection

from service.core import decoding
from service.core.depth_request import Intrinsics, depth_encoding
from service.core.engine import InferenceEngine
from service.core.errors import InvalidInput, NotReady, ServiceError, Unavailable
from service.core.tls import TlsFiles
from service.core.tracks import TrackStore
from service.core.views import ModelInfoResponse, PoseResponse
from service.grpc_api.convert import (
    DEPTH_ENCODINGS,
    model_info_to_proto,
    options_from_proto,
    response_to_proto,
)
from service.grpc_api.generated import pose_estimation_pb2 as pb
from service.grpc_api.generated import pose_estimation_pb2_grpc as pb_grpc
from service.grpc_api.mailbox import LatestMailbox
from service.settings import MB, Settings
from slprnet.pipeline.estimator import EstimateResult, PosePrior

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PoseEstimation"].full_name
MAX_MESSAGE_BYTES = 64 * MB
API_KEY_METADATA = "x-api-key"
# frame_ids of one stream whose poses are kept for tracking.
TRACKED_CAMERAS = 8
REQUEST_ID_METADATA = "x-request-id"

SERVER_OPTIONS = [
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
    # gRPC turns SO_REUSEPORT on by default: a second server would bind the same port and silently
    # share its connections. A taken port must be an error at start-up instead.
    ("grpc.so_reuseport", 0),
]


def _metadata(context: Any, key: str) -> str | None:
    for item in context.invocation_metadata() or ():
        if item.key == key:
            return item.value if isinstance(item.value, str) else item.value.decode("latin-1")
    return None


class PoseEstimationServicer(pb_grpc.PoseEstimationServicer):
    """The service's RPCs over one engine."""

    def __init__(self, engine: InferenceEngine, settings: Settings) -> None:
        self.engine = engine
        self.settings = settings
        self.metrics = engine.metrics

    def _record(self, method: str, code: grpc.StatusCode, start: float) -> None:
        self.metrics.requests.labels(transport="grpc", method=method, code=code.name).inc()
        self.metrics.request_duration.labels(transport="grpc", method=method).observe(
            time.perf_counter() - start
        )

    async def _abort(self, context: Any, exc: ServiceError) -> None:
        trailer: tuple[tuple[str, str], ...] = ()
        if isinstance(exc, Unavailable):
            trailer = (("retry-after", str(exc.retry_after_s)),)
        await context.abort(exc.grpc_code, exc.detail, trailing_metadata=trailer)

    async def _estimate(
        self,
        request: Any,
        request_id: str,
        on_submit: Callable[[], None] | None = None,
        priors: list[PosePrior] | None = None,
        track_id: str | None = None,
        timeout_s: float | None = None,
    ) -> tuple[Any, EstimateResult]:
        """One ``EstimatePosesRequest`` -> ``EstimatePosesResponse`` and the pipeline's result; raises
        :class:`ServiceError`.

        ``on_submit`` is called in the same step as the estimate is handed to the engine (after decoding),
        so a caller counting its requests not yet in the engine never sees one in neither place.
        ``priors``: the poses of an earlier frame to track (:attr:`EstimateOptions.priors`); ``track_id``:
        track from the engine's kept poses of that id instead (:mod:`service.core.tracks`); ``timeout_s``:
        the call's deadline (the estimate stops when it passes).
        """
        engine = self.engine
        if not engine.ready:
            raise NotReady(engine.not_ready_reason, retry_after_s=self.settings.retry_after_s)
        options = options_from_proto(request)
        if priors:
            options = dataclasses.replace(options, priors=priors)
        which = request.WhichOneof("input")
        max_points = self.settings.max_points
        start = time.perf_counter()
        if which == "cloud":
            cloud = request.cloud
            points = await asyncio.to_thread(
                decoding.decode_raw_cloud, cloud.data, max_points, cloud.point_count
            )
            decode_ms = (time.perf_counter() - start) * 1000.0
            if on_submit is not None:
                on_submit()
            result = await engine.estimate_cloud_async(
                points, options, decode_ms=decode_ms, track_id=track_id, timeout_s=timeout_s
            )
        elif which == "depth":
            depth = request.depth
            fmt = DEPTH_ENCODINGS.get(depth.encoding)
            if fmt is None:
                raise InvalidInput(
                    "depth.encoding must be DEPTH_ENCODING_PNG, DEPTH_ENCODING_NPY or DEPTH_ENCODING_RAW16"
                )
            if not depth.HasField("intrinsics"):
                raise InvalidInput("depth.intrinsics (fx, fy, cx, cy) are required")
            k = depth.intrinsics
            image = await asyncio.to_thread(
                decoding.decode_depth, depth.data, fmt, max_points, k.width, k.height
            )
            decode_ms = (time.perf_counter() - start) * 1000.0
            intrinsics = Intrinsics(k.fx, k.fy, k.cx, k.cy, k.width, k.height)
            if on_submit is not None:
                on_submit()
            encoding = depth_encoding(depth.depth_scale, depth.depth_offset, list(depth.depth_invalid))
            result = await engine.estimate_depth_async(
                image,
                intrinsics,
                encoding,
                options,
                decode_ms=decode_ms,
                track_id=track_id,
                timeout_s=timeout_s,
            )
        else:
            raise InvalidInput("the request carries neither a cloud nor a depth image")
        response = response_to_proto(PoseResponse.from_result(result, engine.model_info, request_id))
        return response, result

    async def EstimatePoses(self, request: Any, context: Any) -> Any:
        start = time.perf_counter()
        request_id = _metadata(context, REQUEST_ID_METADATA) or uuid.uuid4().hex
        try:
            if request.options.HasField("track"):
                raise InvalidInput(
                    "options.track is a StreamPoses option: a unary request tracks by options.track_id"
                )
            track_id = request.options.track_id or None
            # The client's deadline, as gRPC carries it (None without one; one already past: at once).
            remaining = context.time_remaining()
            timeout_s = None if remaining is None else max(float(remaining), 1e-3)
            response, _ = await self._estimate(
                request, request_id[:128], track_id=track_id, timeout_s=timeout_s
            )
        except ServiceError as exc:
            self._record("EstimatePoses", exc.grpc_code, start)
            await self._abort(context, exc)
            raise  # abort raises; this line is for type checkers
        self._record("EstimatePoses", grpc.StatusCode.OK, start)
        return response

    async def StreamPoses(self, request_iterator: AsyncIterator[Any], context: Any) -> AsyncIterator[Any]:
        start = time.perf_counter()
        stream_id = uuid.uuid4().hex[:12]
        mailbox: LatestMailbox[tuple[int, Any]] = LatestMailbox()
        depth = self.settings.stream_depth

        async def pump() -> None:
            try:
                async for frame in request_iterator:
                    if mailbox.put((mailbox.received, frame)):
                        self.metrics.stream_frames.labels(outcome="dropped").inc()
            except (asyncio.CancelledError, grpc.RpcError):
                pass
            finally:
                mailbox.close()

        # Frames of this stream taken from the mailbox and not yet handed to the engine (decoding): the
        # engine does not count them among its busy workers yet.
        starting = 0
        # Tracking, per frame_id (the camera's frame, ROS header.frame_id: one stream may carry several
        # cameras): the poses of the newest frame answered. A few frame_ids at most, the least recently
        # answered forgotten first, so frames that each carry their own id cost no memory; kept while the
        # stream is open.
        tracks = TrackStore(TRACKED_CAMERAS, math.inf)

        async def answer(index: int, frame: Any) -> Any:
            nonlocal starting
            submitted = False
            frame_id = frame.frame_id or "camera"
            track = frame.options.track if frame.options.HasField("track") else self.settings.stream_tracking

            def on_submit() -> None:
                nonlocal starting, submitted
                starting -= 1
                submitted = True

            reply = pb.StreamPosesResponse(frame_id=frame_id, frame_index=index)
            try:
                if frame.options.track_id:
                    raise InvalidInput(
                        "options.track_id is an EstimatePoses option: a stream tracks its frames by their "
                        "frame_id (options.track)"
                    )
                # Frames begin in their order, before anything is awaited: tickets follow the frames, so of
                # frames in flight side by side finishing out of order, only a newer one's poses replace
                # a camera's priors; a frame that does not track leaves none behind it.
                ticket, known = tracks.begin(frame_id)
                priors = known if track else None
                response, result = await self._estimate(frame, f"{stream_id}-{index}", on_submit, priors)
                reply.result.CopyFrom(response)
                self.metrics.stream_frames.labels(outcome="processed").inc()
                tracks.finish(frame_id, ticket, result.priors if track else [])
            except ServiceError as exc:
                reply.error.CopyFrom(pb.FrameError(code=exc.grpc_code.value[0], message=exc.detail))
                self.metrics.stream_frames.labels(outcome="failed").inc()
            finally:
                if not submitted:
                    starting -= 1
            return reply

        def room() -> bool:
            """Whether the waiting frame may start now: always when none of ours is in flight (it then
            queues like any request), otherwise only below ``depth`` and onto a worker that is idle."""
            if not in_flight:
                return True
            return len(in_flight) < depth and self.engine.admission.idle_workers() - starting > 0

        def retrieve(task: asyncio.Task[Any]) -> None:
            # A frame's unexpected error ends the stream when its turn comes; one cancelled behind it is
            # still read here, so that asyncio does not report it as never retrieved.
            if not task.cancelled():
                task.exception()

        reader = asyncio.create_task(pump())
        # Frames being answered, oldest first: replies go out in the frames' order. One frame at a time
        # unless ``stream_frames_in_flight`` allows more; a further one starts only while a worker is
        # idle, so a stream never queues behind itself (the latest frame still wins) nor takes a worker
        # another client is waiting for. A finished frame waiting for an older one still counts against
        # ``depth``, which bounds the replies held back.
        in_flight: collections.deque[asyncio.Task[Any]] = collections.deque()
        ready: asyncio.Task[bool] | None = None  # waits for a frame in the mailbox, taking none
        blocked = False  # a frame waits with no worker free: look again once one of ours finishes
        ended = False
        code = grpc.StatusCode.OK
        try:
            while in_flight or not ended:
                if not (ended or blocked) and ready is None and (not in_flight or len(in_flight) < depth):
                    ready = asyncio.create_task(mailbox.wait_ready())
                # Only the frames still running: a finished one behind the oldest would end every wait at
                # once and spin this loop until the oldest finishes.
                waiting: set[asyncio.Future[Any]] = {task for task in in_flight if not task.done()}
                if ready is not None:
                    waiting.add(ready)
                await asyncio.wait(waiting, return_when=asyncio.FIRST_COMPLETED)
                blocked = False
                if ready is not None and ready.done():
                    if not ready.result():
                        ended = True
                        ready = None
                    elif room():
                        # Checked and taken in one step, when the frame is there: no worker can have been
                        # taken in between.
                        ready = None
                        index, frame = mailbox.take()
                        starting += 1
                        task = asyncio.create_task(answer(index, frame))
                        task.add_done_callback(retrieve)
                        in_flight.append(task)
                    else:
                        # A frame waits but no worker is free for it: it stays in the mailbox (a newer one
                        # may replace it) until one of ours finishes.
                        ready, blocked = None, True
                while in_flight and in_flight[0].done():
                    reply = in_flight.popleft().result()
                    reply.frames_received = mailbox.received
                    reply.frames_dropped = mailbox.dropped
                    yield reply
        except asyncio.CancelledError:
            code = grpc.StatusCode.CANCELLED
            raise
        finally:
            reader.cancel()
            if ready is not None:
                ready.cancel()
            for task in in_flight:
                task.cancel()
            self._record("StreamPoses", code, start)

    async def GetModelInfo(self, request: Any, context: Any) -> Any:
        start = time.perf_counter()
        info = model_info_to_proto(ModelInfoResponse.model_validate(self.engine.describe()))
        self._record("GetModelInfo", grpc.StatusCode.OK, start)
        return info


class ApiKeyInterceptor(grpc.aio.ServerInterceptor):
    """UNAUTHENTICATED for calls to the pose service without the right ``x-api-key`` metadata (health and
    reflection stay open, as HTTP's health endpoints do)."""

    def __init__(self, key: bytes) -> None:
        self.key = key

    def _allowed(self, metadata: Any) -> bool:
        for item in metadata or ():
            if item.key == API_KEY_METADATA:
                value = (
                    item.value
                    if isinstance(item.value, bytes)
                    else item.value.encode("utf-8", "surrogateescape")
                )
                return hmac.compare_digest(value, self.key)
        return False

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(handler_call_details)
        method = handler_call_details.method or ""
        if handler is None or not method.startswith(f"/{SERVICE_NAME}/"):
            return handler
        if self._allowed(handler_call_details.invocation_metadata):  # type: ignore[attr-defined]
            return handler
        has_key = any(i.key == API_KEY_METADATA for i in handler_call_details.invocation_metadata or ())  # type: ignore[attr-defined]
        message = (
            f"the {API_KEY_METADATA} metadata does not hold a valid API key"
            if has_key
            else f"this server requires an API key in the {API_KEY_METADATA} metadata"
        )

        async def deny(_request: Any, context: Any) -> None:
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

        kwargs = {
            "request_deserializer": handler.request_deserializer,
            "response_serializer": handler.response_serializer,
        }
        if handler.request_streaming and handler.response_streaming:
            return grpc.stream_stream_rpc_method_handler(deny, **kwargs)
        if handler.request_streaming:
            return grpc.stream_unary_rpc_method_handler(deny, **kwargs)
        if handler.response_streaming:
            return grpc.unary_stream_rpc_method_handler(deny, **kwargs)
        return grpc.unary_unary_rpc_method_handler(deny, **kwargs)


class GrpcFrontEnd:
    """The gRPC server with the pose service, health and reflection; start/stop from the event loop."""

    def __init__(self, engine: InferenceEngine, settings: Settings, tls: TlsFiles | None = None) -> None:
        self.engine = engine
        self.settings = settings
        key = settings.api_key_bytes()
        interceptors = [ApiKeyInterceptor(key)] if key is not None else []
        self.server = grpc.aio.server(interceptors=interceptors, options=SERVER_OPTIONS)
        pb_grpc.add_PoseEstimationServicer_to_server(PoseEstimationServicer(engine, settings), self.server)
        self.health = HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        reflection.enable_server_reflection(
            (
                SERVICE_NAME,
                health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
                reflection.SERVICE_NAME,
            ),
            self.server,
        )
        address = f"{settings.grpc_host}:{settings.grpc_port}"
        try:
            if tls is None:
                self.port = self.server.add_insecure_port(address)
            else:
                self.port = self.server.add_secure_port(address, tls.grpc_credentials())
        except RuntimeError as exc:  # grpcio reports a failed bind as RuntimeError
            raise OSError(f"cannot bind the gRPC server to {address}: {exc}") from None
        if self.port == 0:  # older grpcio: 0 instead of an exception
            raise OSError(f"cannot bind the gRPC server to {address}")

    async def start(self) -> None:
        await self.server.start()
        await self.set_serving(self.engine.ready)

    async def set_serving(self, serving: bool) -> None:
        status = (
            health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        )
        for service in ("", SERVICE_NAME):
            await self.health.set(service, status)

    async def stop(self, grace_s: float) -> None:
        """Refuse new calls, let running ones finish for up to ``grace_s`` seconds."""
        await self.health.enter_graceful_shutdown()
        await self.server.stop(grace_s)
