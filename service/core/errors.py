"""Errors of the service, each with its HTTP status and gRPC code, shared by both front ends.

A :class:`ServiceError` carries a precise ``detail`` meant for the client. The HTTP front end renders it as
RFC 9457 ``application/problem+json`` (``type`` = :attr:`ServiceError.type_uri`), the gRPC front end as
a status with the same detail. Bad input is always a 4xx / INVALID_ARGUMENT-like code; only faults of the
server itself are 500 / INTERNAL.
"""

from __future__ import annotations

from typing import ClassVar

import grpc

PROBLEM_BASE = "urn:slprnet:problem:"


class ServiceError(Exception):
    """Base class; subclasses fix the status, title and problem type."""

    http_status: ClassVar[int] = 500
    grpc_code: ClassVar[grpc.StatusCode] = grpc.StatusCode.INTERNAL
    title: ClassVar[str] = "Internal server error"
    slug: ClassVar[str] = "internal"

    def __init__(self, detail: str) -> None:
        super().__init__(detail)
        self.detail = detail

    @property
    def type_uri(self) -> str:
        return PROBLEM_BASE + self.slug

    def headers(self) -> dict[str, str]:
        """Extra HTTP response headers."""
        return {}


class BadRequest(ServiceError):
    """The body cannot be decoded (truncated, malformed, not the declared format)."""

    http_status = 400
    grpc_code = grpc.StatusCode.INVALID_ARGUMENT
    title = "Malformed request body"
    slug = "malformed-body"


class Unauthorized(ServiceError):
    """The API key is missing or wrong."""

    http_status = 401
    grpc_code = grpc.StatusCode.UNAUTHENTICATED
    title = "Missing or invalid API key"
    slug = "unauthorized"

    def headers(self) -> dict[str, str]:
        return {"WWW-Authenticate": 'ApiKey header="X-API-Key"'}


class NotFound(ServiceError):
    http_status = 404
    grpc_code = grpc.StatusCode.NOT_FOUND
    title = "Not found"
    slug = "not-found"


class MethodNotAllowed(ServiceError):
    http_status = 405
    grpc_code = grpc.StatusCode.UNIMPLEMENTED
    title = "Method not allowed"
    slug = "method-not-allowed"


class PayloadTooLarge(ServiceError):
    """The body, the cloud or the image exceeds a configured limit."""

    http_status = 413
    grpc_code = grpc.StatusCode.RESOURCE_EXHAUSTED
    title = "Payload too large"
    slug = "payload-too-large"


class UnsupportedMediaType(ServiceError):
    http_status = 415
    grpc_code = grpc.StatusCode.INVALID_ARGUMENT
    title = "Unsupported media type"
    slug = "unsupported-media-type"


class InvalidInput(ServiceError):
    """Decodable input that the pipeline cannot use (shape, dtype, too few points, bad options...)."""

    http_status = 422
    grpc_code = grpc.StatusCode.INVALID_ARGUMENT
    title = "Invalid input"
    slug = "invalid-input"


class TimedOut(ServiceError):
    """The request's deadline passed (the client's ``timeout`` / gRPC deadline, or the server's
    ``request_timeout_s``): its estimate stopped where it was. Not retried blindly: the same request would
    need the same time again."""

    http_status = 504
    grpc_code = grpc.StatusCode.DEADLINE_EXCEEDED
    title = "Deadline exceeded"
    slug = "deadline-exceeded"


class Unavailable(ServiceError):
    """Temporarily unable to serve; the client should retry after :attr:`retry_after_s` seconds."""

    http_status = 503
    grpc_code = grpc.StatusCode.UNAVAILABLE
    title = "Service unavailable"
    slug = "unavailable"

    def __init__(self, detail: str, retry_after_s: int = 1) -> None:
        super().__init__(detail)
        self.retry_after_s = int(retry_after_s)

    def headers(self) -> dict[str, str]:
        return {"Retry-After": str(self.retry_after_s)}


class NotReady(Unavailable):
    """The model is not loaded or not warmed up yet, or the service is shutting down."""

    title = "Not ready"
    slug = "not-ready"


class Overloaded(Unavailable):
    """Every worker is busy and the admission queue is full (or the request waited too long)."""

    grpc_code = grpc.StatusCode.RESOURCE_EXHAUSTED
    title = "Overloaded"
    slug = "overloaded"
