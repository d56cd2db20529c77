"""``slprnet bench`` against a real ``slprnet serve`` on loopback (the rule-based stand-in model): every
figure the benchmark reports is there, no request failed, and the server's own stage split comes back.
Bad arguments and an unreachable server are clear errors with a non-zero exit."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from service_testlib import REPO, build_transport_model, start_server

STAGES = {"decode", "queue", "preprocess", "inference", "postprocess", "icp", "total"}


def bench(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "slprnet.cli.main", "bench", *args],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=REPO,
    )


def test_bench_reports_latency_throughput_stream_and_the_server_stages(tmp_path: Path) -> None:
    model = build_transport_model(tmp_path / "transport.onnx", class_name="brick")
    server = start_server(model, tmp_path / "serve.log", pose_search_starts=0)
    try:
        proc = bench(
            "--http",
            server.url,
            "--grpc",
            server.grpc_target,
            "--objects",
            "3",
            "--requests",
            "2",
            "--warmup",
            "1",
            "--stream-fps",
            "4",
            "--stream-seconds",
            "1",
            # A pick request's options reach both front ends (without the search, the server's stop_early
            # changes nothing; the count does).
            "--max-instances",
            "1",
            "--stop-early",
            "--track-id",
            "bench-cam",
            "--passes",
            "1",
            "--json",
        )
    finally:
        server.stop()
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    assert report["frame"]["parts"] == 3 and report["frame"]["icp"] is True
    assert report["request"] == {
        "max_instances": 1,
        "min_score": None,
        "stop_early": True,
        "track_id": "bench-cam",
        "passes": 1,
    }
    for key in ("http_latency_ms", "grpc_latency_ms"):
        lat = report[key]
        assert lat["requests"] == 2 and lat["errors"] == 0 and lat["detections"] == 1, (key, lat)
        # Without the pose search there are no poses to track from (tracking is tested in test_service_grpc).
        assert lat["tracked_fraction"] == 0.0, (key, lat)
        assert 0 < lat["p50"] <= lat["p95"] <= lat["max"], (key, lat)
    stages = report["http_latency_ms"]["server_stages_ms"]
    assert set(stages) == STAGES, stages
    assert all(v >= 0 for v in stages.values()) and stages["inference"] > 0
    # The server's total is part of what the client waited for.
    assert stages["total"] <= report["http_latency_ms"]["max"]
    t = report["throughput"]
    assert t["one_client"]["errors"] == t["concurrent"]["errors"] == 0 and t["speedup"] > 0
    assert report["stream"]["frames"] == 4 and report["stream"]["errors"] == 0
    assert report["stream"]["answered"] >= 1
    stream = report["stream"]
    assert 0 < stream["reply_ms_p50"] <= stream["reply_ms_p95"] <= stream["reply_ms_max"], stream
    # Without the pose search nothing is tracked (every frame has the camera's one frame_id).
    assert report["stream"]["tracked_fraction"] == 0.0


def test_bench_refuses_bad_arguments_and_an_unreachable_server() -> None:
    proc = bench("--requests", "0")
    assert proc.returncode != 0 and "must be positive" in proc.stderr, proc.stderr
    proc = bench("--stop-early")
    assert proc.returncode != 0 and "--stop-early needs --max-instances" in proc.stderr, proc.stderr
    proc = bench("--passes", "0")
    assert proc.returncode != 0 and "--passes must lie in 1..16, got 0" in proc.stderr, proc.stderr
    proc = bench("--track-id", "bin camera")
    assert proc.returncode != 0 and "--track-id: track_id must be 1 to 128" in proc.stderr, proc.stderr
    proc = bench("--http", "http://127.0.0.1:9", "--requests", "1")
    assert proc.returncode != 0, proc.stdout
    assert "cannot reach the service at http://127.0.0.1:9" in proc.stderr, proc.stderr
    assert proc.stdout == ""
