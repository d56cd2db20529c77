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
from service_testlib import (
    CX,
    CY,
    DEPTH_SCALE,
    FX,
    FY,
    HEIGHT,
    REPO,
    WIDTH,
    grpc_stub,
    metric,
    png16_bytes,
    render_scene,
    serve_command,
    server_env,
    slow_and_quick_frames,
    start_server,
    stream_when,
)

from service.core.processes import cpu_shares
from service.grpc_api.generated import pose_estimation_pb2 as pb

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


def allowed_cpus(pid: int, tid: int | None = None) -> list[int]:
    """The CPUs a process (or one of its threads) may run on, from ``Cpus_allowed_list`` (``0-2,4``)."""
    path = Path(f"/proc/{pid}/status") if tid is None else Path(f"/proc/{pid}/task/{tid}/status")
    spec = re.search(r"^Cpus_allowed_list:\s*(\S+)$", path.read_text(), re.M).group(1)  # type: ignore[union-attr]
    cpus: list[int] = []
    for part in spec.split(","):
        low, _, high = part.partition("-")
        cpus += range(int(low), int(high or low) + 1)
    return cpus


def thread_cpus(pid: int) -> list[tuple[int, ...]]:
    """The distinct CPU sets of the threads of a process, sorted."""
    tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    return sorted({tuple(allowed_cpus(pid, tid)) for tid in tids})


def alive(pid: int) -> bool:
    """Running (a zombie, left unreaped where PID 1 does not reap, counts as gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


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
        # Each worker on a CPU share of its own, every thread of it (the server's front ends stay unpinned).
        assert sorted(allowed_cpus(pid) for pid in workers) == cpu_shares(CPUS, 2)
        for pid in workers:
            assert thread_cpus(pid) == [tuple(allowed_cpus(pid))], (pid, thread_cpus(pid))
        assert allowed_cpus(multi.proc.pid) == CPUS
        before = {pid: cpu_seconds(pid) for pid in workers}

        # Two clients at once: both workers estimate, and the answers are the single process's.
        answers: list[dict] = []
        failures: list[str] = []

        def client() -> None:
            with httpx.Client(timeout=60) as c:
                for _ in range(4):
                    r = c.post(f"{multi.url}/v1/poses", content=raw, headers=RAW)
                    if r.status_code == 200:
                        answers.append(r.json())
                    else:
                        failures.append(r.text)

        threads = [threading.Thread(target=client) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
            assert not t.is_alive(), "a client never got its answers"
        assert not failures and len(answers) == 8, failures
        for answer in answers:
            got = answer["detections"]
            assert [d["class_name"] for d in got] == [d["class_name"] for d in expected["detections"]]
            for d, e in zip(got, expected["detections"], strict=True):
                position = [d["position"][axis] for axis in "xyz"]
                np.testing.assert_allclose(position, [e["position"][axis] for axis in "xyz"], atol=2e-3)
            assert set(answer["timing_ms"]) >= {"queue", "inference", "icp", "total"}
        used = {pid: cpu_seconds(pid) - before[pid] for pid in workers}
        assert all(seconds > 0.05 for seconds in used.values()), used

        # A depth image over gRPC takes the same path (back-projected in the worker).
        channel, stub = grpc_stub(multi.grpc_target)
        k = pb.Intrinsics(fx=FX, fy=FY, cx=CX, cy=CY, width=WIDTH, height=HEIGHT)
        reply = stub.EstimatePoses(
            pb.EstimatePosesRequest(
                depth=pb.DepthImage(
                    data=png16_bytes(scene.depth_u16()),
                    encoding=pb.DEPTH_ENCODING_PNG,
                    intrinsics=k,
                    depth_scale=DEPTH_SCALE,
                )
            ),
            timeout=60,
        )
        channel.close()
        assert [d.class_name for d in reply.detections] == [d["class_name"] for d in expected["detections"]]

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
    assert not [pid for pid in workers if alive(pid)]


@needs_two_cpus
def test_a_dead_estimator_process_stops_the_server_with_its_reason(tmp_path, transport_model) -> None:
    """A worker killed while the service idles (the OOM killer, an operator): the server shuts down by
    itself with a non-zero exit saying why, for its supervisor to restart it (short of a worker it would
    otherwise report ready and answer every request with an error)."""
    multi = start_server(transport_model, tmp_path / "killed.log", processes=2)
    try:
        workers = estimator_processes(multi.proc.pid)
        os.kill(workers[0], signal.SIGKILL)
        assert multi.proc.wait(30) == 2
    finally:
        multi.stop()
    log = multi.log()
    assert "an estimator process died: the service is not ready and stops" in log
    assert "cannot serve: an estimator process died; the service must be restarted" in log
    assert "Traceback" not in log
    deadline = time.monotonic() + 10
    while any(alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [pid for pid in workers if alive(pid)]


@needs_two_cpus
def test_processes_start_without_a_warm_up_too(tmp_path, transport_model) -> None:
    """``--no-warmup``: the workers are still started (and pinned) before the service reports ready, and
    the first request is answered."""
    scene = render_scene(seed=2, n_objects=3)
    multi = start_server(transport_model, tmp_path / "nowarm.log", processes=2, warmup="false")
    try:
        workers = estimator_processes(multi.proc.pid)
        assert len(workers) == 2 and sorted(allowed_cpus(pid) for pid in workers) == cpu_shares(CPUS, 2)
        raw = scene.points.astype("<f4").tobytes()
        r = httpx.post(f"{multi.url}/v1/poses", content=raw, headers=RAW, timeout=60)
        assert r.status_code == 200 and r.json()["detections"]
        assert multi.stop() == 0
    finally:
        multi.stop()
    assert "warmed up" not in multi.log() and "warm-up done" not in multi.log()


@needs_two_cpus
def test_a_stream_estimates_a_frame_on_the_idle_process(tmp_path, transport_model) -> None:
    """Two processes: while one estimates a slow frame, the stream's next frame is estimated on the idle
    one at once, and the replies keep the frames' order though the quick frame finished first. When
    another client holds the other process, the stream does not queue a frame behind its own: of two
    quick frames arriving meanwhile the older is dropped, as with one process."""
    scene = render_scene(seed=2, n_objects=3)
    slow, quick1, quick2 = slow_and_quick_frames(scene.points)
    multi = start_server(transport_model, tmp_path / "stream.log", processes=2)
    try:
        channel, stub = grpc_stub(multi.grpc_target)

        def running(n: int):  # -> () -> bool
            return lambda: metric(multi.url, "slprnet_inflight_requests") == n

        processed = 'slprnet_stream_frames_total{outcome="processed"}'

        beside: dict[str, float] = {}

        def quick1_done() -> bool:
            if metric(multi.url, processed) < 1:
                return False
            beside["running"] = metric(multi.url, "slprnet_inflight_requests")
            return True

        cpu, wall = cpu_seconds(multi.proc.pid), time.monotonic()
        got = stream_when(stub, [(None, slow), (running(1), quick1), (quick1_done, quick2)])
        cpu, wall = cpu_seconds(multi.proc.pid) - cpu, time.monotonic() - wall
        assert beside == {"running": 1}, "quick1 was not estimated while the slow frame ran"
        assert [r.frame_id for r in got] == ["slow", "quick1", "quick2"]
        assert [r.frame_index for r in got] == [0, 1, 2]
        assert got[-1].frames_received == 3 and got[-1].frames_dropped == 0
        assert all(r.WhichOneof("outcome") == "result" and r.result.detections for r in got)
        # The server process only decodes and forwards while the quick frame's reply waits for the slow
        # one (a loop that kept waking up for the finished frame would burn a core meanwhile).
        assert cpu < 0.3 * wall, (cpu, wall)

        # Another client's request holds one process: the stream's quick frames find no idle one.
        raw = scene.points.astype("<f4").tobytes()
        other: dict[str, int] = {}
        thread = threading.Thread(
            target=lambda: other.update(
                status=httpx.post(f"{multi.url}/v1/poses", content=raw, headers=RAW, timeout=60).status_code
            )
        )
        wait_idle = running(0)
        assert wait_idle()
        thread.start()
        got = stream_when(stub, [(running(1), slow), (running(2), quick1), (None, quick2)])
        thread.join(60)
        channel.close()
        assert other == {"status": 200}
        assert [r.frame_id for r in got] == ["slow", "quick2"] and got[-1].frames_dropped == 1
        assert all(r.WhichOneof("outcome") == "result" for r in got)
    finally:
        multi.stop()


@needs_two_cpus
def test_estimator_processes_end_with_a_killed_server(tmp_path, transport_model) -> None:
    """SIGKILL leaves the server no chance to stop its pool: the workers notice and exit on their own."""
    multi = start_server(transport_model, tmp_path / "sigkill.log", processes=2)
    try:
        workers = estimator_processes(multi.proc.pid)
        assert len(workers) == 2
        multi.proc.kill()
        multi.proc.wait(10)
        deadline = time.monotonic() + 15
        while (left := [pid for pid in workers if alive(pid)]) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not left, f"estimator processes {left} outlived their server"
    finally:
        multi.stop()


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
        assert "invalid settings: settings: Value error, max_concurrent 1 with processes 2" in both.stderr
        deep = run_serve(transport_model, "--processes", "2", "--stream-frames-in-flight", "3")
        assert deep.returncode == 2 and "Traceback" not in deep.stderr
        assert (
            "invalid settings: settings: Value error, stream_frames_in_flight 3 exceeds the 2 requests "
            "estimated at once" in deep.stderr
        )
    shallow = run_serve(transport_model, "--stream-frames-in-flight", "0")
    assert shallow.returncode == 2 and "invalid settings: stream_frames_in_flight" in shallow.stderr


@needs_two_cpus
def test_processes_with_a_corrupt_model_exit_with_its_reason(tmp_path) -> None:
    """The server loads the model before it starts any worker: the reason is the one-process one."""
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(b"this is not an onnx file" * 50)
    proc = run_serve(bad, "--processes", "2")
    assert proc.returncode == 2
    assert "cannot serve: cannot load ONNX model" in proc.stderr and "Traceback" not in proc.stderr
