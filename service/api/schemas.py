"""Pydantic models of the HTTP API that only HTTP has: the JSON point cloud body, health, problems.

The response views HTTP shares with gRPC live in :mod:`service.core.views` and are re-exported here, so
the OpenAPI document and the routes name them as before.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from service.core.views import (
    ClassInfo,
    Detection,
    ModelInfoResponse,
    ModelRef,
    PoseResponse,
    Quaternion,
    Refinement,
    Timing,
    Vector3,
)

__all__ = [
    "ClassInfo",
    "Detection",
    "Health",
    "ModelInfoResponse",
    "ModelRef",
    "PointsBody",
    "PoseResponse",
    "Problem",
    "Quaternion",
    "Refinement",
    "Timing",
    "Vector3",
]


class PointsBody(BaseModel):
    """JSON point cloud: camera frame, metres."""

    model_config = ConfigDict(extra="forbid")

    points: list[tuple[float, float, float]] = Field(description="[[x, y, z], ...]")


class Health(BaseModel):
    status: Literal["ok", "ready", "not ready"]
    detail: str | None = None


class Problem(BaseModel):
    """RFC 9457 problem details (``application/problem+json``)."""

    type: str = Field(description="URI identifying the problem type, e.g. urn:slprnet:problem:invalid-input")
    title: str
    status: int
    detail: str = Field(description="what exactly is wrong with this request")
    instance: str | None = Field(default=None, description="the request path")
    request_id: str | None = None
    errors: list[dict[str, object]] | None = Field(
        default=None, description="per-field validation errors (location, message)"
    )
