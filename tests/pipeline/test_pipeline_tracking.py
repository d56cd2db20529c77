"""Tracking in PoseEstimator, on the ray-cast bin scene of conftest.py: an earlier frame's
``EstimateResult.priors`` given back keep the parts that stayed (refined, or unmoved without ICP) and
search the rest.

The runner (``OracleRunner`` in conftest.py, which says what it answers) stands in for a trained network;
everything after the network is real.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import make, match

from slprnet.geometry.rotations import axis_angle_to_matrix
from slprnet.pipeline.estimator import EstimateOptions, PostprocessConfig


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
