"""PoseEstimator end to end on a ray-cast bin scene, with a runner that answers from the ground truth:
the estimate path (ICP, options, depth images, batches, passes), the model's contract and metadata,
training crops and deadlines. The pose search is in test_pipeline_search.py, tracking from priors in
test_pipeline_tracking.py.

The runner (``OracleRunner`` in conftest.py, which says what it answers) stands in for a trained network;
everything after the network is real.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import CX, CY, FX, FY, OracleRunner, make, match

from slprnet.geometry.camera import CameraIntrinsics
from slprnet.pipeline.estimator import (
    EstimateOptions,
    ModelInfo,
    ModelOutputError,
    PoseEstimator,
    PostprocessConfig,
)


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
