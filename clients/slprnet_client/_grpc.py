"""gRPC transport (``slprnet.v1.PoseEstimation``) on ``grpc.aio``, with retries; the blocking client
runs it on its own loop.

The messages and stub are generated from the service's own ``.proto`` (:mod:`slprnet_client._proto`).
Health uses the standard ``grpc.health.v1.Health/Check``; its two messages are declared here in a private
descriptor pool (wire-compatible with the standard ones) so that the SDK needs no
``grpcio-health-checking`` and cannot clash with it when both are imported.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import AsyncIterable, AsyncIterator
from typing import Any

import grpc

from slprnet_client._common import MAX_MESSAGE_BYTES, ClientConfig, Endpoint, Prepared, TlsConfig, retrying
from slprnet_client._proto import pose_estimation_pb2 as pb
from slprnet_client._proto import pose_estimation_pb2_grpc as pb_grpc
from slprnet_client.errors import PoseServiceError
from slprnet_client.options import EstimateOptions
from slprnet_client.results import Health, ModelInfo, PoseResult, StreamResult

__all__ = ["GrpcTransport", "proto_options", "request"]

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


# Options that are fields of the request rather than of its ``EstimateOptions`` message.
REQUEST_FIELDS = ("frame_id",)
DEPTH_ENCODINGS = {"npy": pb.DEPTH_ENCODING_NPY, "png": pb.DEPTH_ENCODING_PNG}


def proto_options(options: EstimateOptions) -> Any:
    """The ``EstimateOptions`` message: every option that is set, into the field of its name."""
    msg = pb.EstimateOptions()
    for field in dataclasses.fields(options):
        value = getattr(options, field.name)
        if value is None or field.name in REQUEST_FIELDS:
            continue
        if field.name == "roi":
            lo, hi = value[:3], value[3:]
            msg.roi.CopyFrom(
                pb.Box(min=pb.Vector3(x=lo[0], y=lo[1], z=lo[2]), max=pb.Vector3(x=hi[0], y=hi[1], z=hi[2]))
            )
        elif isinstance(value, tuple):
            getattr(msg, field.name).extend(value)
        else:
            setattr(msg, field.name, value)
    return msg


def request(p: Prepared) -> Any:
    """The ``EstimatePosesRequest`` of a prepared cloud or depth image."""
    msg = pb.EstimatePosesRequest(options=proto_options(p.options), frame_id=p.options.frame_id)
    if p.encoding is None:
        msg.cloud.CopyFrom(pb.PointCloud(data=p.data, point_count=p.n))
    else:
        k = p.intrinsics
        assert k is not None and p.depth is not None
        msg.depth.CopyFrom(
            pb.DepthImage(
                data=p.data,
                encoding=DEPTH_ENCODINGS[p.encoding],
                intrinsics=pb.Intrinsics(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, width=k.width, height=k.height),
                depth_scale=p.depth.scale,
                depth_offset=p.depth.offset,
                depth_invalid=list(p.depth.invalid),
            )
        )
    return msg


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


def _channel(endpoint: Endpoint, tls: TlsConfig) -> Any:
    target = endpoint.host_port
    if endpoint.secure:
        ca, cert, key = tls.pem()
        credentials = grpc.ssl_channel_credentials(
            root_certificates=ca, private_key=key, certificate_chain=cert
        )
        return grpc.aio.secure_channel(target, credentials, options=CHANNEL_OPTIONS)
    return grpc.aio.insecure_channel(target, options=CHANNEL_OPTIONS)


class GrpcTransport:
    """gRPC over one ``grpc.aio`` channel (made on the loop that uses it)."""

    def __init__(self, config: ClientConfig) -> None:
        self.target = config.endpoint.host_port
        self.timeout = config.timeout
        self.policy = config.policy
        self.metadata = ((API_KEY_METADATA, config.api_key),) if config.api_key else ()
        self.channel = _channel(config.endpoint, config.tls)
        self.stub = pb_grpc.PoseEstimationStub(self.channel)
        req, resp = _health_messages()
        self._health = self.channel.unary_unary(
            HEALTH_CHECK, request_serializer=req.SerializeToString, response_deserializer=resp.FromString
        )

    async def close(self) -> None:
        await self.channel.close()

    async def _call(self, method: Any, message: Any, timeout: float | None) -> Any:
        limit = self.timeout if timeout is None else timeout

        async def attempt() -> Any:
            try:
                return await method(message, timeout=limit, metadata=self.metadata)
            except grpc.RpcError as exc:
                raise rpc_error(exc, self.target) from None

        return await retrying(self.policy, attempt)

    async def estimate(self, p: Prepared, timeout: float | None) -> PoseResult:
        return PoseResult.from_proto(await self._call(self.stub.EstimatePoses, request(p), timeout))

    async def overlay(self, request_id: str, timeout: float | None) -> bytes:
        raise ValueError(
            "answers are drawn over HTTP only (GET /v1/requests/{id}/overlay.png): open an http:// client"
        )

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

    async def stream(self, frames: AsyncIterable[Prepared]) -> AsyncIterator[StreamResult]:
        async def requests() -> AsyncIterator[Any]:
            async for p in frames:
                yield request(p)

        call = self.stub.StreamPoses(requests(), metadata=self.metadata)
        try:
            async for reply in call:
                yield _stream_result(reply)
        except grpc.RpcError as exc:
            raise rpc_error(exc, self.target) from None
        finally:
            call.cancel()
