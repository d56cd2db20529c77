"""Post-processing on hand-built per-point predictions with known poses."""

from __future__ import annotations

import numpy as np
import pytest

from slprnet.geometry.rotations import (
    axis_angle_to_matrix,
    geodesic_angle,
    random_rotations,
)
from slprnet.geometry.symmetry import parse_symmetry
from slprnet.pipeline.config import PostprocessConfig
from slprnet.pipeline.postprocess import (
    ClassSpec,
    average_rotation,
    check_outputs,
    cluster_centres,
    postprocess,
)

DIAM = 0.1


def small_rotations(n: int, max_deg: float, rng: np.random.Generator) -> np.ndarray:
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return axis_angle_to_matrix(axes * np.deg2rad(rng.uniform(0, max_deg, (n, 1))))


def votes(R, t, n, rng, cls=1, vis=0.8, centre_sigma=0.002, rot_deg=3.0, group=None):
    """Predictions of ``n`` sampled points on one instance at pose (R, t)."""
    offsets = rng.normal(size=(n, 3))
    offsets *= (0.4 * DIAM) / np.linalg.norm(offsets, axis=1, keepdims=True)
    rot = R @ small_rotations(n, rot_deg, rng)
    if group is not None:
        rot = rot @ group[rng.integers(0, len(group), n)]
    return {
        "points": t + offsets,
        "cls": np.full(n, cls),
        "center": t + rng.normal(0, centre_sigma, (n, 3)),
        "rotation": rot,
        "visibility": np.full(n, vis),
    }


def assemble(parts, num_classes, rng, n_background=100):
    """Stack vote groups (plus background points) into one batch element's outputs and points."""
    bg = {
        "points": rng.uniform([-0.3, -0.3, 0.9], [0.3, 0.3, 1.0], (n_background, 3)),
        "cls": np.zeros(n_background, dtype=int),
        "center": rng.uniform([-0.3, -0.3, 0.9], [0.3, 0.3, 1.0], (n_background, 3)),
        "rotation": random_rotations(n_background, rng),
        "visibility": np.zeros(n_background),
    }
    parts = [*parts, bg]
    cat = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    k = len(cat["cls"])
    logits = rng.normal(0, 0.1, (k, num_classes + 1))
    logits[np.arange(k), cat["cls"]] += 5.0
    # The sampled points sit after some unsampled ones, so sample_index matters.
    points = np.concatenate([rng.uniform(-1, 1, (50, 3)), cat["points"]])
    outputs = {
        "sample_index": np.arange(50, 50 + k),
        "class_logits": logits,
        "center": cat["center"],
        "rotation": cat["rotation"],
        "visibility": cat["visibility"],
    }
    return outputs, points


def specs(*symmetries: str) -> list[ClassSpec]:
    return [
        ClassSpec(index=i + 1, name=f"part{i + 1}", symmetry=parse_symmetry(s), diameter_m=DIAM)
        for i, s in enumerate(symmetries)
    ]


def test_two_instances_of_one_class() -> None:
    rng = np.random.default_rng(0)
    poses = [(random_rotations(1, rng)[0], np.array([0.0, 0.0, 0.95])),
             (random_rotations(1, rng)[0], np.array([0.06, 0.0, 0.95]))]  # fmt: skip
    parts = [votes(R, t, 80, rng) for R, t in poses]
    outputs, points = assemble(parts, 1, rng)
    found = postprocess(outputs, points, specs("none"), PostprocessConfig())
    assert len(found) == 2
    for R, t in poses:
        inst = min(found, key=lambda i: np.linalg.norm(i.t - t))
        assert np.linalg.norm(inst.t - t) < 1e-3
        assert np.rad2deg(geodesic_angle(inst.R, R)) < 1.5
        assert inst.support == 80
        assert inst.class_name == "part1" and inst.class_index == 1
        assert inst.visibility == pytest.approx(0.8)
        assert inst.refinement.method == "none"
    assert all(0 < i.score <= 1 for i in found)


@pytest.mark.parametrize("spec", ["cyclic:z:6", "box", "dihedral:x:4"])
def test_finite_symmetry_members_differ_by_group_elements(spec: str) -> None:
    rng = np.random.default_rng(1)
    sym = parse_symmetry(spec)
    R, t = random_rotations(1, rng)[0], np.array([0.02, -0.01, 0.9])
    outputs, points = assemble([votes(R, t, 120, rng, group=sym.group)], 1, rng)
    found = postprocess(outputs, points, specs(spec), PostprocessConfig())
    assert len(found) == 1
    # Correct up to the symmetry: some g makes the estimate equal to the truth.
    err = np.rad2deg(np.min(geodesic_angle(found[0].R @ sym.group, R)))
    assert err < 1.5
    # Canonicalisation alone (no outlier rejection) recovers the pose from all the votes...
    rots = outputs["rotation"][:120]
    alone = average_rotation(rots, sym, outlier_deg=180.0)
    assert np.rad2deg(np.min(geodesic_angle(alone @ sym.group, R))) < 1.5
    # ...whereas the raw votes cancel out: their mean is far from any rotation (a rotation has all
    # singular values 1).
    assert np.linalg.svd(rots.mean(axis=0), compute_uv=False).min() < 0.7


@pytest.mark.parametrize("spec", ["revolution:z", "revolution:z:flip"])
def test_revolution_object_axis(spec: str) -> None:
    rng = np.random.default_rng(2)
    sym = parse_symmetry(spec)
    R, t = random_rotations(1, rng)[0], np.array([-0.05, 0.03, 0.92])
    part = votes(R, t, 100, rng)
    # Any spin about the axis is the same pose; with a flip, so is the upside-down one.
    spins = axis_angle_to_matrix(np.outer(rng.uniform(-np.pi, np.pi, 100), sym.axis))
    part["rotation"] = part["rotation"] @ spins
    if sym.flip:
        flips = rng.random(100) < 0.5
        part["rotation"][flips] = part["rotation"][flips] @ sym.group[1]
    outputs, points = assemble([part], 1, rng)
    found = postprocess(outputs, points, specs(spec), PostprocessConfig())
    assert len(found) == 1
    got, want = found[0].R @ sym.axis, R @ sym.axis
    cos = abs(got @ want) if sym.flip else got @ want
    assert np.rad2deg(np.arccos(np.clip(cos, -1, 1))) < 1.0
    assert np.linalg.norm(found[0].t - t) < 1e-3
    np.testing.assert_allclose(found[0].R @ found[0].R.T, np.eye(3), atol=1e-9)
    # Without outlier rejection only the sign alignment keeps flipped axes from cancelling.
    alone = average_rotation(part["rotation"], sym, outlier_deg=180.0) @ sym.axis
    cos = abs(alone @ want) if sym.flip else alone @ want
    assert np.rad2deg(np.arccos(np.clip(cos, -1, 1))) < 1.0


def test_low_visibility_and_stray_votes_are_ignored() -> None:
    rng = np.random.default_rng(3)
    R, t = random_rotations(1, rng)[0], np.array([0.0, 0.05, 0.95])
    good = votes(R, t, 60, rng)
    # A compact cluster the network calls barely visible (below min_visibility 0.1).
    faint = votes(random_rotations(1, rng)[0], np.array([0.15, 0.0, 0.95]), 60, rng, vis=0.05)
    # Stray votes spread over the bin: no mode gathers min_support of them.
    stray = votes(np.eye(3), np.zeros(3), 40, rng)
    stray["center"] = rng.uniform([-0.3, -0.3, 0.8], [0.3, 0.3, 1.0], (40, 3))
    stray["points"] = stray["center"] + rng.normal(0, 0.01, (40, 3))
    # Votes pointing farther from their own point than one diameter: impossible, dropped.
    far = votes(random_rotations(1, rng)[0], np.array([-0.15, 0.0, 0.95]), 60, rng)
    far["points"] = far["points"] + np.array([0.0, 0.0, 0.3])
    outputs, points = assemble([good, faint, stray, far], 1, rng)
    found = postprocess(outputs, points, specs("none"), PostprocessConfig())
    assert len(found) == 1
    assert np.linalg.norm(found[0].t - t) < 1e-3
    # The faint cluster is found when the threshold allows it: the test does exercise the threshold.
    lenient = postprocess(outputs, points, specs("none"), PostprocessConfig(min_visibility=0.01))
    assert any(np.linalg.norm(i.t - [0.15, 0.0, 0.95]) < 1e-3 for i in lenient)


def test_class_filter_and_classes() -> None:
    rng = np.random.default_rng(4)
    a = votes(random_rotations(1, rng)[0], np.array([0.0, 0.0, 0.95]), 60, rng, cls=1)
    b = votes(random_rotations(1, rng)[0], np.array([0.1, 0.0, 0.95]), 60, rng, cls=2)
    outputs, points = assemble([a, b], 2, rng)
    classes = specs("none", "box")
    both = postprocess(outputs, points, classes, PostprocessConfig())
    assert sorted(i.class_name for i in both) == ["part1", "part2"]
    only = postprocess(outputs, points, classes, PostprocessConfig(), class_filter={2})
    assert [i.class_name for i in only] == ["part2"]
    assert np.linalg.norm(only[0].t - [0.1, 0.0, 0.95]) < 1e-3


def test_nms_max_instances_and_score_order() -> None:
    rng = np.random.default_rng(5)
    R = random_rotations(1, rng)[0]
    # Two blobs 1.5 cm apart (0.15 diameters): one part whose votes a narrow bandwidth splits in two.
    centres = [[0.0, 0.0, 0.95], [0.015, 0.0, 0.95], [0.2, 0.0, 0.95], [-0.2, 0.0, 0.95]]
    parts = [
        votes(R, np.array(c), n, rng, centre_sigma=0.0005)
        for c, n in zip(centres, [50, 30, 40, 20], strict=True)
    ]
    outputs, points = assemble(parts, 1, rng)
    narrow = PostprocessConfig(bandwidth_factor=0.05)
    found = postprocess(outputs, points, specs("none"), narrow)
    assert [i.support for i in found] == [50, 40, 20]  # the weaker half of the split part is suppressed
    scores = [i.score for i in found]
    assert scores == sorted(scores, reverse=True) and scores[0] == pytest.approx(0.8)
    no_nms = postprocess(
        outputs, points, specs("none"), PostprocessConfig(bandwidth_factor=0.05, nms_radius_factor=0)
    )
    assert len(no_nms) == 4
    capped = postprocess(outputs, points, specs("none"), narrow, max_instances=2)
    assert [i.support for i in capped] == [50, 40]


def test_empty_and_background_only() -> None:
    rng = np.random.default_rng(6)
    outputs, points = assemble([], 1, rng)
    assert postprocess(outputs, points, specs("none"), PostprocessConfig()) == []


def test_output_shape_errors_name_the_key() -> None:
    rng = np.random.default_rng(7)
    outputs, points = assemble([votes(np.eye(3), np.array([0.0, 0.0, 1.0]), 20, rng)], 1, rng)
    bad = dict(outputs, center=outputs["center"][:, :2])
    with pytest.raises(ValueError, match=r"center must have shape"):
        check_outputs(bad, len(points), 1)
    with pytest.raises(ValueError, match=r"class_logits"):
        check_outputs(outputs, len(points), 2)
    with pytest.raises(ValueError, match=r"sample_index must lie"):
        check_outputs(dict(outputs, sample_index=outputs["sample_index"] + 1000), len(points), 1)
    with pytest.raises(ValueError, match=r"lack \['visibility'\]"):
        check_outputs({k: v for k, v in outputs.items() if k != "visibility"}, len(points), 1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mean_shift_agrees_with_scikit_learn(seed: int) -> None:
    # scikit-learn's MeanShift is the reference implementation of the algorithm cluster_centres vectorises.
    from sklearn.cluster import MeanShift
    from sklearn.metrics import adjusted_rand_score

    rng = np.random.default_rng(seed)
    modes = rng.random((20, 3)) * 0.5
    x = np.concatenate(
        [m + rng.normal(0, 0.006, (int(rng.integers(5, 150)), 3)) for m in modes]
        + [rng.random((80, 3)) * 0.5]
    )
    bandwidth = 0.025
    ours = cluster_centres(x, bandwidth)
    ref = MeanShift(bandwidth=bandwidth, bin_seeding=True, min_bin_freq=1, cluster_all=False).fit(x).labels_
    assert ours.max() == ref.max()
    assert np.count_nonzero(ours == -1) == pytest.approx(np.count_nonzero(ref == -1), abs=3)
    assert adjusted_rand_score(ref, ours) > 0.99
    # Modes come ordered by support: label 0 is the largest cluster.
    sizes = np.bincount(ours[ours >= 0])
    assert sizes[0] == sizes.max()


def test_mean_shift_edge_cases() -> None:
    assert cluster_centres(np.zeros((0, 3)), 0.01).shape == (0,)
    assert list(cluster_centres(np.zeros((5, 3)), 0.01)) == [0] * 5
    with pytest.raises(ValueError, match=r"\(M, 3\).*\(4, 2\)"):
        cluster_centres(np.zeros((4, 2)), 0.01)
    with pytest.raises(ValueError, match="bandwidth"):
        cluster_centres(np.zeros((4, 3)), 0.0)


def test_alternative_classes_from_the_votes_near_an_instance() -> None:
    from slprnet.pipeline.postprocess import alternative_classes
    from slprnet.pipeline.types import Instance

    specs = [ClassSpec(i, f"c{i}", parse_symmetry("none"), DIAM) for i in (1, 2, 3)]
    centre = np.array([0.0, 0.0, 0.5])
    k = 40
    logits = np.full((k, 4), -10.0)
    logits[:, 1] = np.log(0.6)  # near the instance: class 1 0.6, class 2 0.3, class 3 0.1
    logits[:, 2] = np.log(0.3)
    logits[:, 3] = np.log(0.1)
    outputs = {
        "class_logits": logits,
        "center": np.r_[np.tile(centre, (30, 1)), np.tile(centre + 1.0, (10, 1))],  # 10 votes far away
        "visibility": np.ones(k),
    }
    inst = Instance(
        class_name="c1", class_index=1, R=np.eye(3), t=centre, score=1.0, visibility=1.0, support=30
    )
    far = inst.replace(t=centre + 5.0)
    config = PostprocessConfig(alternative_class_prob=0.2)
    assert alternative_classes(outputs, [inst, far], specs, config) == [(2,), ()]
    assert alternative_classes(outputs, [inst], specs, PostprocessConfig(alternative_class_prob=0.05)) == [
        (2, 3)
    ]
    assert alternative_classes(outputs, [inst], specs, config, class_filter={1, 3}) == [()]
    assert alternative_classes(outputs, [inst], specs, PostprocessConfig(alternative_class_prob=1.0)) == [()]
    with pytest.raises(ValueError, match=r"class_logits must be \(K, 4\)"):
        alternative_classes({**outputs, "class_logits": logits[:, :3]}, [inst], specs, config)
