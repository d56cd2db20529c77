"""``GET /viewer``: a page to try the service from a browser.

Upload a 16-bit depth PNG with the camera's intrinsics and see the answer drawn over it with its
detections' table; ``/viewer?request=ID`` shows one of the server's recent answers (``GET
/v1/requests/{id}`` and its ``overlay.png``). The page is static and talks to the same origin's API as
any client would (an API key typed into it is sent as ``X-API-Key``), so it needs no key of its own.
"""

from __future__ import annotations

from functools import cache
from importlib import resources

from fastapi import APIRouter
from fastapi.responses import HTMLResponse

router = APIRouter(tags=["viewer"])


@cache
def _page() -> str:
    return resources.files("service").joinpath("static/viewer.html").read_text(encoding="utf-8")


@router.get("/viewer", response_class=HTMLResponse, summary="A page to try the service from a browser")
async def viewer() -> HTMLResponse:
    return HTMLResponse(_page())
