"""Estimator processes: requests estimated side by side in worker processes pinned to their share of the
CPUs (``SLPRNET_PROCESSES``).

Why: one request keeps both cores of a small machine busy for only part of its time (the network's
post-processing, the clustering and a pick request's search of one part run mostly on one core), and the
threads of one process cannot fill the gaps with a second request: Python holds one interpreter lock, and
Open3D runs each registration on every core whatever thread calls it. N processes, each pinned to 1/N of
the CPUs, estimate N requests at once instead; each request then has only its share of the cores, so one
client alone waits longer than with one process (``benchmarks/service/README.md`` has both measured).

How: the front ends, admission, metrics and readiness stay in the server process (:mod:`service.core.
engine`); only the estimate itself (the :class:`~slprnet.pipeline.estimator.PoseEstimator` call) is sent to
the pool, whose workers take requests from one shared queue, so the next request goes to whichever process
is free. Each worker pins itself to its CPUs before anything sizes a thread pool from them (onnxruntime,
Open3D's, the pose workers'), builds its own estimator from the same settings and warms it up. Workers
ignore SIGINT and SIGTERM: the server process shuts them down after the requests in flight have finished.
A worker that dies breaks the pool (:class:`concurrent.futures.process.BrokenProcessPool`); the engine then
reports not ready for good, for the orchestrator to restart the service.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Sequence
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from slprnet.pipeline.estimator import EstimateOptions, EstimateResult

if TYPE_CHECKING:
    from slprnet.pipeline.estimator import PoseEstimator

__all__ = ["EstimatorProcesses", "cpu_shares"]

# Longest a worker waits for the others during the pool's warm-up (each warms up on its own share).
_WARM_UP_TIMEOUT_S = 600.0

# How often a worker checks that the server process is still there.
_PARENT_POLL_S = 1.0

# The worker process's estimator and the pool's warm-up barrier (set by its initializer).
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


def _start_worker(fields: dict[str, Any], shares: Any, barrier: Any) -> None:
    """Initializer of a worker process (spawned: a fresh interpreter)."""
    global _ESTIMATOR, _MODEL_PATH, _BARRIER
    _BARRIER = barrier
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True).start()
    os.sched_setaffinity(0, shares.get(timeout=10))
    # Imported only now: the thread pools they size must see this process's CPUs.
    from service.core.engine import build_estimator
    from service.settings import Settings

    # One estimator of the pool: its own threads are its CPUs' (processes=1 is what it is).
    settings = Settings(**{**fields, "processes": 1, "max_concurrent": 1})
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


def _warm_up() -> tuple[int, list[int], float]:
    """Warm this worker's estimator up, then wait for the others: each worker takes exactly one of the
    pool's warm-up tasks. Returns ``(pid, cpus, milliseconds)``."""
    from service.core.engine import warm_up_estimator

    try:
        ms = warm_up_estimator(_estimator(), _MODEL_PATH)
    except BaseException:
        _BARRIER.abort()  # the others stop waiting for this one (BrokenBarrierError)
        raise
    _BARRIER.wait(_WARM_UP_TIMEOUT_S)
    return os.getpid(), sorted(os.sched_getaffinity(0)), ms


def _estimate_cloud(points: np.ndarray, options: EstimateOptions) -> EstimateResult:
    return _estimator().estimate(points, options)


def _estimate_depth(
    depth: np.ndarray,
    k: tuple[float, float, float, float],
    depth_scale: float,
    options: EstimateOptions,
) -> EstimateResult:
    return _estimator().estimate_depth(depth, *k, depth_scale, options)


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
        self._pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=processes,
            mp_context=ctx,
            initializer=_start_worker,
            initargs=(fields, queue, ctx.Barrier(processes)),
        )
        self.broken = False  # a worker died: the pool cannot estimate any more
        self.pids: list[int] = []  # the workers, once warmed up

    @property
    def processes(self) -> int:
        return len(self.shares)

    def warm_up(self) -> list[tuple[int, list[int], float]]:
        """Start every worker and warm its estimator up; ``(pid, cpus, milliseconds)`` per worker.

        Raises:
            concurrent.futures.process.BrokenProcessPool: a worker failed to start.
        """
        futures = [self._pool.submit(_warm_up) for _ in range(self.processes)]
        try:
            workers = [f.result() for f in futures]
        except BrokenProcessPool:
            self.broken = True
            raise
        self.pids = [pid for pid, _, _ in workers]
        return workers

    def _call(self, fn: Any, *args: Any) -> EstimateResult:
        try:
            result: EstimateResult = self._pool.submit(fn, *args).result()
        except BrokenProcessPool:
            self.broken = True
            raise
        return result

    def estimate_cloud(self, points: np.ndarray, options: EstimateOptions) -> EstimateResult:
        """``PoseEstimator.estimate`` in the next free worker (blocks; its exceptions propagate).

        Raises:
            concurrent.futures.process.BrokenProcessPool: a worker has died; the pool estimates no more.
        """
        return self._call(_estimate_cloud, points, options)

    def estimate_depth(
        self,
        depth: np.ndarray,
        k: tuple[float, float, float, float],
        depth_scale: float,
        options: EstimateOptions,
    ) -> EstimateResult:
        """``PoseEstimator.estimate_depth`` in the next free worker (``k`` = fx, fy, cx, cy)."""
        return self._call(_estimate_depth, depth, k, depth_scale, options)

    def close(self) -> None:
        """Stop the workers once the estimates they run have finished (at once, when one has died)."""
        if not self.broken:
            self._pool.shutdown(wait=True)
        else:
            # Waiting on a pool whose worker died can hang (CPython 3.11's executor joins queues that the
            # dead worker left half-read): stop what is left of it instead.
            self._pool.shutdown(wait=False, cancel_futures=True)
            for pid in self.pids:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        self._queue.close()
