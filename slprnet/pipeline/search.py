"""The pose search of a frame's detected instances: each one's rotation hypotheses (the rotation stage's,
or uniform starts) fitted by :mod:`~slprnet.pipeline.hypotheses` and judged by the depth test, as its class
and its alternative classes, tracked from an earlier frame's pose where one is given, side by side on the
worker threads, a wave at a time for a request that stops early.

:class:`~slprnet.pipeline.estimator.PoseEstimator` owns one :class:`PoseSearch` and calls
:meth:`PoseSearch.run` after clustering; why the search exists is in ``docs/ARCHITECTURE.md``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from slprnet.pipeline.calibration import ScoreCalibration
from slprnet.pipeline.config import IcpConfig, PostprocessConfig
from slprnet.pipeline.deadline import Deadline
from slprnet.pipeline.depth_test import DepthSupport
from slprnet.pipeline.hypotheses import SearchOutcome, refine_search, search_instance, track_pose
from slprnet.pipeline.model_info import ModelClasses
from slprnet.pipeline.model_surface import ModelSurface
from slprnet.pipeline.parallel import WorkerPool
from slprnet.pipeline.postprocess import ClassSpec, suppress_duplicates
from slprnet.pipeline.refine import SceneCloud
from slprnet.pipeline.rotation_stage import RotationStage
from slprnet.pipeline.score_features import score_features
from slprnet.pipeline.types import Instance, PosePrior, Track

__all__ = ["PoseSearch"]

# One instance's work in the pose search: the network's instance, its alternative classes, the prior
# (with its class index) it is first tracked from, and the rotation stage's hypotheses per class index.
_Job = tuple[Instance, tuple[int, ...], tuple[int, PosePrior] | None, Mapping[int, np.ndarray] | None]


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1000.0


class PoseSearch:
    """The pose search over one model's classes.

    Args:
        model: the model's classes (their surfaces are shared with the estimator's plain refinement).
        config: the pipeline's thresholds (:class:`PostprocessConfig`, its ``icp`` the search's).
        workers: the threads that search a frame's instances side by side.
        rotation_stage: the model's second stage, whose hypotheses start the search; None: uniform starts.
    """

    def __init__(
        self,
        model: ModelClasses,
        config: PostprocessConfig,
        workers: WorkerPool,
        rotation_stage: RotationStage | None = None,
        calibration: ScoreCalibration | None = None,
    ) -> None:
        self.model = model
        self.class_index = {spec.name: spec.index for spec in model.specs}
        self.config = config
        self.workers = workers
        self.rotation_stage = rotation_stage
        self.calibration = calibration

    def calibrated(self, inst: Instance, scene: SceneCloud) -> Instance:
        """``inst`` (scored by its fit) with its :class:`ScoreFeatures`, scored by the calibration (the
        probability its pose is right), or by its fit without one.

        Only what leaves the search is calibrated: its own decisions (fallback, tracking, alternatives,
        merging duplicates) compare fits with fits.
        """
        spec, surface = self.class_surface(inst.class_index)
        features = score_features(inst, surface, scene, spec.diameter_m, self.config.icp.facing_cos)
        score = inst.score if self.calibration is None else self.calibration.score(inst.class_name, features)
        return inst.replace(score=score, features=features)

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
                spec = self.model.spec(index)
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
            self.config.hypothesis_min_ratio,
        )
        for (i, index), hyp in zip(rows, found, strict=True):
            per_class = out[i]
            if per_class is None:
                per_class = out[i] = {}
            per_class[index] = hyp.rotations
        return out

    def match_priors(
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
            index = self.class_index[prior.class_name]
            radius = config.track_radius_factor * self.model.spec(index).diameter_m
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

    def class_surface(self, index: int) -> tuple[ClassSpec, ModelSurface]:
        """Class ``index`` (1..C) and its object's model samples."""
        spec = self.model.spec(index)
        return spec, self.model.surface(spec.name)

    def settles_class(self, outcome: SearchOutcome, surface: ModelSurface) -> bool:
        """Whether the search's best fit confirms enough of its visible side that the instance's other
        classes need no search (:attr:`PostprocessConfig.alternative_skip_fraction`)."""
        gate = self.config.alternative_skip_fraction
        if gate <= 0:
            return False
        # The search judged every sample_step-th model sample: the typical visible side scales with it.
        min_facing = self.min_facing(surface) / outcome.sample_step
        support = outcome.candidates[0].support
        return support.confirmed_fraction(self.config.icp.violation_weight, min_facing) >= gate

    def fallback_bar(self, inst: Instance) -> float:
        """The score below which a part searched from its hypotheses is searched again from uniform starts
        (:attr:`PostprocessConfig.fallback_score`, :attr:`PostprocessConfig.fallback_visibility_ratio`)."""
        bar = self.config.fallback_score
        ratio = self.config.fallback_visibility_ratio
        return bar if ratio <= 0 else min(bar, ratio * float(inst.visibility))

    def min_facing(self, surface: ModelSurface) -> float:
        """The fewest visible samples an instance score is taken over (``IcpConfig.score_view_fraction``
        of the object's typical visible side)."""
        icp = self.config.icp
        if icp.score_view_fraction <= 0:
            return 0.0
        return icp.score_view_fraction * surface.typical_visible(icp.facing_cos)

    def run(
        self,
        instances: list[Instance],
        scene: SceneCloud,
        alternatives: Sequence[tuple[int, ...]] | None = None,
        stop_at: tuple[int, float | None] | None = None,
        priors: Sequence[PosePrior] | None = None,
        stage_ms: list[float] | None = None,
        deadline: Deadline | None = None,
        segment: Callable[[list[Instance]], list[Instance]] | None = None,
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
        that prior's pose (:meth:`match_priors`, :func:`~slprnet.pipeline.hypotheses.track_pose`) and
        searched only when that pose no longer scores :attr:`PostprocessConfig.track_keep_ratio` of the
        prior's searched score.

        With a rotation stage, each wave's instances get its hypotheses first (one network call per wave,
        :meth:`hypotheses`; its milliseconds are appended to ``stage_ms``; ``segment`` first gives the
        wave's instances their segments, e.g. the segment stage's masks) and are searched from those
        rotations; only when its best pose scores below :meth:`fallback_bar` is it searched again from
        the uniform starts (``icp.search_starts``), keeping the better fit.

        ``deadline`` is checked before each wave, each part and each class a part is searched as; once it
        has passed, :class:`~slprnet.pipeline.deadline.DeadlineExceeded` ends the search.
        """
        icp: IcpConfig = self.config.icp
        alts: list[tuple[int, ...]] = (
            list(alternatives) if alternatives is not None else [() for _ in instances]
        )
        matched = self.match_priors(instances, alts, priors or ())

        def as_class(inst: Instance, index: int, surface: ModelSurface, result: tuple[Any, ...]) -> Instance:
            spec = self.model.spec(index)
            R, t, refinement, support = result
            return inst.replace(
                class_name=spec.name,
                class_index=spec.index,
                R=R,
                t=t,
                refinement=refinement,
                score=support.confirmed_fraction(icp.violation_weight, self.min_facing(surface)),
            )

        def track(inst: Instance, index: int, prior: PosePrior) -> Instance | None:
            spec, surface = self.class_surface(index)
            accept: Callable[[DepthSupport], bool] | None = None
            if self.config.track_verify_ratio > 0:
                # The same score the kept instance gets (as_class), against the same searched score.
                floor, facing = (
                    self.config.track_verify_ratio * prior.searched_score,
                    self.min_facing(surface),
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

        def check(step: str) -> None:
            if deadline is not None:
                deadline.check(step)

        def search_one(job: _Job) -> Instance | None:
            inst, others, match, starts = job
            check(f"searching a {inst.class_name}")
            if match is not None:
                tracked = track(inst, *match)
                if tracked is not None:
                    return tracked
            if starts is None:
                return search_from(inst, others, None)[0]
            best, area = search_from(inst, others, starts)
            fallback = self.fallback_bar(inst)
            if icp.search_starts == 0 or fallback <= 0 or (best is not None and best.score >= fallback):
                return best
            check(f"the uniform search of a {inst.class_name}")
            uniform, uniform_area = search_from(inst, others, None)
            return uniform if uniform is not None and uniform_area > area else best

        def search_from(
            inst: Instance, others: tuple[int, ...], starts: Mapping[int, np.ndarray] | None
        ) -> tuple[Instance | None, float]:
            """The instance searched as its class and its alternatives (from ``starts`` per class, or
            uniform starts), with the area its best fit explains."""
            searched = []
            for index in (inst.class_index, *others):
                check(f"searching a {inst.class_name} as class {index}")
                spec, surface = self.class_surface(index)
                rotations = None if starts is None else starts.get(index)
                if starts is not None and rotations is None:
                    continue
                outcome = search_instance(
                    scene, inst.R, inst.t, surface, spec.diameter_m, spec.symmetry, icp, rotations
                )
                if outcome is not None and outcome.candidates:
                    # (None: fewer scene points near it than ICP needs, no part can be there.)
                    searched.append((index, spec, surface, outcome))
                    if index == inst.class_index and others and self.settles_class(outcome, surface):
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

        diameters = {spec.index: spec.diameter_m for spec in self.model.specs}

        def distinct(found: list[Instance]) -> list[Instance]:
            ranked = sorted(found, key=lambda inst: -inst.score)
            return suppress_duplicates(
                ranked, diameters, self.config.nms_radius_factor, self.config.nms_across_classes
            )

        # Each found pose is judged once, though a pick request's waves look at the parts found so far again.
        judged: dict[int, Instance] = {}

        def scored(inst: Instance) -> Instance:
            if id(inst) not in judged:
                judged[id(inst)] = self.calibrated(inst, scene)
            return judged[id(inst)]

        jobs: list[_Job] = [
            (inst, others, match, None) for inst, others, match in zip(instances, alts, matched, strict=True)
        ]
        # (network instance, what the search or tracking made of it), every instance searched.
        done: list[tuple[Instance, Instance]] = []

        def run(wave: list[_Job]) -> None:
            check("the next wave of the pose search")
            if self.rotation_stage is not None:
                t_stage = time.perf_counter()
                parts = [job[0] for job in wave]
                if segment is not None:
                    parts = segment(parts)
                starts = self.hypotheses(parts, [job[1] for job in wave])
                wave = [
                    (inst, others, match, s)
                    for inst, (_, others, match, _), s in zip(parts, wave, starts, strict=True)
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
                kept = [scored(inst) for inst in distinct([f for _, f in done])]
                missing = count - sum(inst.score >= threshold for inst in kept)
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
        # Duplicates are merged by their fits (a decision of the search), then scored.
        found = [scored(inst) for inst in distinct([f for _, f in done])]
        return sorted(found, key=lambda inst: -inst.score), priors
