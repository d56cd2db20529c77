"""The HTTP front end against a real ``slprnet serve`` on loopback: encodings, options, health, metrics."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from service_testlib import (
    CX,
    CY,
    DEPTH_SCALE,
    FX,
    FY,
    HEIGHT,
    WIDTH,
    npy_bytes,
    pcd_bytes,
    ply_bytes,
    png16_bytes,
    render_scene,
)

from service.api.schemas import PoseResponse


@pytest.fixture(scope="module")
def scene():
    return render_scene(seed=3, n_objects=3)


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=60) as c:
        yield c


def poses(client: httpx.Client, body: bytes, content_type: str, **params) -> PoseResponse:
    params.setdefault("icp", "false")  # ICP costs ~0.3 s per request on this machine; on where it matters
    r = client.post("/v1/poses", content=body, headers={"content-type": content_type}, params=params)
    assert r.status_code == 200, r.text
    return PoseResponse.model_validate(r.json())


def key(resp: PoseResponse) -> list[tuple]:
    return [
        (d.class_name, d.position.x, d.position.y, d.position.z, *d.matrix, d.score) for d in resp.detections
    ]


def test_health_and_model(client) -> None:
    assert client.get("/healthz").json()["status"] == "ok"
    assert client.get("/readyz").status_code == 200
    assert client.get("/v2/health/live").json() == {"live": True}
    assert client.get("/v2/health/ready").json() == {"ready": True}
    info = client.get("/v1/models").json()
    assert info["name"] == "transport-test-model" and info["n_points"] == 2048 and info["k"] == 1024
    assert info["classes"] == [
        {"index": 1, "name": "bunny", "symmetry": "none", "diameter_m": pytest.approx(0.0997, abs=1e-3)}
    ]


def test_every_cloud_encoding_gives_the_same_detections(client, scene) -> None:
    pts = scene.points
    base = poses(client, pts.astype("<f4").tobytes(), "application/octet-stream")
    assert len(base.detections) >= 2
    assert base.units == "m" and base.frame_id == "camera" and base.model.name == "transport-test-model"
    assert base.n_points_input == len(pts)
    bodies = {
        "npy float32": (npy_bytes(pts), "application/x-npy"),
        "npy float64": (npy_bytes(pts.astype(np.float64)), "application/x-npy"),
        "ply binary": (ply_bytes(pts, binary=True), "application/x-ply"),
        "ply ascii": (ply_bytes(pts, binary=False), "application/ply"),
        "pcd binary": (pcd_bytes(pts, binary=True), "application/x-pcd"),
        "pcd ascii": (pcd_bytes(pts, binary=False), "application/x-pcd"),
        "json": (
            b'{"points": ' + str(pts.astype(np.float64).tolist()).encode() + b"}",
            "application/json; charset=utf-8",
        ),
    }
    for name, (body, ctype) in bodies.items():
        assert key(poses(client, body, ctype)) == key(base), name
    uploads = {
        "scan.ply": ply_bytes(pts),
        "scan.pcd": pcd_bytes(pts),
        "scan.npy": npy_bytes(pts),
        "scan.bin": pts.astype("<f4").tobytes(),
        "unnamed": ply_bytes(pts, binary=False),  # format from the magic bytes
    }
    for filename, data in uploads.items():
        r = client.post(
            "/v1/poses",
            files={"file": (filename, data, "application/octet-stream")},
            params={"icp": "false"},  # as the base: the decoded points decide, not ICP
        )
        assert r.status_code == 200, (filename, r.text)
        assert key(PoseResponse.model_validate(r.json())) == key(base), filename


def test_depth_image_encodings_match_the_cloud(client, scene) -> None:
    cloud = poses(client, scene.points.astype("<f4").tobytes(), "application/octet-stream")
    depth = scene.depth_u16()
    q = {"fx": FX, "fy": FY, "cx": CX, "cy": CY, "depth_scale": DEPTH_SCALE, "icp": "false"}
    requests = [
        (png16_bytes(depth), "image/png", q),
        (npy_bytes(depth), "application/x-npy", q),
        (depth.astype("<u2").tobytes(), "application/octet-stream", {**q, "width": WIDTH, "height": HEIGHT}),
    ]
    results = []
    for body, ctype, params in requests:
        r = client.post("/v1/poses/depth", content=body, headers={"content-type": ctype}, params=params)
        assert r.status_code == 200, (ctype, r.text)
        results.append(PoseResponse.model_validate(r.json()))
    form = {k: str(v) for k, v in q.items() if k != "icp"}
    r = client.post(
        "/v1/poses/depth",
        files={"file": ("d.png", png16_bytes(depth), "image/png")},
        data=form,
        params={"icp": "false"},
    )
    assert r.status_code == 200, r.text
    results.append(PoseResponse.model_validate(r.json()))
    for res in results:
        assert res.n_points_input == cloud.n_points_input
        assert len(res.detections) == len(cloud.detections)
        for a, b in zip(res.detections, cloud.detections, strict=True):
            assert a.class_name == b.class_name
            np.testing.assert_allclose(a.matrix, b.matrix, atol=1e-4)


def test_response_fields_are_consistent(client, scene) -> None:
    from scipy.spatial.transform import Rotation

    res = poses(client, scene.points.astype("<f4").tobytes(), "application/octet-stream", icp="true")
    assert res.detections
    for i, d in enumerate(res.detections):
        assert d.id == i
        T = np.array(d.matrix).reshape(4, 4)
        np.testing.assert_allclose(T[:3, 3], [d.position.x, d.position.y, d.position.z])
        np.testing.assert_allclose(T[3], [0, 0, 0, 1])
        q = [d.orientation.x, d.orientation.y, d.orientation.z, d.orientation.w]
        assert np.linalg.norm(q) == pytest.approx(1.0) and q[3] >= 0
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), T[:3, :3], atol=1e-9)
        assert d.refinement.method != "none"
        assert 0 <= d.score <= 1 and 0 <= d.visibility <= 1
    scores = [d.score for d in res.detections]
    assert scores == sorted(scores, reverse=True)
    t = res.timing_ms
    assert t.total == pytest.approx(t.decode + t.queue + t.preprocess + t.inference + t.postprocess + t.icp)
    assert t.icp > 0 and t.inference > 0


def test_options(client, scene) -> None:
    raw = scene.points.astype("<f4").tobytes()
    every = poses(client, raw, "application/octet-stream")
    assert len(every.detections) >= 2
    one = poses(client, raw, "application/octet-stream", max_instances=1)
    assert key(one) == key(every)[:1]
    no_icp = poses(client, raw, "application/octet-stream", frame_id="bin_cam_optical")
    assert no_icp.frame_id == "bin_cam_optical"
    assert all(d.refinement.method == "none" and not d.refinement.converged for d in no_icp.detections)
    assert no_icp.timing_ms.icp < 1.0
    # A box around the leftmost part only (x < -0.06 m): its neighbours vanish.
    left = poses(client, raw, "application/octet-stream", roi="-1,-1,0,-0.06,1,2")
    assert left.detections and all(d.position.x < -0.03 for d in left.detections)
    assert left.n_points_used < every.n_points_used
    same = poses(client, raw, "application/octet-stream", classes="bunny")
    assert key(same) == key(every)
    nan_rows = np.concatenate([scene.points, np.full((50, 3), np.nan, np.float32)])
    with_nan = poses(client, nan_rows.astype("<f4").tobytes(), "application/octet-stream")
    assert with_nan.n_points_input == len(nan_rows) and with_nan.n_points_used == len(scene.points)


def test_request_ids_and_metrics(client, scene) -> None:
    r = client.post(
        "/v1/poses",
        content=scene.points.astype("<f4").tobytes(),
        headers={"content-type": "application/octet-stream", "x-request-id": "robot-7.frame-42"},
        params={"icp": "false"},
    )
    assert r.headers["x-request-id"] == "robot-7.frame-42" and r.json()["request_id"] == "robot-7.frame-42"
    r = client.get("/healthz", headers={"x-request-id": "bad id with spaces"})
    assert len(r.headers["x-request-id"]) == 32
    text = client.get("/metrics").text
    assert 'slprnet_requests_total{code="200",method="/v1/poses",transport="http"}' in text
    assert 'slprnet_stage_duration_seconds_bucket{le="0.005",stage="inference"}' in text
    assert "slprnet_inflight_requests 0.0" in text and "slprnet_ready 1.0" in text
    assert (
        'slprnet_model_info{k="1024",n_points="2048",name="transport-test-model",version="0.0.0-test"} 1.0'
        in text
    )
