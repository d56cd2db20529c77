"""Multi-start pose search and the depth test, on ray-cast views of catalog objects."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import render

from slprnet.geometry.pose_distance import pose_distance
from slprnet.geometry.rotations import axis_angle_to_matrix, geodesic_angle
from slprnet.geometry.symmetry import Symmetry, parse_symmetry
from slprnet.pipeline.config import IcpConfig
from slprnet.pipeline.depth_test import DepthSupport, RayIndex, depth_support, depth_supports
from slprnet.pipeline.hypotheses import search_and_refine, search_pose, track_pose
from slprnet.pipeline.model_surface import ModelSurface, SurfaceCache, camera_facing, facing_masks
from slprnet.pipeline.refine import SceneCloud, refine_pose
from slprnet.pipeline.search_starts import fibonacci_directions, offset_centres, start_rotations

# The pose of the part in the single-part views below.
R_TRUE = axis_angle_to_matrix(np.array([0.5, -0.7, 0.2]))
T_TRUE = np.array([0.01, -0.02, 0.6])


def alone_on_a_floor(obj, R_true: np.ndarray, t_true: np.ndarray) -> SceneCloud:
    """The ray-cast view of one part at ``(R_true, t_true)`` lying 1 mm above a floor."""
    far = (np.asarray(obj.load_mesh().vertices) @ R_true.T + t_true)[:, 2].max()
    return SceneCloud(render([(obj, R_true, t_true)], floor_z=far + 0.001).points)


def turned_away(obj, turn_deg: float) -> tuple[SceneCloud, ModelSurface, np.ndarray]:
    """The part at ``(R_TRUE, T_TRUE)`` on a floor, its model samples, and a start rotation turned
    ``turn_deg`` about the camera's y axis from the truth (outside ICP's basin for large turns)."""
    R0 = axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]) * np.deg2rad(turn_deg)) @ R_TRUE
    return alone_on_a_floor(obj, R_TRUE, T_TRUE), SurfaceCache(2000).get(obj), R0


def test_fibonacci_directions_are_unit_and_spread() -> None:
    d = fibonacci_directions(200)
    assert d.shape == (200, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert abs(d.mean(axis=0)).max() < 0.02  # balanced over the sphere
    half = fibonacci_directions(50, hemisphere=True)
    assert half[:, 2].min() >= 0.0
    with pytest.raises(ValueError, match="positive integer"):
        fibonacci_directions(0)


def test_start_rotations_follow_the_symmetry() -> None:
    assert start_rotations(Symmetry.none(), 72).shape == (72, 3, 3)
    assert start_rotations(parse_symmetry("box"), 72).shape == (24, 3, 3)
    rev = start_rotations(parse_symmetry("revolution:z"), 72)
    axes = rev @ np.array([0.0, 0.0, 1.0])
    assert rev.shape == (18, 3, 3) and axes[:, 2].min() < -0.9 and axes[:, 2].max() > 0.9
    flip = start_rotations(parse_symmetry("revolution:z:flip"), 72) @ np.array([0.0, 0.0, 1.0])
    assert flip[:, 2].min() >= 0.0  # an axis and its opposite are the same pose
    with pytest.raises(ValueError, match="positive integer"):
        start_rotations(Symmetry.none(), 0)


def test_offset_centres_lie_along_and_across_the_ray() -> None:
    t = np.array([0.1, -0.05, 0.7])
    centres = offset_centres(t, 0.02)
    assert centres.shape == (6, 3)
    shifts = centres - t
    np.testing.assert_allclose(np.linalg.norm(shifts, axis=1), 0.02, atol=1e-12)
    ray = t / np.linalg.norm(t)
    np.testing.assert_allclose(shifts[[0, 3]] @ ray, [0.02, -0.02], atol=1e-12)  # away from / towards
    np.testing.assert_allclose(shifts[[1, 2, 4, 5]] @ ray, 0.0, atol=1e-12)  # across the ray
    assert abs(shifts[1] @ shifts[2]) < 1e-12
    # A centre on the x axis (the helper direction's own line) still gets two directions across the ray.
    across = offset_centres(np.array([0.5, 0.0, 0.0]), 0.01)[1:3] - np.array([0.5, 0.0, 0.0])
    np.testing.assert_allclose(across[:, 0], 0.0, atol=1e-12)
    with pytest.raises(ValueError, match=r"t must have shape \(3,\), got \(2,\)"):
        offset_centres(np.zeros(2), 0.01)
    with pytest.raises(ValueError, match=r"offset_m must be positive, got 0\.0"):
        offset_centres(t, 0.0)


def test_depth_support_classifies_rays() -> None:
    # A scene wall at 1 m seen over a 21 x 21 grid of rays.
    u, v = np.meshgrid(np.linspace(-0.1, 0.1, 21), np.linspace(-0.1, 0.1, 21))
    dirs = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    rays = RayIndex(dirs * 1.0)
    on = dirs[:5] * 1.0  # on the wall
    behind = dirs[5:8] * 1.2  # hidden by the wall: no evidence
    in_front = dirs[8:10] * 0.8  # the camera sees the wall through these: impossible
    outside = np.array([[0.5, 0.0, 1.0]])  # no scene ray there
    s = depth_support(rays, np.concatenate([on, behind, in_front, outside]), tolerance_m=0.01)
    assert s == DepthSupport(inliers=5, occluded=3, violations=2, unseen=1)
    assert s.facing == 11
    assert s.score(violation_weight=2.0, samples=10) == pytest.approx((5 - 4) / 10)
    assert s.confirmed_fraction(violation_weight=2.0) == pytest.approx((5 - 4) / 11)
    assert DepthSupport(1, 0, 3, 0).confirmed_fraction(2.0) == 0.0
    # Taken over at least min_facing samples: a sliver of 11 facing samples is no full confirmation.
    assert DepthSupport(11, 0, 0, 0).confirmed_fraction(2.0) == 1.0
    assert DepthSupport(11, 0, 0, 0).confirmed_fraction(2.0, min_facing=44.0) == pytest.approx(0.25)
    assert DepthSupport(50, 0, 0, 0).confirmed_fraction(2.0, min_facing=44.0) == 1.0
    with pytest.raises(ValueError, match=r"\(S, 3\)"):
        depth_support(rays, np.zeros((4, 2)), 0.01)


def test_typical_visible_side_against_an_edge_on_gear(catalog) -> None:
    # The score's floor on the visible side (IcpConfig.score_view_fraction) rests on this: a gear seen
    # edge-on shows a third of what a camera usually sees of it; seen face-on, most of it.
    gear = SurfaceCache(2000).get(catalog.get("gear"))
    typical = gear.typical_visible()
    t = np.array([0.0, 0.0, 0.6])
    edge_on = np.count_nonzero(gear.visible(axis_angle_to_matrix(np.array([np.pi / 2, 0.0, 0.0])), t))
    face_on = np.count_nonzero(gear.visible(np.eye(3), t))
    assert edge_on < 0.4 * typical < 0.5 * typical < 0.7 * typical < face_on <= typical
    assert gear.typical_visible() == typical  # cached
    with pytest.raises(ValueError, match=r"score_view_fraction must lie in \[0, 1\], got 1.5"):
        IcpConfig(score_view_fraction=1.5)


@pytest.mark.parametrize(
    ("name", "turn_deg"),
    [("bunny", 150.0), ("bracket", 100.0), ("gear", 70.0), ("candlestick", 120.0)],
)
def test_search_recovers_a_pose_icp_alone_cannot(catalog, name: str, turn_deg: float) -> None:
    """From the right centre but a rotation far outside ICP's basin, the search finds the part again
    (Siléane criterion: pose distance below 0.1 diameter), and plain refinement does not."""
    obj = catalog.get(name)
    R_true, t_true = R_TRUE, T_TRUE
    scene, surface, R0 = turned_away(obj, turn_deg)
    t0 = t_true + np.array([0.004, -0.003, 0.006])
    config = IcpConfig()
    result = search_and_refine(scene, R0, t0, surface, obj.diameter_m, obj.symmetry, config)
    assert result is not None
    R, t, _refinement, support = result
    d = pose_distance(R, t, R_true, t_true, obj.Lambda, obj.symmetry)
    assert d < 0.1 * obj.diameter_m, (d, np.rad2deg(geodesic_angle(R, R_true)))
    assert support.confirmed_fraction(config.violation_weight) > 0.7  # an unoccluded, well-placed part
    # Coarse-to-fine ICP from the network's pose alone does not get there.
    R1, t1, _ = refine_pose(scene, R0, t0, surface, obj.diameter_m, obj.symmetry, config)
    assert pose_distance(R1, t1, R_true, t_true, obj.Lambda, obj.symmetry) > 0.1 * obj.diameter_m


def test_offset_starts_find_a_bracket_from_a_centre_behind_it(catalog) -> None:
    """``search_offset_factor``: from a centre a quarter diameter behind the bracket along the camera ray
    and a rotation flipped 180 degrees (what the CPU-trained network gives brackets), the search from that
    centre alone settles on a wrong pose; starts from the shifted centres find the part."""
    obj = catalog.get("bracket")
    R_true = axis_angle_to_matrix(np.random.default_rng(0).normal(size=3))
    t_true = np.array([0.01, -0.02, 0.6])
    scene = alone_on_a_floor(obj, R_true, t_true)
    surface = SurfaceCache(2000).get(obj)
    R0 = axis_angle_to_matrix(np.array([np.pi, 0.0, 0.0])) @ R_true
    t0 = t_true + np.array([0.0, 0.0, 0.25 * obj.diameter_m])
    errors = {}
    for factor in (0.0, 0.15):
        config = IcpConfig(search_offset_factor=factor)
        result = search_and_refine(scene, R0, t0, surface, obj.diameter_m, obj.symmetry, config)
        assert result is not None
        errors[factor] = pose_distance(result[0], result[1], R_true, t_true, obj.Lambda, obj.symmetry)
    assert errors[0.15] < 0.1 * obj.diameter_m < errors[0.0], errors


def test_visible_judges_every_step_th_sample_like_the_full_mask(catalog) -> None:
    """``ModelSurface.visible(step=k)`` is the full mask sliced ``[::k]``; looking into the mug, the
    ray cast hides camera-facing samples of its inside (what ``search_self_occlusion`` relies on)."""
    mug = SurfaceCache(2000).get(catalog.get("mug"))
    R = axis_angle_to_matrix(np.array([0.6, 0.0, 0.0]))  # tilted so the camera looks into the cup
    t = np.array([0.0, 0.02, 0.5])
    full = mug.visible(R, t)
    for step in (1, 3, 5):
        np.testing.assert_array_equal(mug.visible(R, t, step=step), full[::step])
    facing = camera_facing(mug, R, t)
    assert np.count_nonzero(full) < 0.95 * np.count_nonzero(facing)
    with pytest.raises(ValueError, match="step must be a positive integer, got 0"):
        mug.visible(R, t, step=0)


def test_batched_visibility_and_depth_test_equal_one_pose_at_a_time(catalog) -> None:
    """What the search judges a round's poses with at once (``visible_many``, ``depth_supports``) is
    exactly what one call per pose gives, samples hidden by the model itself included."""
    mug = SurfaceCache(2000).get(catalog.get("mug"))
    rotations = start_rotations(Symmetry.none(), 24)
    centres = np.array([0.0, 0.02, 0.5]) + np.random.default_rng(0).normal(0.0, 0.02, (24, 3))
    for step in (1, 4):
        masks = mug.visible_many(rotations, centres, 0.1, step=step)
        assert masks.shape == (24, len(mug.points[::step]))
        for R, t, mask in zip(rotations, centres, masks, strict=True):
            np.testing.assert_array_equal(mug.visible(R, t, 0.1, step=step), mask)
    assert (
        np.count_nonzero(masks, axis=1)
        < np.count_nonzero(facing_masks(mug.points[::4], mug.normals[::4], rotations, centres, 0.1), axis=1)
    ).any()
    scene = mug.points[mug.visible(rotations[0], centres[0])] @ rotations[0].T + centres[0]
    rays = RayIndex(scene)
    views = [mug.points[mug.visible(R, t)] @ R.T + t for R, t in zip(rotations[:6], centres[:6], strict=True)]
    views.append(np.zeros((0, 3)))
    batched = depth_supports(rays, views, 0.002)
    assert batched == [depth_support(rays, v, 0.002) for v in views]
    assert batched[0].inliers > 0.9 * len(views[0]) and batched[-1] == DepthSupport(0, 0, 0, 0)
    # Against independent one-pose formulas: the normalised facing cosine, and a brute-force search of
    # the scene rays near each sample's ray (the nearest 4 within the chord limit).
    facing = facing_masks(mug.points, mug.normals, rotations, centres, 0.1)
    for R, t, mask in zip(rotations, centres, facing, strict=True):
        p, n = mug.points @ R.T + t, mug.normals @ R.T
        np.testing.assert_array_equal(mask, np.sum(n * -p / np.linalg.norm(p, axis=1)[:, None], axis=1) > 0.1)
    dirs = scene / np.linalg.norm(scene, axis=1)[:, None]
    for view, support in zip(views, batched, strict=True):
        if not len(view):
            continue
        rng = np.linalg.norm(view, axis=1)
        chords = np.linalg.norm((view / rng[:, None])[:, None] - dirs[None], axis=2)
        near = np.argsort(chords, axis=1)[:, :4]
        ok = np.take_along_axis(chords, near, axis=1) <= rays.max_chord
        diff = np.where(ok, np.linalg.norm(scene, axis=1)[near] - rng[:, None], np.nan)
        with np.errstate(invalid="ignore"):
            match = (np.abs(diff) <= 0.002).any(axis=1)
            nearer = (diff < -0.002).any(axis=1)
        seen = ok.any(axis=1)
        expected = (
            match.sum(),
            (seen & ~match & nearer).sum(),
            (seen & ~match & ~nearer).sum(),
            (~seen).sum(),
        )
        assert (support.inliers, support.occluded, support.violations, support.unseen) == expected
    with pytest.raises(ValueError, match=r"R must have shape \(H, 3, 3\) and t \(H, 3\), got \(3, 3\)"):
        facing_masks(mug.points, mug.normals, rotations[0], centres[0])
    with pytest.raises(ValueError, match=r"R must have shape \(3, 3\) and t \(3,\), got \(1, 3, 3\)"):
        mug.visible(rotations[:1], centres[0])
    with pytest.raises(ValueError, match=r"model_points_camera must have shape \(S, 3\), got \(4, 2\)"):
        depth_supports(rays, [views[0], np.zeros((4, 2))], 0.002)


def test_search_self_occlusion_judges_the_samples_the_camera_sees(catalog) -> None:
    """``search_self_occlusion``: the search's depth test counts the samples the model does not hide from
    the camera itself (fewer than the camera-facing ones for an L bracket), and still finds the part."""
    from slprnet.pipeline import hypotheses

    obj = catalog.get("bracket")
    R_true, t_true = R_TRUE, T_TRUE
    scene, surface, R0 = turned_away(obj, 100.0)
    hidden = {}
    for on in (False, True):
        config = IcpConfig(search_self_occlusion=on)
        outcome = hypotheses.search_instance(scene, R0, t_true, surface, obj.diameter_m, obj.symmetry, config)
        assert outcome is not None and outcome.candidates
        step = outcome.sample_step
        hidden[on] = 0
        for cand in outcome.candidates:
            facing = np.count_nonzero(camera_facing(surface, cand.R, cand.t)[::step])
            seen = np.count_nonzero(surface.visible(cand.R, cand.t, step=step))
            assert cand.support.facing == (seen if on else facing)
            hidden[on] += facing - seen
        best = outcome.candidates[0]
        assert pose_distance(best.R, best.t, R_true, t_true, obj.Lambda, obj.symmetry) < 0.1 * obj.diameter_m
    assert hidden[True] > 0, hidden


def test_refinement_skips_candidates_far_behind(catalog, monkeypatch: pytest.MonkeyPatch) -> None:
    """``refine_score_ratio``: candidates whose search score trails the best one's are not refined (the
    real refinement runs; it is only counted), and the best pose is still found."""
    from slprnet.pipeline import hypotheses

    obj = catalog.get("bunny")
    R_true, t_true = R_TRUE, T_TRUE
    scene, surface, R0 = turned_away(obj, 150.0)
    calls: list[int] = []

    def counted(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(1)
        return refine_pose(*args, **kwargs)

    monkeypatch.setattr(hypotheses, "refine_pose", counted)
    found = {}
    for ratio in (0.0, 1.0):
        calls.clear()
        config = IcpConfig(refine_score_ratio=ratio, search_keep=3)
        outcome = hypotheses.search_instance(scene, R0, t_true, surface, obj.diameter_m, obj.symmetry, config)
        assert outcome is not None and len(outcome.candidates) == config.search_keep
        result = hypotheses.refine_search(scene, outcome, surface, obj.diameter_m, obj.symmetry, config)
        assert result is not None
        lead = outcome.candidates[0].score
        expected = sum(c.score >= ratio * lead for c in outcome.candidates)
        d = pose_distance(result[0], result[1], R_true, t_true, obj.Lambda, obj.symmetry)
        found[ratio] = (len(calls), expected, d)
    assert found[0.0][:2] == (3, 3) and found[1.0][0] == found[1.0][1] < 3, found
    assert found[1.0][2] < 0.1 * obj.diameter_m, found
    with pytest.raises(ValueError, match="refine_score_ratio must lie in"):
        IcpConfig(refine_score_ratio=-0.1)


def test_track_pose_refines_over_its_own_stages(catalog) -> None:
    """``IcpConfig.track_distance_factors``: a prior 1 cm off (a part that stayed, a network centre that
    wobbled) is refined onto the truth by the last stage alone (the default); 2 cm and 10 degrees off (a
    part nudged) the last stage cannot reach it and the depth test says so with a score far below the
    searched one's, so the estimator searches the part again; the three stages of a search candidate's
    refinement would have reached it."""
    obj = catalog.get("brick")
    scene = alone_on_a_floor(obj, R_TRUE, T_TRUE)
    surface = SurfaceCache(2000).get(obj)
    config = IcpConfig()
    assert config.track_distance_factors == (0.05,)
    errors, scores = {}, {}
    for off_m, turn_deg in ((0.01, 5.0), (0.02, 10.0)):
        R0 = axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]) * np.deg2rad(turn_deg)) @ R_TRUE
        t0 = T_TRUE + np.array([off_m, 0.0, 0.0])
        for stages in (config.track_distance_factors, config.distance_factors):
            tracked = track_pose(
                scene,
                R0,
                t0,
                T_TRUE,
                surface,
                obj.diameter_m,
                obj.symmetry,
                IcpConfig(track_distance_factors=stages),
            )
            assert tracked is not None
            R, t, _refinement, support = tracked
            error_m = pose_distance(R, t, R_TRUE, T_TRUE, obj.Lambda, obj.symmetry)
            errors[off_m, stages] = error_m / obj.diameter_m
            scores[off_m, stages] = support.score(config.violation_weight, len(surface.points))
    last, full = config.track_distance_factors, config.distance_factors
    assert max(errors[0.01, last], errors[0.01, full], errors[0.02, full]) < 0.01, errors
    assert errors[0.02, last] > 0.1, errors
    assert scores[0.02, last] < 0.5 * scores[0.02, full], scores
    with pytest.raises(ValueError, match=r"track_distance_factors must be a non-empty tuple of positive"):
        IcpConfig(track_distance_factors=())
    with pytest.raises(ValueError, match=r"distance_factors must be a non-empty tuple of positive"):
        IcpConfig(distance_factors=(0.1, -0.05))


def test_track_pose_keeps_a_pose_its_accept_test_passes_without_icp(catalog) -> None:
    """``accept``: a pose whose unmoved depth test passes comes back as it is, unrefined (no fitness), with
    the support ``accept`` saw; one that fails is refined as without it (1 cm off: towards the truth)."""
    obj = catalog.get("brick")
    scene = alone_on_a_floor(obj, R_TRUE, T_TRUE)
    surface = SurfaceCache(2000).get(obj)
    t0 = T_TRUE + np.array([0.01, 0.0, 0.0])
    seen: list = []

    def accept(support) -> bool:
        seen.append(support)
        return support.inliers > 0.9 * support.facing

    at_truth = track_pose(
        scene, R_TRUE, T_TRUE, T_TRUE, surface, obj.diameter_m, obj.symmetry, IcpConfig(), False, accept
    )
    assert at_truth is not None
    R, t, refinement, support = at_truth
    assert np.array_equal(R, R_TRUE) and np.array_equal(t, T_TRUE)
    assert refinement.fitness is None and refinement.method == "icp_generalized" and not refinement.converged
    assert support is seen[-1] and accept(support)
    off = track_pose(
        scene, R_TRUE, t0, T_TRUE, surface, obj.diameter_m, obj.symmetry, IcpConfig(), True, accept
    )
    assert off is not None and not accept(seen[-1])  # 1 cm off: the test fails, ICP runs
    R, t, refinement, _ = off
    assert refinement.fitness is not None and refinement.converged
    before = pose_distance(R_TRUE, t0, R_TRUE, T_TRUE, obj.Lambda, obj.symmetry)
    assert pose_distance(R, t, R_TRUE, T_TRUE, obj.Lambda, obj.symmetry) < 0.75 * before


def test_track_pose_keeps_an_earlier_pose_its_refinement_would_make_worse(catalog) -> None:
    """Parts at their true pose, a neighbour resting on them: ICP from the truth often slides a little
    onto the neighbour's points, to a pose the depth test confirms less. ``track_pose`` then keeps the
    earlier pose itself (unmoved, converged as given, no fitness), so it never returns a pose the depth data
    confirms less than the one it was given, judged around a network centre 1 cm off."""
    rng = np.random.default_rng(0)
    config = IcpConfig()
    kept_unmoved = reported_unconverged = 0
    for _ in range(8):
        part, neighbour = catalog.get(str(rng.choice(["bracket", "bunny", "gear"]))), catalog.get("brick")
        R, t = axis_angle_to_matrix(rng.normal(size=3)), np.array([0.0, 0.0, 0.6])
        Rn = axis_angle_to_matrix(rng.normal(size=3))
        tn = t + np.array([rng.uniform(0.03, 0.06), rng.uniform(-0.02, 0.02), -0.04])
        far = max(
            (np.asarray(o.load_mesh().vertices) @ Ro.T + to)[:, 2].max()
            for o, Ro, to in ((part, R, t), (neighbour, Rn, tn))
        )
        scene = SceneCloud(render([(part, R, t), (neighbour, Rn, tn)], floor_z=far + 0.001).points)
        surface = SurfaceCache(2000).get(part)
        centre = t + rng.normal(size=3) * 0.01
        tracked = track_pose(scene, R, t, centre, surface, part.diameter_m, part.symmetry, config)
        assert tracked is not None
        R1, t1, refinement, support = tracked
        samples = len(surface.points)
        rays = RayIndex(scene.crop(centre, config.search_crop_factor * part.diameter_m))
        tolerance = max(config.depth_tolerance_factor * part.diameter_m, config.min_distance_m)
        visible = surface.points[surface.visible(R, t, config.facing_cos)]
        given = depth_support(rays, visible @ R.T + t, tolerance)
        assert support.score(config.violation_weight, samples) >= given.score(
            config.violation_weight, samples
        )
        if refinement.fitness is None:
            kept_unmoved += 1
            assert np.array_equal(R1, R) and np.array_equal(t1, t) and refinement.converged
            assert support == given
            # An earlier pose whose own refinement had been rejected is reported so when kept.
            again = track_pose(scene, R, t, centre, surface, part.diameter_m, part.symmetry, config, False)
            assert again is not None
            if again[2].fitness is None:
                assert not again[2].converged
                reported_unconverged += 1
    assert 0 < kept_unmoved < 8, kept_unmoved  # both ways happen in these scenes
    assert reported_unconverged > 0


def test_search_gives_up_on_an_empty_neighbourhood(bunny) -> None:
    scene = SceneCloud(np.array([[0.0, 0.0, 1.0], [0.001, 0.0, 1.0]]))
    surface = SurfaceCache(2000).get(bunny)
    result = search_and_refine(
        scene, np.eye(3), np.array([0.0, 0.0, 1.0]), surface, bunny.diameter_m, bunny.symmetry, IcpConfig()
    )
    assert result is None


def test_search_config_is_checked() -> None:
    with pytest.raises(ValueError, match="search_samples"):
        IcpConfig(search_samples=5000)
    with pytest.raises(ValueError, match="search_starts"):
        IcpConfig(search_starts=-1)
    with pytest.raises(ValueError, match="search_offset_factor and search_offset_starts must be >= 0"):
        IcpConfig(search_offset_factor=-0.1)
    with pytest.raises(ValueError, match=r"start_centres must have shape \(2, 3\) like starts, got \(3, 3\)"):
        search_pose(
            None,  # type: ignore[arg-type]  # the shapes are checked before anything is read
            None,  # type: ignore[arg-type]
            np.zeros((10, 3)),
            np.zeros((10, 3)),
            np.stack([np.eye(3)] * 2),
            np.zeros(3),
            0.1,
            (0.25,),
            (3,),
            10,
            0.002,
            2.0,
            start_centres=np.zeros((3, 3)),
        )
