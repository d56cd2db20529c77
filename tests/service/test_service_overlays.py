"""A picture of every answer: ``GET /v1/requests/{id}/overlay.png`` draws a recent depth or cloud answer
over its frame, the SDK saves one, and an id the server no longer keeps is a 404."""

from __future__ import annotations

import io
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image
from service_testlib import CX, CY, DEPTH_SCALE, FX, FY, npy_bytes, render_scene, running_server
from slprnet_client import PoseClient, PoseServiceError

from slprnet.visualize.overlay import PALETTE

K = {"fx": FX, "fy": FY, "cx": CX, "cy": CY}


@pytest.fixture(scope="module")
def scene():  # type: ignore[no-untyped-def]
    return render_scene(seed=3, n_objects=3)


def _class_pixels(png: bytes) -> int:
    """Pixels in the first class's colour: the outlines of its detections."""
    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return int(np.sum(np.all(np.abs(image - np.array(PALETTE[0])) <= 2, axis=2)))


def test_recent_answers_are_drawn_over_their_frames(server, scene, tmp_path: Path) -> None:
    with PoseClient(server.url) as client:
        depth = client.estimate_depth(scene.depth_u16(), K, DEPTH_SCALE, icp=False)
        cloud = client.estimate(scene.points, icp=False)
        assert len(depth.detections) >= 1 and len(cloud.detections) >= 1
        png = client.overlay(depth)
        saved = client.save_overlay(cloud.request_id, tmp_path / "cloud.png")
    image = Image.open(io.BytesIO(png))
    assert image.format == "PNG" and image.width >= 320
    assert _class_pixels(png) > 50, "no detection outline in the picture"
    assert saved.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and _class_pixels(saved.read_bytes()) > 50

    with httpx.Client(base_url=server.url, timeout=60) as http:
        r = http.get(f"/v1/requests/{depth.request_id}/overlay.png")
        assert r.status_code == 200 and r.headers["content-type"] == "image/png" and r.content == png
        missing = http.get("/v1/requests/never-sent/overlay.png")
        assert missing.status_code == 404 and missing.headers["content-type"] == "application/problem+json"
        assert "no recent answer 'never-sent'" in missing.json()["detail"]
        assert http.get("/v1/requests/bad%20id/overlay.png").status_code == 422


def test_only_the_last_answers_are_kept_and_grpc_clients_are_told(
    tmp_path: Path, transport_model, scene
) -> None:
    with running_server(transport_model, tmp_path / "overlays.log", overlay_requests=2) as server:
        with PoseClient(server.url) as client:
            first, *_ = [
                client.estimate(scene.points, icp=False) for _ in range(3)
            ]  # the first answer is the oldest of three: dropped
            with pytest.raises(PoseServiceError) as err:
                client.overlay(first)
            assert err.value.status == 404
        with httpx.Client(base_url=server.url) as http:
            r = http.post(
                "/v1/poses", content=npy_bytes(scene.points), headers={"content-type": "application/x-npy"}
            )
            assert http.get(f"/v1/requests/{r.json()['request_id']}/overlay.png").status_code == 200
        with PoseClient(f"grpc://{server.grpc_target}") as grpc_client:
            with pytest.raises(ValueError, match="over HTTP only"):
                grpc_client.overlay("any")
