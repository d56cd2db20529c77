"""``POST /v1/poses`` (a point cloud) and ``POST /v1/poses/depth`` (a depth image).

The body's Content-Type selects its decoder (:mod:`service.core.decoding`); decoding runs in a worker
thread, the estimate in the engine's admission-controlled pool, so the event loop only moves bytes.
"""

from __future__ import annotations

import math
import time
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi import Path as PathParam
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from service.api.deps import (
    get_engine,
    get_settings,
    pose_options,
    require_api_key,
    timeout_param,
    track_id_param,
)
from service.api.errors import problem_responses, request_id_of
from service.api.schemas import PointsBody, PoseResponse
from service.core import decoding
from service.core.depth_request import Intrinsics, depth_encoding
from service.core.engine import InferenceEngine
from service.core.errors import BadRequest, InvalidInput, NotFound, ServiceError, UnsupportedMediaType
from service.settings import Settings
from slprnet.pipeline.estimator import EstimateOptions

router = APIRouter(tags=["poses"], dependencies=[Depends(require_api_key)])

_BINARY = {"schema": {"type": "string", "format": "binary"}}

CLOUD_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "description": "A point cloud in the camera frame (metres), in one of these encodings. NaN / Inf "
        "points are dropped; at least 32 finite points are needed.",
        "content": {
            "application/octet-stream": {
                **_BINARY,
                "description": "packed little-endian float32 x, y, z (12 bytes per point)",
            },
            "application/x-npy": {**_BINARY, "description": "NumPy .npy of shape (N, 3), float (no pickle)"},
            "application/x-ply": {**_BINARY, "description": "PLY (ascii or binary), vertex x, y, z"},
            "application/x-pcd": {**_BINARY, "description": "PCD v0.7 (DATA ascii or binary), fields x y z"},
            "application/json": {"schema": {"$ref": "#/components/schemas/PointsBody"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "file": {
                            "type": "string",
                            "format": "binary",
                            "description": "a .ply, .pcd, .npy, .json or raw .bin file",
                        }
                    },
                    "required": ["file"],
                }
            },
        },
    }
}

_INTRINSIC_FIELDS = {
    "fx": {"type": "number", "description": "focal length x, pixels"},
    "fy": {"type": "number", "description": "focal length y, pixels"},
    "cx": {"type": "number", "description": "principal point x, pixels"},
    "cy": {"type": "number", "description": "principal point y, pixels"},
    "depth_scale": {"type": "number", "description": "metres per depth unit (0.001 for millimetres)"},
    "depth_offset": {
        "type": "number",
        "description": "metres added to every value: z = depth_offset + depth_scale * value (default 0)",
    },
    "depth_invalid": {
        "type": "string",
        "description": "comma-separated raw values meaning no measurement, e.g. 0,65535 (default 0)",
    },
    "width": {"type": "integer", "description": "image width, pixels (checked against the image)"},
    "height": {"type": "integer", "description": "image height, pixels (checked against the image)"},
}

DEPTH_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "description": "A depth image in depth units (z = depth_offset + depth_scale * value; the "
        "depth_invalid values, 0 by default, = no measurement); intrinsics and the encoding as query "
        "parameters, or as form fields of a multipart upload.",
        "content": {
            "image/png": {**_BINARY, "description": "single-channel 16-bit PNG"},
            "application/x-npy": {**_BINARY, "description": "NumPy .npy of shape (H, W), uint16 or float"},
            "application/octet-stream": {
                **_BINARY,
                "description": "raw little-endian uint16, row-major (width and height required)",
            },
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "properties": {
                        "file": {
                            "type": "string",
                            "format": "binary",
                            "description": "a .png or .npy depth image",
                        },
                        **_INTRINSIC_FIELDS,
                    },
                    "required": ["file"],
                }
            },
        },
    }
}

ERRORS = problem_responses(400, 401, 413, 415, 422, 503, 504)
# An answer's request id names it again, and its picture, for a while (service.core.overlays): OpenAPI
# links, so generated clients and stateful fuzzers can follow them.
ANSWER_LINKS: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "Successful Response",
        "links": {
            name: {"operationId": operation, "parameters": {"request_id": "$response.body#/request_id"}}
            for name, operation in (
                ("RecentAnswer", "recent_answer_v1_requests__request_id__get"),
                ("AnswerOverlay", "request_overlay_v1_requests__request_id__overlay_png_get"),
            )
        },
    }
}


def decode_json_points(data: bytes) -> np.ndarray:
    """``{"points": [[x, y, z], ...]}`` -> (N, 3) float64.

    Raises:
        BadRequest: not JSON.
        InvalidInput: JSON of another shape (the message names the first offending places).
    """
    if not data:
        raise BadRequest('empty JSON body: expected {"points": [[x, y, z], ...]}')
    try:
        body = PointsBody.model_validate_json(data)
    except ValidationError as exc:
        errors = exc.errors()
        if any(e["type"] == "json_invalid" for e in errors):
            raise BadRequest(f"body is not valid JSON: {errors[0]['msg']}") from None
        where = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'body'}: {e['msg']}" for e in errors[:3])
        raise InvalidInput(f'expected {{"points": [[x, y, z], ...]}}: {where}') from None
    return np.asarray(body.points, dtype=np.float64).reshape(-1, 3)


def _decode_cloud(data: bytes, fmt: str, max_points: int) -> np.ndarray:
    if fmt == "json":
        return decode_json_points(data)
    return decoding.decode_cloud(data, fmt, max_points)


async def _read_upload(request: Request) -> tuple[bytes, str | None, str, dict[str, str]]:
    """The single file part of a multipart body: (data, filename, content type, other fields)."""
    try:
        form = await request.form(max_files=1, max_fields=16)
    except (ServiceError, ClientDisconnect):
        raise  # body over the limit, client gone: handled as such
    except StarletteHTTPException as exc:  # Starlette's wrapper of python-multipart's parse errors
        raise BadRequest(f"cannot parse the multipart/form-data body: {exc.detail}") from None
    except Exception as exc:  # python-multipart's own errors on bodies Starlette does not pre-check
        raise BadRequest(f"cannot parse the multipart/form-data body: {exc}") from None
    upload = form.get("file")
    if not isinstance(upload, UploadFile):
        raise BadRequest("multipart/form-data body must carry the data in a file part named 'file'")
    data = await upload.read()
    fields = {k: v for k, v in form.items() if isinstance(v, str)}
    return data, upload.filename, upload.content_type or "", fields


@router.post(
    "/v1/poses",
    response_model=PoseResponse,
    responses={**ANSWER_LINKS, **ERRORS},
    summary="Poses of the instances in a point cloud",
    openapi_extra=CLOUD_BODY,
)
async def estimate_poses(
    request: Request,
    options: Annotated[EstimateOptions, Depends(pose_options)],
    track_id: Annotated[str | None, Depends(track_id_param)],
    timeout: Annotated[float | None, Depends(timeout_param)],
    engine: Annotated[InferenceEngine, Depends(get_engine)],
    settings: Annotated[Settings, Depends(get_settings)],
) -> PoseResponse:
    mt = decoding.media_type(request.headers.get("content-type"))
    if mt == "multipart/form-data":
        data, filename, part_type, _ = await _read_upload(request)
        fmt = decoding.cloud_format(part_type) if part_type not in ("", "application/octet-stream") else None
        fmt = fmt or decoding.sniff_cloud_format(data, filename)
        if fmt is None:
            raise UnsupportedMediaType(
                f"cannot tell the format of the uploaded file {filename!r}: name it .ply, .pcd, .npy, .json "
                "or .bin (raw float32), or give the part a content type"
            )
    else:
        fmt = decoding.cloud_format(mt)
        if fmt is None:
            raise UnsupportedMediaType(
                f"Content-Type {mt or '(none)'!r} is not a point cloud encoding; use "
                "application/octet-stream (float32 xyz), application/x-npy, application/x-ply, "
                "application/x-pcd, application/json or multipart/form-data"
            )
        data = await request.body()
    start = time.perf_counter()
    points = await run_in_threadpool(_decode_cloud, data, fmt, settings.max_points)
    decode_ms = (time.perf_counter() - start) * 1000.0
    result = await engine.estimate_cloud_async(
        points, options, decode_ms=decode_ms, track_id=track_id, timeout_s=timeout
    )
    request_id = request_id_of(request) or ""
    engine.recent.keep_cloud(request_id, points, result)
    return PoseResponse.from_result(result, engine.model_info, request_id)


def _field(name: str, query: float | None, fields: dict[str, str]) -> float | None:
    """A number from the query string, else from the multipart form fields, else None."""
    if query is not None:
        return query
    if name not in fields:
        return None
    try:
        return float(fields[name])
    except ValueError:
        raise InvalidInput(f"form field {name}={fields[name]!r} is not a number") from None


def _required(name: str, query: float | None, fields: dict[str, str]) -> float:
    value = _field(name, query, fields)
    if value is None:
        raise InvalidInput(f"{name} is required: pass it as a query parameter (or a multipart form field)")
    return value


def _invalid_values(text: str | None) -> list[float]:
    """``depth_invalid``'s comma-separated numbers (none given: the default)."""
    if text is None or not text.strip():
        return []
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise InvalidInput(f"depth_invalid={text!r} is not a comma-separated list of numbers") from None


def _pixels(name: str, query: int | None, fields: dict[str, str]) -> int:
    """An optional image size (0 = not stated)."""
    value = _field(name, None if query is None else float(query), fields)
    if value is None:
        return 0
    if not math.isfinite(value) or value != int(value) or value < 1:
        raise InvalidInput(f"{name} must be a positive whole number of pixels, got {value:g}")
    return int(value)


@router.post(
    "/v1/poses/depth",
    response_model=PoseResponse,
    responses={**ANSWER_LINKS, **ERRORS},
    summary="Poses of the instances in a depth image",
    openapi_extra=DEPTH_BODY,
)
async def estimate_poses_depth(
    request: Request,
    options: Annotated[EstimateOptions, Depends(pose_options)],
    track_id: Annotated[str | None, Depends(track_id_param)],
    timeout: Annotated[float | None, Depends(timeout_param)],
    engine: Annotated[InferenceEngine, Depends(get_engine)],
    settings: Annotated[Settings, Depends(get_settings)],
    fx: Annotated[float | None, Query(description="focal length x, pixels")] = None,
    fy: Annotated[float | None, Query(description="focal length y, pixels")] = None,
    cx: Annotated[float | None, Query(description="principal point x, pixels")] = None,
    cy: Annotated[float | None, Query(description="principal point y, pixels")] = None,
    depth_scale: Annotated[
        float | None, Query(description="metres per depth unit, e.g. 0.001 for millimetres")
    ] = None,
    depth_offset: Annotated[
        float | None,
        Query(description="metres added to every value: z = depth_offset + depth_scale * value (default 0)"),
    ] = None,
    depth_invalid: Annotated[
        str | None,
        Query(
            description="comma-separated raw values that mean no measurement, e.g. 0,65535 (default 0; "
            "NaN always means none)",
            pattern=r"^\s*-?[0-9.eE+-]+(\s*,\s*-?[0-9.eE+-]+)*\s*$",
        ),
    ] = None,
    width: Annotated[int | None, Query(description="image width, pixels (checked against the image)")] = None,
    height: Annotated[
        int | None, Query(description="image height, pixels (checked against the image)")
    ] = None,
) -> PoseResponse:
    mt = decoding.media_type(request.headers.get("content-type"))
    fields: dict[str, str] = {}
    if mt == "multipart/form-data":
        data, filename, part_type, fields = await _read_upload(request)
        fmt = decoding.depth_format(part_type)
        if fmt is None and filename:
            ext = filename.rsplit(".", 1)[-1].lower()
            fmt = {"png": "png", "npy": "npy", "raw": "raw16"}.get(ext)
        if fmt is None:
            fmt = "png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "npy" if data[:6] == b"\x93NUMPY" else None
        if fmt is None:
            raise UnsupportedMediaType(
                f"the uploaded file {filename!r} is neither a PNG nor a .npy depth image"
            )
    else:
        fmt = decoding.depth_format(mt) or ("raw16" if mt == "application/octet-stream" else None)
        if fmt is None:
            raise UnsupportedMediaType(
                f"Content-Type {mt or '(none)'!r} is not a depth image encoding; use image/png (16-bit), "
                "application/x-npy, application/octet-stream (raw uint16 with width and height) or "
                "multipart/form-data"
            )
        data = await request.body()
    k = Intrinsics(
        fx=_required("fx", fx, fields),
        fy=_required("fy", fy, fields),
        cx=_required("cx", cx, fields),
        cy=_required("cy", cy, fields),
        width=_pixels("width", width, fields),
        height=_pixels("height", height, fields),
    )
    encoding = depth_encoding(
        _required("depth_scale", depth_scale, fields),
        _field("depth_offset", depth_offset, fields) or 0.0,
        _invalid_values(depth_invalid if depth_invalid is not None else fields.get("depth_invalid")),
    )
    start = time.perf_counter()
    depth = await run_in_threadpool(decoding.decode_depth, data, fmt, settings.max_points, k.width, k.height)
    decode_ms = (time.perf_counter() - start) * 1000.0
    result = await engine.estimate_depth_async(
        depth, k, encoding, options, decode_ms=decode_ms, track_id=track_id, timeout_s=timeout
    )
    request_id = request_id_of(request) or ""
    engine.recent.keep_depth(request_id, depth, k.camera(depth), encoding, result)
    return PoseResponse.from_result(result, engine.model_info, request_id)


REQUEST_ID = PathParam(pattern=r"^[A-Za-z0-9._:\-]{1,128}$", description="the answer's X-Request-ID")


def _not_kept(request_id: str, engine: InferenceEngine) -> NotFound:
    return NotFound(
        f"no recent answer {request_id!r}: the server keeps its last {engine.recent.capacity} "
        "(SLPRNET_OVERLAY_REQUESTS)"
    )


@router.get(
    "/v1/requests/{request_id}",
    response_model=PoseResponse,
    responses=problem_responses(401, 404, 422),
    summary="A recent answer, again",
    description="One of the server's last answers (SLPRNET_OVERLAY_REQUESTS) to POST /v1/poses or "
    "/v1/poses/depth, by its X-Request-ID: what the viewer (GET /viewer) shows beside its picture.",
)
async def recent_answer(
    request_id: Annotated[str, REQUEST_ID],
    engine: Annotated[InferenceEngine, Depends(get_engine)],
) -> PoseResponse:
    result = engine.recent.result(request_id)
    if result is None:
        raise _not_kept(request_id, engine)
    return PoseResponse.from_result(result, engine.model_info, request_id)


@router.get(
    "/v1/requests/{request_id}/overlay.png",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {}}, "description": "the answer drawn over its frame"},
        **problem_responses(401, 404, 422),
    },
    summary="A picture of a recent answer",
    description="The depth frame of one of the server's last answers (SLPRNET_OVERLAY_REQUESTS, 16) to "
    "POST /v1/poses or /v1/poses/depth, named by its X-Request-ID, with each detection's outline, axes, "
    "class and score; a cloud is drawn through a pinhole view that frames it.",
)
async def request_overlay(
    request_id: Annotated[str, REQUEST_ID],
    engine: Annotated[InferenceEngine, Depends(get_engine)],
) -> Response:
    png = await run_in_threadpool(engine.recent.overlay, request_id)
    if png is None:
        raise _not_kept(request_id, engine)
    return Response(png, media_type="image/png")
