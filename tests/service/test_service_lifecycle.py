"""``slprnet serve`` as a process: refuses to start on a missing or corrupt model, shuts down gracefully."""

from __future__ import annotations

import signal
import subprocess
import threading
import time

import httpx
import pytest
from service_testlib import REPO, serve_command, server_env, start_server

from service.grpc_api.generated import pose_estimation_pb2 as pb


def run_serve(model, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    env = server_env(model, http_port=0, grpc_port=0)
    return subprocess.run(
        serve_command(False, *args), env=env, capture_output=True, text=True, timeout=timeout, cwd=REPO
    )


def test_missing_model_exits_with_a_clear_message(tmp_path) -> None:
    proc = run_serve(tmp_path / "absent.onnx")
    assert proc.returncode == 2
    assert "slprnet serve: error: cannot serve: model file not found:" in proc.stderr
    assert "absent.onnx" in proc.stderr and "Traceback" not in proc.stderr


def test_corrupt_model_exits_with_a_clear_message(tmp_path) -> None:
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(b"this is not an onnx file" * 50)
    proc = run_serve(bad)
    assert proc.returncode == 2
    assert "cannot serve: cannot load ONNX model" in proc.stderr and "Traceback" not in proc.stderr


def test_model_without_metadata_exits(tmp_path, transport_model) -> None:
    import onnx

    model = onnx.load(str(transport_model))
    del model.metadata_props[:]
    path = tmp_path / "no_meta.onnx"
    onnx.save(model, str(path))
    proc = run_serve(path)
    assert proc.returncode == 2
    assert "model metadata lacks" in proc.stderr


def test_invalid_settings_exit(transport_model) -> None:
    proc = run_serve(transport_model, "--max-concurrent", "0")
    assert proc.returncode == 2 and "invalid settings: max_concurrent" in proc.stderr


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("0.05, 0.1", 'error parsing value for field "pose_track_distance_factors"'),
        ("[0.1, -0.05]", "pose_track_distance_factors.1: Input should be greater than 0"),
    ],
)
def test_invalid_environment_settings_exit(transport_model, value: str, message: str) -> None:
    """A list setting from the environment: not JSON, or a value out of range, is a clear exit."""
    env = server_env(transport_model, http_port=0, grpc_port=0)
    env["SLPRNET_POSE_TRACK_DISTANCE_FACTORS"] = value
    proc = subprocess.run(serve_command(False), env=env, capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 2 and f"invalid settings: {message}" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


def test_sigterm_finishes_in_flight_requests(tmp_path, transport_model) -> None:
    """SIGTERM while a request runs: that request still gets its 200, readiness flips, the process exits 0."""
    from service_testlib import grpc_stub, render_scene

    scene = render_scene(seed=2, n_objects=3)
    raw = scene.points.astype("<f4").tobytes()
    server = start_server(transport_model, tmp_path / "sigterm.log", max_concurrent=1, max_queue=4)
    try:
        results: dict[str, object] = {}

        def slow_http() -> None:
            r = httpx.post(
                f"{server.url}/v1/poses",
                content=raw,
                headers={"content-type": "application/octet-stream"},
                timeout=60,
            )
            results["http"] = (r.status_code, len(r.json().get("detections", [])))
            results["http_done"] = time.monotonic()

        def slow_grpc() -> None:
            channel, stub = grpc_stub(server.grpc_target)
            reply = stub.EstimatePoses(
                pb.EstimatePosesRequest(cloud=pb.PointCloud(data=raw, point_count=len(scene.points))),
                timeout=60,
            )
            results["grpc"] = len(reply.detections)
            results["grpc_done"] = time.monotonic()
            channel.close()

        threads = [threading.Thread(target=slow_http), threading.Thread(target=slow_grpc)]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:  # both admitted (one running, one queued) before the signal
            metrics = httpx.get(f"{server.url}/metrics", timeout=5).text
            if "slprnet_inflight_requests 1.0" in metrics and "slprnet_queued_requests 1.0" in metrics:
                break
            time.sleep(0.01)
        else:
            pytest.fail("the two requests were never in flight together")
        server.proc.send_signal(signal.SIGTERM)
        signalled = time.monotonic()
        for t in threads:
            t.join(60)
        assert results["http"][0] == 200 and results["http"][1] > 0, results
        assert results["grpc"] > 0, results
        # Both were still in flight when the signal arrived.
        assert min(results["http_done"], results["grpc_done"]) > signalled, results
        assert server.proc.wait(30) == 0
    finally:
        server.stop()
    log = server.log()
    assert "received SIGTERM: shutting down gracefully" in log and "stopped" in log
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"{server.url}/healthz", timeout=2)


@pytest.mark.parametrize("which", ["http_port", "grpc_port"])
def test_port_in_use_exits_with_a_clear_message(transport_model, which: str) -> None:
    import socket

    from service_testlib import free_port

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        ports = {"http_port": free_port(), "grpc_port": free_port(), which: port}
        env = server_env(transport_model, **ports)
        proc = subprocess.run(
            serve_command(False), env=env, capture_output=True, text=True, timeout=60, cwd=REPO
        )
    assert proc.returncode == 2
    server = "HTTP" if which == "http_port" else "gRPC"
    assert f"cannot serve: cannot bind the {server} server to 127.0.0.1:{port}" in proc.stderr
    assert f"127.0.0.1:{port}" in proc.stderr and "Traceback" not in proc.stderr
