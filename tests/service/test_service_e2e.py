"""End to end with the trained model: generated bin scenes sent over HTTP (every body encoding and a depth
image) and gRPC (unary and a 30-frame stream) give poses that match the ground truth, and both front ends
give identical detections. Skipped until ``model_export/artifacts/slprnet.onnx`` exists.

A ground-truth instance counts as found when a detection of its class lies within the Siléane criterion:
Brégier pose distance (symmetry-aware) below 0.1 x diameter. Only instances with occlusion below 0.5 are
required; "most" means at least 60 % of them.
"""

from __future__ import annotations

import httpx
import numpy as np
import pytest
from model_floor import require
from service_testlib import grpc_stub, npy_bytes, pcd_bytes, ply_bytes, png16_bytes, stream_lock_step

from service.grpc_api.generated import pose_estimation_pb2 as pb

MIN_RECALL = 0.6
MAX_OCCLUSION = 0.5
DISTANCE_FACTOR = 0.1


@pytest.fixture(scope="module")
def catalog():
    from slprnet.objects.catalog import load_catalog

    return load_catalog(include_user=False)


def generate_bins(model_server, catalog, parts: tuple[int, int], seed: int) -> list[dict]:
    """Three bins like the shipped model's test split: hard preset (a pile in the bin, noise on), one class
    per bin, ``parts`` (min, max) parts each. The easy preset (a few parts spread flat over a wide floor)
    is outside what the model was trained on: it found none of them."""
    from slprnet.scenes.generator import SceneGenerator
    from slprnet.scenes.presets import apply_preset
    from slprnet.scenes.scene_object import SceneObject

    info = httpx.get(f"{model_server.url}/v1/models", timeout=10).json()
    objects = [SceneObject.from_spec(catalog.get(c["name"])) for c in info["classes"]]
    config = apply_preset(
        "hard", objects, {"min_objects": parts[0], "max_objects": parts[1], "mode": "single"}
    )
    gen = SceneGenerator(objects, config, nthreads=1)
    try:
        out = []
        for i in range(3):
            s = gen.generate(i, seed=seed)
            s["class_names"] = [o.name for o in objects]
            out.append(s)
        return out
    finally:
        gen.close()


@pytest.fixture(scope="module")
def scenes(model_server, catalog):
    """Full bins of 20-30 parts, for the single requests."""
    return generate_bins(model_server, catalog, (20, 30), seed=1234)


@pytest.fixture(scope="module")
def stream_scenes(model_server, catalog):
    """Smaller piles of 8-12 parts for the 30-frame stream: the stream's own claims (every frame answered
    in order, none dropped, each matching its bin) do not need full bins, and 30 of those cost 3.5
    minutes of the suite; the single requests above cover full bins."""
    return generate_bins(model_server, catalog, (8, 12), seed=4321)


def full_cloud(scene) -> np.ndarray:
    from slprnet.pipeline.preprocess import depth_to_points

    fx, fy, cx, cy = scene["intrinsics"]
    return depth_to_points(scene["depth"], fx, fy, cx, cy, float(scene["depth_scale"])).astype(np.float32)


def on_part(detection: dict, scene, i: int, catalog) -> bool:
    """Whether the detection is ground-truth instance ``i`` by the Siléane criterion: its class, and a
    Brégier pose distance below 0.1 x diameter."""
    from slprnet.geometry.pose_distance import pose_distance

    name = scene["class_names"][int(scene["inst_class"][i]) - 1]
    if detection["class_name"] != name:
        return False
    spec = catalog.get(name)
    T = np.array(detection["matrix"]).reshape(4, 4)
    dist = pose_distance(
        T[:3, :3], T[:3, 3], scene["inst_R"][i], scene["inst_t"][i], spec.Lambda, spec.symmetry
    )
    return bool(dist < DISTANCE_FACTOR * spec.diameter_m)


def recall(detections: list[dict], scene, catalog) -> float:
    wanted = [i for i, occ in enumerate(scene["inst_occlusion"]) if occ < MAX_OCCLUSION]
    assert wanted, "the scene has no visible instance"
    found = sum(any(on_part(d, scene, i, catalog) for d in detections) for i in wanted)
    return found / len(wanted)


def same_detections(a: list[dict], b: list[dict]) -> bool:
    """Same classes in the same order, poses equal within 1e-9 (ICP in Open3D is not bit-reproducible
    from call to call; it differs by ~1e-13 m)."""
    return len(a) == len(b) and all(
        x["class_name"] == y["class_name"] and np.allclose(x["matrix"], y["matrix"], atol=1e-9, rtol=0)
        for x, y in zip(a, b, strict=True)
    )


def test_the_shipped_models_stages_are_reported_alike_over_http_and_grpc(model_server) -> None:
    """The rotation stage and the segment stage feeding it are one model: GET /v1/models and gRPC's
    GetModelInfo describe them the same way."""
    http = httpx.get(f"{model_server.url}/v1/models", timeout=10).json()
    stage = http["rotation_stage"]
    assert stage is not None and stage["segment_points"] > 0 and stage["crop_points"] > 0
    channel, stub = grpc_stub(model_server.grpc_target)
    with channel:
        info = stub.GetModelInfo(pb.GetModelInfoRequest(), timeout=10).rotation_stage
    assert (info.grid_size, info.crop_points, info.hypotheses, info.segment_points) == (
        stage["grid_size"],
        stage["crop_points"],
        stage["hypotheses"],
        stage["segment_points"],
    )


def test_http_every_encoding_matches_ground_truth(model_server, scenes, catalog) -> None:
    scene = scenes[0]
    pts = full_cloud(scene)
    bodies = {
        "raw": (pts.astype("<f4").tobytes(), "application/octet-stream"),
        "npy": (npy_bytes(pts), "application/x-npy"),
        "ply": (ply_bytes(pts), "application/x-ply"),
        "pcd": (pcd_bytes(pts), "application/x-pcd"),
        "json": (b'{"points": ' + str(pts.astype(np.float64).tolist()).encode() + b"}", "application/json"),
    }
    # The bin's part as the class filter, as a cell that knows its bin sends it: five full searches as
    # every class the network hesitated between would cost a minute more, and the depth-image and gRPC
    # unary tests below run without a filter.
    part = scene["class_names"][int(scene["inst_class"][0]) - 1]
    found = {}
    recalls = {}
    with httpx.Client(base_url=model_server.url, timeout=120) as c:
        for name, (body, ctype) in bodies.items():
            r = c.post("/v1/poses", content=body, headers={"content-type": ctype}, params={"classes": part})
            assert r.status_code == 200, (name, r.text)
            dets = r.json()["detections"]
            recalls[name] = recall(dets, scene, catalog)
            found[name] = dets
    assert all(same_detections(dets, found["raw"]) for dets in found.values())
    require(min(recalls.values()) >= MIN_RECALL, f"recall per encoding {recalls}")


def test_http_depth_image_matches_ground_truth(model_server, scenes, catalog) -> None:
    scene = scenes[1]
    fx, fy, cx, cy = scene["intrinsics"]
    w, h = scene["image_size"]
    params = {
        "fx": fx,
        "fy": fy,
        "cx": cx,
        "cy": cy,
        "depth_scale": float(scene["depth_scale"]),
        "width": int(w),
        "height": int(h),
    }
    r = httpx.post(
        f"{model_server.url}/v1/poses/depth",
        content=png16_bytes(scene["depth"]),
        headers={"content-type": "image/png"},
        params=params,
        timeout=120,
    )
    assert r.status_code == 200, r.text
    depth_recall = recall(r.json()["detections"], scene, catalog)
    cloud = httpx.post(
        f"{model_server.url}/v1/poses",
        content=full_cloud(scene).tobytes(),
        headers={"content-type": "application/octet-stream"},
        timeout=120,
    ).json()
    # The server's back-projection and ours agree to float32 rounding, and the pose search may settle a
    # borderline part differently on such a difference: the same parts, give or take one in twenty.
    by_depth, by_cloud = r.json()["detections"], cloud["detections"]
    assert abs(len(by_depth) - len(by_cloud)) <= max(1, len(by_cloud) // 20), (len(by_depth), len(by_cloud))
    shared = sum(
        any(
            d["class_name"] == c["class_name"]
            and np.linalg.norm(
                np.array(d["matrix"]).reshape(4, 4)[:3, 3] - np.array(c["matrix"]).reshape(4, 4)[:3, 3]
            )
            < 1e-3
            for c in by_cloud
        )
        for d in by_depth
    )
    assert shared >= 0.9 * len(by_depth), (shared, len(by_depth))
    require(depth_recall >= MIN_RECALL, f"depth-image recall {depth_recall:.2f}")


def grpc_dets(result) -> list[dict]:
    return [{"class_name": d.class_name, "matrix": list(d.matrix)} for d in result.detections]


def test_grpc_unary_matches_http_and_ground_truth(model_server, scenes, catalog) -> None:
    scene = scenes[2]
    pts = full_cloud(scene)
    channel, stub = grpc_stub(model_server.grpc_target)
    try:
        reply = stub.EstimatePoses(
            pb.EstimatePosesRequest(cloud=pb.PointCloud(data=pts.tobytes(), point_count=len(pts))),
            timeout=120,
        )
    finally:
        channel.close()
    http = httpx.post(
        f"{model_server.url}/v1/poses",
        content=pts.tobytes(),
        headers={"content-type": "application/octet-stream"},
        timeout=120,
    ).json()
    assert same_detections(grpc_dets(reply), http["detections"])
    np.testing.assert_allclose([d.score for d in reply.detections], [d["score"] for d in http["detections"]])
    unary_recall = recall(grpc_dets(reply), scene, catalog)
    require(unary_recall >= MIN_RECALL, f"gRPC unary recall {unary_recall:.2f}")


def test_grpc_stream_of_30_frames_matches_ground_truth(model_server, stream_scenes, catalog) -> None:
    scenes = stream_scenes
    frames = []
    for i in range(30):
        s = scenes[i % 3]
        fx, fy, cx, cy = s["intrinsics"]
        w, h = s["image_size"]
        k = pb.Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=int(w), height=int(h))
        depth = pb.DepthImage(
            data=png16_bytes(s["depth"]),
            encoding=pb.DEPTH_ENCODING_PNG,
            intrinsics=k,
            depth_scale=float(s["depth_scale"]),
        )
        # A cell streaming from a single-class bin names its part (which also skips the search of
        # alternative classes; the unary and HTTP tests above run without a class filter).
        part = s["class_names"][int(s["inst_class"][0]) - 1]
        options = pb.EstimateOptions(classes=[part])
        frames.append(pb.EstimatePosesRequest(depth=depth, options=options, frame_id=f"frame-{i:02d}"))
    channel, stub = grpc_stub(model_server.grpc_target)
    try:
        got = stream_lock_step(stub, frames, timeout=600)
    finally:
        channel.close()
    assert [r.frame_id for r in got] == [f"frame-{i:02d}" for i in range(30)]
    assert got[-1].frames_dropped == 0
    for r in got:
        assert r.WhichOneof("outcome") == "result", r.error.message
    stream_recalls = [recall(grpc_dets(r.result), scenes[i % 3], catalog) for i, r in enumerate(got)]
    require(min(stream_recalls) >= MIN_RECALL, f"lowest recall over the stream {min(stream_recalls):.2f}")


def correct_parts(detections: list[dict], scene, catalog) -> int:
    """How many detections lie on a ground-truth part (:func:`on_part`), however occluded that part is: a
    pose a robot could pick."""
    parts = range(len(scene["inst_class"]))
    return sum(any(on_part(d, scene, i, catalog) for i in parts) for d in detections)


def test_pick_request_stops_early_with_correct_parts(model_server, scenes, catalog) -> None:
    """A pick request (``max_instances=3, min_score=0.5, stop_early``) on a full bin, over HTTP and gRPC:
    the same three parts from both, each scoring at least 0.5 and in a pose within the Siléane criterion
    of a real part."""
    scene = scenes[0]
    pts = full_cloud(scene)
    http = httpx.post(
        f"{model_server.url}/v1/poses",
        content=pts.tobytes(),
        headers={"content-type": "application/octet-stream"},
        params={"max_instances": 3, "min_score": 0.5, "stop_early": "true"},
        timeout=120,
    )
    assert http.status_code == 200, http.text
    dets = http.json()["detections"]
    channel, stub = grpc_stub(model_server.grpc_target)
    try:
        reply = stub.EstimatePoses(
            pb.EstimatePosesRequest(
                cloud=pb.PointCloud(data=pts.tobytes(), point_count=len(pts)),
                options=pb.EstimateOptions(max_instances=3, min_score=0.5, stop_early=True),
            ),
            timeout=120,
        )
    finally:
        channel.close()
    assert same_detections(grpc_dets(reply), dets)
    assert len(dets) == 3 and all(d["score"] >= 0.5 for d in dets), [d["score"] for d in dets]
    correct = correct_parts(dets, scene, catalog)
    require(correct == 3, f"{correct} of the 3 parts of a pick request in a correct pose")
