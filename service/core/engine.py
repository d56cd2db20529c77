"""The inference engine both front ends share: one onnxruntime-backed ``PoseEstimator`` and its admission.

All pre- and post-processing (validation, cleaning, ROI, resampling, depth back-projection, clustering,
ICP) is :class:`slprnet.pipeline.estimator.PoseEstimator`'s; this module adds what serving needs around it:

- loading: the ONNX model, its metadata and the catalog objects of its classes, created once, with
  explicit onnxruntime thread counts (:class:`~service.settings.Settings`);
- warm-up: one full estimate (ICP on) on a synthetic cloud before the engine reports ready, so the first
  client does not pay for lazy initialisation (allocator growth, surface sampling of every class);
- estimator processes (``processes > 1``, :mod:`service.core.processes`): the estimates run in worker
  processes pinned to their share of the CPUs instead of in this process's threads;
- admission: ``max_concurrent`` worker threads (``processes`` of them with estimator processes) and at
  most ``max_queue`` requests waiting for them. A
  request beyond that is refused at once with :class:`~service.core.errors.Overloaded` (HTTP 503 with
  ``Retry-After``, gRPC RESOURCE_EXHAUSTED) instead of joining an unbounded queue; one that waits and runs
  longer than ``request_timeout_s`` is given up (cancelled if it has not started);
- tracking between requests: a request naming a ``track_id`` starts from the poses of the newest answered
  request with that id and leaves its own for the next (:mod:`service.core.tracks`);
- timings: ``timing_ms`` of the estimator plus ``decode`` (transport decoding, measured by the caller) and
  ``queue`` (waiting for a worker); ``total`` is their sum; all are exported as Prometheus histograms.

Bad input surfaces from the pipeline as ``ValueError`` and becomes :class:`~service.core.errors.InvalidInput`
(422 / INVALID_ARGUMENT) here, so neither front end interprets pipeline errors itself.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from service.core.errors import InvalidInput, NotReady, Overloaded, PayloadTooLarge
from service.core.metrics import ServiceMetrics
from service.core.tracks import TrackStore, check_track_id
from service.settings import Settings
from slprnet.pipeline.estimator import (
    EstimateOptions,
    EstimateResult,
    IcpConfig,
    ModelInfo,
    PoseEstimator,
    PostprocessConfig,
)

if TYPE_CHECKING:
    from service.core.processes import EstimatorProcesses

log = logging.getLogger(__name__)

STAGES = ("decode", "queue", "preprocess", "inference", "postprocess", "icp")
_PROCESSES_LOST = "an estimator process died; the service must be restarted"


class ModelUnavailable(Exception):
    """The model cannot be served (missing, corrupt, unknown classes, failed warm-up); says why."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth image (pixels); ``width`` / ``height`` 0 = not stated by the client."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 0
    height: int = 0


def warmup_cloud(diameters: list[float], n_points: int, seed: int = 0) -> np.ndarray:
    """A synthetic bin view for warm-up: a floor 1 m away with one sphere per class resting on it.

    Returns:
        (2 * n_points, 3) float32 camera-frame points.
    """
    rng = np.random.default_rng(seed)
    n_floor = n_points
    floor = np.column_stack([rng.uniform(-0.2, 0.2, (n_floor, 2)), np.full(n_floor, 1.0)])
    parts = [floor]
    per = max(1, n_points // max(1, len(diameters)))
    xs = np.linspace(-0.1, 0.1, len(diameters)) if len(diameters) > 1 else np.zeros(len(diameters))
    for x, diameter in zip(xs, diameters, strict=True):
        r = diameter / 2
        direction = rng.normal(size=(per, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        direction[:, 2] = -np.abs(direction[:, 2])  # the camera-facing half
        parts.append(np.array([x, 0.0, 1.0 - r]) + r * direction)
    return np.concatenate(parts).astype(np.float32)


def build_estimator(settings: Settings, quiet: bool = False) -> tuple[PoseEstimator, Path]:
    """The estimator ``settings`` describe: the ONNX model at ``settings.model_path`` with explicit
    onnxruntime thread counts, and the catalog objects of its classes; also where the model came from.

    Args:
        settings: the model path, thread counts and pose-search settings.
        quiet: do not log the model loaded (an estimator process, whose server already did).

    Raises:
        ModelUnavailable: the file is missing or not a usable SLPRNet ONNX model, or a class of the model
            is not in the object catalog.
    """
    from slprnet.objects.catalog import load_catalog
    from slprnet.pipeline.onnx_runner import ModelLoadError, OnnxRunner

    path = Path(settings.model_path)
    try:
        runner = OnnxRunner(path, settings.intra_op_threads, settings.inter_op_threads)
        info = runner.model_info()
    except FileNotFoundError:
        raise ModelUnavailable(
            f"model file not found: {path} (set SLPRNET_MODEL_PATH or pass --model)"
        ) from None
    except ModelLoadError as exc:
        raise ModelUnavailable(str(exc)) from None
    catalog = load_catalog()
    missing = [name for name in info.class_names if name not in catalog]
    if missing:
        raise ModelUnavailable(
            f"model {path} detects classes {missing} that are not in the object catalog "
            f"(known: {catalog.names()}); register them with `slprnet objects add` or set "
            "SLPRNET_OBJECTS_DIR"
        )
    try:
        config = PostprocessConfig(
            passes=settings.pose_passes,
            alternative_class_prob=settings.pose_alternative_class_prob,
            alternative_refine_ratio=settings.pose_alternative_refine_ratio,
            alternative_skip_fraction=settings.pose_alternative_skip_fraction,
            track_verify_ratio=settings.pose_track_verify_ratio,
            icp=IcpConfig(
                search_starts=settings.pose_search_starts,
                track_distance_factors=settings.pose_track_distance_factors,
            ),
        )
        estimator = PoseEstimator(
            runner,
            info,
            [catalog.get(name) for name in info.class_names],
            config,
            workers=settings.pose_workers,
            default_roi=settings.default_roi_box(),
        )
    except ValueError as exc:
        raise ModelUnavailable(f"model {path}: {exc}") from None
    if not quiet:
        log.info(
            "loaded model %s %s from %s: classes %s, N=%d, K=%d, onnxruntime threads %d/%d",
            info.name,
            info.version,
            path,
            list(info.class_names),
            info.n_points,
            info.k,
            settings.intra_op_threads,
            settings.inter_op_threads,
        )
    return estimator, path


def warm_up_estimator(estimator: PoseEstimator, model_path: Path | None = None) -> float:
    """One full estimate (ICP on) on a synthetic cloud, after sampling every class's surface, so that the
    first request does not pay for lazy initialisation; returns its wall time in ms.

    Raises:
        ModelUnavailable: the model fails on it (e.g. outputs that break the model contract).
    """
    start = time.perf_counter()
    for obj in estimator.objects.values():
        # Each class's surface samples and the size of its usual visible side (what instance scores are
        # taken over) are computed once, here rather than in the first request that meets the class.
        estimator.surfaces.get(obj).typical_visible(estimator.config.icp.facing_cos)
    cloud = warmup_cloud([c.diameter_m for c in estimator.classes], estimator.model_info.n_points)
    try:
        # The synthetic view need not lie in the model's crop (the training bin's cavity, which may
        # exclude a floor 1 m away): its own box keeps every point, so the warm-up runs the network and
        # ICP on the whole view whatever the default crop is.
        box = np.stack([cloud.min(0), cloud.max(0)]).astype(np.float64)
        estimator.estimate(cloud, EstimateOptions(roi=box, icp=True))
    except Exception as exc:
        raise ModelUnavailable(f"model {model_path} failed its warm-up run: {exc}") from exc
    return (time.perf_counter() - start) * 1000.0


class InferenceEngine:
    """One model, shared by the HTTP and gRPC front ends.

    Args:
        estimator: the pipeline's estimator (its runner must be thread-safe, as onnxruntime sessions are).
        settings: limits and timeouts.
        model_path: where the model came from (reported, not read).
        metrics: collectors (default: a fresh registry).
        processes: estimator processes to run the estimates in (the engine closes them); None runs them
            on ``estimator`` in this process. With processes, ``estimator`` only describes the model.
    """

    def __init__(
        self,
        estimator: PoseEstimator,
        settings: Settings,
        model_path: Path | None = None,
        metrics: ServiceMetrics | None = None,
        processes: EstimatorProcesses | None = None,
    ) -> None:
        self.estimator = estimator
        self.settings = settings
        self.model_path = model_path
        self.metrics = metrics if metrics is not None else ServiceMetrics()
        self.processes = processes
        # Each estimator process estimates one request at a time.
        self.concurrency = settings.max_concurrent if processes is None else processes.processes
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=self.concurrency, thread_name_prefix="slprnet-infer"
        )
        self._lock = threading.Lock()
        self._pending = 0  # submitted and not finished (running + queued)
        self._running = 0
        self._ready = False
        self._draining = False
        self._closed = False
        self._broken = False
        # Called (from any thread) when the engine can no longer serve: the runner stops the server.
        self.on_fatal: Callable[[], None] | None = None
        self.tracks = TrackStore(settings.request_tracks, settings.request_track_ttl_s)
        info = self.model_info
        self.metrics.model_info.labels(
            name=info.name, version=info.version, n_points=str(info.n_points), k=str(info.k)
        ).set(1)
        self.metrics.ready.set(0)

    # -- construction -------------------------------------------------------------------------------

    @classmethod
    def load(cls, settings: Settings, metrics: ServiceMetrics | None = None) -> InferenceEngine:
        """Load the ONNX model at ``settings.model_path`` and the catalog objects of its classes, and start
        the estimator processes when ``settings.processes > 1`` (they load and warm up in :meth:`warm_up`).

        Raises:
            ModelUnavailable: the file is missing or not a usable SLPRNet ONNX model, or a class of the
                model is not in the object catalog.
        """
        processes = None
        if settings.processes > 1:
            from service.core.processes import EstimatorProcesses

            # This process's estimator then only describes the model (the workers estimate): one thread.
            estimator, path = build_estimator(
                settings.model_copy(update={"intra_op_threads": 1, "inter_op_threads": 1, "pose_workers": 1})
            )
            processes = EstimatorProcesses(settings.model_dump(exclude_unset=True), settings.processes)
        else:
            estimator, path = build_estimator(settings)
        return cls(estimator, settings, model_path=path, metrics=metrics, processes=processes)

    def warm_up(self, estimate: bool = True) -> float:
        """Run one full estimate on a synthetic cloud, then report ready; returns its wall time in ms.

        With estimator processes, every worker is started here and warms up on its own share of the CPUs;
        ``estimate=False`` (``SLPRNET_WARMUP=false``) still starts them, only without the synthetic
        estimate (in one process it only reports ready).

        Raises:
            ModelUnavailable: the model fails on it (e.g. outputs that break the model contract), or an
                estimator process failed to start.
        """
        start = time.perf_counter()
        if self.processes is not None:
            for pid, cpus, ms in self.processes.start(estimate, on_death=self._processes_died):
                warmed = "" if ms is None else f", warmed up in {ms:.0f} ms"
                log.info("estimator process %d on CPUs %s%s", pid, cpus, warmed)
        elif estimate:
            warm_up_estimator(self.estimator, self.model_path)
        ms = (time.perf_counter() - start) * 1000.0
        if estimate:
            log.info("warm-up done in %.0f ms", ms)
        self.set_ready()
        return ms

    def set_ready(self) -> None:
        """Report ready (used directly when warm-up is disabled)."""
        self._ready = True
        self.metrics.ready.set(1)

    @property
    def ready(self) -> bool:
        """Loaded, warmed up and not shutting down (what readiness probes report)."""
        return self._ready and not self._draining and not self._broken

    @property
    def failed(self) -> bool:
        """The engine can no longer estimate (an estimator process died) and will not recover."""
        return self._broken

    @property
    def not_ready_reason(self) -> str:
        """Why the engine is not ready, for the 503 answers (meaningful only while :attr:`ready` is False)."""
        if self._broken:
            return _PROCESSES_LOST
        return "the model is warming up or the service is shutting down"

    @property
    def model_info(self) -> ModelInfo:
        return self.estimator.model_info

    def describe(self) -> dict[str, Any]:
        """The model: name, version, units, N, K, config hash, default crop, classes (index, name, symmetry,
        diameter)."""
        info = self.model_info
        return {
            "name": info.name,
            "version": info.version,
            "units": info.units,
            "n_points": info.n_points,
            "k": info.k,
            "config_hash": info.config_hash,
            "default_roi": self.estimator.default_roi_values,
            "classes": [
                {
                    "index": c.index,
                    "name": c.name,
                    "symmetry": info.symmetries[c.index - 1],
                    "diameter_m": c.diameter_m,
                }
                for c in self.estimator.classes
            ],
        }

    def load_state(self) -> dict[str, int]:
        """Current ``running`` and ``queued`` estimates."""
        with self._lock:
            return {"running": self._running, "queued": self._pending - self._running}

    def idle_workers(self) -> int:
        """Workers with nothing to do now (no request running or queued for them)."""
        with self._lock:
            return max(self.concurrency - self._pending, 0)

    # -- admission ----------------------------------------------------------------------------------

    def submit(
        self, fn: Callable[..., EstimateResult], *args: Any
    ) -> concurrent.futures.Future[EstimateResult]:
        """Run ``fn(*args)`` on a worker if there is room; returns its future.

        Raises:
            NotReady: not warmed up yet, or shutting down.
            Overloaded: ``max_concurrent`` running and ``max_queue`` waiting already.
        """
        retry = self.settings.retry_after_s
        if self._broken:
            self.metrics.rejected.labels(reason="not_ready").inc()
            raise NotReady(_PROCESSES_LOST, retry_after_s=retry)
        if self._closed or not self._ready:
            self.metrics.rejected.labels(reason="not_ready").inc()
            state = "shutting down" if self._closed else "warming up"
            raise NotReady(f"the service is {state}; retry in {retry} s", retry_after_s=retry)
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
        except RuntimeError:  # executor shut down between the readiness check and here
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

    def _timeout_error(self, cancelled: bool) -> Overloaded:
        self.metrics.rejected.labels(reason="timeout").inc()
        where = "waiting for a worker" if cancelled else "running"
        return Overloaded(
            f"the request did not finish within {self.settings.request_timeout_s:g} s (it was {where}); "
            f"retry in {self.settings.retry_after_s} s",
            retry_after_s=self.settings.retry_after_s,
        )

    def wait(self, future: concurrent.futures.Future[EstimateResult]) -> EstimateResult:
        """Block for ``future``'s result, at most ``request_timeout_s``."""
        try:
            return future.result(timeout=self.settings.request_timeout_s)
        except concurrent.futures.TimeoutError:
            raise self._timeout_error(future.cancel()) from None

    async def wait_async(self, future: concurrent.futures.Future[EstimateResult]) -> EstimateResult:
        """Await ``future``'s result, at most ``request_timeout_s``."""
        try:
            return await asyncio.wait_for(asyncio.wrap_future(future), self.settings.request_timeout_s)
        except TimeoutError:
            raise self._timeout_error(future.cancelled()) from None

    # -- estimates ----------------------------------------------------------------------------------

    def _finish(self, result: EstimateResult, decode_ms: float) -> EstimateResult:
        timing = result.timing_ms
        timing["decode"] = decode_ms
        timing.setdefault("queue", 0.0)
        timing["total"] = float(sum(timing.get(stage, 0.0) for stage in STAGES))
        self.metrics.observe_stages(timing)
        for inst in result.instances:
            self.metrics.detections.labels(class_name=inst.class_name).inc()
        return result

    def _cloud_now(self, points: np.ndarray, options: EstimateOptions) -> EstimateResult:
        try:
            if self.processes is not None:
                return self.processes.estimate_cloud(points, options)
            return self.estimator.estimate(points, options)
        except ValueError as exc:
            raise InvalidInput(str(exc)) from None
        except BrokenProcessPool:
            raise self._processes_lost() from None

    def _depth_now(
        self, depth: np.ndarray, intrinsics: Intrinsics, depth_scale: float, options: EstimateOptions
    ) -> EstimateResult:
        k = intrinsics
        try:
            if self.processes is not None:
                return self.processes.estimate_depth(depth, (k.fx, k.fy, k.cx, k.cy), depth_scale, options)
            return self.estimator.estimate_depth(depth, k.fx, k.fy, k.cx, k.cy, depth_scale, options)
        except ValueError as exc:
            raise InvalidInput(str(exc)) from None
        except BrokenProcessPool:
            raise self._processes_lost() from None

    def _processes_lost(self) -> NotReady:
        self._processes_died()
        return NotReady(_PROCESSES_LOST, retry_after_s=self.settings.retry_after_s)

    def _processes_died(self) -> None:
        """An estimator process died (killed, out of memory): the pool cannot estimate any more, so the
        engine reports not ready for good and asks its server to stop (:attr:`on_fatal`), whose exit
        lets the orchestrator start the service again."""
        with self._lock:
            first, self._broken = not self._broken, True
        if not first:
            return
        log.error("an estimator process died: the service is not ready and stops")
        self.metrics.ready.set(0)
        if self.on_fatal is not None:
            self.on_fatal()

    def _check_cloud_size(self, points: np.ndarray) -> None:
        n = points.shape[0] if points.ndim else 0
        if n > self.settings.max_points:
            raise PayloadTooLarge(
                f"{n} points exceed the limit of {self.settings.max_points} (SLPRNET_MAX_POINTS)"
            )

    def _check_depth_size(self, depth: np.ndarray) -> None:
        if depth.size > self.settings.max_points:
            raise PayloadTooLarge(
                f"a depth image of {depth.size} pixels exceeds the limit of {self.settings.max_points} "
                "(SLPRNET_MAX_POINTS)"
            )

    def submit_cloud(
        self, points: np.ndarray, options: EstimateOptions
    ) -> concurrent.futures.Future[EstimateResult]:
        """Admit an estimate on ``points`` (N, 3) and return its future (see :meth:`submit`)."""
        self._check_cloud_size(points)
        return self.submit(self._cloud_now, points, options)

    def submit_depth(
        self, depth: np.ndarray, intrinsics: Intrinsics, depth_scale: float, options: EstimateOptions
    ) -> concurrent.futures.Future[EstimateResult]:
        """Admit an estimate on a depth image (H, W) and return its future (see :meth:`submit`)."""
        self._check_depth_size(depth)
        return self.submit(self._depth_now, depth, intrinsics, depth_scale, options)

    def _begin_track(
        self, options: EstimateOptions, track_id: str | None
    ) -> tuple[EstimateOptions, int | None]:
        """``options`` with the kept poses of ``track_id`` as priors, and the request's ticket (None
        without a track id)."""
        if track_id is None:
            return options, None
        try:
            check_track_id(track_id)
        except ValueError as exc:
            raise InvalidInput(str(exc)) from None
        ticket, priors = self.tracks.begin(track_id)
        return (dataclasses.replace(options, priors=priors) if priors else options), ticket

    def _end_track(self, track_id: str | None, ticket: int | None, result: EstimateResult) -> EstimateResult:
        if track_id is not None and ticket is not None:
            self.tracks.finish(track_id, ticket, result.priors)
        return result

    def estimate_cloud(
        self,
        points: np.ndarray,
        options: EstimateOptions | None = None,
        decode_ms: float = 0.0,
        track_id: str | None = None,
    ) -> EstimateResult:
        """Instances in a cloud, blocking; ``points`` (N, 3) camera frame, metres. ``track_id``: start from
        the poses of the newest answered request with this id, and keep this one's
        (:mod:`service.core.tracks`).

        Raises:
            PayloadTooLarge: more than ``max_points`` points.
            InvalidInput: the pipeline rejected the cloud or the options, or a malformed ``track_id``.
            NotReady, Overloaded: see :meth:`submit`, or the request timed out.
        """
        opts, ticket = self._begin_track(options or EstimateOptions(), track_id)
        future = self.submit_cloud(points, opts)
        return self._end_track(track_id, ticket, self._finish(self.wait(future), decode_ms))

    def estimate_depth(
        self,
        depth: np.ndarray,
        intrinsics: Intrinsics,
        depth_scale: float,
        options: EstimateOptions | None = None,
        decode_ms: float = 0.0,
        track_id: str | None = None,
    ) -> EstimateResult:
        """Instances in a depth image (H, W) in ``depth_scale`` metres per unit, blocking; ``track_id`` as
        for :meth:`estimate_cloud`."""
        opts, ticket = self._begin_track(options or EstimateOptions(), track_id)
        future = self.submit_depth(depth, intrinsics, depth_scale, opts)
        return self._end_track(track_id, ticket, self._finish(self.wait(future), decode_ms))

    async def estimate_cloud_async(
        self,
        points: np.ndarray,
        options: EstimateOptions | None = None,
        decode_ms: float = 0.0,
        track_id: str | None = None,
    ) -> EstimateResult:
        """:meth:`estimate_cloud` for asyncio callers (the event loop is never blocked)."""
        opts, ticket = self._begin_track(options or EstimateOptions(), track_id)
        future = self.submit_cloud(points, opts)
        return self._end_track(track_id, ticket, self._finish(await self.wait_async(future), decode_ms))

    async def estimate_depth_async(
        self,
        depth: np.ndarray,
        intrinsics: Intrinsics,
        depth_scale: float,
        options: EstimateOptions | None = None,
        decode_ms: float = 0.0,
        track_id: str | None = None,
    ) -> EstimateResult:
        """:meth:`estimate_depth` for asyncio callers."""
        opts, ticket = self._begin_track(options or EstimateOptions(), track_id)
        future = self.submit_depth(depth, intrinsics, depth_scale, opts)
        return self._end_track(track_id, ticket, self._finish(await self.wait_async(future), decode_ms))

    # -- shutdown -----------------------------------------------------------------------------------

    def begin_shutdown(self) -> None:
        """Report not ready (probes, new requests at the front ends get 503); requests already being
        handled are still admitted and finish."""
        self._draining = True
        self.metrics.ready.set(0)

    def close(self) -> None:
        """Refuse every new estimate and wait for the admitted ones to finish."""
        self.begin_shutdown()
        self._closed = True
        self._executor.shutdown(wait=True)
        if self.processes is not None:
            self.processes.close()
        self.estimator.workers.close()
