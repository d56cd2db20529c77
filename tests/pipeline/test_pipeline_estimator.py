"""PoseEstimator end to end on a ray-cast bin scene, with a runner that answers from the ground truth.

The runner stands in for a trained network (it is the estimator's injected dependency, not our code):
each sampled point gets its true instance's class, a centre with 2 mm noise, a rotation 3° off and the
paper's visibility. Everything after the network — resampling, clustering, aggregation, ICP — is real.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import CX, CY, FX, FY, PeakedRotationNetwork, render
from scipy.spatial import cKDTree

from slprnet.geometry.camera import CameraIntrinsics
from slprnet.geometry.rotations import axis_angle_to_matrix, geodesic_angle
from slprnet.geometry.symmetry import parse_symmetry
from slprnet.pipeline.calibration import ClassCalibration, ScoreCalibration
from slprnet.pipeline.estimator import (
    EstimateOptions,
    ModelInfo,
    ModelOutputError,
    PoseEstimator,
    PostprocessConfig,
)
from slprnet.pipeline.refine import refine_pose

N_POINTS, K = 4096, 2048


class OracleRunner:
    """Ground-truth predictions for the points it is given (looked up in the labelled render); with
    ``rotation_off_deg`` every rotation is turned that far about the camera's x axis, like a network that
    places parts well but has not learned their rotations."""

    def __init__(
        self, points, labels, truth, num_classes, seed=0, rotation_off_deg=0.0, mislabel=None, hesitate=None
    ):
        self.mislabel = mislabel  # (true class, class it is mostly called), like a confused network
        self.hesitate = hesitate  # (true class, runner-up class): right, but not sure
        self.turn = axis_angle_to_matrix(np.array([np.deg2rad(rotation_off_deg), 0.0, 0.0]))
        self.tree = cKDTree(points)
        self.labels = labels
        self.truth = truth  # per instance: (class_index, R, t)
        self.num_classes = num_classes
        self.rng = np.random.default_rng(seed)
        self.batch_sizes = []

    def __call__(self, batch):
        self.batch_sizes.append(batch.shape[0])
        assert batch.dtype == np.float32 and batch.shape[1:] == (N_POINTS, 3)
        out = {k: [] for k in ("sample_index", "class_logits", "center", "rotation", "visibility")}
        for cloud in batch:
            idx = np.sort(self.rng.choice(N_POINTS, K, replace=False))
            _, nearest = self.tree.query(cloud[idx])
            inst = self.labels[nearest]
            counts = np.bincount(inst[inst >= 0], minlength=len(self.truth))
            logits = np.zeros((K, self.num_classes + 1), np.float32)
            center = np.zeros((K, 3), np.float32)
            rotation = np.tile(np.eye(3, dtype=np.float32), (K, 1, 1))
            vis = np.zeros(K, np.float32)
            for i, (cls, R, t) in enumerate(self.truth):
                m = inst == i
                logits[m, cls] = 5.0
                if self.mislabel is not None and cls == self.mislabel[0]:
                    logits[m, cls], logits[m, self.mislabel[1]] = 4.0, 5.0
                if self.hesitate is not None and cls == self.hesitate[0]:
                    logits[m, self.hesitate[1]] = 4.0
                center[m] = t + self.rng.normal(0, 0.002, (m.sum(), 3))
                axes = self.rng.normal(size=(m.sum(), 3))
                axes *= np.deg2rad(3.0) / np.linalg.norm(axes, axis=1, keepdims=True)
                rotation[m] = self.turn @ R @ axis_angle_to_matrix(axes)
                vis[m] = counts[i] / counts.max()
            logits[inst < 0, 0] = 5.0
            for key, value in zip(out, (idx, logits, center, rotation, vis), strict=True):
                out[key].append(value)
        return {k: np.stack(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def scene(catalog):
    bunny, duck = catalog.get("bunny"), catalog.get("duck")
    truth_objects = [
        (bunny, 1, axis_angle_to_matrix(np.array([0.4, -0.9, 0.3])), np.array([-0.1, 0.0, 0.6])),
        (duck, 2, axis_angle_to_matrix(np.array([-1.2, 0.2, 0.5])), np.array([0.0, 0.02, 0.6])),
        (bunny, 1, axis_angle_to_matrix(np.array([2.0, 0.3, -0.4])), np.array([0.1, -0.02, 0.6])),
    ]
    far = max((np.asarray(o.load_mesh().vertices) @ R.T + t)[:, 2].max() for o, _, R, t in truth_objects)
    frame = render([(o, R, t) for o, _, R, t in truth_objects], floor_z=far + 0.001)
    truth = [(cls, R, t) for _, cls, R, t in truth_objects]
    info = ModelInfo(
        name="oracle",
        version="0",
        class_names=("bunny", "duck"),
        symmetries=("none", "none"),
        n_points=N_POINTS,
        k=K,
    )
    return frame, truth, info, {"bunny": bunny, "duck": duck}


def make(
    scene,
    rotation_off_deg=0.0,
    mislabel=None,
    hesitate=None,
    workers=0,
    rotation_stage=None,
    calibration=None,
    segment_stage=None,
    **config,
):
    frame, truth, info, objects = scene
    runner = OracleRunner(
        frame.points,
        frame.point_labels,
        truth,
        info.num_classes,
        rotation_off_deg=rotation_off_deg,
        mislabel=mislabel,
        hesitate=hesitate,
    )
    estimator = PoseEstimator(
        runner,
        info,
        objects,
        PostprocessConfig(**config),
        workers=workers,
        rotation_stage=rotation_stage,
        calibration=calibration,
        segment_stage=segment_stage,
    )
    return estimator, runner


@pytest.fixture
def searched(monkeypatch: pytest.MonkeyPatch) -> list[np.ndarray]:
    """The centres the pose search is run from, as the estimator calls it (the real search runs; each call
    is only recorded)."""
    from slprnet.pipeline import search as search_module

    calls: list[np.ndarray] = []
    search = search_module.search_instance

    def counted(scene_cloud, R, t, *args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(np.array(t))
        return search(scene_cloud, R, t, *args, **kwargs)

    monkeypatch.setattr(search_module, "search_instance", counted)
    return calls


def match(instances, truth):
    """For each true instance, the found instance nearest to it and its translation / rotation errors."""
    out = []
    for cls, R, t in truth:
        inst = min(instances, key=lambda i: np.linalg.norm(i.t - t))
        out.append((inst, np.linalg.norm(inst.t - t), np.rad2deg(geodesic_angle(inst.R, R)), cls))
    return out


def test_estimate_with_icp(scene) -> None:
    _, truth, _, _ = scene
    est, _ = make(scene)
    result = est.estimate(scene[0].points.astype(np.float32))
    assert len(result.instances) == 3
    for inst, dt, dr, cls in match(result.instances, truth):
        assert inst.class_index == cls and inst.class_name == ("bunny" if cls == 1 else "duck")
        assert dt < 1e-3 and dr < 1.0, (dt, dr)
        assert inst.refinement.converged and inst.refinement.method == "icp_generalized"
        np.testing.assert_allclose(inst.matrix()[:3, :3], inst.R)
        np.testing.assert_allclose(inst.matrix()[:3, 3], inst.t)
        q = inst.quaternion_xyzw()
        assert q.shape == (4,) and q[3] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
    scores = [i.score for i in result.instances]
    assert scores == sorted(scores, reverse=True)
    t = result.timing_ms
    assert set(t) == {"preprocess", "inference", "postprocess", "icp", "total"}
    assert all(v >= 0 for v in t.values())
    assert t["total"] == pytest.approx(t["preprocess"] + t["inference"] + t["postprocess"] + t["icp"])
    assert result.n_points_input == len(scene[0].points) == result.n_points_used


def test_without_icp_the_network_pose_is_returned(scene) -> None:
    est, _ = make(scene)
    result = est.estimate(scene[0].points, EstimateOptions(icp=False, frame_id="cam0"))
    assert result.frame_id == "cam0" and result.timing_ms["icp"] < 1.0
    for inst, dt, dr, _ in match(result.instances, scene[1]):
        assert inst.refinement.method == "none" and inst.refinement.fitness is None
        # Trimmed mean of 2 mm votes and the average of 3° rotations: close, but not ICP-close.
        assert dt < 3e-3 and dr < 3.0


def test_options_filter_classes_roi_and_count(scene) -> None:
    est, _ = make(scene)
    pts = scene[0].points
    ducks = est.estimate(pts, EstimateOptions(classes=["duck"], icp=False)).instances
    assert [i.class_name for i in ducks] == ["duck"]
    # An ROI keeping x > 0.05 m holds only the right-hand bunny.
    roi = [[0.05, -1.0, 0.0], [1.0, 1.0, 2.0]]
    right = est.estimate(pts, EstimateOptions(roi=roi, icp=False)).instances
    assert len(right) == 1 and np.linalg.norm(right[0].t - scene[1][2][2]) < 3e-3
    one = est.estimate(pts, EstimateOptions(max_instances=1, icp=False)).instances
    assert len(one) == 1
    with pytest.raises(ValueError, match=r"unknown classes \['gear'\]"):
        est.estimate(pts, EstimateOptions(classes=["gear"]))


def test_depth_image_input(scene) -> None:
    est, _ = make(scene)
    depth = np.round(scene[0].depth / 1e-4).astype(np.uint16)  # 0.1 mm units
    result = est.estimate_depth(depth, CameraIntrinsics.for_image(depth, FX, FY, CX, CY), encoding=1e-4)
    assert len(result.instances) == 3
    for _, dt, dr, _ in match(result.instances, scene[1]):
        assert dt < 1e-3 and dr < 1.0


def test_batch_runs_the_network_once(scene) -> None:
    est, runner = make(scene)
    pts = scene[0].points
    results = est.estimate_batch(
        [pts, pts[::2]], [EstimateOptions(icp=False), EstimateOptions(classes=["duck"])]
    )
    assert runner.batch_sizes == [2 * est.config.passes]  # every resampling of both clouds in one call
    assert len(results[0].instances) == 3
    assert [i.class_name for i in results[1].instances] == ["duck"]
    assert results[1].instances[0].refinement.converged
    assert results[0].timing_ms["inference"] == results[1].timing_ms["inference"]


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
    assert passes > 1 and len(picked) == 1 and masks.batches == [1] * passes
    masks.batches.clear()
    seen.clear()
    assert len(est.estimate(pts).instances) == 3 and sum(masks.batches) == 3 * passes
    # Crops are in diameters: the masks (0.3 of one about the centre) reach less far than whole parts.
    masked_reach = max(float(np.linalg.norm(crop, axis=1).max()) for crop in seen)
    seen.clear()
    make(scene, rotation_stage=stage, workers=2)[0].estimate(pts)
    assert masked_reach < 0.4 < max(float(np.linalg.norm(crop, axis=1).max()) for crop in seen)
    masks.batches.clear()
    detected = est.estimate(pts, EstimateOptions(icp=False)).instances
    assert masks.batches == [3] * passes and all(inst.segment is not None for inst in detected)


def test_priors_track_parts_that_stayed_and_search_the_rest(scene, searched: list[np.ndarray]) -> None:
    """``EstimateResult.priors`` given back with the same scene (``EstimateOptions.priors``): every part is
    refined where it was and kept, none searched (the real search runs; it is only counted); a prior
    turned 120° (the part turned), one whose part is gone, one of another class, or one carried over
    ``track_max_frames`` times already is not kept: that part is searched and found in its true pose."""
    from slprnet.pipeline.estimator import PosePrior, Track

    pts = scene[0].points
    est, _ = make(scene, rotation_off_deg=120.0, track_max_frames=3)
    first = est.estimate(pts)
    assert len(first.instances) == 3 and not any(i.tracked for i in first.instances)
    assert len(searched) >= 3 and len(first.priors) >= 3
    for prior in first.priors:  # each prior is one of the poses found, for one network instance
        assert min(np.linalg.norm(prior.t - i.t) for i in first.instances) < 1e-3
        assert prior.tracked_frames == 0 and np.linalg.norm(prior.detected_t - prior.t) < 0.05
        assert 0.0 < prior.detected_visibility <= 1.0

    def estimate(given: list[PosePrior]):  # type: ignore[no-untyped-def]
        searched.clear()
        return est.estimate(pts, EstimateOptions(priors=given))

    def check_truth(found: list) -> None:  # type: ignore[type-arg]
        assert len(found) == 3
        for inst, dt, dr, cls in match(found, scene[1]):
            assert inst.class_index == cls and dt < 1e-3 and dr < 1.0, (dt, dr)

    again = estimate(first.priors)
    check_truth(again.instances)
    assert not searched and all(i.tracked for i in again.instances)
    for inst in again.instances:
        prior = min(first.priors, key=lambda p: np.linalg.norm(p.t - inst.t))
        assert inst.track == Track(prior.searched_score, 1)
        assert inst.score >= 0.9 * prior.searched_score
    # Carried over frame after frame, a part is kept against the score its search gave it, and searched
    # again once it has been carried over track_max_frames times.
    assert sorted(p.searched_score for p in again.priors) == sorted(p.searched_score for p in first.priors)
    assert {p.tracked_frames for p in again.priors} == {1}
    stale = [dataclasses.replace(p, tracked_frames=3) if k == 0 else p for k, p in enumerate(again.priors)]
    found = estimate(stale).instances
    check_truth(found)
    assert len(searched) == 1 and sum(i.tracked for i in found) == 2
    assert all(i.track is not None and i.track.frames == 2 for i in found if i.tracked)

    turn = axis_angle_to_matrix(np.array([np.deg2rad(120.0), 0.0, 0.0]))
    other = {"bunny": "duck", "duck": "bunny"}
    changed = [
        dataclasses.replace(p, R=turn @ p.R)  # the part turned
        if k == 0
        else dataclasses.replace(p, t=p.t + np.array([0.0, 0.0, -0.3]))  # gone: nothing there now
        if k == 1
        else dataclasses.replace(p, class_name=other[p.class_name])
        for k, p in enumerate(first.priors)
    ]
    found = estimate(changed).instances
    check_truth(found)
    # Every part was searched (the turned and the missing one once their tracked poses failed the depth
    # test, the other one for want of a prior of its class).
    assert not any(i.tracked for i in found) and len(searched) == len(first.priors)
    prior = first.priors[0]
    with pytest.raises(ValueError, match=r"a prior has the unknown class 'gear'"):
        est.estimate(pts, EstimateOptions(priors=[dataclasses.replace(prior, class_name="gear")]))
    with pytest.raises(ValueError, match=r"priors must be PosePrior values, got tuple"):
        est.estimate(pts, EstimateOptions(priors=[("bunny", np.eye(3), np.zeros(3), 1.0)]))  # type: ignore[list-item]
    with pytest.raises(ValueError, match=r"t and detected_t \(3,\), got \(3, 3\), \(3,\) and \(2,\)"):
        PosePrior("bunny", np.eye(3), np.zeros(3), np.zeros(2), 0.5, 1.0)
    with pytest.raises(ValueError, match=r"non-finite"):
        PosePrior("bunny", np.eye(3), np.array([0.0, np.nan, 0.6]), np.zeros(3), 0.5, 1.0)
    with pytest.raises(ValueError, match=r"track_keep_ratio must lie in \(0, 1\], got 1.5"):
        PostprocessConfig(track_keep_ratio=1.5)
    with pytest.raises(ValueError, match=r"R is not a rotation"):
        PosePrior("bunny", 2 * np.eye(3), np.zeros(3), np.zeros(3), 0.5, 1.0)
    with pytest.raises(ValueError, match=r"searched_score must lie in \[0, 1\], got 1.5"):
        PosePrior("bunny", np.eye(3), np.zeros(3), np.zeros(3), 0.5, 1.5)
    with pytest.raises(ValueError, match=r"tracked_frames must be a non-negative integer, got 1.5"):
        PosePrior("bunny", np.eye(3), np.zeros(3), np.zeros(3), 0.5, 1.0, 1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"converged must be True or False, got 'yes'"):
        PosePrior("bunny", np.eye(3), np.zeros(3), np.zeros(3), 0.5, 1.0, 0, "yes")  # type: ignore[arg-type]
    # A prior remembers whether the refinement that left it was accepted.
    assert all(
        p.converged == i.refinement.converged for p, i in zip(first.priors, first.instances, strict=False)
    )
    with pytest.raises(ValueError, match=r"priors must be a list of PosePrior values, got generator"):
        est.estimate(pts, EstimateOptions(priors=(p for p in first.priors)))  # type: ignore[arg-type]
    # A part its search scored low for is searched again once the network sees more of it (uncovered),
    # and tracked while it does not.
    low, _ = make(scene, rotation_off_deg=120.0, track_min_score=0.999)
    searched.clear()
    found = low.estimate(pts, EstimateOptions(priors=first.priors)).instances
    assert all(i.tracked for i in found) and not searched
    assert all(p.detected_visibility > 0.15 for p in first.priors)
    hidden = [dataclasses.replace(p, detected_visibility=0.0) for p in first.priors]
    found = low.estimate(pts, EstimateOptions(priors=hidden)).instances
    assert not any(i.tracked for i in found) and len(searched) == len(first.priors)
    # A part that scored well is tracked however much more of it the network sees.
    searched.clear()
    assert (
        all(i.tracked for i in est.estimate(pts, EstimateOptions(priors=hidden)).instances) and not searched
    )
    # Without the search nothing is tracked and no priors are left.
    plain = est.estimate(pts, EstimateOptions(icp=False, priors=first.priors))
    assert plain.priors == [] and not any(i.tracked for i in plain.instances)


def test_priors_the_depth_confirms_unmoved_skip_icp(scene, searched: list[np.ndarray]) -> None:
    """``track_verify_ratio``: a part whose earlier pose the depth data still confirms is kept exactly as it
    was, without ICP (no fitness); a prior turned 120 degrees fails the test and its part is searched."""
    pts = scene[0].points
    est, _ = make(scene, rotation_off_deg=120.0, track_verify_ratio=0.95)
    first = est.estimate(pts)
    searched.clear()
    again = est.estimate(pts, EstimateOptions(priors=first.priors))
    assert not searched and len(again.instances) == 3
    for inst in again.instances:
        assert inst.tracked and inst.refinement.fitness is None
        assert any(np.array_equal(inst.R, p.R) and np.array_equal(inst.t, p.t) for p in first.priors)
    turn = axis_angle_to_matrix(np.array([np.deg2rad(120.0), 0.0, 0.0]))
    turned = [dataclasses.replace(p, R=turn @ p.R) for p in first.priors]
    searched.clear()
    found = est.estimate(pts, EstimateOptions(priors=turned)).instances
    assert searched and not any(i.tracked for i in found)
    for inst, dt, dr, cls in match(found, scene[1]):
        assert inst.class_index == cls and dt < 1e-3 and dr < 1.0, (dt, dr)
    with pytest.raises(ValueError, match=r"track_verify_ratio must lie in \[0, 1\], got 1.5"):
        PostprocessConfig(track_verify_ratio=1.5)


def test_passes_merge_votes_in_one_network_call(scene) -> None:
    est, runner = make(scene, passes=3)
    result = est.estimate(scene[0].points, EstimateOptions(icp=False))
    assert runner.batch_sizes == [3]  # three resamplings of one cloud, one call
    assert len(result.instances) == 3
    one, _ = make(scene, passes=1)
    single = one.estimate(scene[0].points, EstimateOptions(icp=False)).instances
    # Three times the votes behind each part.
    merged = sorted(i.support for i in result.instances)
    alone = sorted(i.support for i in single)
    assert all(m > 2 * a for m, a in zip(merged, alone, strict=True)), (merged, alone)
    with pytest.raises(ValueError, match="passes must be >= 1"):
        PostprocessConfig(passes=0)
    # A request's own count, per cloud of a batch (the oracle samples anew on every call: compare totals).
    runner.batch_sizes.clear()
    both = est.estimate_batch(
        [scene[0].points, scene[0].points], [EstimateOptions(icp=False, passes=1), EstimateOptions(icp=False)]
    )
    assert runner.batch_sizes == [1 + 3]
    votes = [sum(i.support for i in r.instances) for r in both]
    assert votes[1] > 2 * votes[0] > 0, votes
    for bad in (0, 17, 1.5, True, "2"):
        with pytest.raises(ValueError, match=rf"passes must be a whole number from 1 to 16, got {bad!r}"):
            EstimateOptions(passes=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="alternative_choice must be 'searched' or 'refined', got 'best'"):
        PostprocessConfig(alternative_choice="best")


def test_contract_errors(scene) -> None:
    frame, truth, info, objects = scene
    runner = OracleRunner(frame.points, frame.point_labels, truth, info.num_classes)

    def broken(batch):
        out = runner(batch)
        out["center"] = out["center"][..., :2]
        return out

    est = PoseEstimator(broken, info, objects)
    with pytest.raises(ModelOutputError, match=r"center must have shape"):
        est.estimate(frame.points)
    est = PoseEstimator(lambda b: {k: v for k, v in runner(b).items() if k != "rotation"}, info, objects)
    with pytest.raises(ModelOutputError, match=r"lack \['rotation'\]"):
        est.estimate(frame.points)
    with pytest.raises(ValueError, match=r"no catalog object for the model classes \['duck'\]"):
        PoseEstimator(runner, info, [objects["bunny"]])
    with pytest.raises(ValueError, match=r"too few points"):
        PoseEstimator(runner, info, objects).estimate(frame.points[:5])


def test_model_info_metadata_round_trip() -> None:
    info = ModelInfo("m", "1.2", ("a", "b"), ("none", "revolution:z:flip"), 16384, 1024, config_hash="abc")
    meta = info.to_metadata()
    assert all(isinstance(v, str) for v in meta.values())
    assert ModelInfo.from_metadata(meta) == info
    assert info.class_index("b") == 2 and info.symmetry(2).flip
    with pytest.raises(ValueError, match=r"lacks \['k'\]"):
        ModelInfo.from_metadata({k: v for k, v in meta.items() if k != "k"})
    with pytest.raises(ValueError, match=r"'class_names' is not JSON"):
        ModelInfo.from_metadata(meta | {"class_names": "[a"})
    with pytest.raises(ValueError, match=r"symmetries has 1 entries for 2 classes"):
        ModelInfo("m", "1", ("a", "b"), ("none",), 10, 10)
    with pytest.raises(ValueError, match=r"symmetry of class 'a'"):
        ModelInfo("m", "1", ("a",), ("cyclic:q:3",), 10, 10)
    with pytest.raises(ValueError, match=r"units must be 'm'"):
        ModelInfo("m", "1", ("a",), ("none",), 10, 10, units="mm")


def test_model_info_carries_the_training_crop() -> None:
    info = ModelInfo("m", "1", ("a",), ("none",), 10, 10, input_roi=[[-0.1, -0.1, 0.2], [0.1, 0.1, 0.8]])
    assert info.input_roi == (-0.1, -0.1, 0.2, 0.1, 0.1, 0.8)
    meta = info.to_metadata()
    assert meta["input_roi"] == "[-0.1, -0.1, 0.2, 0.1, 0.1, 0.8]"
    assert ModelInfo.from_metadata(meta) == info
    # A model without a crop writes no key, so its metadata is what it was before crops existed.
    assert "input_roi" not in ModelInfo("m", "1", ("a",), ("none",), 10, 10).to_metadata()
    with pytest.raises(ValueError, match=r"'input_roi' must be a JSON list of six numbers"):
        ModelInfo.from_metadata(meta | {"input_roi": "[1, 2]"})
    with pytest.raises(ValueError, match=r"input_roi: roi minimum exceeds maximum on axis z"):
        ModelInfo("m", "1", ("a",), ("none",), 10, 10, input_roi=[0, 0, 1, 1, 1, 0])


def test_a_model_trained_on_crops_crops_clouds_sent_without_an_roi(scene) -> None:
    frame, truth, info, objects = scene
    # The "training crop" of this model holds only the right-hand bunny (x > 0.05 m).
    cropped_info = dataclasses.replace(info, input_roi=(0.05, -1.0, 0.0, 1.0, 1.0, 2.0))

    def estimator(**kwargs):
        runner = OracleRunner(frame.points, frame.point_labels, truth, info.num_classes)
        return PoseEstimator(runner, cropped_info, objects, **kwargs)

    pts = frame.points
    by_model = estimator().estimate(pts, EstimateOptions(icp=False))
    assert len(by_model.instances) == 1 and np.linalg.norm(by_model.instances[0].t - truth[2][2]) < 3e-3
    assert by_model.n_points_used < len(pts)
    # The request's own roi wins over the model's; default_roi=None turns the crop off.
    everything = EstimateOptions(roi=[-1, -1, 0, 1, 1, 2], icp=False)
    assert len(estimator().estimate(pts, everything).instances) == 3
    assert len(estimator(default_roi=None).estimate(pts, EstimateOptions(icp=False)).instances) == 3
    with pytest.raises(ValueError, match=r"default_roi must be 'model', None or a box"):
        estimator(default_roi="bin")


def test_a_deadline_stops_the_estimate_before_its_next_step(scene, monkeypatch: pytest.MonkeyPatch) -> None:
    """A deadline already past stops the estimate before the network; one that passes while the first part
    is searched stops it before the next part (one worker: parts one after another), whatever is left."""
    import time

    from slprnet.pipeline import search as search_module
    from slprnet.pipeline.deadline import Deadline, DeadlineExceeded

    pts = scene[0].points
    est, runner = make(scene, rotation_off_deg=120.0, workers=1)
    with pytest.raises(DeadlineExceeded, match="before the network"):
        est.estimate(pts, deadline=Deadline(time.monotonic() - 1.0))
    assert runner.batch_sizes == []
    deadline = Deadline.within(60.0)
    search = search_module.search_instance
    calls = []

    def passes_during_the_first(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(1)
        deadline.tighten(time.monotonic())
        return search(*args, **kwargs)

    monkeypatch.setattr(search_module, "search_instance", passes_during_the_first)
    with pytest.raises(DeadlineExceeded, match=r"60 s deadline passed .* before searching a (bunny|duck)"):
        est.estimate(pts, deadline=deadline)
    assert len(calls) == 1  # of the three parts (and their classes), only the first was searched
    monkeypatch.undo()
    assert len(est.estimate(pts, deadline=Deadline.within(60.0)).instances) == 3
    with pytest.raises(ValueError, match="positive number of seconds"):
        Deadline.within(0.0)


def test_a_calibrated_model_scores_what_leaves_the_search_and_thresholds_on_it(scene) -> None:
    """With a score calibration every searched instance is scored by its class's curve of its fit; the
    order is the fit's, ``min_score`` and ``stop_early`` compare calibrated scores, and the priors for the
    next frame keep the fit (tracking compares fits with fits)."""
    pts = scene[0].points
    plain, _ = make(scene, workers=1)
    fits = plain.estimate(pts)
    # Curves that trust a bunny's fit less than a duck's.
    curves = {"bunny": ClassCalibration(10.0, -10.0), "duck": ClassCalibration(10.0, -5.0)}
    calibrated, _ = make(scene, workers=1, calibration=ScoreCalibration(curves))
    result = calibrated.estimate(pts)
    assert len(result.instances) == len(fits.instances) == 3
    by_place = {tuple(np.round(i.t, 3)): i for i in fits.instances}
    for inst in result.instances:
        fit = by_place[tuple(np.round(inst.t, 3))]
        assert inst.score == pytest.approx(curves[inst.class_name](fit.score))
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
