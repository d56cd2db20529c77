"""The viewer page (``GET /viewer``) in headless Chromium against a real server: a recent answer's picture
and detections table, and the page's own upload form sending a depth PNG."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import httpx
import pytest
from service_testlib import CX, CY, DEPTH_SCALE, FX, FY, png16_bytes, render_scene
from slprnet_client import PoseClient

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None and not os.environ.get("CI"), reason="no chromium (make browser installs it)"
)


def _chromium(url: str, tmp_path: Path, *extra: str) -> str:
    assert CHROMIUM is not None, "chromium is missing: make test installs it (make browser)"
    proc = subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
         f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=20000", *extra, url],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def test_the_viewer_shows_an_answer_and_its_picture(server, tmp_path: Path) -> None:
    scene = render_scene(seed=3, n_objects=3)
    with PoseClient(server.url) as client:
        result = client.estimate_depth(
            scene.depth_u16(), {"fx": FX, "fy": FY, "cx": CX, "cy": CY}, DEPTH_SCALE
        )
    assert len(result.detections) >= 1
    page = httpx.get(f"{server.url}/viewer", timeout=30)
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")

    dom = _chromium(f"{server.url}/viewer?request={result.request_id}", tmp_path, "--dump-dom")
    assert f'data-shown="{result.request_id}"' in dom, dom[-3000:]
    rows = re.findall(r"<tr><td>(\d+)</td><td class=\"name\">(\w+)</td><td>([0-9.]+)</td>", dom)
    assert [(int(i), name) for i, name, _ in rows] == [(d.id, d.class_name) for d in result.detections]
    assert [float(s) for *_, s in rows] == pytest.approx([d.score for d in result.detections], abs=1e-3)
    assert re.search(r'<img id="overlay" alt="answer [^"]+" src="blob:', dom), "the picture did not load"
    assert f"{len(result.detections)} detections" in dom

    shot = tmp_path / "viewer.png"
    _chromium(
        f"{server.url}/viewer?request={result.request_id}",
        tmp_path,
        f"--screenshot={shot}",
        "--window-size=1280,900",
    )
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # A request the server does not keep: the page says so.
    dom = _chromium(f"{server.url}/viewer?request=not-kept", tmp_path, "--dump-dom")
    assert "404 Not found: no recent answer" in dom


def test_the_viewer_form_uploads_a_depth_png(server, tmp_path: Path) -> None:
    """The form's own code path: the viewer's page, with a script that puts a depth PNG into the file
    input and submits the form as a person choosing the file would (headless Chromium has no file
    dialog), loaded from a file with the server as its base URL."""
    scene = render_scene(seed=4, n_objects=2)
    data = png16_bytes(scene.depth_u16()).hex()
    html = httpx.get(f"{server.url}/viewer", timeout=30).text
    driver = f"""<script>
      const bytes = new Uint8Array("{data}".match(/../g).map((h) => parseInt(h, 16)));
      const files = new DataTransfer();
      files.items.add(new File([bytes], "depth.png", {{ type: "image/png" }}));
      document.getElementById("file").files = files.files;
      const values = [["fx", {FX}], ["fy", {FY}], ["cx", {CX}], ["cy", {CY}], ["scale", {DEPTH_SCALE}]];
      for (const [id, v] of values) document.getElementById(id).value = v;
      document.getElementById("ask").requestSubmit();
    </script></body>"""
    page = tmp_path / "viewer_driven.html"
    page.write_text(html.replace("<head>", f'<head><base href="{server.url}/">').replace("</body>", driver))
    # The page's relative API calls go to the server (its base URL): a file page calling it is
    # cross-origin, which this browser profile allows.
    dom = _chromium(page.as_uri(), tmp_path, "--dump-dom", "--disable-web-security")
    match = re.search(r'data-shown="([^"]+)"', dom)
    assert match, dom[-3000:]
    with httpx.Client(base_url=server.url, timeout=30) as http:
        answer = http.get(f"/v1/requests/{match.group(1)}")
    assert answer.status_code == 200 and len(answer.json()["detections"]) >= 1
    assert f"{len(answer.json()['detections'])} detections" in dom
