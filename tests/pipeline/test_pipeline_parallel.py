"""The worker pool that refines a frame's instances side by side."""

from __future__ import annotations

import threading

import pytest

from slprnet.pipeline.parallel import WorkerPool, available_cpus


def test_map_keeps_order_and_uses_pool_threads() -> None:
    pool = WorkerPool(2)
    names: set[str] = set()
    barrier = threading.Barrier(2, timeout=10)

    def work(i: int) -> int:
        names.add(threading.current_thread().name)
        if i < 2:
            barrier.wait()  # both first items run at the same time, or this times out
        return i * i

    try:
        assert pool.map(work, range(6)) == [i * i for i in range(6)]
    finally:
        pool.close()
    assert all(name.startswith("slprnet-pose") for name in names)


def test_one_worker_runs_in_the_caller_and_errors_propagate() -> None:
    pool = WorkerPool(1)
    assert (
        pool.map(lambda _: threading.current_thread().name, [0, 1]) == [threading.current_thread().name] * 2
    )

    def boom(i: int) -> int:
        raise RuntimeError(f"item {i}")

    with pytest.raises(RuntimeError, match="item 0"):
        WorkerPool(2).map(boom, [0, 1])


def test_default_and_invalid_worker_counts() -> None:
    assert WorkerPool(0).workers == available_cpus() >= 1
    with pytest.raises(ValueError, match="non-negative"):
        WorkerPool(-1)
