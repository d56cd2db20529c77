"""Admission of estimates: bounded workers and queue, and each request's deadline.

At most ``concurrency`` estimates run and ``max_queue`` wait for a worker; a request beyond that is refused
at once with :class:`~service.core.errors.Overloaded` (HTTP 503 with ``Retry-After``, gRPC
RESOURCE_EXHAUSTED) instead of joining an unbounded queue. Every admitted request has a
:class:`~slprnet.pipeline.deadline.Deadline` (the client's, at most ``request_timeout_s``) that its waiter
and its estimate both keep: past it, the waiter answers :class:`~service.core.errors.TimedOut` and the
estimate stops at its next step. A server shutting down brings every live deadline forward to the end of
``shutdown_grace_s`` (:meth:`Admission.begin_grace`).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
import time
import weakref
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from service.core.errors import InvalidInput, NotReady, Overloaded, TimedOut
from service.core.metrics import ServiceMetrics
from slprnet.pipeline.deadline import Deadline

if TYPE_CHECKING:
    from service.settings import Settings
    from slprnet.pipeline.estimator import EstimateResult

__all__ = ["Admission"]


class Admission:
    """The worker threads of the estimates and the bookkeeping around them.

    Args:
        concurrency: estimates run at once (worker threads).
        settings: ``max_queue``, ``retry_after_s``, ``request_timeout_s``, ``shutdown_grace_s``.
        metrics: the in-flight and queue gauges and the rejection counter.
    """

    def __init__(self, concurrency: int, settings: Settings, metrics: ServiceMetrics) -> None:
        self.concurrency = concurrency
        self.settings = settings
        self.metrics = metrics
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=concurrency, thread_name_prefix="slprnet-infer"
        )
        self._lock = threading.Lock()
        self._pending = 0  # submitted and not finished (running + queued)
        self._running = 0
        # The deadlines of the requests admitted and not answered, brought forward at shutdown.
        self._deadlines: weakref.WeakSet[Deadline] = weakref.WeakSet()
        self._grace_until: float | None = None

    def load_state(self) -> dict[str, int]:
        """Current ``running`` and ``queued`` estimates."""
        with self._lock:
            return {"running": self._running, "queued": self._pending - self._running}

    def idle_workers(self) -> int:
        """Workers with nothing to do now (no request running or queued for them)."""
        with self._lock:
            return max(self.concurrency - self._pending, 0)

    def submit(
        self, fn: Callable[..., EstimateResult], *args: Any
    ) -> concurrent.futures.Future[EstimateResult]:
        """Run ``fn(*args)`` on a worker if there is room; returns its future.

        Raises:
            Overloaded: ``concurrency`` running and ``max_queue`` waiting already.
            NotReady: the workers have been shut down.
        """
        retry = self.settings.retry_after_s
        capacity = self.concurrency + self.settings.max_queue
        with self._lock:
            if self._pending >= capacity:
                self.metrics.rejected.labels(reason="overloaded").inc()
                raise Overloaded(
                    f"overloaded: {self._running} requests running and {self._pending - self._running} "
                    f"queued (limits: {self.concurrency} concurrent, {self.settings.max_queue} "
                    f"queued); retry in {retry} s",
                    retry_after_s=retry,
                )
            self._pending += 1
            self.metrics.queued.set(self._pending - self._running)
        submitted = time.perf_counter()
        try:
            future = self._executor.submit(self._run, fn, args, submitted)
        except RuntimeError:  # shut down between the caller's readiness check and here
            self._finished(None)
            raise NotReady("the service is shutting down", retry_after_s=retry) from None
        future.add_done_callback(self._finished)
        return future

    def _finished(self, _future: object) -> None:
        with self._lock:
            self._pending -= 1
            self.metrics.queued.set(self._pending - self._running)

    def _run(
        self, fn: Callable[..., EstimateResult], args: tuple[Any, ...], submitted: float
    ) -> EstimateResult:
        queue_ms = (time.perf_counter() - submitted) * 1000.0
        with self._lock:
            self._running += 1
            self.metrics.inflight.set(self._running)
            self.metrics.queued.set(self._pending - self._running)
        try:
            result = fn(*args)
        finally:
            with self._lock:
                self._running -= 1
                self.metrics.inflight.set(self._running)
        result.timing_ms["queue"] = queue_ms
        return result

    def deadline(self, timeout_s: float | None = None) -> Deadline:
        """A request's deadline: ``timeout_s`` (the client's) or ``request_timeout_s``, whichever is
        sooner, and no later than the end of the shutdown grace once the server is stopping.

        Raises:
            InvalidInput: ``timeout_s`` is not a positive number.
        """
        budget = self.settings.request_timeout_s
        if timeout_s is not None:
            if not timeout_s > 0:
                raise InvalidInput(f"timeout must be a positive number of seconds, got {timeout_s!r}")
            budget = min(budget, float(timeout_s))
        deadline = Deadline.within(budget)
        with self._lock:
            if self._grace_until is not None:
                deadline.tighten(self._grace_until)
            self._deadlines.add(deadline)
        return deadline

    def begin_grace(self) -> None:
        """Bring every live deadline, and every later one, forward to ``shutdown_grace_s`` from now."""
        with self._lock:
            if self._grace_until is None:
                self._grace_until = time.monotonic() + self.settings.shutdown_grace_s
                for deadline in list(self._deadlines):
                    deadline.tighten(self._grace_until)

    def _timeout_error(self, deadline: Deadline, cancelled: bool) -> TimedOut:
        self.metrics.rejected.labels(reason="timeout").inc()
        where = "waiting for a worker" if cancelled else "running; its estimate stops at its next step"
        return TimedOut(
            f"the request did not finish within its {deadline.budget_s:g} s deadline (it was {where})"
        )

    def wait(self, future: concurrent.futures.Future[EstimateResult], deadline: Deadline) -> EstimateResult:
        """Block for ``future``'s result until ``deadline``; :class:`TimedOut` after it."""
        try:
            return future.result(timeout=max(deadline.remaining(), 0.0))
        except concurrent.futures.TimeoutError:
            raise self._timeout_error(deadline, future.cancel()) from None

    async def wait_async(
        self, future: concurrent.futures.Future[EstimateResult], deadline: Deadline
    ) -> EstimateResult:
        """Await ``future``'s result until ``deadline``; :class:`TimedOut` after it."""
        try:
            return await asyncio.wait_for(asyncio.wrap_future(future), max(deadline.remaining(), 0.0))
        except TimeoutError:
            raise self._timeout_error(deadline, future.cancelled()) from None

    def shutdown(self) -> None:
        """Refuse further work and wait for the admitted estimates to finish."""
        self._executor.shutdown(wait=True)
