"""The pose search inside PoseEstimator, on the ray-cast bin scene of conftest.py: multi-start search and
its fallback, the alternative classes the network hesitated between, stopping early, the segment stage
a wave at a time, and calibrated search scores.

The runner (``OracleRunner`` in conftest.py, which says what it answers) stands in for a trained network;
everything after the network is real.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from conftest import PeakedRotationNetwork, make, match

from slprnet.geometry.rotations import geodesic_angle
from slprnet.geometry.symmetry import parse_symmetry
from slprnet.pipeline.calibration import ClassCalibration, ScoreCalibration
from slprnet.pipeline.estimator import EstimateOptions, PoseEstimator, PostprocessConfig
from slprnet.pipeline.refine import refine_pose


def test_pose_search_recovers_rotations_the_network_got_wrong(scene) -> None:
    """120° off is far outside ICP's basin: refining the network's pose alone stays wrong; the default
    multi-start search finds every part, and scores it by the share of its visible side the depth confirms."""
    from slprnet.pipeline.config import IcpConfig

    pts = scene[0].points
    alone, _ = make(scene, rotation_off_deg=120.0, icp=IcpConfig(search_starts=0))
    wrong = [dr for _, _, dr, _ in match(alone.estimate(pts).instances, scene[1])]
    assert min(wrong) > 20.0, wrong
    est, _ = make(scene, rotation_off_deg=120.0)
    result = est.estimate(pts)
    assert len(result.instances) == 3
    for inst, dt, dr, _ in match(result.instances, scene[1]):
        assert dt < 1e-3 and dr < 1.0, (dt, dr)
        assert 0.7 < inst.score <= 1.0  # unoccluded parts on a floor, exactly placed
    # A request's score threshold and count apply to the search's scores, not the network's (whose
    # scores here are far lower: they would have dropped everything before the search).
    strict = est.estimate(pts, EstimateOptions(min_score=0.7)).instances
    assert len(strict) == 3 and all(i.score >= 0.7 for i in strict)
    best = est.estimate(pts, EstimateOptions(max_instances=1)).instances
    assert len(best) == 1 and best[0].score == max(i.score for i in result.instances)


def test_parts_whose_hypotheses_all_fail_fall_back_to_the_uniform_search(scene) -> None:
    """A rotation stage peaked at one wrong rotation per class and a network 120° off: searched from those
    alone the parts stay wrong; the fallback searches every part scoring below its bar from the uniform
    starts and finds it. The bar is scaled down by the predicted visibility (``fallback_visibility_ratio``):
    a correct pose of a part the network sees little of confirms little of its visible side."""
    from slprnet.geometry.symmetry import rotation_error_deg
    from slprnet.pipeline.rotation_stage import RotationStage, RotationStageInfo, rotation_grid

    grid = rotation_grid(256)
    peaks = {1: 7, 2: 99}
    for cls, R, _ in scene[1]:  # the premise: every hypothesis is far outside ICP's basin
        assert rotation_error_deg(grid[peaks[cls]], R, parse_symmetry("none")) > 45.0
    info = RotationStageInfo(("bunny", "duck"), grid_size=256, crop_points=64)
    stage = RotationStage(PeakedRotationNetwork(grid, peaks), info, ["bunny", "duck"])
    pts = scene[0].points

    def rotation_errors(**config) -> list[float]:
        est, _ = make(scene, rotation_off_deg=120.0, rotation_stage=stage, hypotheses=1, **config)
        return [dr for _, _, dr, _ in match(est.estimate(pts).instances, scene[1])]

    assert max(rotation_errors(fallback_score=0.0)) > 20.0
    assert max(rotation_errors()) < 1.0
    est, _ = make(scene, rotation_stage=stage)
    part = est.estimate(pts, EstimateOptions(icp=False)).instances[0]
    for visibility, bar in ((1.0, 0.5), (0.4, 0.32), (0.0, 0.0)):
        assert est.search.fallback_bar(part.replace(visibility=visibility)) == pytest.approx(bar)
    absolute, _ = make(scene, rotation_stage=stage, fallback_visibility_ratio=0.0)
    assert absolute.search.fallback_bar(part.replace(visibility=0.4)) == 0.5


@pytest.mark.parametrize("choice", ["refined", "searched"])
def test_search_tries_the_classes_the_network_hesitated_between(scene, choice: str) -> None:
    """The duck's votes say bunny (p ~ 0.73) over duck (~ 0.27): searched only as a bunny, the duck is
    lost; searched as every class the votes near it allow, it comes back as a duck in its true pose,
    whether the class is chosen on the refined fits or on the search's (then only the winner is refined)."""
    pts = scene[0].points
    _, truth, _, _ = scene
    duck_t = truth[1][2]
    off, _ = make(scene, mislabel=(2, 1), alternative_class_prob=1.0)
    near = [i for i in off.estimate(pts).instances if np.linalg.norm(i.t - duck_t) < 0.02]
    assert all(i.class_name == "bunny" for i in near)
    est, _ = make(scene, mislabel=(2, 1), alternative_choice=choice)
    found = est.estimate(pts).instances
    assert sorted(i.class_name for i in found) == ["bunny", "bunny", "duck"]
    for inst, dt, dr, cls in match(found, truth):
        assert inst.class_index == cls and dt < 1e-3 and dr < 1.0, (inst.class_name, dt, dr)
    # A class filter limits the alternatives: asked for bunnies only, no duck appears.
    only = est.estimate(pts, EstimateOptions(classes=("bunny",))).instances
    assert only and all(i.class_name == "bunny" for i in only)


def test_alternative_refine_ratio_skips_classes_far_behind(scene, monkeypatch: pytest.MonkeyPatch) -> None:
    """``alternative_refine_ratio``: an alternative class whose search fit explains far less than the best
    class's is not refined (the real refinement runs; it is only counted), and the duck still comes back
    as a duck."""
    from slprnet.pipeline import hypotheses

    calls: list[int] = []

    def counted(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(1)
        return refine_pose(*args, **kwargs)

    monkeypatch.setattr(hypotheses, "refine_pose", counted)
    pts = scene[0].points
    _, truth, _, _ = scene
    refined = {}
    for ratio in (0.0, 0.8):
        calls.clear()
        est, _ = make(scene, mislabel=(2, 1), alternative_refine_ratio=ratio)
        found = est.estimate(pts).instances
        assert sorted(i.class_name for i in found) == ["bunny", "bunny", "duck"], ratio
        for inst, dt, dr, cls in match(found, truth):
            assert inst.class_index == cls and dt < 1e-3 and dr < 1.0, (ratio, inst.class_name, dt, dr)
        refined[ratio] = len(calls)
    assert refined[0.8] < refined[0.0], refined
    with pytest.raises(ValueError, match=r"alternative_refine_ratio must lie in \[0, 1\], got 1.5"):
        PostprocessConfig(alternative_refine_ratio=1.5)


def test_alternative_skip_fraction_skips_alternatives_of_a_settled_part(
    scene, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``alternative_skip_fraction``: a duck the network calls a duck, hesitating towards bunny, is not
    searched as a bunny once the duck's fit confirms its visible side (the real search runs; it is only
    counted); a duck the network calls a bunny is searched as a duck too, and comes back as one."""
    from slprnet.pipeline import search as search_module

    searched: list[str] = []
    search = search_module.search_instance

    def counted(scene_cloud, R, t, surface, *args, **kwargs):  # type: ignore[no-untyped-def]
        searched.append("duck" if surface is est.surfaces.get(est.objects["duck"]) else "bunny")
        return search(scene_cloud, R, t, surface, *args, **kwargs)

    monkeypatch.setattr(search_module, "search_instance", counted)
    pts = scene[0].points
    _, truth, _, _ = scene
    counts = {}
    for labels, skip in (
        (dict(hesitate=(2, 1)), 0.0),
        (dict(hesitate=(2, 1)), 0.8),
        (dict(mislabel=(2, 1)), 0.8),
    ):
        searched.clear()
        est, _ = make(scene, alternative_skip_fraction=skip, **labels)
        found = est.estimate(pts).instances
        assert sorted(i.class_name for i in found) == ["bunny", "bunny", "duck"], (labels, skip)
        for inst, dt, dr, cls in match(found, truth):
            assert inst.class_index == cls and dt < 1e-3 and dr < 1.0, (labels, skip, inst.class_name, dt, dr)
        counts[(next(iter(labels)), skip)] = sorted(searched)
    # Without the gate the duck is searched as both classes; with it, as a duck only.
    assert counts[("hesitate", 0.0)] == ["bunny", "bunny", "bunny", "duck"], counts
    assert counts[("hesitate", 0.8)] == ["bunny", "bunny", "duck"], counts
    # Searched as a bunny first, the duck's fit confirms too little to stop there.
    assert counts[("mislabel", 0.8)] == ["bunny", "bunny", "bunny", "duck"], counts
    with pytest.raises(ValueError, match=r"alternative_skip_fraction must lie in \[0, 1\], got 1.5"):
        PostprocessConfig(alternative_skip_fraction=1.5)


def test_stop_early_searches_the_network_order_until_enough_parts_are_found(
    scene, searched: list[np.ndarray], monkeypatch: pytest.MonkeyPatch
) -> None:
    """``stop_early``: the parts are searched in the network's order, a wave of workers at a time, until
    ``max_instances`` of them score at least ``min_score`` (the real search runs; it is only counted); the
    parts returned are the network's first ones, in their true poses; a threshold no part reaches searches
    them all."""
    pts = scene[0].points
    _, truth, _, _ = scene
    one, _ = make(scene, rotation_off_deg=120.0, workers=1)
    network_order = [i.t for i in one.estimate(pts, EstimateOptions(icp=False)).instances]
    assert len(network_order) == 3 and not searched

    def ask(est: PoseEstimator, **options) -> list:  # type: ignore[no-untyped-def, type-arg]
        searched.clear()
        options.setdefault("min_score", 0.7)
        return est.estimate(pts, EstimateOptions(stop_early=True, **options)).instances

    for count in (1, 2):
        found = ask(one, max_instances=count)
        assert len(found) == count and len(searched) == count, (count, len(searched))
        # The parts returned are the network's first ones.
        for inst in found:
            assert min(np.linalg.norm(inst.t - t) for t in network_order[:count]) < 0.01
        for inst in found:
            cls, R, t = min(truth, key=lambda g: np.linalg.norm(g[2] - inst.t))
            dt, dr = np.linalg.norm(inst.t - t), np.rad2deg(geodesic_angle(inst.R, R))
            assert inst.class_index == cls and dt < 1e-3 and dr < 1.0 and inst.score >= 0.7, (dt, dr)
    # Two workers search two parts at a time, but never more than are still missing: two parts asked
    # for are one wave of two, one part is one wave of one (waves counted on the real pool).
    two, _ = make(scene, rotation_off_deg=120.0, workers=2)
    waves: list[int] = []
    pool_map = two.workers.map

    def counted_map(fn, items):  # type: ignore[no-untyped-def]
        waves.append(len(items))
        return pool_map(fn, items)

    monkeypatch.setattr(two.workers, "map", counted_map)
    assert len(ask(two, max_instances=2)) == 2 and len(searched) == 2 and waves == [2]
    waves.clear()
    assert len(ask(two, max_instances=1)) == 1 and len(searched) == 1 and waves == [1]
    waves.clear()
    assert ask(two, max_instances=2, min_score=0.999) == [] and waves == [2, 1]
    # No part confirms 99.9 % of its visible side: every part is searched, none is returned.
    assert ask(one, max_instances=1, min_score=0.999) == [] and len(searched) == 3
    # Without the search the option changes nothing.
    assert len(ask(one, max_instances=2, icp=False)) == 2 and not searched
    with pytest.raises(ValueError, match="stop_early needs max_instances"):
        one.estimate(pts, EstimateOptions(stop_early=True))


class _CountedNearCentreMask:
    """A stand-in segment-stage network that marks the ball points within 0.3 diameters of the ball's
    centre, recording how many balls each call gets."""

    def __init__(self) -> None:
        self.batches: list[int] = []

    def __call__(self, points: np.ndarray, view: np.ndarray, classes: np.ndarray) -> np.ndarray:
        self.batches.append(len(points))
        return 0.3 - np.linalg.norm(points, axis=2)


def test_the_segment_stage_runs_for_the_parts_a_wave_searches(scene) -> None:
    """Inside the search the segment stage runs a wave at a time: a pick request (one part, stop early)
    cuts one ball, a whole frame one per part, each ``segment_passes`` times; the rotation stage sees
    those masks (every segment lies within the ball's marked reach); without the search every instance's
    mask comes back."""
    from slprnet.pipeline.rotation_stage import RotationStage, RotationStageInfo, rotation_grid
    from slprnet.pipeline.segment_stage import SegmentStage, SegmentStageInfo

    grid = rotation_grid(256)
    seen: list[np.ndarray] = []

    class Recording(PeakedRotationNetwork):
        def __call__(self, points: np.ndarray, view: np.ndarray, classes: np.ndarray) -> np.ndarray:
            seen.extend(points)
            return super().__call__(points, view, classes)

    stage = RotationStage(
        Recording(grid, {1: 7, 2: 99}), RotationStageInfo(("bunny", "duck"), 256, 64), ["bunny", "duck"]
    )
    masks = _CountedNearCentreMask()
    segments = SegmentStage(masks, SegmentStageInfo(("bunny", "duck"), 128, 0.1), ["bunny", "duck"])
    est, _ = make(scene, rotation_stage=stage, segment_stage=segments, workers=2)
    pts = scene[0].points
    picked = est.estimate(pts, EstimateOptions(max_instances=1, min_score=0.0, stop_early=True)).instances
    passes = est.config.segment_passes

    def cut(first: int) -> bool:
        """The wave's parts in the first pass, then at most as many in each later one (those whose ball
        the mask moved), at most ``passes`` in all."""
        b = masks.batches
        return b[0] == first and 1 < len(b) <= passes and all(x >= y for x, y in itertools.pairwise(b))

    assert passes > 1 and len(picked) == 1 and cut(1)
    masks.batches.clear()
    seen.clear()
    assert len(est.estimate(pts).instances) == 3 and cut(3)
    # Crops are in diameters: the masks (0.3 of one about the centre) reach less far than whole parts.
    masked_reach = max(float(np.linalg.norm(crop, axis=1).max()) for crop in seen)
    seen.clear()
    make(scene, rotation_stage=stage, workers=2)[0].estimate(pts)
    assert masked_reach < 0.4 < max(float(np.linalg.norm(crop, axis=1).max()) for crop in seen)
    masks.batches.clear()
    detected = est.estimate(pts, EstimateOptions(icp=False)).instances
    assert cut(3) and all(inst.segment is not None for inst in detected)


def test_a_calibrated_model_scores_what_leaves_the_search_and_thresholds_on_it(scene) -> None:
    """With a score calibration every searched instance is scored by its class's model of its score
    features (here curves of the fit alone); the features hold the fit; ``min_score`` and ``stop_early``
    compare calibrated scores, and the priors for the next frame keep the fit (tracking compares fits with
    fits)."""
    pts = scene[0].points
    plain, _ = make(scene, workers=1)
    fits = plain.estimate(pts)
    # Curves that trust a bunny's fit less than a duck's.
    curves = {"bunny": ClassCalibration.of_fit(10.0, -10.0), "duck": ClassCalibration.of_fit(10.0, -5.0)}
    calibrated, _ = make(scene, workers=1, calibration=ScoreCalibration(curves))
    result = calibrated.estimate(pts)
    assert len(result.instances) == len(fits.instances) == 3
    by_place = {tuple(np.round(i.t, 3)): i for i in fits.instances}
    for inst in result.instances:
        fit = by_place[tuple(np.round(inst.t, 3))]
        assert fit.features is not None and inst.features is not None
        assert inst.features.fit == pytest.approx(fit.score) == pytest.approx(fit.features.fit)
        assert inst.score == pytest.approx(curves[inst.class_name](fit.features))
    assert [i.score for i in result.instances] == sorted((i.score for i in result.instances), reverse=True)
    assert sorted(p.searched_score for p in result.priors) == pytest.approx(
        sorted(i.score for i in fits.instances)
    )
    # Every part fits 0.8-0.95; calibrated, the bunnies score below 0.5 and the duck above 0.9: a 0.6 bar
    # keeps the duck only.
    assert all(i.score > 0.8 for i in fits.instances)
    kept = calibrated.estimate(pts, EstimateOptions(min_score=0.6)).instances
    assert [i.class_name for i in kept] == ["duck"]
    picked = calibrated.estimate(pts, EstimateOptions(max_instances=2, min_score=0.6, stop_early=True))
    assert [i.class_name for i in picked.instances] == ["duck"]
    with pytest.raises(ValueError, match="no curve for the classes"):
        make(scene, calibration=ScoreCalibration({"bunny": curves["bunny"]}))
