"""CPU count and the worker pool that refines a frame's instances side by side.

Why threads: the per-instance work (Open3D ICP, KD-tree queries, the depth test) runs in C++, so threads
of one process overlap it without copying the scene to other processes. What they can add is bounded
because Open3D already runs each registration on every core (its own thread pool, which
``OMP_NUM_THREADS`` does not limit). Measured on the 2-core machine (``python
benchmarks/model/pipeline_speed.py``): 4 x 100 small point-to-point ICPs take 0.53 s serially and 0.40 s on
2 threads (x1.3); 8 x 10 generalized ICPs of a refinement stage's size 1.90 s serially with 2.0 cores
busy, 1.76 s on 2 threads (x1.08), and 3.14 s pinned to one core (``taskset -c 0``).
"""

from __future__ import annotations

import concurrent.futures
import os
import threading
from collections.abc import Callable, Iterable
from typing import TypeVar

__all__ = ["WorkerPool", "available_cpus"]

T = TypeVar("T")
R = TypeVar("R")


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask, which containers and ``taskset`` narrow)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class WorkerPool:
    """A thread pool created on first use and shared by every caller of one estimator.

    Sharing bounds the CPU use of concurrent requests: two frames estimated at once queue their instances
    into the same ``workers`` threads instead of each starting its own.

    Args:
        workers: threads; 0 means :func:`available_cpus`, 1 runs everything in the calling thread.
    """

    def __init__(self, workers: int = 0) -> None:
        if int(workers) != workers or workers < 0:
            raise ValueError(f"workers must be a non-negative integer, got {workers!r}")
        self.workers = int(workers) or available_cpus()
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._lock = threading.Lock()

    def map(self, fn: Callable[[T], R], items: Iterable[T]) -> list[R]:
        """``[fn(x) for x in items]`` in input order, on the pool's threads; the first exception raised by
        ``fn`` propagates."""
        todo = list(items)
        if self.workers == 1 or len(todo) <= 1:
            return [fn(x) for x in todo]
        with self._lock:
            if self._pool is None:
                self._pool = concurrent.futures.ThreadPoolExecutor(
                    max_workers=self.workers, thread_name_prefix="slprnet-pose"
                )
            pool = self._pool
        return list(pool.map(fn, todo))

    def close(self) -> None:
        """Stop the threads once running work has finished (the pool restarts on the next ``map``)."""
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)
