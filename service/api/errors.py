"""RFC 9457 problem details for every HTTP error, FastAPI's own (validation, 404, 405) included.

Every error answer is ``application/problem+json`` with ``type``, ``title``, ``status``, a precise
``detail``, ``instance`` (the request path) and ``request_id``. Bad input is never a 500: the pipeline's
``ValueError`` is mapped to :class:`~service.core.errors.InvalidInput` by the engine, decoding errors are
raised as 400 / 413 / 415 by :mod:`service.core.decoding`, and only an unexpected exception (a fault of the
server) is rendered as 500, with its details logged rather than sent.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from service.core.errors import PROBLEM_BASE, ServiceError

log = logging.getLogger(__name__)

PROBLEM_JSON = "application/problem+json"
CLIENT_CLOSED_REQUEST = 499

# Slugs of the problem types of plain HTTP statuses (FastAPI / Starlette errors).
_STATUS_SLUGS = {
    400: ("malformed-request", "Bad request"),
    401: ("unauthorized", "Missing or invalid API key"),
    404: ("not-found", "Not found"),
    405: ("method-not-allowed", "Method not allowed"),
    413: ("payload-too-large", "Payload too large"),
    415: ("unsupported-media-type", "Unsupported media type"),
    422: ("invalid-input", "Invalid input"),
    500: ("internal", "Internal server error"),
    503: ("unavailable", "Service unavailable"),
    504: ("deadline-exceeded", "Deadline exceeded"),
}


def request_id_of(request: Request) -> str | None:
    return getattr(request.state, "request_id", None)


def problem_response(
    request: Request,
    status: int,
    detail: str,
    type_uri: str | None = None,
    title: str | None = None,
    headers: dict[str, str] | None = None,
    errors: list[dict[str, Any]] | None = None,
) -> JSONResponse:
    """A problem+json response."""
    slug, default_title = _STATUS_SLUGS.get(status, ("error", "Error"))
    body: dict[str, Any] = {
        "type": type_uri or PROBLEM_BASE + slug,
        "title": title or default_title,
        "status": status,
        "detail": detail,
        "instance": request.url.path,
        "request_id": request_id_of(request),
    }
    if errors is not None:
        body["errors"] = errors
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_JSON)


def service_error_response(request: Request, exc: ServiceError) -> JSONResponse:
    return problem_response(
        request, exc.http_status, exc.detail, type_uri=exc.type_uri, title=exc.title, headers=exc.headers()
    )


def _location(loc: tuple[Any, ...] | list[Any]) -> str:
    parts = [str(p) for p in loc]
    kinds = {"query": "query parameter", "path": "path parameter", "header": "header", "body": "body"}
    if parts and parts[0] in kinds:
        rest = ".".join(parts[1:])
        return f"{kinds[parts[0]]} {rest!r}" if rest else kinds[parts[0]]
    return ".".join(parts)


def validation_detail(errors: list[dict[str, Any]]) -> str:
    """One line naming each invalid field and why, e.g. "query parameter 'max_instances': Input ..."."""
    shown = [f"{_location(e.get('loc', ()))}: {e.get('msg', 'invalid')}" for e in errors[:5]]
    more = f" (and {len(errors) - 5} more)" if len(errors) > 5 else ""
    return "; ".join(shown) + more


def _plain_errors(errors: list[dict[str, Any]]) -> list[dict[str, Any]]:
    # Pydantic's error dicts may hold the offending input and exception objects: keep what is JSON.
    return [
        {
            "loc": [str(p) for p in e.get("loc", ())],
            "msg": str(e.get("msg", "")),
            "type": str(e.get("type", "")),
        }
        for e in errors
    ]


def install_error_handlers(app: FastAPI) -> None:
    """Register the problem+json handlers on ``app``."""

    async def on_service_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, ServiceError)
        return service_error_response(request, exc)

    async def on_validation_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        errors = list(exc.errors())
        return problem_response(request, 422, validation_detail(errors), errors=_plain_errors(errors))

    async def on_http_exception(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no endpoint at {request.method} {request.url.path}; see /docs for the API"
        elif exc.status_code == 405:
            detail = f"{request.method} is not allowed on {request.url.path}"
        return problem_response(request, exc.status_code, detail, headers=getattr(exc, "headers", None))

    async def on_unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception(
            "internal error on %s %s (request %s)", request.method, request.url.path, request_id_of(request)
        )
        return problem_response(
            request, 500, f"internal server error ({type(exc).__name__}); the server log has the details"
        )

    async def on_disconnect(request: Request, exc: Exception) -> Response:
        # The client went away mid-body: nobody reads an answer; 499 (nginx's "client closed request")
        # keeps it apart from server faults in the metrics.
        log.info("client disconnected during %s %s", request.method, request.url.path)
        return Response(status_code=CLIENT_CLOSED_REQUEST)

    app.add_exception_handler(ClientDisconnect, on_disconnect)
    app.add_exception_handler(ServiceError, on_service_error)
    app.add_exception_handler(RequestValidationError, on_validation_error)
    app.add_exception_handler(StarletteHTTPException, on_http_exception)
    app.add_exception_handler(Exception, on_unexpected)


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries documenting problem+json answers for ``statuses``."""
    from service.api.schemas import Problem

    out: dict[int | str, dict[str, Any]] = {}
    for status in statuses:
        out[status] = {
            "model": Problem,
            "description": _STATUS_SLUGS.get(status, ("", "Error"))[1],
            "content": {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}},
        }
        if status == 503:
            out[status]["headers"] = {
                "Retry-After": {
                    "description": "seconds to wait before retrying",
                    "schema": {"type": "integer"},
                }
            }
    return out
