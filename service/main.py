"""The HTTP application: ``create_app(settings, engine)`` assembles routers, middleware and error handlers.

The app does not load the model itself: :mod:`service.runner` (``slprnet serve``) loads it once and hands
the same engine to the HTTP and gRPC front ends. Without an engine every estimate answers 503, which is
also how the OpenAPI document is generated (``python -m service.tools.gen_openapi``).
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from service.api import health, kserve, metrics, models, poses, viewer
from service.api.errors import PROBLEM_JSON, install_error_handlers
from service.api.kserve import InferRequest
from service.api.middleware import BodyLimitMiddleware, RequestContextMiddleware
from service.api.schemas import PointsBody, Problem
from service.core.engine import InferenceEngine
from service.core.metrics import ServiceMetrics
from service.settings import Settings
from slprnet import __version__

DESCRIPTION = """\
6D poses of every instance in a bin, from a point cloud or a depth image (SLPRNet + ICP).

Conventions: metres; camera frame OpenCV optical (x right, y down, z forward); a pose is T_camera_object
(p_camera = R p_object + t); quaternions (x, y, z, w); matrices 4x4 row-major. Errors are RFC 9457
`application/problem+json`; 503 answers carry `Retry-After`. The same service speaks gRPC
(`slprnet.v1.PoseEstimation`).
"""


def create_app(settings: Settings | None = None, engine: InferenceEngine | None = None) -> FastAPI:
    """The FastAPI app.

    Args:
        settings: limits and the API key (default: from the environment).
        engine: the loaded engine; None answers 503 on every estimate (until ``app.state.engine`` is set).
    """
    settings = settings if settings is not None else Settings()
    app = FastAPI(
        title="SLPRNet pose service",
        version=__version__,
        description=DESCRIPTION,
        openapi_url="/openapi.json",
        docs_url="/docs",
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.engine = engine
    app.state.metrics = engine.metrics if engine is not None else ServiceMetrics()
    install_error_handlers(app)
    for module in (poses, models, health, kserve, metrics, viewer):
        app.include_router(module.router)
    # Starlette runs the middleware added last first: request ids exist before a body is refused.
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(RequestContextMiddleware, metrics=app.state.metrics)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = build_openapi(app)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


def build_openapi(app: FastAPI) -> dict[str, Any]:
    """FastAPI's document, completed with the schemas of raw bodies and with problem+json-only errors, its
    security as the app's settings configure it (an API key required only where one is set)."""
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    for model in (PointsBody, Problem, InferRequest):
        schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.update(schema.pop("$defs", {}))  # nested models become components of their own
        schemas[model.__name__] = schema
    for path in doc.get("paths", {}).values():
        for operation in path.values():
            for status, response in operation.get("responses", {}).items():
                content = response.get("content", {})
                # FastAPI adds an application/json twin of every documented error; errors are only
                # ever problem+json.
                if status[:1] in ("4", "5") and PROBLEM_JSON in content:
                    content.pop("application/json", None)
            # FastAPI's own 422 entry points at its HTTPValidationError; ours is a Problem.
            if "422" in operation.get("responses", {}):
                operation["responses"]["422"] = {
                    "description": "Invalid input",
                    "content": {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}},
                }
    for unused in ("HTTPValidationError", "ValidationError"):
        schemas.pop(unused, None)
    settings: Settings = app.state.settings
    if settings.api_key is None:
        # The document says what this server enforces: without a key, no operation requires one (the
        # scheme stays described, for a server started with SLPRNET_API_KEY).
        for path in doc.get("paths", {}).values():
            for operation in path.values():
                operation.pop("security", None)
    return doc
