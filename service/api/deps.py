"""FastAPI dependencies: settings, the engine, the API key check and the per-request options.

Options are query parameters, the same for ``/v1/poses`` and ``/v1/poses/depth``. Their values are handed
to the pipeline as :class:`~slprnet.pipeline.estimator.EstimateOptions`, which validates them (ROI order and
finiteness, known class names, ``max_depth``); only what a query string cannot express as a type (six
numbers in ``roi``) is parsed here.
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Query, Request, Security
from fastapi.security import APIKeyHeader

from service.core.engine import InferenceEngine
from service.core.errors import InvalidInput, NotReady, Unauthorized
from service.core.tracks import TRACK_ID_PATTERN
from service.settings import Settings
from slprnet.pipeline.estimator import EstimateOptions
from slprnet.pipeline.types import MAX_PASSES

API_KEY_HEADER = "X-API-Key"

api_key_scheme = APIKeyHeader(
    name=API_KEY_HEADER,
    auto_error=False,
    description="Required when the server runs with SLPRNET_API_KEY set.",
)


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_engine(request: Request) -> InferenceEngine:
    """The engine, when it is ready; else 503 with Retry-After."""
    engine: InferenceEngine | None = request.app.state.engine
    settings: Settings = request.app.state.settings
    if engine is None:
        raise NotReady("no model is loaded", retry_after_s=settings.retry_after_s)
    if not engine.ready:
        raise NotReady(engine.not_ready_reason, settings.retry_after_s)
    return engine


def require_api_key(request: Request, key: Annotated[str | None, Security(api_key_scheme)] = None) -> None:
    """401 unless the ``X-API-Key`` header equals the configured key (constant-time comparison)."""
    expected = get_settings(request).api_key_bytes()
    if expected is None:
        return
    if not key:
        raise Unauthorized(f"this server requires an API key in the {API_KEY_HEADER} header")
    if not hmac.compare_digest(key.encode("utf-8", "surrogateescape"), expected):
        raise Unauthorized(f"the {API_KEY_HEADER} header does not hold a valid API key")


def _split(values: list[str] | None) -> list[str]:
    # Both ?roi=1&roi=2 and ?roi=1,2 are accepted: repeated keys are awkward to type in a shell.
    return [part.strip() for value in values or [] for part in value.split(",") if part.strip()]


def parse_roi(values: list[str] | None) -> list[float] | None:
    """Six numbers ``xmin, ymin, zmin, xmax, ymax, zmax`` (metres), or None when absent."""
    parts = _split(values)
    if not parts:
        return None
    numbers = []
    for part in parts:
        try:
            numbers.append(float(part))
        except ValueError:
            raise InvalidInput(f"roi value {part!r} is not a number") from None
    if len(numbers) != 6:
        raise InvalidInput(
            f"roi needs 6 numbers xmin,ymin,zmin,xmax,ymax,zmax (metres), got {len(numbers)}: {numbers}"
        )
    return numbers


def pose_options(
    roi: Annotated[
        list[str] | None,
        Query(
            description="region of interest in the camera frame, metres: xmin,ymin,zmin,xmax,ymax,zmax "
            "(comma-separated or repeated); points outside are ignored",
            examples=["-0.3,-0.3,0.5,0.3,0.3,1.5"],
        ),
    ] = None,
    classes: Annotated[
        list[str] | None,
        Query(description="report only these class names (comma-separated or repeated; see /v1/models)"),
    ] = None,
    max_instances: Annotated[
        int | None, Query(ge=1, le=10000, description="at most this many detections, best score first")
    ] = None,
    min_score: Annotated[
        float | None, Query(ge=0.0, le=1.0, description="drop detections scoring below this (0..1)")
    ] = None,
    max_depth: Annotated[
        float | None, Query(gt=0.0, le=1e6, description="ignore points farther than this z, metres")
    ] = None,
    icp: Annotated[bool, Query(description="refine the poses with ICP")] = True,
    stop_early: Annotated[
        bool,
        Query(
            description="search the parts in the network's order (least buried first) and stop once "
            "max_instances of them score at least min_score: a pick request's next parts in a fraction of "
            "the time, not necessarily the frame's best; needs max_instances"
        ),
    ] = False,
    frame_id: Annotated[
        str, Query(max_length=256, description="echoed in the response (ROS header.frame_id)")
    ] = "camera",
    passes: Annotated[
        int | None,
        Query(
            ge=1,
            le=MAX_PASSES,
            description="network passes (resamplings of the cloud the network votes on; default: the "
            "server's SLPRNET_POSE_PASSES, 3): 1 halves a tracked pick request's time, but finds fewer "
            "parts of a whole frame",
        ),
    ] = None,
) -> EstimateOptions:
    names = _split(classes)
    return EstimateOptions(
        roi=parse_roi(roi),
        classes=names or None,
        max_instances=max_instances,
        icp=icp,
        frame_id=frame_id,
        max_depth=max_depth,
        min_score=min_score,
        stop_early=stop_early,
        passes=passes,
    )


def track_id_param(
    track_id: Annotated[
        str | None,
        Query(
            pattern=TRACK_ID_PATTERN,
            description="a name for a camera that stays put between requests (1 to 128 letters, digits "
            "and . _ : / @ -): the request starts from the poses of the newest answered request with the "
            "same track_id and refines each part where it was, searching only the parts that moved, "
            "appeared, were uncovered or were carried over for ten requests (the response marks the others "
            "`tracked`); the server keeps the poses of its SLPRNET_REQUEST_TRACKS most recently answered "
            "ids for SLPRNET_REQUEST_TRACK_TTL_S seconds. Leave it out for a camera that moves (on the "
            "arm) or a scene changed between requests beyond a few parts",
            examples=["cell-3/bin-camera"],
        ),
    ] = None,
) -> str | None:
    return track_id


def timeout_param(
    timeout: Annotated[
        float | None,
        Query(
            ge=0.05,
            le=86400,
            description="seconds the client will wait for the answer (its own deadline): the estimate stops "
            "when they have passed and the answer is 504 deadline-exceeded, which a client should not "
            "retry as it is; the server's SLPRNET_REQUEST_TIMEOUT_S (120) bounds it. Under 50 ms no "
            "estimate can finish, so a shorter deadline is refused as bad input",
            examples=[10.0],
        ),
    ] = None,
) -> float | None:
    return timeout
