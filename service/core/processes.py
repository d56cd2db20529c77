"""Estimator processes: requests estimated side by side in worker processes pinned to their share of the
CPUs (``SLPRNET_PROCESSES``).

Why: one request keeps both cores of a small machine busy for only part of its time (the network's
post-processing, the clustering and a pick request's search of one part run mostly on one core), and the
threads of one process cannot fill the gaps with a second request: Python holds one interpreter lock, and
Open3D runs each registration on every core whatever thread calls it. N processes, each pinned to 1/N of
the CPUs, estimate N requests at once instead; each request then has only its share of the cores, so one
client alone waits longer than with one process (``benchmarks/RESULTS.md`` has both measured).

How: the front ends, admission, metrics and readiness stay in the server process (:mod:`service.core.
engine`); only the estimate itself (the :class:`~slprnet.pipeline.estimator.PoseEstimator` call) is sent to
the pool, whose workers take requests from one shared queue, so the next request goes to whichever process
is free. Each worker pins itself (every thread it has) to its CPUs before anything sizes a thread pool
from them (onnxruntime, OpenMP, the pose workers'), caps the thread settings it inherits at its share,
builds its own estimator from the same settings and warms it up. Workers ignore SIGINT (a terminal's Ctrl+C
reaches the whole process group; the server shuts them down after the requests in flight have finished)
and exit once the server process is gone. A worker that dies breaks the pool: a watcher thread notices at
once, the engine reports not ready, and the server shuts down and exits non-zero, for whatever runs it (a
container's restart policy, Kubernetes) to start it again.
"""

from __future__ import annotations

import concurrent.futures
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from threading import BrokenBarrierError
from typing import TYPE_CHECKING, Any

# Only what a spawned worker can import before it has pinned itself: the heavy libraries (numpy's BLAS,
# Open3D, onnxruntime) start thread pools when they load, so they are imported after the pinning, with the
# estimator's builder (:mod:`service.core.model`; this module never imports the engine, which imports it).
if TYPE_CHECKING:
    import numpy as np

    from slprnet.geometry.camera import CameraIntrinsics, DepthEncoding
    from slprnet.pipeline.deadline import Deadline
    from slprnet.pipeline.estimator import EstimateOptions, EstimateResult, PoseEstimator

__all__ = ["EstimatorProcesses", "cpu_shares"]

log = logging.getLogger(__name__)

# Longest a worker waits for the others while the pool starts (each warms up on its own share).
_START_TIMEOUT_S = 600.0

# How often a worker checks that the server process is still there.
_PARENT_POLL_S = 1.0

# The worker process's estimator and the pool's start barrier (set by its initializer).
_ESTIMATOR: PoseEstimator | None = None
_MODEL_PATH: Path | None = None
_BARRIER: Any = None


def cpu_shares(cpus: Sequence[int], processes: int) -> list[list[int]]:
    """Split CPUs into ``processes`` disjoint shares as equal as they can be, in order.

    Args:
        cpus: the CPU ids this process may use (``os.sched_getaffinity(0)``).
        processes: how many shares, ``1 <= processes <= len(cpus)``.

    Returns:
        ``processes`` lists of CPU ids; the first ``len(cpus) % processes`` have one more.

    Raises:
        ValueError: more processes than CPUs (two pinned to one CPU would only take turns on it).
    """
    ids = sorted(int(c) for c in cpus)
    if not 1 <= processes <= len(ids):
        raise ValueError(
            f"processes must be between 1 and the {len(ids)} CPUs this process may use ({ids}), "
            f"got {processes}"
        )
    size, extra = divmod(len(ids), processes)
    shares, start = [], 0
    for i in range(processes):
        end = start + size + (1 if i < extra else 0)
        shares.append(ids[start:end])
        start = end
    return shares


def _pin(cpus: list[int]) -> None:
    """Pin every thread of this process to ``cpus`` (the affinity call pins only the calling thread)."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), cpus)
        except ProcessLookupError:
            continue  # the thread has exited meanwhile


def _start_worker(fields: dict[str, Any], shares: Any, barrier: Any, server_pid: int) -> None:
    """Initializer of a worker process (spawned: a fresh interpreter)."""
    global _ESTIMATOR, _MODEL_PATH, _BARRIER
    _BARRIER = barrier
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_exit_with_parent, args=(server_pid,), daemon=True).start()
    cpus = shares.get(timeout=10)
    _pin(cpus)
    # OpenMP (Open3D's ICP) sizes its pool from this when it first runs, after the pinning.
    os.environ["OMP_NUM_THREADS"] = str(min(int(os.environ.get("OMP_NUM_THREADS", len(cpus))), len(cpus)))
    from service.core.model import build_estimator
    from service.settings import Settings

    # One estimator of the pool (processes=1 is what it is), with no more threads than its CPUs even where
    # the environment sets thread counts for the whole server.
    settings = Settings(**{**fields, "processes": 1, "max_concurrent": 1})
    settings = settings.model_copy(
        update={
            "intra_op_threads": min(settings.intra_op_threads, len(cpus)),
            "pose_workers": min(settings.pose_workers, len(cpus)),
        }
    )
    logging.basicConfig(
        level=settings.log_level, format="%(asctime)s %(levelname)s [%(process)d] %(name)s: %(message)s"
    )
    _ESTIMATOR, _MODEL_PATH = build_estimator(settings, quiet=True)


def _exit_with_parent(parent: int) -> None:
    """End this worker once the server process is gone (killed with SIGKILL, it cannot stop its pool).

    Why a poll: a worker holds both ends of the pool's queues, so it never reads an end of file from a dead
    server, and ``PR_SET_PDEATHSIG`` would fire when the server *thread* that started it exits.
    """
    while os.getppid() == parent:
        time.sleep(_PARENT_POLL_S)
    os._exit(0)


def _estimator() -> PoseEstimator:
    if _ESTIMATOR is None:  # the initializer raises instead of leaving it unset
        raise RuntimeError("estimator process without an estimator")
    return _ESTIMATOR


def _start(warm: bool) -> tuple[int, list[int], float | None]:
    """Warm this worker's estimator up (when ``warm``), then wait for the others: each worker takes
    exactly one of the pool's start tasks. Returns ``(pid, cpus, warm-up milliseconds or None)``."""
    from service.core.model import warm_up_estimator

    try:
        ms = warm_up_estimator(_estimator(), _MODEL_PATH) if warm else None
    except BaseException:
        _BARRIER.abort()  # the others stop waiting for this one (BrokenBarrierError)
        raise
    _BARRIER.wait(_START_TIMEOUT_S)
    return os.getpid(), sorted(os.sched_getaffinity(0)), ms


def _estimate_cloud(
    points: np.ndarray, options: EstimateOptions, deadline: Deadline | None
) -> EstimateResult:
    return _estimator().estimate(points, options, deadline=deadline)


def _estimate_depth(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    encoding: DepthEncoding | float,
    options: EstimateOptions,
    deadline: Deadline | None,
) -> EstimateResult:
    return _estimator().estimate_depth(depth, intrinsics, encoding, options, deadline=deadline)


class EstimatorProcesses:
    """A pool of pinned estimator processes built from the server's settings.

    Args:
        fields: the settings that were set explicitly (``Settings.model_dump(exclude_unset=True)``); each
            worker derives the rest (thread and worker counts) from its own CPUs.
        processes: worker processes, at most the CPUs this process may use.

    Raises:
        ValueError: more processes than CPUs.
    """

    def __init__(self, fields: dict[str, Any], processes: int) -> None:
        self.shares = cpu_shares(sorted(os.sched_getaffinity(0)), processes)
        ctx = multiprocessing.get_context("spawn")
        queue = ctx.Queue()
        for share in self.shares:
            queue.put(share)
        self._queue = queue  # kept open until every worker has taken its share
        # Synchronisation objects reach spawned processes only as their start arguments, hence here.
        self._barrier = ctx.Barrier(processes)
        self._pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=processes,
            mp_context=ctx,
            initializer=_start_worker,
            initargs=(fields, queue, self._barrier, os.getpid()),
        )
        self.broken = False  # a worker died: the pool cannot estimate any more
        self._closing = False
        self._workers: list[multiprocessing.process.BaseProcess] = []

    @property
    def processes(self) -> int:
        return len(self.shares)

    def start(self, warm: bool, on_death: Callable[[], None]) -> list[tuple[int, list[int], float | None]]:
        """Start every worker (and warm its estimator up, when ``warm``), then watch them: ``on_death`` is
        called (from a watcher thread) as soon as one dies. Returns ``(pid, cpus, warm-up ms or None)`` per
        worker.

        Raises:
            ModelUnavailable: a worker failed to start or to warm up (the first failure's reason).
        """
        from service.core.model import ModelUnavailable

        futures = [self._pool.submit(_start, warm) for _ in range(self.processes)]
        concurrent.futures.wait(futures)
        failures = [f.exception() for f in futures if f.exception() is not None]
        if failures:
            self._barrier.abort()
            self.broken = True
            # The failing worker's own error, not the others' "the barrier broke" or the pool's "broken".
            failures.sort(key=lambda e: isinstance(e, (BrokenBarrierError, BrokenProcessPool)))
            first = failures[0]
            if isinstance(first, ModelUnavailable):
                raise first
            if isinstance(first, BrokenProcessPool):
                raise ModelUnavailable("an estimator process died while starting (out of memory?)")
            raise ModelUnavailable(f"an estimator process failed to start: {first}")
        workers = [f.result() for f in futures]
        pids = {pid for pid, _, _ in workers}
        self._workers = [p for p in multiprocessing.active_children() if p.pid in pids]
        threading.Thread(target=self._watch, args=(on_death,), name="slprnet-watch", daemon=True).start()
        return workers

    def _watch(self, on_death: Callable[[], None]) -> None:
        multiprocessing.connection.wait([p.sentinel for p in self._workers])
        if not self._closing:
            self.broken = True
            on_death()

    def _call(self, fn: Any, *args: Any) -> EstimateResult:
        try:
            result: EstimateResult = self._pool.submit(fn, *args).result()
        except BrokenProcessPool:
            self.broken = True
            raise
        return result

    def estimate_cloud(
        self, points: np.ndarray, options: EstimateOptions, deadline: Deadline | None = None
    ) -> EstimateResult:
        """``PoseEstimator.estimate`` in the next free worker (blocks; its exceptions propagate). The
        worker gets a copy of ``deadline`` (one monotonic clock for all processes).

        Raises:
            concurrent.futures.process.BrokenProcessPool: a worker has died; the pool estimates no more.
        """
        return self._call(_estimate_cloud, points, options, deadline)

    def estimate_depth(
        self,
        depth: np.ndarray,
        intrinsics: CameraIntrinsics,
        encoding: DepthEncoding | float,
        options: EstimateOptions,
        deadline: Deadline | None = None,
    ) -> EstimateResult:
        """``PoseEstimator.estimate_depth`` in the next free worker."""
        return self._call(_estimate_depth, depth, intrinsics, encoding, options, deadline)

    def close(self) -> None:
        """Stop the workers once the estimates they run have finished (at once, when one has died).
        Idempotent."""
        self._closing = True
        if self.broken:
            # What is left of a broken pool is stopped, not waited for: a survivor may sit at the start
            # barrier or in the middle of a request nobody will read.
            self._pool.shutdown(wait=False, cancel_futures=True)
            for proc in multiprocessing.active_children():  # the pool's workers, and only they
                proc.kill()
        self._pool.shutdown(wait=True)
        self._queue.close()
