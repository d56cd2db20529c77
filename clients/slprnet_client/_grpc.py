"""gRPC transport (``slprnet.v1.PoseEstimation``), blocking and ``grpc.aio``, with retries.

The messages and stub are generated from the service's own ``.proto`` (:mod:`slprnet_client._proto`).
Health uses the standard ``grpc.health.v1.Health/Check``; its two messages are declared here in a private
descriptor pool (wire-compatible with the standard ones) so that the SDK needs no
``grpcio-health-checking`` and cannot clash with it when both are imported.
"""

from __future__ import annotations

import asyncio
import functools
import time
from collections.abc import AsyncIterable, AsyncIterator, Iterable, Iterator
from typing import Any

import grpc

from slprnet_client._common import MAX_MESSAGE_BYTES, Endpoint, EstimateOptions, Intrinsics, RetryPolicy
from slprnet_client._proto import pose_estimation_pb2 as pb
from slprnet_client._proto import pose_estimation_pb2_grpc as pb_grpc
from slprnet_client.errors import RETRYABLE_GRPC, PoseServiceError
from slprnet_client.results import Health, ModelInfo, PoseResult, StreamResult

__all__ = ["AsyncGrpcTransport", "GrpcTransport", "cloud_request", "depth_request"]

API_KEY_METADATA = "x-api-key"
SERVICE_NAME = "slprnet.v1.PoseEstimation"
HEALTH_CHECK = "/grpc.health.v1.Health/Check"
CHANNEL_OPTIONS = [
    ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
    ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
]


@functools.cache
def _health_messages() -> tuple[Any, Any]:
    """``HealthCheckRequest`` and ``HealthCheckResponse`` classes (grpc/health/v1/health.proto layout)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    F = descriptor_pb2.FieldDescriptorProto
    fd = descriptor_pb2.FileDescriptorProto(
        name="slprnet_client/grpc_health_v1.proto", package="grpc.health.v1", syntax="proto3"
    )
    request = fd.message_type.add(name="HealthCheckRequest")
    request.field.add(name="service", number=1, type=F.TYPE_STRING, label=F.LABEL_OPTIONAL)
    response = fd.message_type.add(name="HealthCheckResponse")
    status = response.enum_type.add(name="ServingStatus")
    for number, name in enumerate(("UNKNOWN", "SERVING", "NOT_SERVING", "SERVICE_UNKNOWN")):
        status.value.add(name=name, number=number)
    response.field.add(
        name="status",
        number=1,
        type=F.TYPE_ENUM,
        type_name=".grpc.health.v1.HealthCheckResponse.ServingStatus",
        label=F.LABEL_OPTIONAL,
    )
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    return (
        message_factory.GetMessageClass(pool.FindMessageTypeByName("grpc.health.v1.HealthCheckRequest")),
        message_factory.GetMessageClass(pool.FindMessageTypeByName("grpc.health.v1.HealthCheckResponse")),
    )


SERVING = 1


def _proto_options(options: EstimateOptions) -> Any:
    msg = pb.EstimateOptions()
    if options.roi is not None:
        lo, hi = options.roi[:3], options.roi[3:]
        msg.roi.CopyFrom(
            pb.Box(min=pb.Vector3(x=lo[0], y=lo[1], z=lo[2]), max=pb.Vector3(x=hi[0], y=hi[1], z=hi[2]))
        )
    if options.classes is not None:
        msg.classes.extend(options.classes)
    if options.max_instances is not None:
        msg.max_instances = options.max_instances
    if options.icp is not None:
        msg.icp = options.icp
    if options.max_depth is not None:
        msg.max_depth = options.max_depth
    if options.min_score is not None:
        msg.min_score = options.min_score
    msg.stop_early = options.stop_early
    if options.track is not None:
        msg.track = options.track
    if options.track_id is not None:
        msg.track_id = options.track_id
    if options.passes is not None:
        msg.passes = options.passes
    return msg


def cloud_request(data: bytes, n: int, options: EstimateOptions) -> Any:
    """An ``EstimatePosesRequest`` carrying a packed float32 cloud of ``n`` points."""
    return pb.EstimatePosesRequest(
        cloud=pb.PointCloud(data=data, point_count=n),
        options=_proto_options(options),
        frame_id=options.frame_id,
    )


def depth_request(data: bytes, k: Intrinsics, depth_scale: float, options: EstimateOptions) -> Any:
    """An ``EstimatePosesRequest`` carrying an ``.npy`` depth image."""
    return pb.EstimatePosesRequest(
        depth=pb.DepthImage(
            data=data,
            encoding=pb.DEPTH_ENCODING_NPY,
            intrinsics=pb.Intrinsics(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, width=k.width, height=k.height),
            depth_scale=depth_scale,
        ),
        options=_proto_options(options),
        frame_id=options.frame_id,
    )


def _trailer(metadata: Any, key: str) -> str | None:
    for item in metadata or ():
        k, v = (item.key, item.value) if hasattr(item, "key") else item
        if k == key:
            return v.decode("latin-1") if isinstance(v, bytes) else str(v)
    return None


def rpc_error(exc: grpc.RpcError, target: str) -> PoseServiceError:
    """The :class:`PoseServiceError` of a failed call."""
    code = exc.code() if hasattr(exc, "code") else grpc.StatusCode.UNKNOWN
    details = exc.details() if hasattr(exc, "details") else str(exc)
    trailers = exc.trailing_metadata() if hasattr(exc, "trailing_metadata") else None
    retry_after = None
    value = _trailer(trailers, "retry-after")
    if value is not None:
        try:
            retry_after = max(0.0, float(value))
        except ValueError:
            retry_after = None
    name = code.name if code is not None else "UNKNOWN"
    detail = details or name
    if name == "UNAVAILABLE" and retry_after is None:
        detail = f"{detail} (server {target})"
    return PoseServiceError(detail, code=name, retry_after=retry_after)


_CODE_NAMES = {code.value[0]: code.name for code in grpc.StatusCode}


def _stream_result(reply: Any) -> StreamResult:
    which = reply.WhichOneof("outcome")
    result = PoseResult.from_proto(reply.result) if which == "result" else None
    error = None
    if which == "error":
        name = _CODE_NAMES.get(reply.error.code, str(reply.error.code))
        error = PoseServiceError(reply.error.message, code=name)
    return StreamResult(
        frame_id=reply.frame_id,
        frame_index=int(reply.frame_index),
        frames_received=int(reply.frames_received),
        frames_dropped=int(reply.frames_dropped),
        result=result,
        error=error,
    )


def _channel(endpoint: Endpoint, aio: bool) -> Any:
    target = endpoint.host_port
    module = grpc.aio if aio else grpc
    if endpoint.secure:
        return module.secure_channel(target, grpc.ssl_channel_credentials(), options=CHANNEL_OPTIONS)
    return module.insecure_channel(target, options=CHANNEL_OPTIONS)


def _retryable(error: PoseServiceError) -> bool:
    return error.code in RETRYABLE_GRPC and error.retryable


class GrpcTransport:
    """Blocking gRPC transport over one channel."""

    def __init__(
        self, endpoint: Endpoint, api_key: str | None, timeout: float, policy: RetryPolicy, user_agent: str
    ) -> None:
        self.target = endpoint.host_port
        self.timeout = timeout
        self.policy = policy
        self.metadata = ((API_KEY_METADATA, api_key),) if api_key else ()
        self.channel = _channel(endpoint, aio=False)
        self.stub = pb_grpc.PoseEstimationStub(self.channel)
        req, resp = _health_messages()
        self._health = self.channel.unary_unary(
            HEALTH_CHECK, request_serializer=req.SerializeToString, response_deserializer=resp.FromString
        )

    def close(self) -> None:
        self.channel.close()

    def _call(self, method: Any, request: Any, timeout: float | None) -> Any:
        limit = self.timeout if timeout is None else timeout
        attempts = self.policy.retries + 1
        for attempt in range(attempts):
            try:
                return method(request, timeout=limit, metadata=self.metadata)
            except grpc.RpcError as exc:
                error = rpc_error(exc, self.target)
            if not _retryable(error) or attempt + 1 >= attempts:
                raise error.with_attempts(attempt + 1)
            time.sleep(self.policy.delay(attempt, error.retry_after))
        raise AssertionError("unreachable")

    def estimate_cloud(
        self, data: bytes, n: int, options: EstimateOptions, timeout: float | None
    ) -> PoseResult:
        return PoseResult.from_proto(
            self._call(self.stub.EstimatePoses, cloud_request(data, n, options), timeout)
        )

    def estimate_depth(
        self, data: bytes, k: Intrinsics, depth_scale: float, options: EstimateOptions, timeout: float | None
    ) -> PoseResult:
        request = depth_request(data, k, depth_scale, options)
        return PoseResult.from_proto(self._call(self.stub.EstimatePoses, request, timeout))

    def model_info(self, timeout: float | None) -> ModelInfo:
        return ModelInfo.from_proto(self._call(self.stub.GetModelInfo, pb.GetModelInfoRequest(), timeout))

    def health(self, timeout: float | None) -> Health:
        req, _ = _health_messages()
        try:
            reply = self._health(
                req(service=SERVICE_NAME), timeout=self.timeout if timeout is None else timeout
            )
        except grpc.RpcError as exc:
            error = rpc_error(exc, self.target)
            return Health(live=error.code != "UNAVAILABLE", ready=False, detail=str(error))
        if reply.status == SERVING:
            return Health(live=True, ready=True)
        return Health(live=True, ready=False, detail=f"health status {reply.status} (not serving)")

    def stream(self, requests: Iterable[Any]) -> Iterator[StreamResult]:
        call = self.stub.StreamPoses(iter(requests), metadata=self.metadata)
        try:
            for reply in call:
                yield _stream_result(reply)
        except grpc.RpcError as exc:
            raise rpc_error(exc, self.target) from None
        finally:
            call.cancel()


class AsyncGrpcTransport:
    """The same over ``grpc.aio``."""

    def __init__(
        self, endpoint: Endpoint, api_key: str | None, timeout: float, policy: RetryPolicy, user_agent: str
    ) -> None:
        self.target = endpoint.host_port
        self.timeout = timeout
        self.policy = policy
        self.metadata = ((API_KEY_METADATA, api_key),) if api_key else ()
        self.channel = _channel(endpoint, aio=True)
        self.stub = pb_grpc.PoseEstimationStub(self.channel)
        req, resp = _health_messages()
        self._health = self.channel.unary_unary(
            HEALTH_CHECK, request_serializer=req.SerializeToString, response_deserializer=resp.FromString
        )

    async def close(self) -> None:
        await self.channel.close()

    async def _call(self, method: Any, request: Any, timeout: float | None) -> Any:
        limit = self.timeout if timeout is None else timeout
        attempts = self.policy.retries + 1
        for attempt in range(attempts):
            try:
                return await method(request, timeout=limit, metadata=self.metadata)
            except grpc.RpcError as exc:
                error = rpc_error(exc, self.target)
            if not _retryable(error) or attempt + 1 >= attempts:
                raise error.with_attempts(attempt + 1)
            await asyncio.sleep(self.policy.delay(attempt, error.retry_after))
        raise AssertionError("unreachable")

    async def estimate_cloud(
        self, data: bytes, n: int, options: EstimateOptions, timeout: float | None
    ) -> PoseResult:
        reply = await self._call(self.stub.EstimatePoses, cloud_request(data, n, options), timeout)
        return PoseResult.from_proto(reply)

    async def estimate_depth(
        self, data: bytes, k: Intrinsics, depth_scale: float, options: EstimateOptions, timeout: float | None
    ) -> PoseResult:
        reply = await self._call(
            self.stub.EstimatePoses, depth_request(data, k, depth_scale, options), timeout
        )
        return PoseResult.from_proto(reply)

    async def model_info(self, timeout: float | None) -> ModelInfo:
        return ModelInfo.from_proto(
            await self._call(self.stub.GetModelInfo, pb.GetModelInfoRequest(), timeout)
        )

    async def health(self, timeout: float | None) -> Health:
        req, _ = _health_messages()
        try:
            reply = await self._health(
                req(service=SERVICE_NAME), timeout=self.timeout if timeout is None else timeout
            )
        except grpc.RpcError as exc:
            error = rpc_error(exc, self.target)
            return Health(live=error.code != "UNAVAILABLE", ready=False, detail=str(error))
        if reply.status == SERVING:
            return Health(live=True, ready=True)
        return Health(live=True, ready=False, detail=f"health status {reply.status} (not serving)")

    async def stream(self, requests: AsyncIterable[Any]) -> AsyncIterator[StreamResult]:
        call = self.stub.StreamPoses(requests.__aiter__(), metadata=self.metadata)
        try:
            async for reply in call:
                yield _stream_result(reply)
        except grpc.RpcError as exc:
            raise rpc_error(exc, self.target) from None
        finally:
            call.cancel()
