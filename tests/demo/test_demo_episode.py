"""The demo's whole chain: simulated depth frame -> SDK -> a real ``slprnet serve`` -> poses -> picks.

With the shipped trained model, a short episode must pick real parts (outcomes read from the
simulation) with accurate poses; that test waits for ``model_export/artifacts/slprnet.onnx``. The CLI
test runs the same chain with the service tests' rule-based stand-in model, which makes no claim about
poses: it checks that ``slprnet demo --server`` talks to the service and writes its report.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("pybullet")
pytest.importorskip("ompl")

from model_floor import require
from service_testlib import REPO, build_transport_model, start_server

SHIPPED_MODEL = REPO / "model_export" / "artifacts" / "slprnet.onnx"


def test_short_episode_with_the_trained_model(tmp_path: Path) -> None:
    if not SHIPPED_MODEL.is_file():
        pytest.skip(
            f"no trained model at {SHIPPED_MODEL.relative_to(REPO)} yet: the perception episode waits for it"
        )
    from slprnet_client import PoseClient

    from slprnet.demo.episode import DemoConfig, run_episode
    from slprnet.demo.perception import MODE_SERVICE, ServicePoses

    server = start_server(SHIPPED_MODEL, tmp_path / "serve.log", timeout=180)
    try:
        # The captures go over one gRPC stream, so the service tracks the parts from pick to pick.
        with PoseClient(f"grpc://{server.grpc_target}", timeout=120) as client:
            report = run_episode(
                ServicePoses(client, stream=True),
                tmp_path / "out",
                DemoConfig(picks=3, seed=1, n_parts=(8, 8)),
            )
        with (
            PoseClient(server.url) as client,
            pytest.raises(ValueError, match="needs a grpc:// pose service"),
        ):
            ServicePoses(client, stream=True)
    finally:
        server.stop()
    assert report["mode"] == MODE_SERVICE
    assert report["parts_delivered"] >= report["successes"]
    detail = report["picks_detail"]
    assert all(d["perception_latency_ms"] > 0 and d["server_time_ms"] > 0 for d in detail)
    # After a pick, the parts that did not move are tracked rather than searched again.
    assert sum(d["detections_tracked"] for d in detail[1:]) > 0 or len(detail) <= 1, detail
    # How many picks are feasible and succeed depends on the poses the model returns.
    require(
        report["picks"] >= 2
        and report["successes"] >= report["picks"] - 1
        and (report["median_translation_error_mm"] or 1e9) < 10.0,
        f"{report['successes']} of {report['picks']} picks ({report['stop_reason']}), median translation "
        f"error {report['median_translation_error_mm']} mm",
    )


def test_cli_runs_the_chain_against_a_server(tmp_path: Path) -> None:
    model = build_transport_model(tmp_path / "transport.onnx", class_name="brick")
    server = start_server(model, tmp_path / "serve.log")
    try:
        out = tmp_path / "demo"
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "slprnet.cli.main",
                "demo",
                "--server",
                f"grpc://{server.grpc_target}",
                "--picks",
                "1",
                "--parts",
                "3",
                "--out",
                str(out),
                "--no-pictures",
                "--json",
            ],
            capture_output=True,
            text=True,
            timeout=600,
            cwd=REPO,
        )
    finally:
        server.stop()
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    assert report == json.loads((out / "report.json").read_text())
    assert report["objects"] == ["brick"] and report["parts_dropped"] == 3
    assert report["captures"] and report["captures"][0]["detections"] > 0  # the service answered the frame
    assert (out / "camera" / "frame_01.png").is_file()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--picks", "0"], "positive integer"),
        (["--parts", "5-2"], "MIN <= MAX"),
        (["--tool", "magnet"], "invalid choice: 'magnet'"),
        (["--server", "ftp://x:1"], "must start with http://"),
        (["--server", "http://127.0.0.1:9"], "cannot reach the pose service"),
        (["--model", "/nonexistent/model.onnx"], "no trained model at /nonexistent/model.onnx"),
    ],
)
def test_cli_bad_input(tmp_path: Path, args: list[str], message: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "slprnet.cli.main", "demo", "--out", str(tmp_path / "o"), *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr
    assert not (tmp_path / "o" / "report.json").exists()
