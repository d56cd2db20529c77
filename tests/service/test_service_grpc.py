"""The gRPC front end against the real server: unary, streaming, model info, health, reflection, errors,
and the same detections as HTTP for the same input."""

from __future__ import annotations

import threading

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from service_testlib import (
    CX,
    CY,
    DEPTH_SCALE,
    FX,
    FY,
    HEIGHT,
    MAX_POINTS,
    WIDTH,
    grpc_stub,
    metric,
    npy_bytes,
    png16_bytes,
    render_scene,
    running_server,
    slow_and_quick_frames,
    stream_lock_step,
    stream_when,
)

from service.grpc_api.generated import pose_estimation_pb2 as pb

SCENE = render_scene(seed=7, n_objects=3)
NO_ICP = pb.EstimateOptions(icp=False)


@pytest.fixture(scope="module")
def stub(server):
    channel, stub = grpc_stub(server.grpc_target)
    yield stub
    channel.close()


def cloud_request(points: np.ndarray, **kw) -> pb.EstimatePosesRequest:
    data = np.ascontiguousarray(points, dtype="<f4").tobytes()
    kw.setdefault("options", NO_ICP)
    return pb.EstimatePosesRequest(cloud=pb.PointCloud(data=data, point_count=len(points)), **kw)


def depth_request(data: bytes, encoding: int, **kw) -> pb.EstimatePosesRequest:
    k = pb.Intrinsics(fx=FX, fy=FY, cx=CX, cy=CY, width=WIDTH, height=HEIGHT)
    kw.setdefault("options", NO_ICP)
    return pb.EstimatePosesRequest(
        depth=pb.DepthImage(data=data, encoding=encoding, intrinsics=k, depth_scale=DEPTH_SCALE), **kw
    )


def detections(reply) -> list[tuple]:
    return [
        (d.class_name, d.score, d.visibility, *d.matrix, d.support, d.refinement.method)
        for d in reply.detections
    ]


def http_detections(body: dict) -> list[tuple]:
    return [
        (d["class_name"], d["score"], d["visibility"], *d["matrix"], d["support"], d["refinement"]["method"])
        for d in body["detections"]
    ]


def test_unary_cloud_equals_http(stub, server) -> None:
    reply = stub.EstimatePoses(cloud_request(SCENE.points, frame_id="cam0"), timeout=60)
    assert reply.frame_id == "cam0" and reply.units == "m" and reply.model.name == "transport-test-model"
    assert len(reply.detections) >= 2 and reply.n_points_input == len(SCENE.points)
    t = reply.timing_ms
    assert t.total == pytest.approx(t.decode + t.queue + t.preprocess + t.inference + t.postprocess + t.icp)
    r = httpx.post(
        f"{server.url}/v1/poses",
        content=SCENE.points.astype("<f4").tobytes(),
        headers={"content-type": "application/octet-stream"},
        params={"icp": "false"},
        timeout=60,
    )
    assert detections(reply) == http_detections(r.json())


def test_unary_with_icp_equals_http(stub, server) -> None:
    reply = stub.EstimatePoses(cloud_request(SCENE.points, options=pb.EstimateOptions()), timeout=60)
    assert reply.detections and all(d.refinement.method != "none" for d in reply.detections)
    assert all(d.refinement.HasField("fitness") for d in reply.detections)
    r = httpx.post(
        f"{server.url}/v1/poses",
        content=SCENE.points.astype("<f4").tobytes(),
        headers={"content-type": "application/octet-stream"},
        timeout=60,
    )
    # ICP (Open3D) is not bit-reproducible from call to call: the same request twice differs by ~1e-13 m
    # in the refined pose (measured on the same process, OMP_NUM_THREADS=1). Equal within 1e-9 it must be.
    grpc_dets, http_dets = detections(reply), http_detections(r.json())
    assert len(grpc_dets) == len(http_dets)
    for g, h in zip(grpc_dets, http_dets, strict=True):
        assert (g[0], g[-2], g[-1]) == (h[0], h[-2], h[-1])
        np.testing.assert_allclose(np.array(g[1:-2], dtype=float), np.array(h[1:-2], dtype=float), atol=1e-9)


def test_unary_depth_encodings(stub, server) -> None:
    depth = SCENE.depth_u16()
    replies = [
        stub.EstimatePoses(depth_request(png16_bytes(depth), pb.DEPTH_ENCODING_PNG), timeout=60),
        stub.EstimatePoses(depth_request(npy_bytes(depth), pb.DEPTH_ENCODING_NPY), timeout=60),
        stub.EstimatePoses(depth_request(depth.astype("<u2").tobytes(), pb.DEPTH_ENCODING_RAW16), timeout=60),
    ]
    r = httpx.post(
        f"{server.url}/v1/poses/depth",
        content=png16_bytes(depth),
        headers={"content-type": "image/png"},
        params={"fx": FX, "fy": FY, "cx": CX, "cy": CY, "depth_scale": DEPTH_SCALE, "icp": "false"},
        timeout=60,
    )
    assert r.status_code == 200, r.text
    for reply in replies:
        assert detections(reply) == http_detections(r.json())


def test_options_are_applied(stub) -> None:
    box = pb.Box(min=pb.Vector3(x=-1, y=-1, z=0), max=pb.Vector3(x=-0.06, y=1, z=2))
    reply = stub.EstimatePoses(
        cloud_request(SCENE.points, options=pb.EstimateOptions(icp=False, roi=box)), timeout=60
    )
    assert reply.detections and all(d.position.x < -0.03 for d in reply.detections)
    reply = stub.EstimatePoses(
        cloud_request(
            SCENE.points, options=pb.EstimateOptions(icp=False, max_instances=1, classes=["bunny"])
        ),
        timeout=60,
    )
    assert len(reply.detections) == 1


def test_passes_reach_both_front_ends(stub, server) -> None:
    """A request's network passes: one pass gives the parts a third of the server's three passes' votes,
    the same over HTTP and gRPC."""
    one = stub.EstimatePoses(
        cloud_request(SCENE.points, options=pb.EstimateOptions(icp=False, passes=1)), timeout=60
    )
    three = stub.EstimatePoses(cloud_request(SCENE.points), timeout=60)
    assert len(one.detections) >= 2 and len(three.detections) >= 2
    assert sum(d.support for d in three.detections) > 2 * sum(d.support for d in one.detections)
    r = httpx.post(
        f"{server.url}/v1/poses",
        content=SCENE.points.astype("<f4").tobytes(),
        headers={"content-type": "application/octet-stream"},
        params={"icp": "false", "passes": "1"},
        timeout=60,
    )
    assert detections(one) == http_detections(r.json())


def test_model_info_matches_http(stub, server) -> None:
    info = stub.GetModelInfo(pb.GetModelInfoRequest(), timeout=10)
    http = httpx.get(f"{server.url}/v1/models", timeout=10).json()
    assert info.name == http["name"] and info.n_points == http["n_points"] and info.k == http["k"]
    assert [(c.index, c.name, c.symmetry, c.diameter_m) for c in info.classes] == [
        (c["index"], c["name"], c["symmetry"], c["diameter_m"]) for c in http["classes"]
    ]
    # The transport model was not trained on crops and the server names no default: no crop.
    assert http["default_roi"] is None and not info.HasField("default_roi")


def test_default_roi_setting_is_reported_and_applied(tmp_path, transport_model) -> None:
    from slprnet_client import PoseClient

    box = [-0.05, -0.2, 0.1, 0.2, 0.2, 1.5]  # keeps the parts right of x = -0.05 m
    with running_server(transport_model, tmp_path / "roi.log", default_roi=",".join(map(str, box))) as server:
        http = httpx.get(f"{server.url}/v1/models", timeout=10).json()
        assert http["default_roi"] == box
        channel, stub = grpc_stub(server.grpc_target)
        with channel:
            roi = stub.GetModelInfo(pb.GetModelInfoRequest(), timeout=10).default_roi
            assert [roi.min.x, roi.min.y, roi.min.z, roi.max.x, roi.max.y, roi.max.z] == pytest.approx(box)
        with PoseClient(server.url) as client:
            assert client.model_info().default_roi == pytest.approx(tuple(box))
            cropped = client.estimate(SCENE.points, icp=False)
            everything = client.estimate(SCENE.points, icp=False, roi=[-1, -1, 0, 1, 1, 2])
        assert cropped.n_points_used < everything.n_points_used == len(SCENE.points)
        assert all(d.position[0] > -0.05 for d in cropped.detections)


def test_health_and_reflection(server) -> None:
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    with grpc.insecure_channel(server.grpc_target) as channel:
        health = health_pb2_grpc.HealthStub(channel)
        for service in ("", "slprnet.v1.PoseEstimation"):
            status = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=10).status
            assert status == health_pb2.HealthCheckResponse.SERVING
        refl = reflection_pb2_grpc.ServerReflectionStub(channel)
        answer = next(
            refl.ServerReflectionInfo(
                iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=10
            )
        )
        names = {s.name for s in answer.list_services_response.service}
        assert {"slprnet.v1.PoseEstimation", "grpc.health.v1.Health"} <= names


@pytest.mark.parametrize(
    ("request_", "code", "fragment"),
    [
        (pb.EstimatePosesRequest(), grpc.StatusCode.INVALID_ARGUMENT, "neither a cloud nor a depth image"),
        (
            pb.EstimatePosesRequest(cloud=pb.PointCloud(data=b"\0" * 24, point_count=3)),
            grpc.StatusCode.INVALID_ARGUMENT,
            "point_count=3 needs 36",
        ),
        (
            pb.EstimatePosesRequest(cloud=pb.PointCloud()),
            grpc.StatusCode.INVALID_ARGUMENT,
            "empty point cloud",
        ),
        (
            cloud_request(np.full((64, 3), np.nan)),
            grpc.StatusCode.INVALID_ARGUMENT,
            "0 finite of 64 received",
        ),
        (
            cloud_request(SCENE.points, options=pb.EstimateOptions(classes=["teapot"])),
            grpc.StatusCode.INVALID_ARGUMENT,
            "unknown classes ['teapot']",
        ),
        (
            cloud_request(SCENE.points, options=pb.EstimateOptions(max_instances=0)),
            grpc.StatusCode.INVALID_ARGUMENT,
            "max_instances must be at least 1",
        ),
        (
            cloud_request(SCENE.points, options=pb.EstimateOptions(stop_early=True)),
            grpc.StatusCode.INVALID_ARGUMENT,
            "stop_early needs max_instances",
        ),
        (
            cloud_request(SCENE.points, options=pb.EstimateOptions(track=True)),
            grpc.StatusCode.INVALID_ARGUMENT,
            "options.track is a StreamPoses option",
        ),
        (
            cloud_request(SCENE.points, options=pb.EstimateOptions(passes=17)),
            grpc.StatusCode.INVALID_ARGUMENT,
            "options.passes must lie in 1..16, got 17",
        ),
        (
            cloud_request(SCENE.points, options=pb.EstimateOptions(track_id="cell 1")),
            grpc.StatusCode.INVALID_ARGUMENT,
            "track_id must be 1 to 128 characters of letters, digits and . _ : / @ -, got 'cell 1'",
        ),
        (
            cloud_request(np.zeros((MAX_POINTS + 1, 3))),
            grpc.StatusCode.RESOURCE_EXHAUSTED,
            "exceed the limit",
        ),
        (
            pb.EstimatePosesRequest(depth=pb.DepthImage(data=b"x", encoding=pb.DEPTH_ENCODING_PNG)),
            grpc.StatusCode.INVALID_ARGUMENT,
            "depth.intrinsics",
        ),
        (
            depth_request(b"x", pb.DEPTH_ENCODING_UNSPECIFIED),
            grpc.StatusCode.INVALID_ARGUMENT,
            "depth.encoding must be",
        ),
        (
            depth_request(b"\x89PNG\r\n\x1a\n" + b"\0" * 40, pb.DEPTH_ENCODING_PNG),
            grpc.StatusCode.INVALID_ARGUMENT,
            "PNG",
        ),
        (
            depth_request(b"\0" * 10, pb.DEPTH_ENCODING_RAW16),
            grpc.StatusCode.INVALID_ARGUMENT,
            f"{WIDTH} x {HEIGHT} pixels need {2 * WIDTH * HEIGHT}",
        ),
        (
            depth_request(npy_bytes(np.zeros((HEIGHT, WIDTH + 1), np.uint16)), pb.DEPTH_ENCODING_NPY),
            grpc.StatusCode.INVALID_ARGUMENT,
            "but the request states width",
        ),
    ],
    ids=[
        "empty",
        "count mismatch",
        "no data",
        "all NaN",
        "unknown class",
        "max_instances 0",
        "stop_early without max_instances",
        "track on a unary call",
        "passes 17",
        "malformed track_id",
        "too many points",
        "no intrinsics",
        "no encoding",
        "bad png",
        "short raw16",
        "npy size mismatch",
    ],
)
def test_bad_requests(stub, request_, code, fragment) -> None:
    with pytest.raises(grpc.RpcError) as info:
        stub.EstimatePoses(request_, timeout=30)
    assert info.value.code() == code
    assert fragment in info.value.details()


def test_stream_lock_step_answers_every_frame(stub) -> None:
    """A client that waits for each reply gets all 30 frames answered, in order, none dropped; a bad frame
    gets an error reply and the stream goes on."""
    frames = [cloud_request(SCENE.points, frame_id=f"f{i:02d}") for i in range(30)]
    frames[10] = cloud_request(np.ones((2, 3)), frame_id="f10")
    got = stream_lock_step(stub, frames, timeout=120, wait=60)
    assert [r.frame_id for r in got] == [f"f{i:02d}" for i in range(30)]
    assert [r.frame_index for r in got] == list(range(30))
    assert got[-1].frames_received == 30 and got[-1].frames_dropped == 0
    assert got[10].WhichOneof("outcome") == "error"
    assert (
        got[10].error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
        and "too few points" in got[10].error.message
    )
    good = [r for i, r in enumerate(got) if i != 10]
    assert all(r.WhichOneof("outcome") == "result" for r in good)
    assert len({tuple(detections(r.result)) for r in good}) == 1  # the same frame, the same answer


def test_stream_tracks_the_parts_of_a_static_camera(stub) -> None:
    """With the pose search, a stream's frames after the first start from the previous answer's poses for
    the same frame_id: the parts that stayed put are marked tracked, in the poses of the first frame; a
    frame of another camera (frame_id) starts anew; ``track=false`` searches every frame."""
    search = pb.EstimateOptions(icp=True)

    def frame(frame_id: str, options: pb.EstimateOptions = search) -> pb.EstimatePosesRequest:
        return cloud_request(SCENE.points, frame_id=frame_id, options=options)

    got = stream_lock_step(stub, [frame("cam"), frame("cam"), frame("other"), frame("cam")])
    assert all(r.WhichOneof("outcome") == "result" for r in got)
    first, again, other, third = (r.result.detections for r in got)
    assert len(first) >= 2 and not any(d.tracked for d in first)
    assert not any(d.tracked for d in other)
    well = sum(d.score >= 0.5 for d in first)
    assert well >= 2
    for tracked in (again, third):
        assert len(tracked) == len(first) and all(d.tracked for d in tracked)
        # The parts found well stay where the first frame found them (a poorly explained one may slide).
        for d in (d for d in tracked if d.score >= 0.5):
            position = np.array([d.position.x, d.position.y, d.position.z])
            nearest = min(
                first, key=lambda f: np.linalg.norm(position - [f.position.x, f.position.y, f.position.z])
            )
            assert nearest.class_name == d.class_name and d.score >= 0.9 * nearest.score
            assert np.allclose(d.matrix, nearest.matrix, atol=2e-3), (d.matrix, nearest.matrix)
        assert sum(d.score >= 0.5 for d in tracked) == well
    untracked = pb.EstimateOptions(icp=True, track=False)
    got = stream_lock_step(stub, [frame("cam", untracked), frame("cam", untracked)])
    assert [len(r.result.detections) for r in got] == [len(first)] * 2
    assert not any(d.tracked for r in got for d in r.result.detections)


def test_stream_tracking_setting_is_the_default_a_frame_overrides(tmp_path, transport_model) -> None:
    """``SLPRNET_STREAM_TRACKING=false``: a stream's frames are searched anew unless a frame asks to track."""
    with running_server(transport_model, tmp_path / "untracked.log", stream_tracking="false") as server:
        channel, stub = grpc_stub(server.grpc_target)
        with channel:
            plain, asked = pb.EstimateOptions(icp=True), pb.EstimateOptions(icp=True, track=True)
            got = stream_lock_step(
                stub, [cloud_request(SCENE.points, frame_id="cam", options=o) for o in (plain, plain)]
            )
            assert got[1].result.detections and not any(d.tracked for d in got[1].result.detections)
            got = stream_lock_step(
                stub, [cloud_request(SCENE.points, frame_id="cam", options=o) for o in (asked, asked)]
            )
            assert any(d.tracked for d in got[1].result.detections)


def test_unary_requests_of_one_track_id_track_across_front_ends(stub, server) -> None:
    """A request naming a track_id starts from the poses of the newest answer with that id, whichever front
    end answered it (one store in the engine): the parts that stayed put come back tracked, in the poses
    found first; another id starts anew; a stream frame may not name one."""
    search = pb.EstimateOptions(icp=True, track_id="cell-7/cam")
    first = stub.EstimatePoses(cloud_request(SCENE.points, options=search), timeout=60).detections
    assert len(first) >= 2 and not any(d.tracked for d in first)
    again = stub.EstimatePoses(cloud_request(SCENE.points, options=search), timeout=60).detections
    assert len(again) == len(first) and all(d.tracked for d in again)
    for d in (d for d in again if d.score >= 0.5):
        nearest = min(first, key=lambda f: np.linalg.norm(np.subtract(d.matrix, f.matrix)))
        assert nearest.class_name == d.class_name and np.allclose(d.matrix, nearest.matrix, atol=2e-3)
    r = httpx.post(
        f"{server.url}/v1/poses",
        content=SCENE.points.astype("<f4").tobytes(),
        headers={"content-type": "application/octet-stream"},
        params={"track_id": "cell-7/cam"},
        timeout=60,
    )
    assert r.status_code == 200, r.text
    assert len(r.json()["detections"]) == len(first) and all(d["tracked"] for d in r.json()["detections"])
    fresh = pb.EstimateOptions(icp=True, track_id="cell-8/cam")
    other = stub.EstimatePoses(cloud_request(SCENE.points, options=fresh), timeout=60).detections
    assert len(other) == len(first) and not any(d.tracked for d in other)
    untracked = stub.EstimatePoses(cloud_request(SCENE.points, options=pb.EstimateOptions()), timeout=60)
    assert not any(d.tracked for d in untracked.detections)
    (reply,) = stream_lock_step(stub, [cloud_request(SCENE.points, options=search)])
    assert reply.WhichOneof("outcome") == "error"
    assert reply.error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
    assert "options.track_id is an EstimatePoses option" in reply.error.message


def test_stream_of_one_process_estimates_one_frame_at_a_time(stub, server) -> None:
    """One estimator process (the default): a stream's next frame waits for the one being estimated, so of
    two frames arriving meanwhile the older is dropped (``stream_frames_in_flight`` defaults to 1 here;
    ``test_service_processes`` has the two-process stream)."""
    slow, quick1, quick2 = slow_and_quick_frames(SCENE.points)

    def slow_running() -> bool:
        return metric(server.url, "slprnet_inflight_requests") == 1

    got = stream_when(stub, [(None, slow), (slow_running, quick1), (None, quick2)])
    assert [r.frame_id for r in got] == ["slow", "quick2"] and [r.frame_index for r in got] == [0, 2]
    assert got[-1].frames_received == 3 and got[-1].frames_dropped == 1
    assert all(r.WhichOneof("outcome") == "result" for r in got)


def test_stream_backpressure_latest_frame_wins(stub) -> None:
    """30 frames sent at once to a server that needs tens of ms per frame: older waiting frames are dropped,
    the newest one is always answered, and every frame is either answered or counted as dropped."""
    frames = [cloud_request(SCENE.points, frame_id=f"f{i:02d}") for i in range(30)]
    sent = threading.Event()

    def requests():
        yield from frames
        sent.set()

    got = list(stub.StreamPoses(requests(), timeout=120))
    assert sent.is_set()
    indices = [r.frame_index for r in got]
    assert indices == sorted(set(indices)) and indices[-1] == 29 and got[-1].frame_id == "f29"
    assert got[-1].frames_received == 30
    assert got[-1].frames_dropped == 30 - len(got) > 0
    assert all(r.frame_id == f"f{r.frame_index:02d}" for r in got)
    assert all(r.WhichOneof("outcome") == "result" for r in got)
