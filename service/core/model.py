"""The served model: the estimator built from :class:`~service.settings.Settings`, its warm-up, and the
error that says why a model cannot be served.

Both the engine (:mod:`service.core.engine`, one estimator in the server process) and the estimator
processes (:mod:`service.core.processes`, one per worker) build and warm up their estimators here, so
neither imports the other for it.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from service.settings import Settings
from slprnet.pipeline.estimator import EstimateOptions, IcpConfig, PoseEstimator, PostprocessConfig

__all__ = ["ModelUnavailable", "build_estimator", "warm_up_estimator", "warmup_cloud"]

log = logging.getLogger(__name__)


class ModelUnavailable(Exception):
    """The model cannot be served (missing, corrupt, unknown classes, failed warm-up); says why."""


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
    from slprnet.pipeline.loading import build_estimator as estimator_of
    from slprnet.pipeline.loading import load_model, model_catalog
    from slprnet.pipeline.onnx_runner import ModelLoadError

    path = Path(settings.model_path)
    try:
        model = load_model(
            path,
            settings.intra_op_threads,
            settings.inter_op_threads,
            settings.pose_rotation_stage,
            settings.pose_calibration,
        )
        info = model.info
    except FileNotFoundError:
        raise ModelUnavailable(
            f"model file not found: {path} (set SLPRNET_MODEL_PATH or pass --model)"
        ) from None
    except ModelLoadError as exc:
        raise ModelUnavailable(str(exc)) from None
    catalog = model_catalog(path)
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
            hypotheses=settings.pose_hypotheses,
            fallback_score=settings.pose_fallback_score,
            icp=IcpConfig(
                search_starts=settings.pose_search_starts,
                track_distance_factors=settings.pose_track_distance_factors,
            ),
        )
        estimator = estimator_of(
            model,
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
