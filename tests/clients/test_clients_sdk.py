"""The SDK against a real server on loopback, over HTTP and gRPC: results, options, errors, API key,
retries with backoff, timeouts, streaming and the async client.

The server runs the service tests' rule-based ONNX model (every point nearer than the floor is a part,
its centre pushed 3 cm away from the camera, rotation identity), so the expected answers are known: the
same detections over both transports and both input kinds, identity rotations, positions on the parts.
"""

from __future__ import annotations

import asyncio
import queue
import socket
import threading
import time

import numpy as np
import pytest
from service_testlib import CX, CY, DEPTH_SCALE, FX, FY, render_scene
from slprnet_client import AsyncPoseClient, Frame, PoseClient, PoseServiceError

K = {"fx": FX, "fy": FY, "cx": CX, "cy": CY}


@pytest.fixture(scope="module")
def scene():
    return render_scene(seed=3, n_objects=3)


@pytest.fixture(params=["http", "grpc"])
def url(request, sdk_server) -> str:
    return sdk_server.url if request.param == "http" else f"grpc://{sdk_server.grpc_target}"


@pytest.fixture(scope="module")
def urls(sdk_server) -> dict[str, str]:
    return {"http": sdk_server.url, "grpc": f"grpc://{sdk_server.grpc_target}"}


def test_health_and_model_info(url, api_key) -> None:
    with PoseClient(url, api_key=api_key) as client:
        health = client.health()
        assert health.live and health.ready, health
        info = client.model_info()
    assert info.name == "transport-test-model" and info.version == "0.0.0-test"
    assert info.class_names == ["bunny"] and info.n_points == 2048 and info.k == 1024
    assert info.classes[0].index == 1 and info.classes[0].symmetry == "none"
    assert 0.05 < info.classes[0].diameter_m < 0.2


def test_cloud_and_depth_results_are_typed_and_agree(url, api_key, scene) -> None:
    with PoseClient(url, api_key=api_key) as client:
        cloud = client.estimate(scene.points, frame_id="cam0")
        depth = client.estimate_depth(scene.depth_u16(), K, DEPTH_SCALE, frame_id="cam0")
    for result in (cloud, depth):
        assert result.frame_id == "cam0" and result.units == "m" and result.request_id
        assert result.model.name == "transport-test-model"
        assert len(result.detections) >= 1
        assert result.timing_ms["total"] > 0 and set(result.timing_ms) >= {"inference", "icp", "total"}
        for d in result.detections:
            assert d.class_name == "bunny" and 0 <= d.score <= 1
            M = d.as_matrix()
            assert M.shape == (4, 4) and np.allclose(M[3], [0, 0, 0, 1])
            assert np.allclose(M[:3, 3], d.position) and d.position.shape == (3,)
            assert d.quaternion.shape == (4,) and abs(np.linalg.norm(d.quaternion) - 1) < 1e-9
            M[0, 0] = 99.0  # as_matrix is a copy
            assert d.matrix[0, 0] != 99.0
            with pytest.raises(ValueError):
                d.position[0] = 1.0  # read-only
    # The cloud is the depth image back-projected: the same scene, the same detections.
    a = np.array(sorted(d.position.tolist() for d in cloud.detections))
    b = np.array(sorted(d.position.tolist() for d in depth.detections))
    assert a.shape == b.shape and np.abs(a - b).max() < 2e-3


def test_a_range_encoded_frame_as_a_camera_writes_it(url, api_key, scene) -> None:
    """depth = offset + scale * v with 65535 for no data (a renderer's or a dataset's encoding, here
    v = 0 at 0.3 m): sent as it is, with its offset and invalid value, it gives the answer of the same
    frame in plain units; with the scale only it would have been garbage."""
    units = scene.depth_u16().astype(np.int64)
    near_units = 3000  # 0.3 m: every measured pixel of the scene lies beyond
    assert units[units > 0].min() > near_units
    raw = np.where(units > 0, units - near_units, 65535).astype(np.uint16)
    offset = near_units * DEPTH_SCALE
    with PoseClient(url, api_key=api_key) as client:
        plain = client.estimate_depth(scene.depth_u16(), K, DEPTH_SCALE)
        ranged = client.estimate_depth(raw, K, DEPTH_SCALE, depth_offset=offset, depth_invalid=[65535])
        frame = Frame(depth=raw, depth_scale=DEPTH_SCALE, depth_offset=offset, depth_invalid=[65535])
        streamed = list(client.stream([frame], intrinsics=K))
        with pytest.raises(ValueError, match="depth_offset must be a finite number"):
            client.estimate_depth(raw, K, 1e-3, depth_offset=float("nan"))
    assert len(plain.detections) >= 1
    a = np.array(sorted(d.position.tolist() for d in plain.detections))
    for result in (ranged, streamed[0].result):
        assert result is not None
        b = np.array(sorted(d.position.tolist() for d in result.detections))
        assert a.shape == b.shape and np.abs(a - b).max() < 2e-3


def test_http_and_grpc_give_the_same_detections(urls, api_key, scene) -> None:
    results = {}
    for name, u in urls.items():
        with PoseClient(u, api_key=api_key) as client:
            results[name] = client.estimate(scene.points, max_instances=2, icp=False)
    h, g = results["http"], results["grpc"]
    assert len(h.detections) == len(g.detections) == 2
    for dh, dg in zip(h.detections, g.detections, strict=True):
        assert dh.class_name == dg.class_name and dh.score == pytest.approx(dg.score)
        assert np.allclose(dh.matrix, dg.matrix, atol=1e-9)
        assert dh.refinement.method == dg.refinement.method == "none"


def test_detections_lie_on_the_parts(url, api_key, scene) -> None:
    with PoseClient(url, api_key=api_key) as client:
        result = client.estimate(scene.points, icp=False)
    true_t = np.array([t for _, t in scene.poses])
    for d in result.detections:
        # The rule-based model puts each centre 3 cm behind the surface it saw: within a part's size.
        assert np.linalg.norm(true_t - d.position, axis=1).min() < 0.08
        assert np.allclose(d.rotation, np.eye(3), atol=1e-6)


def test_options_reach_the_server(url, api_key, scene) -> None:
    with PoseClient(url, api_key=api_key) as client:
        one = client.estimate(scene.points, max_instances=1)
        pick = client.estimate(scene.points, max_instances=1, min_score=0.0, stop_early=True)
        left = client.estimate(scene.points, roi=((-1.0, -1.0, 0.0), (-0.05, 1.0, 2.0)), icp=False)
        votes = [
            sum(d.support for d in client.estimate(scene.points, icp=False, passes=n).detections)
            for n in (1, 3)
        ]
        with pytest.raises(PoseServiceError) as info:
            client.estimate(scene.points, classes=["no-such-class"])
    assert len(one.detections) == len(pick.detections) == 1
    assert left.detections and all(d.position[0] < 0.0 for d in left.detections)
    assert votes[1] > 2 * votes[0] > 0  # one network pass: a third of the votes
    assert "no-such-class" in info.value.detail


def test_ros_and_bop_helpers(url, api_key, scene) -> None:
    with PoseClient(url, api_key=api_key) as client:
        d = client.estimate(scene.points, max_instances=1).detections[0]
    ros = d.to_ros_pose()
    assert set(ros) == {"position", "orientation"}
    assert [ros["position"][k] for k in "xyz"] == pytest.approx(d.position.tolist())
    assert [ros["orientation"][k] for k in "xyzw"] == pytest.approx(d.quaternion.tolist())
    fields = d.to_bop(scene_id=2, im_id=7, obj_id=5).split(",")
    assert fields[:3] == ["2", "7", "5"] and float(fields[3]) == pytest.approx(d.score)
    R = np.array([float(v) for v in fields[4].split()]).reshape(3, 3)
    t = np.array([float(v) for v in fields[5].split()])
    assert np.allclose(R, d.rotation) and np.allclose(t, 1000.0 * d.position) and fields[6] == "-1.0"


def test_bad_input_carries_the_servers_detail(url, api_key) -> None:
    with PoseClient(url, api_key=api_key, retries=0) as client:
        with pytest.raises(PoseServiceError) as info:
            client.estimate(np.zeros((5, 3)))
    err = info.value
    assert "too few points" in err.detail and not err.retryable
    if url.startswith("http"):
        assert err.status == 422 and err.title == "Invalid input" and err.type.endswith("invalid-input")
        assert err.request_id
    else:
        assert err.code == "INVALID_ARGUMENT" and err.status is None


def test_malformed_input_fails_before_sending(url, api_key) -> None:
    with PoseClient(url, api_key=api_key) as client:
        with pytest.raises(ValueError, match=r"shape \(N, 3\), got \(4, 2\)"):
            client.estimate(np.zeros((4, 2)))
        with pytest.raises(ValueError, match="uint16 or float"):
            client.estimate_depth(np.zeros((8, 8), dtype=np.int32), K, 0.001)
        with pytest.raises(ValueError, match="lack 'cy'"):
            client.estimate_depth(np.zeros((8, 8), dtype=np.uint16), {"fx": 1, "fy": 1, "cx": 1}, 0.001)
        with pytest.raises(ValueError, match="width=9"):
            client.estimate_depth(np.zeros((8, 8), dtype=np.uint16), {**K, "width": 9}, 0.001)
        with pytest.raises(ValueError, match="roi"):
            client.estimate(np.zeros((40, 3)), roi=(1, 2, 3))
        with pytest.raises(ValueError, match="stop_early needs max_instances"):
            client.estimate(np.zeros((40, 3)), stop_early=True)
        with pytest.raises(ValueError, match="track_id must be 1 to 128 characters"):
            client.estimate(np.zeros((40, 3)), track_id="bin camera")
        with pytest.raises(ValueError, match="passes must be a whole number from 1 to 16, got 0"):
            client.estimate(np.zeros((40, 3)), passes=0)


def test_api_key_is_required_and_sent(url, api_key, scene) -> None:
    with PoseClient(url, retries=0) as client:
        with pytest.raises(PoseServiceError) as info:
            client.model_info()
        assert client.health().ready  # health needs no key
    err = info.value
    assert err.status == 401 if url.startswith("http") else err.code == "UNAUTHENTICATED"
    assert "API key" in err.detail
    with PoseClient(url, api_key="wrong-key", retries=0) as client, pytest.raises(PoseServiceError):
        client.model_info()


def test_overload_is_retried_with_backoff(url, api_key, scene) -> None:
    """The server runs one estimate at a time with no queue: a concurrent call is refused with 503 /
    RESOURCE_EXHAUSTED and Retry-After 1 s. Without retries that surfaces; with retries it succeeds."""
    errors: list[BaseException] = []
    done = threading.Event()

    def hog() -> None:
        with PoseClient(url, api_key=api_key, retries=0) as c:
            try:
                while not done.is_set():
                    c.estimate(scene.points)
            except PoseServiceError as exc:  # refused while the other thread held the worker
                errors.append(exc)

    thread = threading.Thread(target=hog)
    thread.start()
    try:
        time.sleep(0.3)
        with PoseClient(url, api_key=api_key, retries=0) as c:
            refused = None
            for _ in range(20):
                try:
                    c.estimate(scene.points)
                except PoseServiceError as exc:
                    refused = exc
                    break
        assert refused is not None, "a second concurrent estimate was never refused"
        assert refused.retryable and refused.retry_after == pytest.approx(1.0)
        assert refused.status == 503 if url.startswith("http") else refused.code == "RESOURCE_EXHAUSTED"
    finally:
        done.set()
        thread.join(60)
    # One long estimate holds the only worker; a retrying client is refused, waits out Retry-After
    # (1 s, longer than its own backoff) and then gets its answer.
    busy = threading.Thread(target=lambda: PoseClient(url, api_key=api_key).estimate(scene.points))
    busy.start()
    time.sleep(0.15)
    # Enough retries to outlast the busy estimate on a loaded machine (each waits out Retry-After, 1 s).
    with PoseClient(url, api_key=api_key, retries=10, backoff=0.05) as c:
        start = time.monotonic()
        result = c.estimate(scene.points)
        elapsed = time.monotonic() - start
    busy.join(60)
    assert result.detections
    assert elapsed >= 0.95, (
        f"answered after {elapsed:.2f} s: the first attempt was not refused, or not retried late"
    )


def test_unreachable_server_retries_then_fails(url) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens once the socket closes
    dead = f"{url.split('://')[0]}://127.0.0.1:{port}"
    with PoseClient(dead, retries=2, backoff=0.2, timeout=5) as client:
        start = time.monotonic()
        with pytest.raises(PoseServiceError) as info:
            client.model_info()
        elapsed = time.monotonic() - start
        assert not client.health().live
    err = info.value
    assert err.code == "UNAVAILABLE" and err.attempts == 3 and err.retryable
    # Two retries: 0.2 s and 0.4 s of backoff (at most 10 % jitter off each).
    assert 0.5 < elapsed < 5.0


def test_silent_server_times_out(url) -> None:
    """A socket that accepts and never answers: the call ends after the timeout, it does not hang."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    port = listener.getsockname()[1]
    try:
        with PoseClient(f"{url.split('://')[0]}://127.0.0.1:{port}", timeout=1.0, retries=0) as client:
            start = time.monotonic()
            with pytest.raises(PoseServiceError) as info:
                client.model_info()
            elapsed = time.monotonic() - start
    finally:
        listener.close()
    assert elapsed < 5.0
    assert info.value.code in ("DEADLINE_EXCEEDED", "UNAVAILABLE")


def test_stream_yields_every_answered_frame(url, api_key, scene) -> None:
    frames = [
        Frame(points=scene.points, frame_id="a"),
        ("b", scene.depth_u16()),
        Frame(points=np.zeros((3, 3)), frame_id="bad"),  # too few points: an error reply, the stream goes on
        Frame(depth=scene.depth_u16(), frame_id="c"),
    ]
    answered: queue.Queue = queue.Queue()

    def one_at_a_time():  # the next frame only once the last was answered: nothing is superseded
        for i, frame in enumerate(frames):
            yield frame
            if i < len(frames) - 1:
                answered.get(timeout=60)

    results = []
    with PoseClient(url, api_key=api_key) as client:
        for r in client.stream(one_at_a_time(), intrinsics=K, depth_scale=DEPTH_SCALE):
            results.append(r)
            answered.put(r)
    by_id = {r.frame_id: r for r in results}
    assert set(by_id) == {"a", "b", "bad", "c"}
    assert [r.frame_index for r in results] == [0, 1, 2, 3]
    assert all(by_id[k].ok and by_id[k].result.detections for k in "abc")
    assert not by_id["bad"].ok and "too few points" in str(by_id["bad"].error)


@pytest.mark.parametrize("track", [None, False])
def test_a_stream_tracks_a_static_camera(url, api_key, scene, track) -> None:
    """A frame after the first starts from the stream's last poses (over gRPC the server's default, over
    HTTP through a track_id of the stream's own) and its detections say they were tracked, unless the
    stream asks not to track."""
    answered: queue.Queue = queue.Queue()

    def one_at_a_time():
        yield scene.points
        answered.get(timeout=60)
        yield scene.points

    with PoseClient(url, api_key=api_key) as client:
        results = []
        for r in client.stream(one_at_a_time(), frame_id="cam", track=track):
            results.append(r)
            answered.put(r)
    assert len(results) == 2 and all(r.ok for r in results)
    first, second = (r.result.detections for r in results)
    assert first and len(second) == len(first) and not any(d.tracked for d in first)
    assert all(d.tracked == (track is None) for d in second)
    with (
        PoseClient(url, api_key=api_key) as client,
        pytest.raises(ValueError, match="track must be True, False or None, got 'yes'"),
    ):
        list(client.stream([scene.points], track="yes"))  # type: ignore[arg-type]


def test_requests_naming_a_track_id_track_a_static_camera(url, api_key, scene) -> None:
    """Single requests of one ``track_id`` (HTTP and unary gRPC): the second starts from the first's poses
    and its detections say so, the parts found well in the same poses; a depth request of another id starts
    anew."""
    track_id = f"sdk-{url.split(':')[0]}"
    with PoseClient(url, api_key=api_key) as client:
        first = client.estimate(scene.points, track_id=track_id).detections
        second = client.estimate(scene.points, track_id=track_id).detections
        depth = client.estimate_depth(scene.depth_u16(), K, DEPTH_SCALE, track_id=f"{track_id}-depth")
    assert first and not any(d.tracked for d in first)
    assert len(second) == len(first) and all(d.tracked for d in second)
    well = [d for d in second if d.score >= 0.5]  # a poorly explained part may slide
    assert well
    for d in well:
        assert min(np.abs(d.matrix - f.matrix).max() for f in first) < 2e-3
    assert depth.detections and not any(d.tracked for d in depth.detections)


def test_grpc_stream_drops_frames_under_backpressure(urls, api_key, scene) -> None:
    with PoseClient(urls["grpc"], api_key=api_key) as client:
        results = list(client.stream([(str(i), scene.points) for i in range(8)]))
    assert results and results[-1].frame_id == "7"  # the latest frame is always answered
    last = results[-1]
    assert last.frames_received == 8 and last.frames_dropped == 8 - len(results) > 0


def test_stream_rejects_a_malformed_frame(url, api_key, scene) -> None:
    with PoseClient(url, api_key=api_key) as client, pytest.raises(ValueError, match="frame 1"):
        list(client.stream([scene.points, np.zeros((4, 4, 4))]))


def test_async_client(url, api_key, scene) -> None:
    async def main():
        async with AsyncPoseClient(url, api_key=api_key) as client:
            health = await client.health()
            info = await client.model_info()
            cloud = await client.estimate(scene.points, max_instances=2)
            depth = await client.estimate_depth(scene.depth_u16(), K, DEPTH_SCALE)
            with pytest.raises(PoseServiceError):
                await client.estimate(np.zeros((5, 3)))

            async def frames():
                for i in range(2):
                    await asyncio.sleep(0.8)
                    yield (f"f{i}", scene.points)

            streamed = [r async for r in client.stream(frames())]
            return health, info, cloud, depth, streamed

    health, info, cloud, depth, streamed = asyncio.run(main())
    assert health.ready and info.class_names == ["bunny"]
    assert len(cloud.detections) == 2 and depth.detections
    assert [r.frame_id for r in streamed] == ["f0", "f1"] and all(r.ok for r in streamed)


def test_bad_urls_are_refused() -> None:
    for bad in ("ftp://host:1", "localhost:8000", "http://host:8000/v1", "http://"):
        with pytest.raises(ValueError):
            PoseClient(bad)
    with pytest.raises(ValueError, match="timeout"):
        PoseClient("http://localhost:8000", timeout=0)
