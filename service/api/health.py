"""Health endpoints: ``/healthz`` (the process answers), ``/readyz`` (the model is loaded and warm) and their
KServe v2 aliases ``/v2/health/live`` and ``/v2/health/ready``. None needs the API key."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from service.api.errors import problem_responses, service_error_response
from service.api.schemas import Health
from service.core.errors import NotReady

router = APIRouter(tags=["health"])


def _not_ready(request: Request) -> NotReady | None:
    engine = request.app.state.engine
    retry = request.app.state.settings.retry_after_s
    if engine is None:
        return NotReady("no model is loaded", retry_after_s=retry)
    if not engine.ready:
        return NotReady(engine.not_ready_reason, retry_after_s=retry)
    return None


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
async def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Health,
    responses=problem_responses(503),
    summary="Readiness: the model is loaded and warmed up",
)
async def readyz(request: Request) -> Health | JSONResponse:
    error = _not_ready(request)
    if error is not None:
        return service_error_response(request, error)
    return Health(status="ready")


@router.get("/v2/health/live", summary="KServe v2 liveness")
async def v2_live() -> dict[str, bool]:
    return {"live": True}


@router.get("/v2/health/ready", responses={503: {"description": "not ready"}}, summary="KServe v2 readiness")
async def v2_ready(request: Request) -> JSONResponse:
    error = _not_ready(request)
    if error is not None:
        return JSONResponse({"ready": False}, status_code=503, headers=error.headers())
    return JSONResponse({"ready": True})
