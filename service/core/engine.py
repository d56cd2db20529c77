"""The inference engine both front ends share: one onnxruntime-backed ``PoseEstimator`` and its admission.

All pre- and post-processing (validation, cleaning, ROI, resampling, depth back-projection, clustering,
ICP) is :class:`slprnet.pipeline.estimator.PoseEstimator`'s; this module adds what serving needs around it:

- loading: the ONNX model, its metadata and the catalog objects of its classes, created once, with
  explicit onnxruntime thread counts (:class:`~service.settings.Settings`), by :mod:`service.core.model`;
- warm-up: one full estimate (ICP on) on a synthetic cloud before the engine reports ready, so the first
  client does not pay for lazy initialisation (allocator growth, surface sampling of every class);
- estimator processes (``processes > 1``, :mod:`service.core.processes`): the estimates run in worker
  processes pinned to their share of the CPUs instead of in this process's threads;
- admission and deadlines (:mod:`service.core.admission`): ``max_concurrent`` worker threads (``processes``
  of them with estimator processes), at most ``max_queue`` requests waiting, each request with a deadline
  (the client's, at most ``request_timeout_s``) that its estimate stops at (504 / DEADLINE_EXCEEDED);
- tracking between requests: a request naming a ``track_id`` starts from the poses of the newest answered
  request with that id and leaves its own for the next (:mod:`service.core.tracks`);
- timings: ``timing_ms`` of the estimator plus ``decode`` (transport decoding, measured by the caller) and
  ``queue`` (waiting for a worker); ``total`` is their sum; all are exported as Prometheus histograms.

Bad input surfaces from the pipeline as ``ValueError`` and becomes :class:`~service.core.errors.InvalidInput`
(422 / INVALID_ARGUMENT) here, so neither front end interprets pipeline errors itself.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from service.core.admission import Admission
from service.core.depth_request import Intrinsics
from service.core.errors import InvalidInput, NotReady, PayloadTooLarge, TimedOut
from service.core.metrics import ServiceMetrics
from service.core.model import ModelUnavailable as ModelUnavailable  # re-exported, as is warmup_cloud
from service.core.model import build_estimator, warm_up_estimator
from service.core.model import warmup_cloud as warmup_cloud
from service.core.overlays import RecentAnswers
from service.core.tracks import TrackStore, check_track_id
from service.settings import Settings
from slprnet.geometry.camera import DepthEncoding
from slprnet.pipeline.deadline import Deadline, DeadlineExceeded
from slprnet.pipeline.estimator import (
    EstimateOptions,
    EstimateResult,
    ModelInfo,
    PoseEstimator,
)

if TYPE_CHECKING:
    from service.core.processes import EstimatorProcesses

log = logging.getLogger(__name__)

STAGES = ("decode", "queue", "preprocess", "inference", "postprocess", "icp")
_PROCESSES_LOST = "an estimator process died; the service must be restarted"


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
        self.admission = Admission(self.concurrency, settings, self.metrics)
        self._lock = threading.Lock()
        self._ready = False
        self._draining = False
        self._closed = False
        self._broken = False
        # Called (from any thread) when the engine can no longer serve: the runner stops the server.
        self.on_fatal: Callable[[], None] | None = None
        self.tracks = TrackStore(settings.request_tracks, settings.request_track_ttl_s)
        self.recent = RecentAnswers(settings.overlay_requests, self.estimator.objects)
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
        stage = self.estimator.rotation_stage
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
            "score_calibrated": self.estimator.calibration is not None,
            "rotation_stage": None
            if stage is None
            else {
                "version": stage.info.version,
                "grid_size": stage.info.grid_size,
                "crop_points": stage.info.crop_points,
                "hypotheses": self.estimator.config.hypotheses,
                "segment_points": 0
                if self.estimator.segment_stage is None
                else self.estimator.segment_stage.info.ball_points,
            },
        }

    # -- admission ----------------------------------------------------------------------------------

    def submit(
        self, fn: Callable[..., EstimateResult], *args: Any
    ) -> concurrent.futures.Future[EstimateResult]:
        """Run ``fn(*args)`` on a worker if the engine is ready and there is room (:class:`Admission`).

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
        return self.admission.submit(fn, *args)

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

    def _cloud_now(self, points: np.ndarray, options: EstimateOptions, deadline: Deadline) -> EstimateResult:
        try:
            if self.processes is not None:
                return self.processes.estimate_cloud(points, options, deadline)
            return self.estimator.estimate(points, options, deadline=deadline)
        except DeadlineExceeded as exc:
            raise TimedOut(str(exc)) from None
        except ValueError as exc:
            raise InvalidInput(str(exc)) from None
        except BrokenProcessPool:
            raise self._processes_lost() from None

    def _depth_now(
        self,
        depth: np.ndarray,
        intrinsics: Intrinsics,
        encoding: DepthEncoding | float,
        options: EstimateOptions,
        deadline: Deadline,
    ) -> EstimateResult:
        try:
            camera = intrinsics.camera(depth)
            if self.processes is not None:
                return self.processes.estimate_depth(depth, camera, encoding, options, deadline)
            return self.estimator.estimate_depth(depth, camera, encoding, options, deadline=deadline)
        except DeadlineExceeded as exc:
            raise TimedOut(str(exc)) from None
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
        self, points: np.ndarray, options: EstimateOptions, deadline: Deadline | None = None
    ) -> concurrent.futures.Future[EstimateResult]:
        """Admit an estimate on ``points`` (N, 3) and return its future (see :meth:`submit`); ``deadline``
        defaults to :meth:`Admission.deadline`'s."""
        self._check_cloud_size(points)
        return self.submit(self._cloud_now, points, options, deadline or self.admission.deadline())

    def submit_depth(
        self,
        depth: np.ndarray,
        intrinsics: Intrinsics,
        encoding: DepthEncoding | float,
        options: EstimateOptions,
        deadline: Deadline | None = None,
    ) -> concurrent.futures.Future[EstimateResult]:
        """Admit an estimate on a depth image (H, W) and return its future (see :meth:`submit_cloud`)."""
        self._check_depth_size(depth)
        return self.submit(
            self._depth_now, depth, intrinsics, encoding, options, deadline or self.admission.deadline()
        )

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
        timeout_s: float | None = None,
    ) -> EstimateResult:
        """Instances in a cloud, blocking; ``points`` (N, 3) camera frame, metres. ``track_id``: start from
        the poses of the newest answered request with this id, and keep this one's
        (:mod:`service.core.tracks`).

        Raises:
            PayloadTooLarge: more than ``max_points`` points.
            InvalidInput: the pipeline rejected the cloud or the options, or a malformed ``track_id``.
            NotReady, Overloaded: see :meth:`submit`.
            TimedOut: the request's deadline (:meth:`Admission.deadline` of ``timeout_s``) passed.
        """
        deadline = self.admission.deadline(timeout_s)
        opts, ticket = self._begin_track(options or EstimateOptions(), track_id)
        future = self.submit_cloud(points, opts, deadline)
        return self._end_track(
            track_id, ticket, self._finish(self.admission.wait(future, deadline), decode_ms)
        )

    def estimate_depth(
        self,
        depth: np.ndarray,
        intrinsics: Intrinsics,
        encoding: DepthEncoding | float,
        options: EstimateOptions | None = None,
        decode_ms: float = 0.0,
        track_id: str | None = None,
        timeout_s: float | None = None,
    ) -> EstimateResult:
        """Instances in a depth image (H, W) read by ``encoding`` (a ``DepthEncoding`` or metres per unit),
        blocking; ``track_id`` and ``timeout_s`` as for :meth:`estimate_cloud`."""
        deadline = self.admission.deadline(timeout_s)
        opts, ticket = self._begin_track(options or EstimateOptions(), track_id)
        future = self.submit_depth(depth, intrinsics, encoding, opts, deadline)
        return self._end_track(
            track_id, ticket, self._finish(self.admission.wait(future, deadline), decode_ms)
        )

    async def estimate_cloud_async(
        self,
        points: np.ndarray,
        options: EstimateOptions | None = None,
        decode_ms: float = 0.0,
        track_id: str | None = None,
        timeout_s: float | None = None,
    ) -> EstimateResult:
        """:meth:`estimate_cloud` for asyncio callers (the event loop is never blocked)."""
        deadline = self.admission.deadline(timeout_s)
        opts, ticket = self._begin_track(options or EstimateOptions(), track_id)
        future = self.submit_cloud(points, opts, deadline)
        result = await self.admission.wait_async(future, deadline)
        return self._end_track(track_id, ticket, self._finish(result, decode_ms))

    async def estimate_depth_async(
        self,
        depth: np.ndarray,
        intrinsics: Intrinsics,
        encoding: DepthEncoding | float,
        options: EstimateOptions | None = None,
        decode_ms: float = 0.0,
        track_id: str | None = None,
        timeout_s: float | None = None,
    ) -> EstimateResult:
        """:meth:`estimate_depth` for asyncio callers."""
        deadline = self.admission.deadline(timeout_s)
        opts, ticket = self._begin_track(options or EstimateOptions(), track_id)
        future = self.submit_depth(depth, intrinsics, encoding, opts, deadline)
        result = await self.admission.wait_async(future, deadline)
        return self._end_track(track_id, ticket, self._finish(result, decode_ms))

    # -- shutdown -----------------------------------------------------------------------------------

    def begin_shutdown(self) -> None:
        """Report not ready (probes, new requests at the front ends get 503); requests already being
        handled are still admitted and finish, by the end of ``shutdown_grace_s`` at the latest (their
        deadlines are brought forward to it)."""
        self.admission.begin_grace()
        self._draining = True
        self.metrics.ready.set(0)

    def close(self) -> None:
        """Refuse every new estimate and wait for the admitted ones to finish."""
        self.begin_shutdown()
        self._closed = True
        self.admission.shutdown()
        if self.processes is not None:
            self.processes.close()
        self.estimator.workers.close()
