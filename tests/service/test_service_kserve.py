"""The KServe v2 (Open Inference Protocol) routes against the real server, spoken as the protocol specifies
in plain HTTP/JSON (what a generic v2 client sends): server and model metadata, readiness, an inference
round trip that gives the same detections as ``/v1/poses``, and the protocol's errors."""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from service_testlib import render_scene

SCENE = render_scene(seed=5, n_objects=3)


@pytest.fixture(scope="module")
def model_name(server) -> str:
    return httpx.get(f"{server.url}/v1/models").json()["name"]


def _infer_body(points: np.ndarray, **parameters: object) -> dict:
    return {
        "id": "req-1",
        "parameters": parameters,
        "inputs": [
            {
                "name": "points",
                "shape": list(points.shape),
                "datatype": "FP32",
                "data": points.reshape(-1).tolist(),
            }
        ],
    }


def test_metadata_and_readiness(server, model_name) -> None:
    meta = httpx.get(f"{server.url}/v2").json()
    assert meta["name"] == "slprnet" and meta["version"]
    model = httpx.get(f"{server.url}/v2/models/{model_name}").json()
    assert model["name"] == model_name and model["versions"]
    assert model["inputs"] == [{"name": "points", "datatype": "FP32", "shape": [-1, 3]}]
    assert {o["name"] for o in model["outputs"]} == {
        "class_name",
        "score",
        "visibility",
        "position",
        "orientation",
        "pose",
    }
    ready = httpx.get(f"{server.url}/v2/models/{model_name}/ready")
    assert ready.status_code == 200 and ready.json()["ready"] is True
    missing = httpx.get(f"{server.url}/v2/models/no-such-model/ready")
    assert missing.status_code == 404 and "no-such-model" in missing.json()["error"]


def test_inference_round_trip_matches_v1(server, model_name) -> None:
    points = SCENE.points.astype(np.float32)
    r = httpx.post(
        f"{server.url}/v2/models/{model_name}/infer",
        json=_infer_body(points, icp=False, max_instances=5),
        timeout=60,
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["model_name"] == model_name and body["id"] == "req-1"
    out = {o["name"]: o for o in body["outputs"]}
    m = out["score"]["shape"][0]
    assert 1 <= m <= 5
    assert out["class_name"]["datatype"] == "BYTES" and out["class_name"]["shape"] == [m]
    assert out["position"]["shape"] == [m, 3] and out["orientation"]["shape"] == [m, 4]
    assert out["pose"]["shape"] == [m, 4, 4] and len(out["pose"]["data"]) == 16 * m
    v1 = httpx.post(
        f"{server.url}/v1/poses",
        params={"icp": "false", "max_instances": 5},
        content=points.astype("<f4").tobytes(),
        headers={"content-type": "application/octet-stream"},
        timeout=60,
    ).json()["detections"]
    assert [d["class_name"] for d in v1] == out["class_name"]["data"]
    np.testing.assert_allclose([d["score"] for d in v1], out["score"]["data"], rtol=1e-6)
    positions = np.asarray(out["position"]["data"]).reshape(m, 3)
    np.testing.assert_allclose([[d["position"][k] for k in "xyz"] for d in v1], positions, atol=1e-6)


@pytest.mark.parametrize(
    ("change", "status", "message"),
    [
        (
            {"inputs": [{"name": "cloud", "shape": [1, 3], "datatype": "FP32", "data": [0, 0, 1]}]},
            400,
            "named 'points'",
        ),
        (
            {"inputs": [{"name": "points", "shape": [1, 3], "datatype": "INT8", "data": [0, 0, 1]}]},
            400,
            "FP32",
        ),
        (
            {"inputs": [{"name": "points", "shape": [2, 3], "datatype": "FP32", "data": [0, 0, 1]}]},
            400,
            "holds 3",
        ),
        (
            {"inputs": [{"name": "points", "shape": [3], "datatype": "FP32", "data": [0, 0, 1]}]},
            400,
            "[N, 3]",
        ),
        ({"parameters": {"nonsense": 1}}, 400, "unknown parameters"),
        ({"parameters": {"max_instances": "many"}}, 400, "max_instances"),
        ({"parameters": {"roi": [0, 0]}}, 400, "six numbers"),
        ({"parameters": {"passes": 99}}, 400, "passes"),
        ({"parameters": {"classes": ["no-such-class"]}}, 400, "unknown classes"),
        ({"inputs": []}, 400, "not a v2 inference request"),
    ],
)
def test_protocol_errors(server, model_name, change, status, message) -> None:
    body = {**_infer_body(SCENE.points[:50].astype(np.float32)), **change}
    r = httpx.post(f"{server.url}/v2/models/{model_name}/infer", json=body, timeout=30)
    assert r.status_code == status, r.text
    assert message in r.json()["error"], r.json()


def test_a_model_the_server_does_not_serve_is_404(server) -> None:
    r = httpx.post(f"{server.url}/v2/models/other/infer", json=_infer_body(SCENE.points[:10]), timeout=30)
    assert r.status_code == 404 and "this server serves" in r.json()["error"]
    not_json = httpx.post(f"{server.url}/v2/models/other/infer", content=b"{", timeout=30)
    assert not_json.status_code == 404
