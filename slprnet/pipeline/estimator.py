"""The inference core: a point cloud (or depth image) in, object instances out.

Conventions: camera frame OpenCV optical, metres, poses ``T_camera_object``; the data types are in
:mod:`slprnet.pipeline.types` (request and answer), :mod:`slprnet.pipeline.model_info` and
:mod:`slprnet.pipeline.config` (thresholds), all re-exported here.

:class:`PoseEstimator` chains :mod:`~slprnet.pipeline.preprocess` (validate, clean, crop, resample to the
model's N), the runner (any callable ``points [B, N, 3] float32 -> dict of arrays``: the onnxruntime
:class:`~slprnet.pipeline.onnx_runner.OnnxRunner` in production, the torch module in training-time
evaluation), :mod:`~slprnet.pipeline.postprocess` and the pose search (:mod:`~slprnet.pipeline.search`) or
plain ICP (:mod:`~slprnet.pipeline.refine`), checking the request's deadline between steps
(:mod:`~slprnet.pipeline.deadline`). The Python API, the evaluation suite and both service front ends call
it; none has its own pre- or post-processing.

It is safe to call from several threads at once when the runner is (onnxruntime sessions are).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from slprnet.geometry.camera import CameraIntrinsics, DepthEncoding, depth_to_points
from slprnet.pipeline.calibration import ScoreCalibration
from slprnet.pipeline.config import IcpConfig, PostprocessConfig
from slprnet.pipeline.deadline import Deadline, DeadlineExceeded
from slprnet.pipeline.model_info import ModelClasses, ModelInfo, class_specs
from slprnet.pipeline.model_surface import SurfaceCache
from slprnet.pipeline.parallel import WorkerPool
from slprnet.pipeline.postprocess import (
    OUTPUT_KEYS,
    alternative_classes,
    check_outputs,
    postprocess,
    select_instances,
)
from slprnet.pipeline.preprocess import (
    PreprocessedCloud,
    preprocess_points,
    resample_indices,
    validate_roi,
)
from slprnet.pipeline.refine import SceneCloud, refine_pose
from slprnet.pipeline.rotation_stage import RotationStage
from slprnet.pipeline.search import PoseSearch
from slprnet.pipeline.segment_stage import SegmentStage
from slprnet.pipeline.segments import Segmenter
from slprnet.pipeline.types import (
    NO_REFINEMENT,
    EstimateOptions,
    EstimateResult,
    Instance,
    PosePrior,
    Refinement,
    ScoreFeatures,
    Track,
)

if TYPE_CHECKING:
    from slprnet.objects.catalog import ObjectSpec

__all__ = [
    "NO_REFINEMENT",
    "Deadline",
    "DeadlineExceeded",
    "EstimateOptions",
    "EstimateResult",
    "IcpConfig",
    "Instance",
    "ModelInfo",
    "ModelOutputError",
    "PoseEstimator",
    "PosePrior",
    "PostprocessConfig",
    "Refinement",
    "Runner",
    "ScoreFeatures",
    "Track",
]

Runner = Callable[[np.ndarray], Mapping[str, np.ndarray]]


class ModelOutputError(RuntimeError):
    """The runner returned outputs that break the model contract (a server fault, not bad input)."""


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1000.0


def merge_passes(
    outputs: Sequence[Mapping[str, np.ndarray]], inputs: Sequence[np.ndarray]
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The network outputs of several resamplings of one cloud as one set of votes.

    Args:
        outputs: per pass, the per-cloud outputs (``sample_index`` (K,) into that pass's input, ...).
        inputs: per pass, the (N, 3) network input.

    Returns:
        ``(outputs, points)``: the outputs concatenated along K with ``sample_index`` pointing into
        ``points`` (passes x N, 3), the inputs stacked.
    """
    if len(outputs) == 1:
        return dict(outputs[0]), inputs[0]
    n = inputs[0].shape[0]
    merged = {key: np.concatenate([o[key] for o in outputs]) for key in OUTPUT_KEYS}
    merged["sample_index"] = np.concatenate(
        [np.asarray(o["sample_index"], dtype=np.int64) + i * n for i, o in enumerate(outputs)]
    )
    return merged, np.concatenate(inputs)


class PoseEstimator:
    """Estimate the poses of every instance in a cloud.

    Args:
        runner: callable ``points (B, N, 3) float32 -> {"sample_index" (B, K) int, "class_logits"
            (B, K, C+1), "center" (B, K, 3), "rotation" (B, K, 3, 3), "visibility" (B, K)}``.
        model_info: the model's classes, symmetries, N and K.
        objects: the catalog objects of the model's classes, as a mapping name -> ``ObjectSpec`` or a
            sequence of ``ObjectSpec`` (each needs ``name``, ``diameter_m``, ``symmetry`` and
            ``load_mesh()``); extra objects are ignored.
        config: thresholds (defaults: :class:`PostprocessConfig`).
        workers: threads that refine a frame's instances side by side (0: the CPUs this process may use;
            see :mod:`~slprnet.pipeline.parallel`).
        default_roi: the crop of a cloud whose options name no ROI: ``"model"`` (the box the model's
            training clouds were cropped to, :attr:`ModelInfo.input_roi`, or none), ``None`` (no crop),
            or a box (see :func:`~slprnet.pipeline.preprocess.validate_roi`).
        rotation_stage: the model's second stage (:class:`~slprnet.pipeline.rotation_stage.RotationStage`),
            whose hypotheses the pose search starts from; None searches from uniform starts only.
        calibration: the model's score calibration (:mod:`~slprnet.pipeline.calibration`): searched
            instances are scored by the probability that their pose is right; None keeps the search's fit.
        segment_stage: the network that gives each instance its points for the rotation stage
            (:class:`~slprnet.pipeline.segment_stage.SegmentStage`); None (or an instance it finds no
            points of) takes its cluster's votes (``config.grow_segments``).

    Raises:
        ValueError: an object of a model class is missing.
    """

    def __init__(
        self,
        runner: Runner,
        model_info: ModelInfo,
        objects: Mapping[str, ObjectSpec] | Sequence[ObjectSpec],
        config: PostprocessConfig | None = None,
        workers: int = 0,
        default_roi: Any = "model",
        rotation_stage: RotationStage | None = None,
        calibration: ScoreCalibration | None = None,
        segment_stage: SegmentStage | None = None,
    ) -> None:
        self.runner = runner
        self.rotation_stage = rotation_stage
        self.calibration = calibration
        self.model_info = model_info
        if isinstance(default_roi, str):
            if default_roi != "model":
                raise ValueError(f"default_roi must be 'model', None or a box, got {default_roi!r}")
            default_roi = model_info.input_roi
        self.default_roi: np.ndarray | None = None if default_roi is None else validate_roi(default_roi)
        self.config = config if config is not None else PostprocessConfig()
        self.objects, self.classes = class_specs(model_info, objects)
        self.surfaces = SurfaceCache(self.config.icp.model_points, seed=0)
        model = ModelClasses(tuple(self.classes), self.objects, self.surfaces)
        self.segmenter = Segmenter(model, self.config, segment_stage)
        self.workers = WorkerPool(workers)
        if calibration is not None:
            calibration.check_classes(model_info.class_names)
        self.search = PoseSearch(model, self.config, self.workers, rotation_stage, calibration)

    @property
    def segment_stage(self) -> SegmentStage | None:
        """The model's segment stage (:attr:`segmenter`'s), or None."""
        return self.segmenter.segment_stage

    def radius_m(self, name: str) -> float:
        """How far a point of a ``name`` part lies from its origin (:meth:`Segmenter.radius_m`)."""
        return self.segmenter.radius_m(name)

    @property
    def default_roi_values(self) -> list[float] | None:
        """:attr:`default_roi` as the six numbers reports and API answers carry, or None."""
        return None if self.default_roi is None else self.default_roi.reshape(-1).tolist()

    # -- public API ---------------------------------------------------------------------------------

    def estimate(
        self, points: np.ndarray, options: EstimateOptions | None = None, deadline: Deadline | None = None
    ) -> EstimateResult:
        """Instances in one cloud.

        Args:
            points: (N, 3) floating camera-frame points, metres (any N; NaN rows are dropped).
            options: per-request options.
            deadline: when the work must stop (checked between steps, :mod:`~slprnet.pipeline.deadline`).

        Returns:
            :class:`EstimateResult`, instances best score first.

        Raises:
            ValueError: bad points or options (the message names the problem).
            ModelOutputError: the runner broke the output contract.
            DeadlineExceeded: ``deadline`` passed; the work stopped before its next step.
        """
        return self.estimate_batch([points], options, deadline)[0]

    def estimate_batch(
        self,
        clouds: Sequence[np.ndarray],
        options: EstimateOptions | Sequence[EstimateOptions] | None = None,
        deadline: Deadline | None = None,
    ) -> list[EstimateResult]:
        """Instances in several clouds with one network call.

        Args:
            clouds: B arrays (N_b, 3).
            options: one :class:`EstimateOptions` for all clouds, or one per cloud.
            deadline: as for :meth:`estimate`, for the whole batch.

        Returns:
            B :class:`EstimateResult`; each one's ``timing_ms["inference"]`` is the whole batch's.
        """
        if len(clouds) == 0:
            return []
        opts = self._options_per_cloud(options, len(clouds))
        filters = [self._class_filter(o) for o in opts]
        for o in opts:
            if o.stop_early and o.max_instances is None:
                raise ValueError("stop_early needs max_instances: the count of instances to stop at")
            self._check_priors(o)
        pre: list[PreprocessedCloud] = []
        t_pre: list[float] = []
        for cloud, o in zip(clouds, opts, strict=True):
            start = time.perf_counter()
            pre.append(
                preprocess_points(
                    cloud,
                    self.model_info.n_points,
                    roi=o.roi if o.roi is not None else self.default_roi,
                    max_depth=o.max_depth,
                    seed=self.config.resample_seed,
                    min_points=self.config.min_points,
                )
            )
            t_pre.append(_ms(start))

        # Extra resamplings of each cloud ride in the same network call: more votes per part, so fewer
        # sparsely sampled parts fall below the clustering's min_support. Each cloud has its own count
        # (EstimateOptions.passes), so cloud b's rows are batch[starts[b] : starts[b + 1]].
        batch = []
        starts = [0]
        for p, o in zip(pre, opts, strict=True):
            batch.append(p.sampled)
            for extra in range(1, self.config.passes if o.passes is None else o.passes):
                idx = resample_indices(
                    len(p.full), self.model_info.n_points, self.config.resample_seed + extra
                )
                batch.append(p.full[idx].astype(np.float32))
            starts.append(len(batch))
        if deadline is not None:
            deadline.check("the network")
        start = time.perf_counter()
        outputs = self._infer(np.stack(batch))
        t_inf = _ms(start)

        results = []
        for b, (p, o, keep) in enumerate(zip(pre, opts, filters, strict=True)):
            searched = o.icp and self.searches
            rows = slice(starts[b], starts[b + 1])
            votes, voters = merge_passes(outputs[rows], batch[rows])
            if deadline is not None:
                deadline.check("clustering")
            start = time.perf_counter()
            instances = postprocess(
                votes,
                voters,
                self.classes,
                self.config,
                class_filter=keep,
                # The search rescores every instance (the share of it the depth confirms): the request's
                # score threshold and count apply to those final scores, not the network's.
                max_instances=None if searched else o.max_instances,
                min_score=0.0 if searched else o.min_score,
            )
            scene = SceneCloud(p.full)
            # The segment stage only feeds the rotation stage: inside the search it runs a wave of parts
            # at a time (a pick request pays for the parts it searches only); without one, every
            # instance's learned segment is part of the answer.
            segment_in_search = (
                searched and self.rotation_stage is not None and self.segment_stage is not None
            )
            if instances:
                segments = self.segmenter.clusters(scene, votes, voters, instances)
                instances = [inst.replace(segment=seg) for inst, seg in zip(instances, segments, strict=True)]
                if self.rotation_stage is not None and not segment_in_search:
                    instances = self.segmenter.learned(scene, instances)
            alternatives = (
                alternative_classes(votes, instances, self.classes, self.config, keep) if searched else None
            )
            t_post = _ms(start)
            start = time.perf_counter()
            priors: list[PosePrior] = []
            # The rotation stage runs inside the search (a wave of parts at a time, so a pick request pays
            # for the parts it searches only); its time is the second network's inference, not ICP's.
            stage_ms: list[float] = []
            if searched and instances:
                stop_at = (o.max_instances, o.min_score) if o.stop_early and o.max_instances else None
                instances, priors = self.search.run(
                    instances,
                    scene,
                    alternatives,
                    stop_at,
                    o.priors,
                    stage_ms,
                    deadline,
                    functools.partial(self.segmenter.learned, scene) if segment_in_search else None,
                )
            elif o.icp and instances:
                instances = self._refine_network_poses(instances, scene)
            if searched:
                instances = select_instances(instances, self.config, o.max_instances, o.min_score)
            t_icp = _ms(start) - sum(stage_ms)
            t_inf_b = t_inf + sum(stage_ms)
            timing = {
                "preprocess": t_pre[b],
                "inference": t_inf_b,
                "postprocess": t_post,
                "icp": t_icp,
                "total": t_pre[b] + t_inf_b + t_post + t_icp,
            }
            results.append(
                EstimateResult(
                    instances=instances,
                    timing_ms=timing,
                    frame_id=o.frame_id,
                    n_points_input=p.n_input,
                    n_points_used=len(p.full),
                    priors=priors,
                )
            )
        return results

    def estimate_depth(
        self,
        depth: np.ndarray,
        intrinsics: CameraIntrinsics,
        encoding: DepthEncoding | float,
        options: EstimateOptions | None = None,
        stride: int = 1,
        deadline: Deadline | None = None,
    ) -> EstimateResult:
        """Instances in a depth image ``(H, W)`` of ``intrinsics``'s size, its values read by ``encoding``
        (a :class:`~slprnet.geometry.camera.DepthEncoding`, or metres per unit; see
        :func:`~slprnet.geometry.camera.depth_to_points`).

        ``timing_ms["preprocess"]`` includes the back-projection.
        """
        start = time.perf_counter()
        points = depth_to_points(depth, intrinsics, encoding, stride=stride)
        t_depth = _ms(start)
        result = self.estimate(points, options, deadline)
        result.timing_ms["preprocess"] += t_depth
        result.timing_ms["total"] += t_depth
        return result

    @property
    def searches(self) -> bool:
        """Whether refinement is the pose search (uniform starts or the rotation stage's hypotheses)
        rather than ICP from the network's pose alone."""
        return self.config.icp.search_starts > 0 or self.rotation_stage is not None

    # -- steps --------------------------------------------------------------------------------------

    @staticmethod
    def _options_per_cloud(
        options: EstimateOptions | Sequence[EstimateOptions] | None, n: int
    ) -> list[EstimateOptions]:
        if options is None:
            return [EstimateOptions()] * n
        if isinstance(options, EstimateOptions):
            return [options] * n
        opts = list(options)
        if len(opts) != n:
            raise ValueError(f"got {len(opts)} options for {n} clouds")
        return opts

    def _class_filter(self, options: EstimateOptions) -> set[int] | None:
        if options.classes is None:
            return None
        if isinstance(options.classes, str):
            raise ValueError(f"classes must be a list of class names, got the string {options.classes!r}")
        unknown = [c for c in options.classes if c not in self.model_info.class_names]
        if unknown:
            raise ValueError(
                f"unknown classes {unknown}; the model knows {list(self.model_info.class_names)}"
            )
        return {self.model_info.class_index(c) for c in options.classes}

    def _check_priors(self, options: EstimateOptions) -> None:
        if options.priors is None:
            return
        if not isinstance(options.priors, Sequence) or isinstance(options.priors, str):
            raise ValueError(
                f"priors must be a list of PosePrior values, got {type(options.priors).__name__}"
            )
        for prior in options.priors:
            if not isinstance(prior, PosePrior):
                raise ValueError(f"priors must be PosePrior values, got {type(prior).__name__}")
            if prior.class_name not in self.model_info.class_names:
                raise ValueError(
                    f"a prior has the unknown class {prior.class_name!r}; the model knows "
                    f"{list(self.model_info.class_names)}"
                )

    def _infer(self, batch: np.ndarray) -> list[dict[str, Any]]:
        """Run the network on (B, N, 3) float32 and split its outputs per cloud, checking the contract."""
        raw = self.runner(batch.astype(np.float32, copy=False))
        b = batch.shape[0]
        missing = [key for key in OUTPUT_KEYS if key not in raw]
        if missing:
            raise ModelOutputError(f"model outputs lack {missing}; got {sorted(raw)}")
        arrays = {key: np.asarray(raw[key]) for key in OUTPUT_KEYS}
        for key, arr in arrays.items():
            if arr.ndim == 0 or arr.shape[0] != b:
                raise ModelOutputError(f"output {key} must have batch size {b}, got shape {arr.shape}")
        per_cloud = []
        for i in range(b):
            element = {key: arr[i] for key, arr in arrays.items()}
            try:
                check_outputs(element, batch.shape[1], self.model_info.num_classes)
            except ValueError as exc:
                raise ModelOutputError(f"batch element {i}: {exc}") from None
            per_cloud.append(element)
        return per_cloud

    def _refine_network_poses(self, instances: list[Instance], scene: SceneCloud) -> list[Instance]:
        """The network's poses refined by ICP alone (no search: no start rotations, no rotation stage)."""
        icp: IcpConfig = self.config.icp

        def refine_one(inst: Instance) -> Instance:
            spec, surface = self.search.class_surface(inst.class_index)
            R, t, refinement = refine_pose(
                scene, inst.R, inst.t, surface, spec.diameter_m, spec.symmetry, icp
            )
            return inst.replace(R=R, t=t, refinement=refinement)

        return self.workers.map(refine_one, instances)
