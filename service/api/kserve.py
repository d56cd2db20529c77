"""The KServe Open Inference Protocol (v2) over HTTP, on the same inference core as ``/v1/poses``.

Platforms that host many models (KServe, Seldon, Triton-style gateways) speak it: ``GET /v2`` (server
metadata), ``GET /v2/models/{name}`` (model metadata), ``GET /v2/models/{name}/ready``, and ``POST
/v2/models/{name}/infer`` with one input tensor ``points`` (FP32, shape ``[N, 3]``, camera frame, metres)
and the request options of ``/v1/poses`` as the request's ``parameters`` (the pipeline's
:class:`~slprnet.pipeline.types.EstimateOptions` fields, validated by it). The detections come back as
tensors of one row per detection, best score first: ``class_name`` (BYTES), ``score``, ``visibility`` (FP32
``[M]``), ``position`` (FP32 ``[M, 3]``), ``orientation`` (FP32 ``[M, 4]``, quaternion x y z w) and
``pose`` (FP32 ``[M, 4, 4]``, ``T_camera_object``). Errors are the protocol's ``{"error": "..."}`` with the
status the v1 API would give. The health aliases are in :mod:`service.api.health`.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Depends, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model
from starlette.concurrency import run_in_threadpool

from service.api.deps import get_settings, require_api_key
from service.api.errors import problem_responses
from service.core.engine import InferenceEngine
from service.core.errors import BadRequest, InvalidInput, NotFound, NotReady, ServiceError
from service.core.views import Detection
from service.settings import Settings
from slprnet import __version__
from slprnet.pipeline.types import EstimateOptions

router = APIRouter(tags=["kserve-v2"])

INPUT = "points"
# Name, datatype and shape of each output tensor (-1: one row per detection).
OUTPUTS: dict[str, tuple[str, list[int]]] = {
    "class_name": ("BYTES", [-1]),
    "score": ("FP32", [-1]),
    "visibility": ("FP32", [-1]),
    "position": ("FP32", [-1, 3]),
    "orientation": ("FP32", [-1, 4]),
    "pose": ("FP32", [-1, 4, 4]),
}
# The request options a v2 request may pass: the pipeline's own, less what the server keeps for itself;
# their types are the dataclass's, so the parameters follow the one options contract.
PARAMETERS = tuple(f.name for f in dataclasses.fields(EstimateOptions) if f.name != "priors")
_HINTS = typing.get_type_hints(EstimateOptions)
_Parameters = create_model(  # type: ignore[call-overload]
    "V2Parameters",
    __config__=ConfigDict(extra="forbid"),
    **{
        f.name: (_HINTS[f.name], f.default)
        for f in dataclasses.fields(EstimateOptions)
        if f.name in PARAMETERS
    },
)


class TensorMetadata(BaseModel):
    name: str
    datatype: str
    shape: list[int]


class ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[TensorMetadata]
    outputs: list[TensorMetadata]


class ServerMetadata(BaseModel):
    name: str
    version: str
    extensions: list[str]


class InferInput(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    data: list[Any]
    parameters: dict[str, Any] | None = None


class InferRequest(BaseModel):
    id: str | None = Field(default=None, max_length=256)
    parameters: dict[str, Any] | None = None
    inputs: list[InferInput] = Field(min_length=1)
    outputs: list[dict[str, Any]] | None = None


class InferOutput(BaseModel):
    name: str
    datatype: str
    shape: list[int]
    data: list[Any]


class InferResponse(BaseModel):
    model_name: str
    model_version: str
    id: str | None = None
    outputs: list[InferOutput]


class V2Error(BaseModel):
    error: str


# The protocol's error body, except a missing API key (the server's one 401 problem for every route).
ERRORS: dict[int | str, dict[str, Any]] = {
    **problem_responses(401),
    **{
        status: {"model": V2Error, "description": text}
        for status, text in ((400, "bad request"), (404, "no such model"), (503, "not ready"))
    },
}


def _error(exc: ServiceError) -> JSONResponse:
    return JSONResponse({"error": exc.detail}, status_code=exc.http_status, headers=exc.headers())


def _engine(request: Request, model_name: str) -> InferenceEngine:
    """The engine serving ``model_name``; NotFound for another name, NotReady before the warm-up."""
    engine: InferenceEngine | None = request.app.state.engine
    retry = request.app.state.settings.retry_after_s
    if engine is None:
        raise NotReady("no model is loaded", retry_after_s=retry)
    name = engine.model_info.name
    if model_name != name:
        raise NotFound(f"no model {model_name!r}: this server serves {name!r}")
    return engine


def _points(inputs: list[InferInput]) -> np.ndarray:
    by_name = {i.name: i for i in inputs}
    if set(by_name) != {INPUT} or len(inputs) != 1:
        raise BadRequest(f"inputs must be one tensor named {INPUT!r}, got {[i.name for i in inputs]}")
    tensor = by_name[INPUT]
    if tensor.datatype != "FP32":
        raise BadRequest(f"input {INPUT!r} must be FP32, got {tensor.datatype}")
    if len(tensor.shape) != 2 or tensor.shape[1] != 3 or tensor.shape[0] < 1:
        raise BadRequest(f"input {INPUT!r} must have shape [N, 3] with N >= 1, got {tensor.shape}")
    try:
        flat = np.asarray(tensor.data, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise BadRequest(f"input {INPUT!r} data must be numbers (flat or nested)") from None
    if flat.size != tensor.shape[0] * 3:
        raise BadRequest(f"input {INPUT!r} holds {flat.size} numbers for shape {tensor.shape}")
    return flat.reshape(-1, 3).astype(np.float32)


def _options(parameters: dict[str, Any] | None) -> EstimateOptions:
    params = dict(parameters or {})
    unknown = sorted(set(params) - set(PARAMETERS))
    if unknown:
        raise BadRequest(f"unknown parameters {unknown}; known: {list(PARAMETERS)}")
    roi = params.get("roi")
    if roi is not None and not (
        isinstance(roi, list)
        and len(roi) == 6
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in roi)
    ):
        raise BadRequest("parameter roi must be six numbers [xmin, ymin, zmin, xmax, ymax, zmax] (metres)")
    try:
        return EstimateOptions(**_Parameters.model_validate(params).model_dump())
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise BadRequest(f"invalid parameters: {problems}") from None
    except ValueError as exc:
        raise BadRequest(f"invalid parameters: {exc}") from None


@router.get("/v2", response_model=ServerMetadata, summary="KServe v2 server metadata")
async def server_metadata() -> ServerMetadata:
    return ServerMetadata(name="slprnet", version=__version__, extensions=[])


@router.get(
    "/v2/models/{model_name}",
    response_model=ModelMetadata,
    responses=ERRORS,
    dependencies=[Depends(require_api_key)],
    summary="KServe v2 model metadata",
)
async def model_metadata(request: Request, model_name: str) -> ModelMetadata | JSONResponse:
    try:
        engine = _engine(request, model_name)
    except ServiceError as exc:
        return _error(exc)
    info = engine.model_info
    return ModelMetadata(
        name=info.name,
        versions=[info.version],
        platform="slprnet",
        inputs=[TensorMetadata(name=INPUT, datatype="FP32", shape=[-1, 3])],
        outputs=[TensorMetadata(name=n, datatype=d, shape=s) for n, (d, s) in OUTPUTS.items()],
    )


@router.get(
    "/v2/models/{model_name}/ready",
    responses=ERRORS,
    dependencies=[Depends(require_api_key)],
    summary="KServe v2 model readiness",
)
async def model_ready(request: Request, model_name: str) -> JSONResponse:
    try:
        engine = _engine(request, model_name)
        if not engine.ready:
            raise NotReady(engine.not_ready_reason, retry_after_s=request.app.state.settings.retry_after_s)
    except ServiceError as exc:
        return _error(exc)
    return JSONResponse({"name": model_name, "ready": True})


def _tensors(detections: list[Detection]) -> list[InferOutput]:
    m = len(detections)
    columns: dict[str, list[Any]] = {
        "class_name": [d.class_name for d in detections],
        "score": [d.score for d in detections],
        "visibility": [d.visibility for d in detections],
        "position": [v for d in detections for v in (d.position.x, d.position.y, d.position.z)],
        "orientation": [
            v
            for d in detections
            for v in (d.orientation.x, d.orientation.y, d.orientation.z, d.orientation.w)
        ],
        "pose": [v for d in detections for v in d.matrix],
    }
    return [
        InferOutput(name=name, datatype=kind, shape=[m, *shape[1:]], data=columns[name])
        for name, (kind, shape) in OUTPUTS.items()
    ]


@router.post(
    "/v2/models/{model_name}/infer",
    response_model=InferResponse,
    responses={**ERRORS, 504: {"model": V2Error, "description": "deadline exceeded"}},
    dependencies=[Depends(require_api_key)],
    summary="KServe v2 inference: a point cloud in, the detections out",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/InferRequest"}}},
        }
    },
)
async def infer(
    request: Request, model_name: str, settings: Annotated[Settings, Depends(get_settings)]
) -> InferResponse | JSONResponse:
    try:
        engine = _engine(request, model_name)
        try:
            body = InferRequest.model_validate_json(await request.body())
        except ValidationError as exc:
            raise BadRequest(f"not a v2 inference request: {exc.errors(include_url=False)}") from None
        points = await run_in_threadpool(_points, body.inputs)
        if len(points) > settings.max_points:
            raise BadRequest(f"{len(points)} points exceed this server's limit of {settings.max_points}")
        options = _options(body.parameters)
        result = await engine.estimate_cloud_async(points, options)
    except InvalidInput as exc:
        return _error(BadRequest(exc.detail))
    except ServiceError as exc:
        return _error(exc)
    detections = [Detection.from_instance(i, inst) for i, inst in enumerate(result.instances)]
    return InferResponse(
        model_name=engine.model_info.name,
        model_version=engine.model_info.version,
        id=body.id,
        outputs=_tensors(detections),
    )
