"""Multi-start pose search around a detected instance, ranked by the depth test.

Conventions: poses are ``T_camera_object`` (``p_camera = R @ p_object + t``), metres; the camera sits at the
origin of the scene cloud's frame and looks along +z. Rotations act on column vectors.

Why: ICP refines a pose only from inside its basin (about 30-45 degrees), and a network trained on a 2-core
CPU places instances well (class and centre) long before it regresses their rotations well. So for every
detected instance a set of start rotations spread over the object's symmetry quotient is tried from the
network's centre, each refined by a few point-to-point ICP iterations against the model side the camera
sees under it (facing the camera and not hidden by the part itself, ``IcpConfig.search_self_occlusion``),
and the results are ranked by how well they explain the depth data
(:func:`~slprnet.pipeline.depth_test.depth_support`). The network's own rotation is always one of the
starts, so a good network loses nothing; with a rotation stage its hypotheses replace the uniform starts.

With a network that does not regress rotations well, the search is what makes the poses right, and it is
most of an estimate's time (``benchmarks/RESULTS.md``; ``bash benchmarks/model/ablate_pipeline.sh`` measures
the pipeline with and without it). After the search, an instance's score is the share of its visible side
the depth confirms (:meth:`~slprnet.pipeline.depth_test.DepthSupport.confirmed_fraction`): high for
correct poses, low for wrong ones (``benchmarks/model/failure_analysis.py``), which is what request score
thresholds act on.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import open3d as o3d

from slprnet.geometry.symmetry import Symmetry
from slprnet.pipeline.config import IcpConfig
from slprnet.pipeline.depth_test import DepthSupport, RayIndex, depth_support, depth_supports
from slprnet.pipeline.model_surface import ModelSurface, facing_masks
from slprnet.pipeline.refine import METHODS, SceneCloud, point_cloud, refine_pose, scene_target
from slprnet.pipeline.search_starts import offset_centres, start_rotations
from slprnet.pipeline.types import Refinement

_REG = o3d.pipelines.registration

# Which of the search's model samples (S,) a camera at the origin sees under each of H poses
# (R (H, 3, 3), t (H, 3)): (H, S) bool.
VisibleSamples = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class SearchResult:
    """Best pose of a multi-start search: ``R (3, 3)``, ``t (3,)``, its depth-test score and support."""

    R: np.ndarray
    t: np.ndarray
    score: float
    support: DepthSupport


def _icp_round(
    target: o3d.geometry.PointCloud,
    rays: RayIndex,
    model_points: np.ndarray,
    model_normals: np.ndarray,
    poses: list[tuple[np.ndarray, np.ndarray]],
    distance_m: float,
    iterations: int,
    max_shift_m: float,
    t_ref: np.ndarray,
    tolerance_m: float,
    violation_weight: float,
    seen: VisibleSamples | None = None,
    convergence: float = 1e-6,
) -> list[SearchResult]:
    criteria = _REG.ICPConvergenceCriteria(convergence, convergence, int(iterations))
    estimation = _REG.TransformationEstimationPointToPoint()
    if seen is None:

        def seen(R: np.ndarray, t: np.ndarray) -> np.ndarray:
            return facing_masks(model_points, model_normals, R, t)

    if not poses:
        return []
    # What the camera sees is judged for all poses of the round at once, before and after ICP.
    masks = seen(np.stack([R for R, _ in poses]), np.stack([t for _, t in poses]))
    if np.shape(masks) != (len(poses), len(model_points)):
        raise ValueError(
            f"seen must map (H, 3, 3) rotations and (H, 3) centres to (H, S) = ({len(poses)}, "
            f"{len(model_points)}) masks, got {np.shape(masks)}"
        )
    fitted: list[tuple[np.ndarray, np.ndarray]] = []
    for (R0, t0), mask in zip(poses, masks, strict=True):
        if np.count_nonzero(mask) < 10:
            continue
        T0 = np.eye(4)
        T0[:3, :3] = R0
        T0[:3, 3] = t0
        reg = _REG.registration_icp(
            point_cloud(model_points[mask]), target, distance_m, T0, estimation, criteria
        )
        T = np.asarray(reg.transformation)
        R, t = T[:3, :3], T[:3, 3]
        if not np.all(np.isfinite(T)) or np.linalg.norm(t - t_ref) > max_shift_m:
            continue
        fitted.append((R.copy(), t.copy()))
    if not fitted:
        return []
    Rs, ts = np.stack([R for R, _ in fitted]), np.stack([t for _, t in fitted])
    facing = seen(Rs, ts)
    supports = depth_supports(
        rays, [model_points[m] @ R.T + t for m, R, t in zip(facing, Rs, ts, strict=True)], tolerance_m
    )
    results = [
        SearchResult(R, t, support.score(violation_weight, len(model_points)), support)
        for (R, t), support in zip(fitted, supports, strict=True)
    ]
    results.sort(key=lambda r: r.score, reverse=True)
    return results


def search_pose(
    target: o3d.geometry.PointCloud,
    rays: RayIndex,
    model_points: np.ndarray,
    model_normals: np.ndarray,
    starts: np.ndarray,
    t0: np.ndarray,
    diameter_m: float,
    distance_factors: tuple[float, ...],
    survivors: tuple[int, ...],
    iterations: int,
    tolerance_m: float,
    violation_weight: float,
    start_centres: np.ndarray | None = None,
    seen: VisibleSamples | None = None,
    convergence: float = 1e-6,
) -> list[SearchResult]:
    """Rounds of point-to-point ICP from every start rotation at centre ``t0`` (or at its own centre, see
    ``start_centres``), best results surviving.

    Round ``i`` runs ICP with correspondence distance ``distance_factors[i]`` diameters from the poses the
    previous round left (the starts, in round 0) and keeps the best ``survivors[i]`` by depth-test score:
    a wide first round pulls every start into the part's basin, tighter later ones settle the few
    promising ones, so the ranking that picks the winners is made on well-fitted poses.

    Args:
        target: the scene near the instance (thinned), camera frame.
        rays: the same scene for the depth test.
        model_points, model_normals: ``(S, 3)`` object-frame samples (a few hundred suffice here).
        starts: ``(H, 3, 3)`` start rotations.
        t0: ``(3,)`` start centre.
        diameter_m: object diameter.
        distance_factors: ICP correspondence distance of each round, times the diameter.
        survivors: results kept after each round (same length as ``distance_factors``).
        iterations: ICP iterations per pose and round.
        tolerance_m: depth-test tolerance.
        violation_weight: weight of a violation against an inlier in the score.
        start_centres: optional ``(H, 3)`` centre of each start (default: all at ``t0``); the
            neighbourhood poses must stay in is still ``t0``'s.
        seen: which of ``model_points`` the camera sees under each of a batch of poses, for ICP's source
            and the depth test (default: the camera-facing ones, by their normals).
        convergence: ICP stops early once an iteration changes its fitness by less than this and its
            inlier RMSE by less than this many metres (Open3D's ``relative_fitness`` / ``relative_rmse``).

    Returns:
        Up to ``survivors[-1]`` results, best first; poses that left the neighbourhood of ``t0`` (half a
        diameter) are dropped.
    """
    if starts.ndim != 3 or starts.shape[1:] != (3, 3):
        raise ValueError(f"starts must have shape (H, 3, 3), got {starts.shape}")
    t0 = np.asarray(t0, dtype=np.float64)
    if start_centres is None:
        start_centres = np.broadcast_to(t0, (len(starts), 3))
    elif np.shape(start_centres) != (len(starts), 3):
        raise ValueError(
            f"start_centres must have shape ({len(starts)}, 3) like starts, got {np.shape(start_centres)}"
        )
    if len(distance_factors) == 0 or len(distance_factors) != len(survivors):
        raise ValueError(
            f"distance_factors and survivors need the same, non-zero length, got {distance_factors} and "
            f"{survivors}"
        )
    poses = [(R, np.asarray(c, dtype=np.float64)) for R, c in zip(starts, start_centres, strict=True)]
    results: list[SearchResult] = []
    for factor, keep in zip(distance_factors, survivors, strict=True):
        results = _icp_round(
            target,
            rays,
            model_points,
            model_normals,
            poses,
            factor * diameter_m,
            iterations,
            0.5 * diameter_m,
            t0,
            tolerance_m,
            violation_weight,
            seen,
            convergence,
        )[: max(int(keep), 0)]
        poses = [(r.R, r.t) for r in results]
    return results


@dataclass(frozen=True)
class SearchOutcome:
    """What the multi-start search of one instance left for refinement.

    Attributes:
        candidates: the best search results, best first.
        rays: the scene crop around the instance, for the depth test.
        tolerance_m: the depth-test tolerance used.
        sample_step: the search used every ``sample_step``-th model sample, so one search sample stands
            for ``sample_step`` samples of the model's surface.
    """

    candidates: list[SearchResult]
    rays: RayIndex
    tolerance_m: float
    sample_step: int

    def explained_area(self, surface: ModelSurface, violation_weight: float) -> float:
        """Observed surface (m²) the best candidate explains: confirmed samples less weighted violations."""
        if not self.candidates:
            return -np.inf
        support = self.candidates[0].support
        net = support.inliers - violation_weight * support.violations
        return float(net * self.sample_step * surface.area_per_sample_m2)


def _judged_crop(
    scene: SceneCloud, t: np.ndarray, diameter_m: float, config: IcpConfig
) -> tuple[np.ndarray, RayIndex, float] | None:
    """The scene points (P, 3) a search around centre ``t`` (3,) fits and judges, their depth-test index
    and tolerance (metres); None when fewer than ``config.min_crop_points`` lie there."""
    crop = scene.crop(t, config.search_crop_factor * diameter_m)
    if len(crop) < config.min_crop_points:
        return None
    return crop, RayIndex(crop), max(config.depth_tolerance_factor * diameter_m, config.min_distance_m)


def search_instance(
    scene: SceneCloud,
    R: np.ndarray,
    t: np.ndarray,
    surface: ModelSurface,
    diameter_m: float,
    symmetry: Symmetry,
    config: IcpConfig,
    rotations: np.ndarray | None = None,
) -> SearchOutcome | None:
    """Multi-start search from the network's centre (the rounds of :func:`search_pose`).

    Args:
        scene: full-resolution scene points.
        R: (3, 3), t: (3,) the network's pose (its rotation is one of the starts).
        surface: the object's model samples.
        diameter_m: object diameter.
        symmetry: object symmetry (decides the start rotations).
        config: search and ICP thresholds.
        rotations: ``(H, 3, 3)`` the start rotations besides ``R`` (a rotation stage's hypotheses), or
            None for ``config.search_starts`` spread over the symmetry quotient (and the offset centres).

    Returns:
        The search's candidates, or None when too few scene points lie near the instance to judge any
        pose.
    """
    t = np.asarray(t, dtype=np.float64)
    judged = _judged_crop(scene, t, diameter_m, config)
    if judged is None:
        return None
    crop, rays, tolerance = judged
    # Point-to-point ICP only (search_pose): the target needs no normals.
    target = scene_target(crop, diameter_m, config.search_voxel_factor, config, normals=False)
    step = max(len(surface.points) // config.search_samples, 1)
    others = start_rotations(symmetry, config.search_starts) if rotations is None else rotations
    starts = np.concatenate([np.asarray(R, dtype=np.float64)[None], np.asarray(others, dtype=np.float64)])
    centres = np.broadcast_to(t, (len(starts), 3))
    if rotations is None and config.search_offset_factor > 0 and config.search_offset_starts > 0:
        shifted = offset_centres(t, config.search_offset_factor * diameter_m)
        rotations = start_rotations(symmetry, config.search_offset_starts)
        starts = np.concatenate([starts, np.tile(rotations, (len(shifted), 1, 1))])
        centres = np.concatenate([centres, np.repeat(shifted, len(rotations), axis=0)])
    seen: VisibleSamples | None = None
    if config.search_self_occlusion:

        def seen(R: np.ndarray, t: np.ndarray) -> np.ndarray:
            return surface.visible_many(R, t, config.facing_cos, step=step)

    candidates = search_pose(
        target,
        rays,
        surface.points[::step],
        surface.normals[::step],
        starts,
        t,
        diameter_m,
        config.search_distance_factors,
        (*config.search_survivors, config.search_keep),
        config.search_iterations,
        tolerance,
        config.violation_weight,
        start_centres=centres,
        seen=seen,
        convergence=config.search_convergence_tolerance,
    )
    return SearchOutcome(candidates, rays, tolerance, step)


def _unleashed(config: IcpConfig) -> IcpConfig:
    # The depth test judges every refined pose, so ICP needs no leash here: a move limit would only return
    # the coarser search pose where fine ICP turned or slid it further, which gave worse poses
    # (docs/tuning.md).
    return replace(config, max_rotation_deg=180.0, max_translation_factor=config.search_crop_factor)


def _refine_and_judge(
    scene: SceneCloud,
    R: np.ndarray,
    t: np.ndarray,
    rays: RayIndex,
    tolerance_m: float,
    surface: ModelSurface,
    diameter_m: float,
    symmetry: Symmetry,
    config: IcpConfig,
) -> tuple[np.ndarray, np.ndarray, Refinement, DepthSupport]:
    """Coarse-to-fine ICP from ``(R (3, 3), t (3,))`` (``config`` unleashed), then the depth test of the
    refined pose's visible side (unoccluded by the model itself) against ``rays``."""
    R1, t1, refinement = refine_pose(scene, R, t, surface, diameter_m, symmetry, config)
    return R1, t1, refinement, _judge(R1, t1, rays, tolerance_m, surface, config)


def _judge(
    R: np.ndarray, t: np.ndarray, rays: RayIndex, tolerance_m: float, surface: ModelSurface, config: IcpConfig
) -> DepthSupport:
    """The depth test of pose ``(R (3, 3), t (3,))``'s visible side (unoccluded by the model itself)."""
    visible = surface.points[surface.visible(R, t, config.facing_cos)]
    return depth_support(rays, visible @ R.T + t, tolerance_m)


def refine_search(
    scene: SceneCloud,
    outcome: SearchOutcome,
    surface: ModelSurface,
    diameter_m: float,
    symmetry: Symmetry,
    config: IcpConfig,
) -> tuple[np.ndarray, np.ndarray, Refinement, DepthSupport] | None:
    """Coarse-to-fine ICP of a search's candidates; the best by the depth test of its visible side.

    Returns:
        ``(R, t, refinement, support)`` with ``support`` the depth test of the returned pose over the
        visible model side (unoccluded by the model itself), or None when the search left no candidate.
    """
    unleashed = replace(_unleashed(config), distance_factors=config.search_refine_factors)
    best: tuple[np.ndarray, np.ndarray, Refinement, DepthSupport] | None = None
    best_score = -np.inf
    lead = outcome.candidates[0].score if outcome.candidates else 0.0
    for cand in outcome.candidates:
        if lead > 0 and cand.score < config.refine_score_ratio * lead:
            break  # candidates are sorted best first
        result = _refine_and_judge(
            scene, cand.R, cand.t, outcome.rays, outcome.tolerance_m, surface, diameter_m, symmetry, unleashed
        )
        score = result[3].score(config.violation_weight, len(surface.points))
        if score > best_score:
            best, best_score = result, score
    return best


def track_pose(
    scene: SceneCloud,
    R: np.ndarray,
    t: np.ndarray,
    centre: np.ndarray,
    surface: ModelSurface,
    diameter_m: float,
    symmetry: Symmetry,
    config: IcpConfig,
    converged: bool = True,
    accept: Callable[[DepthSupport], bool] | None = None,
) -> tuple[np.ndarray, np.ndarray, Refinement, DepthSupport] | None:
    """A pose from an earlier frame, ``(R (3, 3), t (3,))``, refined onto this scene (ICP over the stages
    :attr:`IcpConfig.track_distance_factors`) and judged as a search candidate is: by the depth test over
    the crop a search from the network's ``centre`` (3,) in this frame would have judged.

    Why: in a bin seen frame after frame most parts have not moved, and one refinement from where a part
    was costs a few percent of searching it again; the depth test says whether it is still there. Why
    that crop: the search's score, which the tracked one is held against, was judged over the crop around
    the network's centre, and a part's centre lies up to ~0.45 diameters from it; judged around its own
    centre, a partly buried part's same pose in the same frame scored up to 84 % lower (ad hoc, 6 mixed
    bins: 9 of the 15 refinements below 90 % of their searched score).

    Returns:
        ``(R, t, refinement, support)`` as :func:`refine_search`; when the earlier pose itself scores
        better in the depth test than its refinement, that pose, unmoved, with ``refinement`` the ICP's
        method, no fitness or RMSE, and ``converged`` as given: whether the earlier frame's refinement
        that left the pose was accepted. That unmoved pose is also what comes back, without any ICP, when
        ``accept`` says its depth test is good enough (a part that has not moved: ICP would only move it by
        this frame's noise, at 5-10x the cost of the test). None when too few scene points lie near
        ``centre`` to judge any pose.
    """
    judged = _judged_crop(scene, np.asarray(centre, dtype=np.float64), diameter_m, config)
    if judged is None:
        return None
    _, rays, tolerance = judged
    R0, t0 = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    unmoved = _judge(R0, t0, rays, tolerance, surface, config)
    kept = (R0, t0, Refinement(METHODS[config.method], None, None, bool(converged)), unmoved)
    if accept is not None and accept(unmoved):
        return kept
    stages = replace(_unleashed(config), distance_factors=config.track_distance_factors)
    refined = _refine_and_judge(scene, R, t, rays, tolerance, surface, diameter_m, symmetry, stages)
    # The depth test is the judge, as between a search's candidates: ICP fits every scene point of its
    # crop, neighbours included, and can slide a pose the data confirmed onto one it confirms less (the
    # other 6 of those 15: moved 0.1-5 % of a diameter, to scores 1-100 % lower).
    samples = len(surface.points)
    if unmoved.score(config.violation_weight, samples) > refined[3].score(config.violation_weight, samples):
        return kept
    return refined


def search_and_refine(
    scene: SceneCloud,
    R: np.ndarray,
    t: np.ndarray,
    surface: ModelSurface,
    diameter_m: float,
    symmetry: Symmetry,
    config: IcpConfig,
) -> tuple[np.ndarray, np.ndarray, Refinement, DepthSupport] | None:
    """Multi-start search from the network's centre, coarse-to-fine ICP of the best starts, depth test
    (:func:`search_instance`, then :func:`refine_search`).

    Returns:
        ``(R, t, refinement, support)`` with ``support`` the depth test of the returned pose over the
        visible model side (unoccluded by the model itself), or None when too few scene points lie near
        the instance to judge any pose.
    """
    outcome = search_instance(scene, R, t, surface, diameter_m, symmetry, config)
    if outcome is None:
        return None
    return refine_search(scene, outcome, surface, diameter_m, symmetry, config)
