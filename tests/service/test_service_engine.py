"""The engine in-process: loading errors, readiness, admission, timings; the stream mailbox; settings."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest
from service_testlib import CX, CY, DEPTH_SCALE, FX, FY, render_scene

from service.core.depth_request import Intrinsics
from service.core.engine import InferenceEngine, ModelUnavailable, warmup_cloud
from service.core.errors import InvalidInput, NotReady, Overloaded, PayloadTooLarge, TimedOut
from service.grpc_api.mailbox import LatestMailbox
from service.settings import Settings, available_cpus, shipped_model_path
from slprnet.pipeline.config import PostprocessConfig
from slprnet.pipeline.estimator import EstimateOptions, EstimateResult


def make_engine(model, **kw) -> InferenceEngine:
    settings = Settings(model_path=model, intra_op_threads=1, **kw)
    return InferenceEngine.load(settings)


@pytest.fixture(scope="module")
def engine(transport_model):
    e = make_engine(transport_model, max_concurrent=1, max_queue=1, max_points=50_000)
    e.warm_up()
    yield e
    e.close()


def test_load_errors_name_the_cause(tmp_path, transport_model) -> None:
    with pytest.raises(ModelUnavailable, match=r"model file not found: .*nope\.onnx"):
        make_engine(tmp_path / "nope.onnx")
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\x08\x07garbage" * 100)
    with pytest.raises(ModelUnavailable, match="cannot load ONNX model"):
        make_engine(corrupt)


def test_unknown_class_model_is_refused(tmp_path) -> None:
    from service_testlib import build_transport_model

    path = build_transport_model(tmp_path / "m.onnx", class_name="no_such_part")
    with pytest.raises(
        ModelUnavailable, match=r"classes \['no_such_part'\] that are not in the object catalog"
    ):
        make_engine(path)


def test_not_ready_until_warm(transport_model) -> None:
    e = make_engine(transport_model, max_concurrent=1)
    try:
        assert not e.ready
        with pytest.raises(NotReady, match="warming up"):
            e.estimate_cloud(np.zeros((100, 3), np.float32))
        assert e.warm_up() > 0 and e.ready
    finally:
        e.close()
    with pytest.raises(NotReady, match="shutting down"):
        e.estimate_cloud(np.zeros((100, 3), np.float32))


def test_estimates_and_timings(engine) -> None:
    scene = render_scene(0)
    result = engine.estimate_cloud(scene.points, EstimateOptions(icp=False), decode_ms=1.5)
    assert len(result.instances) >= 1
    t = result.timing_ms
    assert set(t) >= {"decode", "queue", "preprocess", "inference", "postprocess", "icp", "total"}
    assert t["decode"] == 1.5
    assert t["total"] == pytest.approx(sum(v for k, v in t.items() if k != "total"))
    depth = engine.estimate_depth(
        scene.depth_u16(), Intrinsics(FX, FY, CX, CY), DEPTH_SCALE, EstimateOptions(icp=False)
    )
    # The depth image and the cloud are the same points: the same detections.
    assert len(depth.instances) == len(result.instances)
    for a, b in zip(depth.instances, result.instances, strict=True):
        np.testing.assert_allclose(a.t, b.t, atol=1e-6)
    text = engine.metrics.render().decode()
    assert 'slprnet_stage_duration_seconds_count{stage="inference"}' in text
    assert (
        'slprnet_model_info{k="1024",n_points="2048",name="transport-test-model",version="0.0.0-test"} 1.0'
        in text
    )


def test_pipeline_errors_become_invalid_input(engine) -> None:
    with pytest.raises(InvalidInput, match=r"points must have shape \(N, 3\), got \(10, 4\)"):
        engine.estimate_cloud(np.zeros((10, 4), np.float32))
    with pytest.raises(InvalidInput, match="unknown classes"):
        engine.estimate_cloud(render_scene(0).points, EstimateOptions(classes=["teapot"]))
    with pytest.raises(PayloadTooLarge, match="60000 points exceed the limit of 50000"):
        engine.estimate_cloud(np.zeros((60_000, 3), np.float32))
    with pytest.raises(InvalidInput, match="fx must be a positive finite number"):
        engine.estimate_depth(np.ones((4, 4), np.uint16), Intrinsics(-1.0, 1.0, 1.0, 1.0), 0.001)


def test_admission_refuses_beyond_queue(engine) -> None:
    """1 worker + 1 queue slot: of three simultaneous estimates, the third is refused at once."""
    scene = render_scene(1)
    gate = threading.Event()
    # Both estimates skip ICP and get a minute: what is tested is admission, and a loaded machine (a
    # training job beside the suite) made a searched estimate outlast shorter waits.
    blocker = engine.submit(
        lambda: (gate.wait(10), engine.estimator.estimate(scene.points, EstimateOptions(icp=False)))[1]
    )
    queued = engine.submit_cloud(scene.points, EstimateOptions(icp=False))
    try:
        deadline = time.monotonic() + 5
        while engine.admission.load_state()["running"] == 0 and time.monotonic() < deadline:
            time.sleep(0.01)  # the worker thread picks the blocker up
        assert engine.admission.load_state() == {"running": 1, "queued": 1}
        start = time.perf_counter()
        with pytest.raises(Overloaded, match="1 requests running and 1 queued") as info:
            engine.estimate_cloud(scene.points)
        assert time.perf_counter() - start < 0.5  # refused, not queued
        assert info.value.headers() == {"Retry-After": "1"}
    finally:
        gate.set()
    assert blocker.result(60).instances is not None
    assert queued.result(60).timing_ms["queue"] > 0
    assert engine.admission.load_state() == {"running": 0, "queued": 0}


def test_request_timeout_cancels_queued_work(transport_model) -> None:
    e = make_engine(transport_model, max_concurrent=1, max_queue=4, request_timeout_s=0.2)
    e.set_ready()
    gate = threading.Event()
    try:
        e.submit(lambda: (gate.wait(10), EstimateResult([], {}))[1])
        start = time.perf_counter()
        with pytest.raises(
            TimedOut, match=r"did not finish within its 0.2 s deadline \(it was waiting for a worker\)"
        ):
            asyncio.run(e.estimate_cloud_async(np.zeros((100, 3), np.float32)))
        assert time.perf_counter() - start < 2
    finally:
        gate.set()
        e.close()


def test_mailbox_latest_wins() -> None:
    async def scenario() -> list[int | None]:
        box: LatestMailbox[int] = LatestMailbox()
        assert not box.put(1)
        assert box.put(2)  # 1 was waiting: dropped
        got = [await box.get()]
        waiter = asyncio.create_task(box.get())
        await asyncio.sleep(0)
        box.put(3)
        got.append(await waiter)
        box.put(4)
        box.close()
        got.append(await box.get())
        got.append(await box.get())
        assert (box.received, box.dropped) == (4, 1)
        return got

    assert asyncio.run(scenario()) == [2, 3, 4, None]


def test_mailbox_says_an_item_waits_without_taking_it() -> None:
    """What a stream with frames in flight uses: it looks whether a frame waits, and takes it only when a
    worker is free; a newer frame may replace it meanwhile, and a cancelled look takes nothing."""

    async def scenario() -> None:
        box: LatestMailbox[int] = LatestMailbox()
        looking = asyncio.create_task(box.wait_ready())
        await asyncio.sleep(0)
        looking.cancel()
        with pytest.raises(asyncio.CancelledError):
            await looking
        box.put(1)
        assert await box.wait_ready() and await box.wait_ready()  # looking twice takes nothing
        assert box.put(2)  # replaces the frame nobody took
        assert box.take() == 2
        with pytest.raises(LookupError, match="no item waits"):
            box.take()
        box.close()
        assert not await box.wait_ready()
        assert (box.received, box.dropped) == (2, 1)

    asyncio.run(scenario())


def test_settings_from_environment(monkeypatch) -> None:
    monkeypatch.setenv("SLPRNET_MAX_CONCURRENT", "3")
    monkeypatch.setenv("SLPRNET_LOG_LEVEL", "debug")
    monkeypatch.setenv("SLPRNET_API_KEY", "")
    s = Settings()
    assert s.max_concurrent == 3 and s.log_level == "DEBUG" and s.api_key is None
    assert s.intra_op_threads == available_cpus() >= 1
    assert s.model_path == shipped_model_path() and s.model_path.name == "slprnet.onnx"
    assert s.model_path.parent.name == "artifacts" and s.model_path.parent.parent.name == "model_export"
    monkeypatch.setenv("SLPRNET_API_KEY", "k")
    assert Settings().api_key_bytes() == b"k"


def test_pose_search_settings_reach_the_estimator(monkeypatch, transport_model) -> None:
    defaults = make_engine(transport_model)
    assert defaults.estimator.config.icp.search_starts == 72 and defaults.estimator.config.passes == 3
    assert defaults.estimator.config.alternative_class_prob == 0.05
    assert defaults.estimator.config.alternative_refine_ratio == 0.5
    assert defaults.estimator.config.alternative_skip_fraction == 0.0
    assert defaults.estimator.config.icp.track_distance_factors == (0.05,)
    assert defaults.estimator.workers.workers == available_cpus()
    assert defaults.tracks.capacity == 64 and defaults.tracks.ttl_s == 300.0
    assert defaults.estimator.config.track_verify_ratio == PostprocessConfig().track_verify_ratio
    defaults.close()
    monkeypatch.setenv("SLPRNET_POSE_SEARCH_STARTS", "0")
    monkeypatch.setenv("SLPRNET_POSE_PASSES", "1")
    monkeypatch.setenv("SLPRNET_POSE_ALTERNATIVE_CLASS_PROB", "1")
    monkeypatch.setenv("SLPRNET_POSE_WORKERS", "1")
    monkeypatch.setenv("SLPRNET_POSE_ALTERNATIVE_REFINE_RATIO", "0")
    monkeypatch.setenv("SLPRNET_POSE_ALTERNATIVE_SKIP_FRACTION", "0.8")
    monkeypatch.setenv("SLPRNET_POSE_TRACK_DISTANCE_FACTORS", "[0.2, 0.1, 0.05]")
    monkeypatch.setenv("SLPRNET_REQUEST_TRACKS", "0")
    monkeypatch.setenv("SLPRNET_POSE_TRACK_VERIFY_RATIO", "0.9")
    monkeypatch.setenv("SLPRNET_REQUEST_TRACK_TTL_S", "5")
    fast = make_engine(transport_model)
    assert fast.tracks.capacity == 0 and fast.tracks.ttl_s == 5.0
    assert fast.estimator.config.track_verify_ratio == 0.9
    assert fast.estimator.config.icp.search_starts == 0 and fast.estimator.config.passes == 1
    assert fast.estimator.config.alternative_class_prob == 1.0 and fast.estimator.workers.workers == 1
    assert fast.estimator.config.alternative_refine_ratio == 0.0
    assert fast.estimator.config.alternative_skip_fraction == 0.8
    assert fast.estimator.config.icp.track_distance_factors == (0.2, 0.1, 0.05)
    fast.close()
    for bad in ("[]", "[0.1, -0.05]", "0.05"):
        monkeypatch.setenv("SLPRNET_POSE_TRACK_DISTANCE_FACTORS", bad)
        with pytest.raises(ValueError, match="pose_track_distance_factors"):
            Settings()
    monkeypatch.delenv("SLPRNET_POSE_TRACK_DISTANCE_FACTORS")
    for name, bad in (("SLPRNET_REQUEST_TRACKS", "-1"), ("SLPRNET_REQUEST_TRACK_TTL_S", "0")):
        monkeypatch.setenv(name, bad)
        with pytest.raises(ValueError, match=name.removeprefix("SLPRNET_").lower()):
            Settings()
        monkeypatch.delenv(name)
    monkeypatch.setenv("SLPRNET_POSE_PASSES", "0")
    with pytest.raises(ValueError, match="pose_passes"):
        Settings()


def test_default_roi_setting(monkeypatch) -> None:
    assert Settings().default_roi_box() == "model"
    monkeypatch.setenv("SLPRNET_DEFAULT_ROI", "None")
    assert Settings().default_roi_box() is None
    monkeypatch.setenv("SLPRNET_DEFAULT_ROI", "-0.1,-0.1,0.2,0.1,0.1,0.8")
    assert Settings().default_roi_box() == [-0.1, -0.1, 0.2, 0.1, 0.1, 0.8]
    monkeypatch.setenv("SLPRNET_DEFAULT_ROI", "0,0,1,1,1,0")
    with pytest.raises(ValueError, match=r"default_roi[\s\S]*minimum exceeds maximum on axis z"):
        Settings()
    monkeypatch.setenv("SLPRNET_DEFAULT_ROI", "bin")
    with pytest.raises(ValueError, match=r"default_roi[\s\S]*six comma-separated numbers"):
        Settings()


def test_warm_up_runs_whatever_the_default_crop(transport_model) -> None:
    # A default crop that holds none of the synthetic warm-up view (a floor 1 m away) must not fail the
    # warm-up: it runs on its own box. Requests then get the crop.
    engine = make_engine(transport_model, default_roi="-0.1,-0.1,0.2,0.1,0.1,0.5")
    try:
        assert engine.warm_up() > 0 and engine.ready
        cloud = warmup_cloud([0.1], 2048)
        with pytest.raises(ValueError, match=r"0 of \d+ finite points left after the roi crop"):
            engine.estimator.estimate(cloud)
    finally:
        engine.close()
