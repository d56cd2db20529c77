"""HTTP transport (``httpx.AsyncClient``), with retries; the blocking client runs it on its own loop.

Requests follow the service's OpenAPI document: ``POST /v1/poses`` with an ``application/octet-stream``
body (float32 ``x, y, z``), ``POST /v1/poses/depth`` with an ``application/x-npy`` (or ``image/png``)
depth image and the intrinsics as query parameters, the options as query parameters named as their
:class:`~slprnet_client.options.EstimateOptions` fields; ``GET /v1/models``, ``GET /readyz``. Errors are
RFC 9457 problem+json; their ``detail`` becomes :attr:`PoseServiceError.detail`.
"""

from __future__ import annotations

import dataclasses
import email.utils
import math
import ssl
import time
from typing import Any
from urllib.parse import quote

import httpx

from slprnet_client._common import ClientConfig, Prepared, retrying
from slprnet_client.errors import PoseServiceError
from slprnet_client.options import STREAM_ONLY, EstimateOptions
from slprnet_client.results import Health, ModelInfo, PoseResult

__all__ = ["HttpTransport", "query"]

DEPTH_TYPES = {"npy": "application/x-npy", "png": "image/png"}

API_KEY_HEADER = "X-API-Key"


def _retry_after(value: str | None) -> float | None:
    """Seconds from a ``Retry-After`` header (delta-seconds or an HTTP date)."""
    if not value:
        return None
    try:
        seconds = float(value)
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return None
        seconds = when.timestamp() - time.time()
    return max(0.0, seconds) if math.isfinite(seconds) else None


def problem_error(response: httpx.Response) -> PoseServiceError:
    """The :class:`PoseServiceError` of a non-2xx answer, from its problem+json body when it has one."""
    problem: dict[str, Any] | None = None
    try:
        body = response.json()
        if isinstance(body, dict):
            problem = body
    except ValueError:
        pass
    detail = None if problem is None else problem.get("detail")
    if not detail:
        text = response.text.strip()
        detail = text[:500] if text else response.reason_phrase or "no detail"
    request_id = (problem or {}).get("request_id") or response.headers.get("x-request-id")
    return PoseServiceError(
        str(detail),
        status=response.status_code,
        title=None if problem is None else problem.get("title"),
        type=None if problem is None else problem.get("type"),
        request_id=request_id,
        retry_after=_retry_after(response.headers.get("retry-after")),
        problem=problem,
    )


def _transport_error(exc: httpx.HTTPError, base: str, timeout: float) -> PoseServiceError:
    if isinstance(exc, httpx.TimeoutException):
        return PoseServiceError(
            f"no answer from {base} within {timeout:g} s ({type(exc).__name__})", code="DEADLINE_EXCEEDED"
        )
    cause: BaseException | None = exc
    while cause is not None and not isinstance(cause, ssl.SSLError):
        cause = cause.__cause__ or cause.__context__
    if cause is not None:
        # Not retried: a certificate the client does not trust (or a server that wants one from the
        # client) fails the same way every time.
        return PoseServiceError(
            f"the TLS handshake with {base} failed: {getattr(cause, 'reason', None) or cause} (check the "
            "client's ca_bundle and, for a server that requires client certificates, its client_cert)",
            code="UNAUTHENTICATED",
        )
    return PoseServiceError(f"cannot reach {base}: {exc or type(exc).__name__}", code="UNAVAILABLE")


def _text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, tuple):
        return ",".join(_text(v) for v in value)
    return str(value)


def query(options: EstimateOptions) -> dict[str, str]:
    """The HTTP query parameters: every option that is set, by its name (a stream's own options aside:
    HTTP has no streams)."""
    params = {}
    for field in dataclasses.fields(options):
        value = getattr(options, field.name)
        if value is not None and field.name not in STREAM_ONLY:
            params[field.name] = _text(value)
    return params


def _request(p: Prepared, timeout: float) -> dict[str, Any]:
    # The server stops the estimate when the client stops waiting (its answer would be read by nobody).
    params = {**query(p.options), "timeout": repr(float(timeout))}
    if p.encoding is None:
        url, content_type = "/v1/poses", "application/octet-stream"
    else:
        k, d = p.intrinsics, p.depth
        assert k is not None and d is not None
        url, content_type = "/v1/poses/depth", DEPTH_TYPES[p.encoding]
        params.update({"fx": repr(k.fx), "fy": repr(k.fy), "cx": repr(k.cx), "cy": repr(k.cy)})
        params.update({"width": str(k.width), "height": str(k.height), "depth_scale": repr(d.scale)})
        if d.offset:
            params["depth_offset"] = repr(d.offset)
        if d.invalid:
            params["depth_invalid"] = ",".join(repr(v) for v in d.invalid)
    return {
        "method": "POST",
        "url": url,
        "params": params,
        "content": p.data,
        "headers": {"Content-Type": content_type},
    }


def _health(response: httpx.Response) -> Health:
    if response.status_code == 200:
        return Health(live=True, ready=True)
    return Health(live=True, ready=False, detail=problem_error(response).detail)


def _headers(api_key: str | None, user_agent: str) -> dict[str, str]:
    headers = {"User-Agent": user_agent, "Accept": "application/json, application/problem+json"}
    if api_key:
        headers[API_KEY_HEADER] = api_key
    return headers


class HttpTransport:
    """HTTP over one ``httpx.AsyncClient`` connection pool."""

    def __init__(self, config: ClientConfig) -> None:
        self.base = config.endpoint.http_base
        self.timeout = config.timeout
        self.policy = config.policy
        self.client = httpx.AsyncClient(
            base_url=self.base,
            headers=_headers(config.api_key, config.user_agent),
            timeout=self.timeout,
            verify=config.tls.ssl_context() if config.endpoint.secure else True,
        )

    async def close(self) -> None:
        await self.client.aclose()

    async def _send(self, request: dict[str, Any], timeout: float | None) -> httpx.Response:
        limit = self.timeout if timeout is None else timeout

        async def attempt() -> httpx.Response:
            try:
                response = await self.client.request(**request, timeout=limit)
            except httpx.HTTPError as exc:
                raise _transport_error(exc, self.base, limit) from None
            if not response.is_success:
                raise problem_error(response)
            return response

        return await retrying(self.policy, attempt)

    async def estimate(self, p: Prepared, timeout: float | None) -> PoseResult:
        response = await self._send(_request(p, self.timeout if timeout is None else timeout), timeout)
        return PoseResult.from_json(response.json())

    async def model_info(self, timeout: float | None) -> ModelInfo:
        return ModelInfo.from_json((await self._send({"method": "GET", "url": "/v1/models"}, timeout)).json())

    async def overlay(self, request_id: str, timeout: float | None) -> bytes:
        url = f"/v1/requests/{quote(request_id, safe='')}/overlay.png"
        return (await self._send({"method": "GET", "url": url}, timeout)).content

    async def health(self, timeout: float | None) -> Health:
        try:
            response = await self.client.get("/readyz", timeout=self.timeout if timeout is None else timeout)
        except httpx.HTTPError as exc:
            return Health(live=False, ready=False, detail=str(_transport_error(exc, self.base, self.timeout)))
        return _health(response)
