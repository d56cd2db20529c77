"""The scripts of docker/: the health probe against a real HTTP server, the pose checks of scene_check.py
on hand-made detections, and the container test script's syntax."""

from __future__ import annotations

import http.server
import importlib.util
import os
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parents[2]
DOCKER = REPO / "docker"


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    return module


healthcheck = _load("docker_healthcheck", DOCKER / "healthcheck.py")
scene_check = _load("docker_scene_check", DOCKER / "scene_check.py")


# -- healthcheck.py ------------------------------------------------------------------------------------------


def test_probe_url_from_the_service_settings() -> None:
    assert healthcheck.probe_url("/healthz", {}) == "http://127.0.0.1:8000/healthz"
    env = {"SLPRNET_HTTP_HOST": "0.0.0.0", "SLPRNET_HTTP_PORT": "9001"}
    assert healthcheck.probe_url("readyz", env) == "http://127.0.0.1:9001/readyz"
    assert (
        healthcheck.probe_url("/healthz", {"SLPRNET_HTTP_HOST": "10.1.2.3"}) == "http://10.1.2.3:8000/healthz"
    )
    assert healthcheck.probe_url("/healthz", {"SLPRNET_HTTP_HOST": "::1"}) == "http://[::1]:8000/healthz"
    tls = {"SLPRNET_TLS_CERT": "/tls/server.pem", "SLPRNET_HTTP_PORT": "8443"}
    assert healthcheck.probe_url("/readyz", tls) == "https://127.0.0.1:8443/readyz"


class _Handler(http.server.BaseHTTPRequestHandler):
    def do_GET(self) -> None:
        code = {"/healthz": 200, "/readyz": 503}.get(self.path, 404)
        self.send_response(code)
        self.send_header("content-length", "0")
        self.end_headers()

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture()
def http_port(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    port = server.server_address[1]
    monkeypatch.setenv("SLPRNET_HTTP_PORT", str(port))
    monkeypatch.delenv("SLPRNET_HTTP_HOST", raising=False)
    yield port
    server.shutdown()
    server.server_close()


def test_healthcheck_exit_status(http_port: int, capsys: pytest.CaptureFixture[str]) -> None:
    assert healthcheck.main([]) == 0  # /healthz answers 200
    assert healthcheck.main(["/readyz"]) == 1  # 503: not ready
    assert "unhealthy" in capsys.readouterr().err


def test_healthcheck_on_a_closed_port(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setenv("SLPRNET_HTTP_PORT", str(port))
    assert healthcheck.main([]) == 1
    assert f"127.0.0.1:{port}" in capsys.readouterr().err


def test_healthcheck_as_the_image_runs_it(http_port: int) -> None:
    # The HEALTHCHECK runs `python /opt/slprnet/healthcheck.py /healthz`: a subprocess, standard library only.
    env = {"PATH": os.environ["PATH"], "SLPRNET_HTTP_PORT": str(http_port)}
    result = subprocess.run(
        ["python3", "-I", str(DOCKER / "healthcheck.py"), "/healthz"],
        env=env,
        timeout=30,
        capture_output=True,
    )
    assert result.returncode == 0, result.stderr


# -- scene_check.py ------------------------------------------------------------------------------------------


def _pose(R: np.ndarray, t: np.ndarray, name: str = "bunny", score: float = 0.9):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    q = Rotation.from_matrix(R).as_quat()  # x, y, z, w
    return scene_check.Pose(name, score, 0.8, np.asarray(t, float), q, T)


def test_contract_accepts_a_consistent_detection() -> None:
    R = Rotation.from_euler("xyz", [0.3, -1.2, 2.0]).as_matrix()
    assert scene_check.contract_problems([_pose(R, np.array([0.1, 0.0, 0.8]))], ["bunny"]) == []


def test_contract_names_each_problem() -> None:
    R = Rotation.from_euler("xyz", [0.3, -1.2, 2.0]).as_matrix()
    good = _pose(R, np.array([0.1, 0.0, 0.8]))
    wrong_quat = scene_check.Pose(
        "bunny", 0.9, 0.8, good.position, np.array([0.0, 0.0, 0.0, 1.0]), good.matrix
    )
    moved = scene_check.Pose("bunny", 0.9, 0.8, good.position + 0.01, good.quaternion, good.matrix)
    unknown = scene_check.Pose("teapot", 1.5, 0.8, good.position, good.quaternion, good.matrix)
    sheared = good.matrix.copy()
    sheared[0, 1] += 0.1
    not_rigid = scene_check.Pose("bunny", 0.9, 0.8, good.position, good.quaternion, sheared)
    problems = scene_check.contract_problems([good, wrong_quat, moved, unknown, not_rigid], ["bunny"])
    text = "\n".join(problems)
    assert "detection 1 (bunny): quaternion (x, y, z, w) does not match" in text
    assert "detection 2 (bunny): position" in text
    assert "detection 3 (teapot): class not served" in text
    assert "detection 3 (teapot): score 1.5 outside [0, 1]" in text
    assert "detection 4 (bunny): matrix rotation is not a rotation" in text
    assert not any(p.startswith("detection 0") for p in problems)


def test_pose_from_an_sdk_detection() -> None:
    from slprnet_client import Detection

    R = Rotation.from_euler("z", 0.5).as_matrix()
    p = _pose(R, np.array([0.0, 0.1, 0.9]))
    doc = {
        "id": 0,
        "class_name": "bunny",
        "score": 0.7,
        "visibility": 0.6,
        "position": dict(zip("xyz", p.position.tolist(), strict=True)),
        "orientation": dict(zip("xyzw", p.quaternion.tolist(), strict=True)),
        "matrix": p.matrix.reshape(-1).tolist(),
        "refinement": {"method": "none", "converged": False},
    }
    back = scene_check.pose_from_sdk(Detection.from_json(doc))
    np.testing.assert_allclose(back.matrix, p.matrix)
    np.testing.assert_allclose(back.quaternion, p.quaternion)
    assert (back.class_name, back.score, back.visibility) == ("bunny", 0.7, 0.6)
    assert scene_check.contract_problems([back], ["bunny"]) == []


@pytest.fixture(scope="module")
def bunny():
    from slprnet.objects.catalog import load_catalog

    return load_catalog().get("bunny")


def test_accuracy_against_ground_truth(bunny) -> None:
    rng = np.random.default_rng(0)
    gt_R = Rotation.random(4, random_state=1).as_matrix()
    gt_t = np.array([[x, 0.0, 0.9] for x in (-0.15, -0.05, 0.05, 0.15)])
    occlusion = np.array([0.1, 0.2, 0.3, 0.9])  # the last one need not be found
    classes = np.ones(4, dtype=np.int16)
    objects = {"bunny": bunny}
    exact = [_pose(gt_R[i], gt_t[i], score=float(rng.uniform(0.5, 1))) for i in range(3)]
    acc = scene_check.accuracy(exact, classes, gt_R, gt_t, occlusion, ["bunny"], objects)
    assert (acc.true_positives, acc.false_positives, acc.to_find) == (3, 0, 3)
    assert acc.recall == 1.0 and acc.precision == 1.0
    # Half a diameter off is beyond the 0.1 x diameter threshold: misses, and false positives.
    off = [_pose(gt_R[i], gt_t[i] + [0.0, 0.5 * bunny.diameter_m, 0.0]) for i in range(3)]
    acc = scene_check.accuracy(off, classes, gt_R, gt_t, occlusion, ["bunny"], objects)
    assert (acc.true_positives, acc.false_positives) == (0, 3)
    assert acc.recall == 0.0 and acc.precision == 0.0
    # A duplicate of a found instance is a false positive.
    acc = scene_check.accuracy(exact + exact[:1], classes, gt_R, gt_t, occlusion, ["bunny"], objects)
    assert (acc.true_positives, acc.false_positives) == (3, 1)


def test_accuracy_rejects_mismatched_ground_truth(bunny) -> None:
    with pytest.raises(ValueError, match="do not match 3 classes"):
        scene_check.accuracy(
            [], np.ones(3), np.zeros((2, 3, 3)), np.zeros((3, 3)), np.zeros(3), ["bunny"], {}
        )


def test_scene_check_reports_an_unreachable_service(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = scene_check.main(
        ["--http", f"http://127.0.0.1:{port}", "--grpc", f"127.0.0.1:{port}", "--timeout", "5"]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("scene_check: error: PoseServiceError"), err


# -- container_test.sh ---------------------------------------------------------------------------------------


def test_container_test_script_parses_and_is_executable() -> None:
    script = DOCKER / "container_test.sh"
    assert os.access(script, os.X_OK)
    result = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True, timeout=30)
    assert result.returncode == 0, result.stderr
    text = script.read_text()
    # The podman invocation this machine needs (../shared/ENVIRONMENT.md), and the image format that keeps
    # the HEALTHCHECK.
    for needle in ("--runtime runc", "--network host", "nofile=1024:1024", "--format docker", "debootstrap"):
        assert needle in text, needle
