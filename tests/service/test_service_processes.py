"""``slprnet serve --processes N``: estimates run in N worker processes pinned to their share of the CPUs
(``service.core.processes``), behind the same front ends, admission and metrics."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from service_testlib import REPO, render_scene, serve_command, server_env, start_server

from service.core.processes import cpu_shares

CPUS = sorted(os.sched_getaffinity(0))
needs_two_cpus = pytest.mark.skipif(len(CPUS) < 2, reason="two estimator processes need two CPUs")
RAW = {"content-type": "application/octet-stream"}


def test_cpu_shares_split_the_cpus_in_order() -> None:
    assert cpu_shares([1, 0], 2) == [[0], [1]]
    assert cpu_shares([0, 1, 2, 3, 4], 2) == [[0, 1, 2], [3, 4]]
    assert cpu_shares([4, 5, 6], 1) == [[4, 5, 6]]
    with pytest.raises(ValueError, match=r"processes must be between 1 and the 2 CPUs this process may use"):
        cpu_shares([0, 1], 3)
    with pytest.raises(ValueError, match="got 0"):
        cpu_shares([0, 1], 0)


def estimator_processes(server_pid: int) -> list[int]:
    """The server's worker processes (its spawned children, less multiprocessing's resource tracker)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, IndexError, ValueError):
            continue  # exited meanwhile
        if ppid == server_pid and "multiprocessing" in cmdline and "resource_tracker" not in cmdline:
            pids.append(int(entry.name))
    return sorted(pids)


def allowed_cpus(pid: int) -> list[int]:
    """The CPUs a process may run on, from ``Cpus_allowed_list`` (e.g. ``0-2,4``)."""
    status = Path(f"/proc/{pid}/status").read_text()
    spec = re.search(r"^Cpus_allowed_list:\s*(\S+)$", status, re.M).group(1)  # type: ignore[union-attr]
    cpus: list[int] = []
    for part in spec.split(","):
        low, _, high = part.partition("-")
        cpus += range(int(low), int(high or low) + 1)
    return cpus


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


@needs_two_cpus
def test_two_pinned_estimator_processes_answer_as_one_process_does(tmp_path, transport_model, server) -> None:
    scene = render_scene(seed=2, n_objects=3)
    raw = scene.points.astype("<f4").tobytes()
    expected = httpx.post(f"{server.url}/v1/poses", content=raw, headers=RAW, timeout=60).json()
    multi = start_server(transport_model, tmp_path / "processes.log", processes=2, max_queue=8)
    try:
        workers = estimator_processes(multi.proc.pid)
        assert len(workers) == 2, workers
        # Each worker on a CPU share of its own (the server's front ends stay unpinned).
        assert sorted(allowed_cpus(pid) for pid in workers) == cpu_shares(CPUS, 2)
        assert allowed_cpus(multi.proc.pid) == CPUS
        before = {pid: cpu_seconds(pid) for pid in workers}

        # Two clients at once: both workers estimate, and the answers are the single process's.
        answers: list[dict] = []

        def client() -> None:
            with httpx.Client(timeout=60) as c:
                for _ in range(4):
                    r = c.post(f"{multi.url}/v1/poses", content=raw, headers=RAW)
                    assert r.status_code == 200, r.text
                    answers.append(r.json())

        threads = [threading.Thread(target=client) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert len(answers) == 8
        for answer in answers:
            got = answer["detections"]
            assert [d["class_name"] for d in got] == [d["class_name"] for d in expected["detections"]]
            for d, e in zip(got, expected["detections"], strict=True):
                position = [d["position"][axis] for axis in "xyz"]
                np.testing.assert_allclose(position, [e["position"][axis] for axis in "xyz"], atol=2e-3)
            assert set(answer["timing_ms"]) >= {"queue", "inference", "icp", "total"}
        used = {pid: cpu_seconds(pid) - before[pid] for pid in workers}
        assert all(seconds > 0.05 for seconds in used.values()), used

        # The pipeline's bad-input errors cross the process boundary as the precise 422.
        bad = httpx.post(f"{multi.url}/v1/poses?stop_early=true", content=raw, headers=RAW, timeout=60)
        assert bad.status_code == 422 and "stop_early needs max_instances" in bad.json()["detail"]
        metrics = httpx.get(f"{multi.url}/metrics", timeout=5).text
        assert 'slprnet_requests_total{code="200",method="/v1/poses",transport="http"} 8.0' in metrics

        # SIGTERM while a request runs: it still gets its answer, and server and workers exit.
        result: dict[str, int] = {}

        def slow() -> None:
            result["status"] = httpx.post(
                f"{multi.url}/v1/poses", content=raw, headers=RAW, timeout=60
            ).status_code

        thread = threading.Thread(target=slow)
        thread.start()
        deadline = time.monotonic() + 20
        while "slprnet_inflight_requests 1.0" not in httpx.get(f"{multi.url}/metrics", timeout=5).text:
            assert time.monotonic() < deadline, "the request was never in flight"
            time.sleep(0.005)
        multi.proc.send_signal(signal.SIGTERM)
        thread.join(60)
        assert result == {"status": 200}
        assert multi.proc.wait(60) == 0
    finally:
        multi.stop()
    log = multi.log()
    assert log.count("warmed up in") == 2 and "received SIGTERM: shutting down gracefully" in log
    assert "Traceback" not in log
    assert not [pid for pid in workers if Path(f"/proc/{pid}").exists()]


@needs_two_cpus
def test_a_dead_estimator_process_turns_the_service_not_ready(tmp_path, transport_model) -> None:
    """A worker killed (the OOM killer, an operator): requests get a 503 that says so, readiness turns
    false for good, and the server still shuts down cleanly."""
    scene = render_scene(seed=2, n_objects=3)
    raw = scene.points.astype("<f4").tobytes()
    multi = start_server(transport_model, tmp_path / "killed.log", processes=2)
    try:
        os.kill(estimator_processes(multi.proc.pid)[0], signal.SIGKILL)
        time.sleep(0.5)
        r = httpx.post(f"{multi.url}/v1/poses", content=raw, headers=RAW, timeout=60)
        assert r.status_code == 503 and r.headers["content-type"] == "application/problem+json"
        assert "an estimator process died; the service must be restarted" in r.json()["detail"]
        ready = httpx.get(f"{multi.url}/readyz", timeout=5)
        assert ready.status_code == 503 and "an estimator process died" in ready.json()["detail"]
        again = httpx.post(f"{multi.url}/v1/poses", content=raw, headers=RAW, timeout=60)
        assert again.status_code == 503
        assert "an estimator process died; the service must be restarted" in again.json()["detail"]
        assert multi.stop() == 0
    finally:
        multi.stop()
    assert "an estimator process died" in multi.log()


@needs_two_cpus
def test_estimator_processes_end_with_a_killed_server(tmp_path, transport_model) -> None:
    """SIGKILL leaves the server no chance to stop its pool: the workers notice and exit on their own."""
    multi = start_server(transport_model, tmp_path / "sigkill.log", processes=2)
    workers = estimator_processes(multi.proc.pid)
    assert len(workers) == 2
    multi.proc.kill()
    multi.proc.wait(10)
    deadline = time.monotonic() + 15
    while (
        alive := [pid for pid in workers if Path(f"/proc/{pid}").exists()]
    ) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not alive, f"estimator processes {alive} outlived their server"


def run_serve(model, *args: str) -> subprocess.CompletedProcess[str]:
    env = server_env(model, http_port=0, grpc_port=0)
    return subprocess.run(
        serve_command(False, *args), env=env, capture_output=True, text=True, timeout=120, cwd=REPO
    )


def test_processes_beyond_the_cpus_or_beside_max_concurrent_are_refused(transport_model) -> None:
    proc = run_serve(transport_model, "--processes", str(len(CPUS) + 1))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert (
        f"invalid settings: processes: Value error, {len(CPUS) + 1} estimator processes need as many CPUs, "
        f"and this process may use {len(CPUS)}" in proc.stderr
    )
    zero = run_serve(transport_model, "--processes", "0")
    assert zero.returncode == 2 and "invalid settings: processes" in zero.stderr
    if len(CPUS) >= 2:
        both = run_serve(transport_model, "--processes", "2", "--max-concurrent", "1")
        assert both.returncode == 2
        assert (
            "max_concurrent 1 with processes 2: each estimator process estimates one request" in both.stderr
        )


@needs_two_cpus
def test_processes_with_a_corrupt_model_exit_with_its_reason(tmp_path) -> None:
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(b"this is not an onnx file" * 50)
    proc = run_serve(bad, "--processes", "2")
    assert proc.returncode == 2
    assert "cannot serve: cannot load ONNX model" in proc.stderr and "Traceback" not in proc.stderr
