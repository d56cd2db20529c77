"""Bad input against the real server: each case is a 4xx problem+json with a precise detail, and the
server keeps serving afterwards."""

from __future__ import annotations

import io
import socket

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
    MAX_BODY_BYTES,
    MAX_POINTS,
    WIDTH,
    npy_bytes,
    ply_bytes,
    png16_bytes,
    render_scene,
)

SCENE = render_scene(seed=5, n_objects=2)
GOOD = SCENE.points.astype("<f4").tobytes()
DEPTH = SCENE.depth_u16()
INTRINSICS = {"fx": FX, "fy": FY, "cx": CX, "cy": CY, "depth_scale": DEPTH_SCALE}
RAW = "application/octet-stream"
NPY = "application/x-npy"


def png(array: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


# (id, path, content type, body, query, status, detail fragment)
CASES = [
    ("empty body", "/v1/poses", RAW, b"", {}, 400, "empty point cloud"),
    ("empty json", "/v1/poses", "application/json", b"", {}, 400, "empty JSON body"),
    (
        "one point",
        "/v1/poses",
        RAW,
        np.ones((1, 3), "<f4").tobytes(),
        {},
        422,
        "too few points: 1 finite of 1 received",
    ),
    (
        "all NaN/Inf",
        "/v1/poses",
        RAW,
        np.array([[np.nan, 0, 1], [np.inf, 0, 1]] * 50, "<f4").tobytes(),
        {},
        422,
        "0 finite of 100 received",
    ),
    ("truncated raw", "/v1/poses", RAW, GOOD[:-5], {}, 400, "not a whole number of points"),
    (
        "wrong shape npy",
        "/v1/poses",
        NPY,
        npy_bytes(np.zeros((100, 4), np.float32)),
        {},
        422,
        "points must have shape (N, 3), got (100, 4)",
    ),
    (
        "wrong dtype npy",
        "/v1/poses",
        NPY,
        npy_bytes(np.zeros((100, 3), np.int32)),
        {},
        422,
        "must be a floating-point array",
    ),
    (
        "truncated npy",
        "/v1/poses",
        NPY,
        npy_bytes(SCENE.points)[:-100],
        {},
        400,
        ".npy point cloud is truncated",
    ),
    (
        "truncated ply",
        "/v1/poses",
        "application/x-ply",
        ply_bytes(SCENE.points)[:-100],
        {},
        400,
        "PLY file is truncated",
    ),
    ("garbage ply", "/v1/poses", "application/x-ply", b"\x00\x01garbage", {}, 400, "PLY header"),
    (
        "compressed pcd",
        "/v1/poses",
        "application/x-pcd",
        b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA binary_compressed\n",
        {},
        415,
        "binary_compressed",
    ),
    (
        "json of wrong shape",
        "/v1/poses",
        "application/json",
        b'{"points": [[1, 2], [3, 4]]}',
        {},
        422,
        "points.0",
    ),
    ("invalid json", "/v1/poses", "application/json", b'{"points": [[1, 2, 3]', {}, 400, "not valid JSON"),
    (
        "wrong content type",
        "/v1/poses",
        "text/csv",
        b"1,2,3\n",
        {},
        415,
        "'text/csv' is not a point cloud encoding",
    ),
    ("no content type", "/v1/poses", None, GOOD, {}, 415, "'(none)' is not a point cloud encoding"),
    (
        "too many points",
        "/v1/poses",
        RAW,
        np.zeros((MAX_POINTS + 1, 3), "<f4").tobytes(),
        {},
        413,
        f"{MAX_POINTS + 1} points exceed the limit of {MAX_POINTS}",
    ),
    (
        "body over limit",
        "/v1/poses",
        RAW,
        b"\0" * (MAX_BODY_BYTES + 12),
        {},
        413,
        f"exceeds the limit of {MAX_BODY_BYTES} bytes",
    ),
    ("unknown class", "/v1/poses", RAW, GOOD, {"classes": "bunny,teapot"}, 422, "unknown classes ['teapot']"),
    ("roi of 4 numbers", "/v1/poses", RAW, GOOD, {"roi": "0,0,1,1"}, 422, "roi needs 6 numbers"),
    (
        "roi min above max",
        "/v1/poses",
        RAW,
        GOOD,
        {"roi": "1,0,0,0,1,1"},
        422,
        "roi minimum exceeds maximum on axis x",
    ),
    (
        "roi not a number",
        "/v1/poses",
        RAW,
        GOOD,
        {"roi": "a,0,0,1,1,1"},
        422,
        "roi value 'a' is not a number",
    ),
    (
        "max_instances 0",
        "/v1/poses",
        RAW,
        GOOD,
        {"max_instances": "0"},
        422,
        "'max_instances': Input should be greater",
    ),
    ("icp not a bool", "/v1/poses", RAW, GOOD, {"icp": "maybe"}, 422, "query parameter 'icp'"),
    (
        "stop_early without max_instances",
        "/v1/poses",
        RAW,
        GOOD,
        {"stop_early": "true"},
        422,
        "stop_early needs max_instances",
    ),
    (
        "negative max_depth",
        "/v1/poses",
        RAW,
        GOOD,
        {"max_depth": "-1"},
        422,
        "'max_depth': Input should be greater",
    ),
    (
        "passes 0",
        "/v1/poses",
        RAW,
        GOOD,
        {"passes": "0"},
        422,
        "'passes': Input should be greater than or equal to 1",
    ),
    (
        "malformed track_id",
        "/v1/poses",
        RAW,
        GOOD,
        {"track_id": "cell 1"},
        422,
        "'track_id': String should match pattern",
    ),
    (
        "8-bit png",
        "/v1/poses/depth",
        "image/png",
        png(np.zeros((HEIGHT, WIDTH), np.uint8)),
        INTRINSICS,
        400,
        "mode 'L' (8-bit grayscale)",
    ),
    (
        "rgb png",
        "/v1/poses/depth",
        "image/png",
        png(np.zeros((HEIGHT, WIDTH, 3), np.uint8)),
        INTRINSICS,
        400,
        "mode 'RGB'",
    ),
    (
        "png of wrong size",
        "/v1/poses/depth",
        "image/png",
        png16_bytes(DEPTH),
        {**INTRINSICS, "width": 640, "height": 480},
        422,
        f"depth image is {WIDTH} x {HEIGHT} pixels but the request states width=640, height=480",
    ),
    (
        "png over pixel limit",
        "/v1/poses/depth",
        "image/png",
        png16_bytes(np.zeros((300, 201), np.uint16)),
        INTRINSICS,
        413,
        f"60300 pixels exceed the limit of {MAX_POINTS}",
    ),
    ("truncated png", "/v1/poses/depth", "image/png", png16_bytes(DEPTH)[:200], INTRINSICS, 400, "depth PNG"),
    ("not a png", "/v1/poses/depth", "image/png", b"GIF89a" + b"\0" * 64, INTRINSICS, 400, "not a PNG"),
    (
        "negative fx",
        "/v1/poses/depth",
        "image/png",
        png16_bytes(DEPTH),
        {**INTRINSICS, "fx": -400},
        422,
        "fx must be a positive finite number",
    ),
    (
        "NaN fy",
        "/v1/poses/depth",
        "image/png",
        png16_bytes(DEPTH),
        {**INTRINSICS, "fy": "nan"},
        422,
        "fy must be a positive finite number",
    ),
    (
        "cx outside image",
        "/v1/poses/depth",
        "image/png",
        png16_bytes(DEPTH),
        {**INTRINSICS, "cx": 1e6},
        422,
        "cx=1000000.0 lies outside the image",
    ),
    (
        "zero depth_scale",
        "/v1/poses/depth",
        "image/png",
        png16_bytes(DEPTH),
        {**INTRINSICS, "depth_scale": 0},
        422,
        "depth_scale must be a positive finite number",
    ),
    (
        "infinite depth_offset",
        "/v1/poses/depth",
        "image/png",
        png16_bytes(DEPTH),
        {**INTRINSICS, "depth_offset": "inf"},
        422,
        "depth_offset must be a finite number",
    ),
    (
        "depth_invalid not numbers",
        "/v1/poses/depth",
        "image/png",
        png16_bytes(DEPTH),
        {**INTRINSICS, "depth_invalid": "0;65535"},
        422,
        "depth_invalid",
    ),
    (
        "missing fx",
        "/v1/poses/depth",
        "image/png",
        png16_bytes(DEPTH),
        {k: v for k, v in INTRINSICS.items() if k != "fx"},
        422,
        "fx is required",
    ),
    (
        "3-D depth npy",
        "/v1/poses/depth",
        NPY,
        npy_bytes(np.zeros((4, 4, 2), np.uint16)),
        INTRINSICS,
        422,
        "depth must have shape (H, W)",
    ),
    (
        "signed depth npy",
        "/v1/poses/depth",
        NPY,
        npy_bytes(DEPTH.astype(np.int16)),
        INTRINSICS,
        422,
        "unsigned-integer (e.g. uint16) or float image",
    ),
    (
        "raw16 without size",
        "/v1/poses/depth",
        RAW,
        DEPTH.tobytes(),
        INTRINSICS,
        422,
        "needs intrinsics width and height",
    ),
    ("empty depth image", "/v1/poses/depth", "image/png", b"", INTRINSICS, 400, "empty depth image"),
    (
        "depth wrong type",
        "/v1/poses/depth",
        "image/jpeg",
        b"\xff\xd8\xff",
        INTRINSICS,
        415,
        "'image/jpeg' is not a depth image encoding",
    ),
    (
        "no valid depth",
        "/v1/poses/depth",
        "image/png",
        png16_bytes(np.zeros((HEIGHT, WIDTH), np.uint16)),
        INTRINSICS,
        422,
        "too few points: 0 finite of 0 received",
    ),
]


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.url, timeout=60) as c:
        yield c


def check_problem(r: httpx.Response, status: int, fragment: str) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json", r.headers
    body = r.json()
    assert body["status"] == status and body["type"].startswith("urn:slprnet:problem:")
    assert body["title"] and body["request_id"] == r.headers["x-request-id"]
    assert fragment in body["detail"], body["detail"]
    return body


@pytest.mark.parametrize(
    ("path", "ctype", "body", "query", "status", "fragment"),
    [c[1:] for c in CASES],
    ids=[c[0] for c in CASES],
)
def test_bad_input_is_a_precise_problem(client, path, ctype, body, query, status, fragment) -> None:
    headers = {} if ctype is None else {"content-type": ctype}
    r = client.post(path, content=body, headers=headers, params={"icp": "false", **query})
    check_problem(r, status, fragment)


def test_chunked_body_over_limit(server) -> None:
    """Without Content-Length the limit is enforced while the body streams in."""

    def chunks():
        for _ in range(MAX_BODY_BYTES // 65536 + 2):
            yield b"\0" * 65536

    with httpx.Client(base_url=server.url, timeout=60) as c:
        r = c.post("/v1/poses", content=chunks(), headers={"content-type": RAW})
    check_problem(r, 413, f"exceeds the limit of {MAX_BODY_BYTES} bytes")


def test_multipart_problems(client) -> None:
    r = client.post("/v1/poses", data={"not_file": "x"}, files={"other": ("a.ply", b"ply\n")})
    check_problem(r, 400, "file part named 'file'")
    for ctype in ("multipart/form-data", "multipart/form-data; boundary=zz"):
        r = client.post("/v1/poses", content=b"--zz\r\nnot a part", headers={"content-type": ctype})
        check_problem(r, 400, "multipart/form-data")
    r = client.post("/v1/poses", files={"file": ("cloud.xyz", b"\x01\x02\x03", "application/octet-stream")})
    check_problem(r, 415, "cannot tell the format of the uploaded file 'cloud.xyz'")
    r = client.post(
        "/v1/poses/depth",
        files={"file": ("d.png", png16_bytes(DEPTH), "image/png")},
        data={**{k: str(v) for k, v in INTRINSICS.items()}, "fx": "wide"},
    )
    check_problem(r, 422, "form field fx='wide' is not a number")


def test_unknown_routes_and_methods(client) -> None:
    check_problem(client.get("/v1/nothing"), 404, "no endpoint at GET /v1/nothing")
    r = client.delete("/v1/poses")
    check_problem(r, 405, "DELETE is not allowed on /v1/poses")
    assert "POST" in r.headers["allow"]


def test_slow_garbage_does_not_hang(server) -> None:
    """A client that announces more bytes than it sends is not answered with a 500 or kept forever by
    the service: it closes its side and the server carries on."""
    with socket.create_connection(("127.0.0.1", server.http_port), timeout=5) as s:
        s.sendall(
            b"POST /v1/poses HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
            b"Content-Length: 1200\r\n\r\n" + b"\0" * 100
        )
    with httpx.Client(base_url=server.url, timeout=10) as c:
        assert c.get("/healthz").status_code == 200


def test_server_still_serves_after_bad_input(client, server) -> None:
    for path, ctype, body, query, _, _ in [c[1:] for c in CASES[:5]]:
        client.post(path, content=body, headers={"content-type": ctype} if ctype else {}, params=query)
    r = client.post("/v1/poses", content=GOOD, headers={"content-type": RAW}, params={"icp": "false"})
    assert r.status_code == 200 and r.json()["detections"]
    assert client.get("/readyz").status_code == 200
    metrics = client.get("/metrics").text
    assert 'slprnet_requests_total{code="500"' not in metrics
    assert "Traceback" not in server.log()
