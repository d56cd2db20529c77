"""Deadlines that stop work: a client's ``timeout`` (HTTP) or gRPC deadline ends its estimate where it is,
the answer is a distinct timeout problem (504 / DEADLINE_EXCEEDED) the SDK does not retry, and a server
shutting down gives in-flight work its grace period, not the work's own longer deadline."""

from __future__ import annotations

import signal
import threading
import time

import grpc
import httpx
import pytest
from service_testlib import grpc_stub, metric, render_scene, start_server, wait_for
from slprnet_client import PoseClient, PoseServiceError

from service.grpc_api.generated import pose_estimation_pb2 as pb

# The pose search over a dozen parts: seconds with the transport model on one worker.
SCENE = render_scene(seed=11, n_objects=12)
RAW = SCENE.points.astype("<f4").tobytes()
OCTET = {"content-type": "application/octet-stream"}


@pytest.fixture(scope="module")
def slow_server(tmp_path_factory, transport_model):
    server = start_server(
        transport_model, tmp_path_factory.mktemp("logs") / "deadlines.log", max_concurrent=1, pose_workers=1
    )
    yield server
    assert server.stop() == 0


@pytest.fixture(scope="module")
def full_seconds(slow_server) -> float:
    """The premise: the whole estimate takes long enough that a stop at a deadline shows."""
    start = time.monotonic()
    r = httpx.post(f"{slow_server.url}/v1/poses", content=RAW, headers=OCTET, timeout=120)
    elapsed = time.monotonic() - start
    assert r.status_code == 200, r.text
    assert elapsed > 2.0, f"the slow request took only {elapsed:.2f} s"
    return elapsed


def _idle(url: str) -> bool:
    return metric(url, "slprnet_inflight_requests") == 0


def test_http_timeout_stops_the_estimate_with_a_504(slow_server, full_seconds) -> None:
    start = time.monotonic()
    r = httpx.post(
        f"{slow_server.url}/v1/poses", params={"timeout": 0.5}, content=RAW, headers=OCTET, timeout=60
    )
    answered = time.monotonic() - start
    assert r.status_code == 504, r.text
    problem = r.json()
    assert problem["type"] == "urn:slprnet:problem:deadline-exceeded" and problem["status"] == 504
    assert "0.5 s deadline" in problem["detail"], problem
    assert "Retry-After" not in r.headers
    assert answered < 0.5 + 0.5 * full_seconds, (answered, full_seconds)
    # The work stopped, not only the wait: the worker is free long before the whole estimate would end.
    wait_for(lambda: _idle(slow_server.url), "the stopped estimate to leave its worker", 0.5 * full_seconds)
    after = time.monotonic() - start
    assert after < 0.5 + 0.6 * full_seconds, (after, full_seconds)
    bad = httpx.post(f"{slow_server.url}/v1/poses", params={"timeout": 0}, content=RAW, headers=OCTET)
    assert bad.status_code == 422 and "timeout" in bad.text


def test_grpc_deadline_stops_the_estimate(slow_server, full_seconds) -> None:
    channel, stub = grpc_stub(slow_server.grpc_target)
    request = pb.EstimatePosesRequest(cloud=pb.PointCloud(data=RAW, point_count=len(SCENE.points)))
    start = time.monotonic()
    with pytest.raises(grpc.RpcError) as info:
        stub.EstimatePoses(request, timeout=0.5)
    channel.close()
    assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    wait_for(lambda: _idle(slow_server.url), "the stopped estimate to leave its worker", 0.6 * full_seconds)
    assert time.monotonic() - start < 0.5 + 0.7 * full_seconds


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_the_sdk_does_not_retry_a_deadline(slow_server, full_seconds, transport) -> None:
    url = slow_server.url if transport == "http" else f"grpc://{slow_server.grpc_target}"
    before = metric(slow_server.url, 'slprnet_rejected_requests_total{reason="timeout"}')
    with PoseClient(url, timeout=0.5, retries=5) as client:
        start = time.monotonic()
        with pytest.raises(PoseServiceError) as info:
            client.estimate(SCENE.points)
        elapsed = time.monotonic() - start
    error = info.value
    assert (error.status, error.code) in ((504, None), (None, "DEADLINE_EXCEEDED")), error
    assert not error.retryable and error.attempts == 1, error
    assert elapsed < 0.5 + 0.5 * full_seconds, elapsed
    wait_for(lambda: _idle(slow_server.url), "the stopped estimate to leave its worker", 0.6 * full_seconds)
    if transport == "http":
        after = metric(slow_server.url, 'slprnet_rejected_requests_total{reason="timeout"}')
        assert after == before + 1


def test_shutdown_keeps_its_grace_with_work_in_flight(tmp_path, transport_model, full_seconds) -> None:
    """SIGTERM with a request that may run for a minute and a 0.5 s grace: the request is answered 504
    at the end of the grace, and the server exits 0 soon after, not when the work would have ended."""
    server = start_server(
        transport_model, tmp_path / "grace.log", max_concurrent=1, pose_workers=1, shutdown_grace_s=0.5
    )
    got: dict[str, object] = {}

    def slow() -> None:
        r = httpx.post(
            f"{server.url}/v1/poses", params={"timeout": 60}, content=RAW, headers=OCTET, timeout=60
        )
        got["status"], got["body"] = r.status_code, r.text

    thread = threading.Thread(target=slow)
    try:
        thread.start()
        wait_for(lambda: metric(server.url, "slprnet_inflight_requests") == 1, "the request to run", 30)
        server.proc.send_signal(signal.SIGTERM)
        signalled = time.monotonic()
        assert server.proc.wait(30) == 0
        exited = time.monotonic() - signalled
        thread.join(30)
    finally:
        server.stop()
    assert got.get("status") == 504 and "deadline" in str(got.get("body")), got
    assert exited < 0.5 + 0.6 * full_seconds, (exited, full_seconds)
