"""The inference core: a point cloud (or depth image) in, object instances out.

Conventions: camera frame OpenCV optical, metres, poses ``T_camera_object``; see
:mod:`slprnet.pipeline.types` for the data types, all re-exported here.

:class:`PoseEstimator` chains :mod:`~slprnet.pipeline.preprocess` (validate, clean, crop, resample to the
model's N), the runner (any callable ``points [B, N, 3] float32 -> dict of arrays``: the onnxruntime
:class:`~slprnet.pipeline.onnx_runner.OnnxRunner` in production, the torch module in training-time
evaluation), :mod:`~slprnet.pipeline.postprocess` and :mod:`~slprnet.pipeline.refine`. The Python API, the
evaluation suite and both service front ends call it; none has its own pre- or post-processing.

It is safe to call from several threads at once when the runner is (onnxruntime sessions are).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from slprnet.geometry.camera import CameraIntrinsics, depth_to_points
from slprnet.pipeline.hypotheses import (
    DepthSupport,
    SearchOutcome,
    refine_search,
    search_instance,
    track_pose,
)
from slprnet.pipeline.parallel import WorkerPool
from slprnet.pipeline.postprocess import (
    OUTPUT_KEYS,
    ClassSpec,
    alternative_classes,
    check_outputs,
    postprocess,
    select_instances,
    suppress_duplicates,
)
from slprnet.pipeline.preprocess import (
    PreprocessedCloud,
    preprocess_points,
    resample_indices,
    validate_roi,
)
from slprnet.pipeline.refine import ModelSurface, SceneCloud, SurfaceCache, refine_pose
from slprnet.pipeline.rotation_stage import RotationStage, instance_segments
from slprnet.pipeline.types import (
    NO_REFINEMENT,
    EstimateOptions,
    EstimateResult,
    IcpConfig,
    Instance,
    ModelInfo,
    PosePrior,
    PostprocessConfig,
    Refinement,
    Track,
)

if TYPE_CHECKING:
    from slprnet.objects.catalog import ObjectSpec

__all__ = [
    "NO_REFINEMENT",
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
    "Track",
]

log = logging.getLogger(__name__)

Runner = Callable[[np.ndarray], Mapping[str, np.ndarray]]
# One instance's work in the pose search: the network's instance, its alternative classes, the prior
# (with its class index) it is first tracked from, and the rotation stage's hypotheses per class index.
_SearchJob = tuple[Instance, tuple[int, ...], tuple[int, PosePrior] | None, Mapping[int, np.ndarray] | None]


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
    ) -> None:
        self.runner = runner
        self.rotation_stage = rotation_stage
        self.model_info = model_info
        if isinstance(default_roi, str):
            if default_roi != "model":
                raise ValueError(f"default_roi must be 'model', None or a box, got {default_roi!r}")
            default_roi = model_info.input_roi
        self.default_roi: np.ndarray | None = None if default_roi is None else validate_roi(default_roi)
        self.config = config if config is not None else PostprocessConfig()
        by_name = dict(objects) if isinstance(objects, Mapping) else {obj.name: obj for obj in objects}
        missing = [name for name in model_info.class_names if name not in by_name]
        if missing:
            raise ValueError(
                f"no catalog object for the model classes {missing}; objects given: {sorted(by_name)}"
            )
        self.objects = {name: by_name[name] for name in model_info.class_names}
        self.classes: list[ClassSpec] = []
        for index, name in enumerate(model_info.class_names, start=1):
            obj = self.objects[name]
            symmetry = model_info.symmetry(index)
            if getattr(obj, "symmetry", symmetry) != symmetry:
                # The model's symmetry decides how its rotations are read; the catalog should agree.
                log.warning(
                    "class %r: catalog symmetry %r differs from the model's %r; using the model's",
                    name,
                    obj.symmetry,
                    symmetry,
                )
            diameter = float(obj.diameter_m)
            if not (np.isfinite(diameter) and diameter > 0):
                raise ValueError(f"object {name!r} has an invalid diameter_m {diameter}")
            lam = getattr(obj, "Lambda", None)
            self.classes.append(
                ClassSpec(
                    index=index,
                    name=name,
                    symmetry=symmetry,
                    diameter_m=diameter,
                    Lambda=None if lam is None else np.asarray(lam, dtype=np.float64),
                )
            )
        self.surfaces = SurfaceCache(self.config.icp.model_points, seed=0)
        self.workers = WorkerPool(workers)

    @property
    def default_roi_values(self) -> list[float] | None:
        """:attr:`default_roi` as the six numbers reports and API answers carry, or None."""
        return None if self.default_roi is None else self.default_roi.reshape(-1).tolist()

    # -- public API ---------------------------------------------------------------------------------

    def estimate(self, points: np.ndarray, options: EstimateOptions | None = None) -> EstimateResult:
        """Instances in one cloud.

        Args:
            points: (N, 3) floating camera-frame points, metres (any N; NaN rows are dropped).
            options: per-request options.

        Returns:
            :class:`EstimateResult`, instances best score first.

        Raises:
            ValueError: bad points or options (the message names the problem).
            ModelOutputError: the runner broke the output contract.
        """
        return self.estimate_batch([points], options)[0]

    def estimate_batch(
        self, clouds: Sequence[np.ndarray], options: EstimateOptions | Sequence[EstimateOptions] | None = None
    ) -> list[EstimateResult]:
        """Instances in several clouds with one network call.

        Args:
            clouds: B arrays (N_b, 3).
            options: one :class:`EstimateOptions` for all clouds, or one per cloud.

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
        start = time.perf_counter()
        outputs = self._infer(np.stack(batch))
        t_inf = _ms(start)

        results = []
        for b, (p, o, keep) in enumerate(zip(pre, opts, filters, strict=True)):
            searched = o.icp and self.searches
            rows = slice(starts[b], starts[b + 1])
            votes, voters = merge_passes(outputs[rows], batch[rows])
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
            if instances:
                segments = instance_segments(
                    p.full,
                    voters[np.asarray(votes["sample_index"], dtype=np.int64)],
                    [
                        inst.members if inst.members is not None else np.zeros(0, np.int64)
                        for inst in instances
                    ],
                )
                instances = [inst.replace(segment=seg) for inst, seg in zip(instances, segments, strict=True)]
            t_post = _ms(start)
            start = time.perf_counter()
            alternatives = (
                alternative_classes(votes, instances, self.classes, self.config, keep) if searched else None
            )
            start = time.perf_counter()
            priors: list[PosePrior] = []
            # The rotation stage runs inside the search (a wave of parts at a time, so a pick request pays
            # for the parts it searches only); its time is the second network's inference, not ICP's.
            stage_ms: list[float] = []
            if o.icp and instances:
                stop_at = (o.max_instances, o.min_score) if o.stop_early and o.max_instances else None
                instances, priors = self._refine(
                    instances, SceneCloud(p.full), alternatives, stop_at, o.priors, stage_ms=stage_ms
                )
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
        depth_scale: float,
        options: EstimateOptions | None = None,
        stride: int = 1,
    ) -> EstimateResult:
        """Instances in a depth image ``(H, W)`` of ``intrinsics``'s size, in ``depth_scale`` metres per
        unit (see :func:`~slprnet.geometry.camera.depth_to_points`).

        ``timing_ms["preprocess"]`` includes the back-projection.
        """
        start = time.perf_counter()
        points = depth_to_points(depth, intrinsics, depth_scale, stride=stride)
        t_depth = _ms(start)
        result = self.estimate(points, options)
        result.timing_ms["preprocess"] += t_depth
        result.timing_ms["total"] += t_depth
        return result

    @property
    def searches(self) -> bool:
        """Whether refinement is the pose search (uniform starts or the rotation stage's hypotheses)
        rather than ICP from the network's pose alone."""
        return self.config.icp.search_starts > 0 or self.rotation_stage is not None

    # -- steps --------------------------------------------------------------------------------------

    def hypotheses(
        self, instances: Sequence[Instance], alternatives: Sequence[tuple[int, ...]] | None
    ) -> list[dict[int, np.ndarray] | None]:
        """Per instance, the rotation stage's start rotations for its class and each alternative class
        (one network call for the whole frame); None for an instance without a segment."""
        if self.rotation_stage is None:
            raise ValueError("this estimator's model has no rotation stage")
        alts = list(alternatives) if alternatives is not None else [() for _ in instances]
        rows: list[tuple[int, int]] = []
        segments, indices, diameters, symmetries = [], [], [], []
        for i, (inst, others) in enumerate(zip(instances, alts, strict=True)):
            if inst.segment is None or len(inst.segment) == 0:
                continue
            for index in (inst.class_index, *others):
                spec = self.classes[index - 1]
                rows.append((i, index))
                segments.append(inst.segment)
                indices.append(index)
                diameters.append(spec.diameter_m)
                symmetries.append(spec.symmetry)
        out: list[dict[int, np.ndarray] | None] = [None] * len(instances)
        if not rows:
            return out
        found = self.rotation_stage.hypotheses(
            segments,
            indices,
            diameters,
            symmetries,
            self.config.hypotheses,
            np.radians(self.config.hypothesis_separation_deg),
        )
        for (i, index), hyp in zip(rows, found, strict=True):
            per_class = out[i]
            if per_class is None:
                per_class = out[i] = {}
            per_class[index] = hyp.rotations
        return out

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

    def _refine(
        self,
        instances: list[Instance],
        scene: SceneCloud,
        alternatives: Sequence[tuple[int, ...]] | None = None,
        stop_at: tuple[int, float | None] | None = None,
        priors: Sequence[PosePrior] | None = None,
        stage_ms: list[float] | None = None,
    ) -> tuple[list[Instance], list[PosePrior]]:
        """The instances refined (or searched), and the priors the search leaves for the next frame;
        ``stage_ms`` collects the milliseconds the rotation stage took."""
        icp: IcpConfig = self.config.icp
        if self.searches:
            return self._search(instances, scene, alternatives, stop_at, priors, stage_ms)

        def refine_one(inst: Instance) -> Instance:
            spec, surface = self._class_surface(inst.class_index)
            R, t, refinement = refine_pose(
                scene, inst.R, inst.t, surface, spec.diameter_m, spec.symmetry, icp
            )
            return inst.replace(R=R, t=t, refinement=refinement)

        return self.workers.map(refine_one, instances), []

    def _match_priors(
        self, instances: list[Instance], alternatives: list[tuple[int, ...]], priors: Sequence[PosePrior]
    ) -> list[tuple[int, PosePrior] | None]:
        """For each instance, the prior it is tracked from (with the prior's class index), or None.

        A prior of the instance's class or of one of its alternative classes whose network centre lies
        within ``track_radius_factor`` diameters of the instance's (the network's); nearest pairs first,
        each prior and each instance in one pair at most.
        Priors carried over ``track_max_frames`` frames already are not used, nor one whose search scored
        below ``track_min_score`` for an instance the network now sees more of (``track_visibility_rise``).
        """
        config = self.config
        pairs: list[tuple[float, int, int, int]] = []
        for p, prior in enumerate(priors):
            if prior.tracked_frames >= config.track_max_frames:
                continue
            low = prior.searched_score < config.track_min_score
            index = self.model_info.class_index(prior.class_name)
            radius = config.track_radius_factor * self.classes[index - 1].diameter_m
            for i, (inst, others) in enumerate(zip(instances, alternatives, strict=True)):
                if index != inst.class_index and index not in others:
                    continue
                if low and inst.visibility > prior.detected_visibility + config.track_visibility_rise:
                    continue
                distance = float(np.linalg.norm(prior.detected_t - inst.t))
                if distance <= radius:
                    pairs.append((distance, i, p, index))
        matched: list[tuple[int, PosePrior] | None] = [None] * len(instances)
        used: set[int] = set()
        for _, i, p, index in sorted(pairs):
            if matched[i] is None and p not in used:
                matched[i] = (index, priors[p])
                used.add(p)
        return matched

    def _class_surface(self, index: int) -> tuple[ClassSpec, ModelSurface]:
        """Class ``index`` (1..C) and its object's model samples."""
        spec = self.classes[index - 1]
        return spec, self.surfaces.get(self.objects[spec.name])

    def _settles_class(self, outcome: SearchOutcome, surface: ModelSurface) -> bool:
        """Whether the search's best fit confirms enough of its visible side that the instance's other
        classes need no search (:attr:`PostprocessConfig.alternative_skip_fraction`)."""
        gate = self.config.alternative_skip_fraction
        if gate <= 0:
            return False
        # The search judged every sample_step-th model sample: the typical visible side scales with it.
        min_facing = self._min_facing(surface) / outcome.sample_step
        support = outcome.candidates[0].support
        return support.confirmed_fraction(self.config.icp.violation_weight, min_facing) >= gate

    def _min_facing(self, surface: ModelSurface) -> float:
        """The fewest visible samples an instance score is taken over (``IcpConfig.score_view_fraction``
        of the object's typical visible side)."""
        icp = self.config.icp
        if icp.score_view_fraction <= 0:
            return 0.0
        return icp.score_view_fraction * surface.typical_visible(icp.facing_cos)

    def _search(
        self,
        instances: list[Instance],
        scene: SceneCloud,
        alternatives: Sequence[tuple[int, ...]] | None = None,
        stop_at: tuple[int, float | None] | None = None,
        priors: Sequence[PosePrior] | None = None,
        stage_ms: list[float] | None = None,
    ) -> tuple[list[Instance], list[PosePrior]]:
        """Multi-start search per instance (:mod:`~slprnet.pipeline.hypotheses`), instances side by side
        on the worker threads; the score becomes the share of the refined pose's visible side that the
        depth data confirms, and instances that converged onto the same part merge.

        ``stop_at = (count, min_score)`` (:attr:`EstimateOptions.stop_early`) searches the instances in
        their given order (the network's, best first), as many at a time as there are workers but no more
        than are still missing, and stops after the wave that leaves ``count`` distinct instances scoring
        at least ``min_score`` (default :attr:`PostprocessConfig.min_score`).

        An instance with alternative classes is searched as each of them too and keeps the class whose
        fit explains the most observed surface (confirmed area less weighted violations): the share of a
        part that is confirmed would favour a small object fitted into a large part's face.

        An instance detected where a prior's was (:attr:`EstimateOptions.priors`) is first refined from
        that prior's pose (:meth:`_match_priors`, :func:`~slprnet.pipeline.hypotheses.track_pose`) and
        searched only when that pose no longer scores :attr:`PostprocessConfig.track_keep_ratio` of the
        prior's searched score.

        With a rotation stage, each wave's instances get its hypotheses first (one network call per wave,
        :meth:`hypotheses`; its milliseconds are appended to ``stage_ms``) and are searched from those
        rotations; only when its best pose scores below :attr:`PostprocessConfig.fallback_score`
        is it searched again from the uniform starts (``icp.search_starts``), keeping the better fit.
        """
        icp: IcpConfig = self.config.icp
        alts: list[tuple[int, ...]] = (
            list(alternatives) if alternatives is not None else [() for _ in instances]
        )
        matched = self._match_priors(instances, alts, priors or ())

        def as_class(inst: Instance, index: int, surface: ModelSurface, result: tuple[Any, ...]) -> Instance:
            spec = self.classes[index - 1]
            R, t, refinement, support = result
            return inst.replace(
                class_name=spec.name,
                class_index=spec.index,
                R=R,
                t=t,
                refinement=refinement,
                score=support.confirmed_fraction(icp.violation_weight, self._min_facing(surface)),
            )

        def track(inst: Instance, index: int, prior: PosePrior) -> Instance | None:
            spec, surface = self._class_surface(index)
            accept: Callable[[DepthSupport], bool] | None = None
            if self.config.track_verify_ratio > 0:
                # The same score the kept instance gets (as_class), against the same searched score.
                floor, facing = (
                    self.config.track_verify_ratio * prior.searched_score,
                    self._min_facing(surface),
                )

                def accept(support: DepthSupport) -> bool:
                    return support.confirmed_fraction(icp.violation_weight, facing) >= floor

            result = track_pose(
                scene,
                prior.R,
                prior.t,
                inst.t,
                surface,
                spec.diameter_m,
                spec.symmetry,
                icp,
                prior.converged,
                accept,
            )
            if result is None:
                return None
            kept = as_class(inst, index, surface, result)
            if kept.score < self.config.track_keep_ratio * prior.searched_score:
                return None
            return kept.replace(track=Track(prior.searched_score, prior.tracked_frames + 1))

        def search_one(job: _SearchJob) -> Instance | None:
            inst, others, match, starts = job
            if match is not None:
                tracked = track(inst, *match)
                if tracked is not None:
                    return tracked
            if starts is None:
                return search_from(inst, others, None)[0]
            best, area = search_from(inst, others, starts)
            fallback = self.config.fallback_score
            if icp.search_starts == 0 or fallback <= 0 or (best is not None and best.score >= fallback):
                return best
            uniform, uniform_area = search_from(inst, others, None)
            return uniform if uniform is not None and uniform_area > area else best

        def search_from(
            inst: Instance, others: tuple[int, ...], starts: Mapping[int, np.ndarray] | None
        ) -> tuple[Instance | None, float]:
            """The instance searched as its class and its alternatives (from ``starts`` per class, or
            uniform starts), with the area its best fit explains."""
            searched = []
            for index in (inst.class_index, *others):
                spec, surface = self._class_surface(index)
                rotations = None if starts is None else starts.get(index)
                if starts is not None and rotations is None:
                    continue
                outcome = search_instance(
                    scene, inst.R, inst.t, surface, spec.diameter_m, spec.symmetry, icp, rotations
                )
                if outcome is not None and outcome.candidates:
                    # (None: fewer scene points near it than ICP needs, no part can be there.)
                    searched.append((index, spec, surface, outcome))
                    if index == inst.class_index and others and self._settles_class(outcome, surface):
                        break  # the network's class explains the part: its alternatives are not searched
            if not searched:
                return None, -np.inf
            areas = [s[3].explained_area(s[2], icp.violation_weight) for s in searched]
            if self.config.alternative_choice == "searched":
                # The class is chosen on the search's fits; only the winner pays for refinement.
                searched = [searched[int(np.argmax(areas))]]
            elif self.config.alternative_refine_ratio > 0 and len(searched) > 1:
                lead = max(areas)
                if lead > 0:
                    ratio = self.config.alternative_refine_ratio
                    searched = [s for s, area in zip(searched, areas, strict=True) if area >= ratio * lead]
            best: Instance | None = None
            best_area = -np.inf
            for index, spec, surface, outcome in searched:
                result = refine_search(scene, outcome, surface, spec.diameter_m, spec.symmetry, icp)
                if result is None:
                    continue
                support = result[3]
                area = (
                    support.inliers - icp.violation_weight * support.violations
                ) * surface.area_per_sample_m2
                if area > best_area:
                    best_area, best = area, as_class(inst, index, surface, result)
            return best, best_area

        diameters = {spec.index: spec.diameter_m for spec in self.classes}

        def distinct(found: list[Instance]) -> list[Instance]:
            ranked = sorted(found, key=lambda inst: -inst.score)
            return suppress_duplicates(
                ranked, diameters, self.config.nms_radius_factor, self.config.nms_across_classes
            )

        jobs: list[_SearchJob] = [
            (inst, others, match, None) for inst, others, match in zip(instances, alts, matched, strict=True)
        ]
        # (network instance, what the search or tracking made of it), every instance searched.
        done: list[tuple[Instance, Instance]] = []

        def run(wave: list[_SearchJob]) -> None:
            if self.rotation_stage is not None:
                t_stage = time.perf_counter()
                starts = self.hypotheses([job[0] for job in wave], [job[1] for job in wave])
                wave = [
                    (inst, others, match, s) for (inst, others, match, _), s in zip(wave, starts, strict=True)
                ]
                if stage_ms is not None:
                    stage_ms.append(_ms(t_stage))
            results = self.workers.map(search_one, wave)
            done.extend((job[0], found) for job, found in zip(wave, results, strict=True) if found)

        if stop_at is None:
            run(jobs)
        else:
            count, min_score = stop_at
            threshold = self.config.min_score if min_score is None else min_score
            # A wave is as wide as the pool but no wider than the parts still missing: a part searched
            # alone still has both cores (Open3D's registrations use every core), and one more part in the
            # wave is one more search to wait for (measured, ad hoc: 0.57 s against 0.77 s a mixed bin for
            # one part). The parts searched depend only on the worker count, not on which thread finishes
            # first.
            start, missing = 0, count
            while start < len(jobs) and missing > 0:
                wave = jobs[start : start + min(self.workers.workers, missing)]
                run(wave)
                start += len(wave)
                missing = count - sum(inst.score >= threshold for inst in distinct([f for _, f in done]))
        priors = [
            PosePrior(
                found.class_name,
                found.R,
                found.t,
                detected.t,
                detected.visibility,
                found.score if found.track is None else found.track.searched_score,
                0 if found.track is None else found.track.frames,
                found.refinement.converged,
            )
            for detected, found in done
        ]
        return distinct([found for _, found in done]), priors
