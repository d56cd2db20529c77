"""The segment stage's inference side and the grown segments of the clusters: which scene points an
instance gets for the rotation stage."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from slprnet.geometry.symmetry import Symmetry
from slprnet.pipeline.model_info import ModelClasses
from slprnet.pipeline.model_surface import SurfaceCache
from slprnet.pipeline.rotation_stage import grow_members
from slprnet.pipeline.segment_stage import (
    SegmentStage,
    SegmentStageInfo,
    ball_indices,
    ball_input,
)


def test_unclaimed_samples_of_the_class_join_the_nearest_instance_in_reach() -> None:
    samples = np.array(
        [
            [0.00, 0, 0],  # member of instance 0
            [0.03, 0, 0],  # free, class 1, nearest instance 0: joins it
            [0.09, 0, 0],  # free, class 1, nearest instance 1: joins it
            [0.05, 0, 0],  # free, class 2: another class, joins nobody
            [0.50, 0, 0],  # free, class 1, out of every reach
            [0.00, 0.01, 0],  # background
        ]
    )
    classes = np.array([1, 1, 1, 2, 1, 0])
    members = [np.array([0]), np.zeros(0, dtype=np.int64)]
    centres = np.array([[0.0, 0, 0], [0.1, 0, 0]])
    out = grow_members(samples, classes, members, [1, 1], centres, [0.06, 0.06])
    assert out[0].tolist() == [0, 1]
    assert out[1].tolist() == [2]
    # A member is never moved to another instance, even one whose centre is nearer.
    out = grow_members(samples, classes, [np.array([0, 2]), np.array([1])], [1, 1], centres, [0.2, 0.2])
    assert 2 in out[0] and 2 not in out[1]


def test_grow_members_names_a_bad_shape() -> None:
    with pytest.raises(ValueError, match=r"\(S, 3\)"):
        grow_members(np.zeros((4, 2)), np.zeros(4), [], [], np.zeros((0, 3)), [])
    with pytest.raises(ValueError, match="2 instances"):
        grow_members(np.zeros((4, 3)), np.zeros(4), [np.zeros(0), np.zeros(0)], [1], np.zeros((2, 3)), [1, 1])


def test_a_ball_is_centred_on_the_instance_scaled_and_looks_along_its_ray() -> None:
    rng = np.random.default_rng(0)
    centre = np.array([0.1, -0.05, 0.8])
    points = centre + rng.normal(0.0, 0.02, (300, 3))
    local, view, pick = ball_input(points, centre, 0.1, 128, np.random.default_rng(1))
    assert local.shape == (128, 3) and local.dtype == np.float32 and len(set(pick.tolist())) == 128
    np.testing.assert_allclose(local, (points[pick] - centre) / 0.1, atol=1e-6)
    np.testing.assert_allclose(view, centre / np.linalg.norm(centre), atol=1e-6)
    # Fewer points than P: drawn with replacement.
    _, _, pick = ball_input(points[:10], centre, 0.1, 64, np.random.default_rng(1))
    assert len(pick) == 64 and pick.max() < 10
    with pytest.raises(ValueError, match=r"\(B, 3\)"):
        ball_input(np.zeros((0, 3)), centre, 0.1, 8, rng)
    with pytest.raises(ValueError, match="diameter_m"):
        ball_input(points, centre, 0.0, 8, rng)
    tree = cKDTree(points)
    idx = ball_indices(tree, centre, 0.03)
    assert (np.linalg.norm(points[idx] - centre, axis=1) <= 0.03).all()
    assert (np.linalg.norm(np.delete(points, idx, axis=0) - centre, axis=1) > 0.03).all()


class _NearCentreMask:
    """A stand-in network: marks the ball points within ``reach`` diameters of the ball's centre."""

    def __init__(self, reach: float = 0.25) -> None:
        self.reach = reach
        self.calls = 0

    def __call__(self, points: np.ndarray, view: np.ndarray, classes: np.ndarray) -> np.ndarray:
        self.calls += 1
        return self.reach - np.linalg.norm(points, axis=2)


def test_segments_are_the_marked_points_of_each_ball_at_full_resolution() -> None:
    rng = np.random.default_rng(3)
    a, b = np.array([0.0, 0.0, 0.7]), np.array([0.3, 0.0, 0.7])
    scene = np.concatenate([a + rng.uniform(-0.05, 0.05, (4000, 3)), b + rng.uniform(-0.05, 0.05, (4000, 3))])
    info = SegmentStageInfo(("bunny", "gear"), ball_points=256, margin_factor=0.1)
    stage = SegmentStage(_NearCentreMask(), info, ["gear", "bunny"])
    far = np.array([2.0, 2.0, 2.0])
    out = stage.segments(scene, np.stack([a, b, far]), [1, 2, 1], [0.1, 0.1, 0.1], [0.05, 0.05, 0.05])
    for seg, centre in zip(out[:2], (a, b), strict=True):
        # Every scene point of the marked region (~260 of the 8000), not only the ~20 of the 256 drawn.
        assert seg is not None and len(seg) > 150
        # Labels carry over by nearest drawn point: the edge moves by about their spacing (~0.016).
        assert np.linalg.norm(seg - centre, axis=1).max() < 0.025 + 0.02
    assert out[2] is None  # an empty ball


def test_segment_stage_refuses_unknown_classes_and_reads_its_metadata() -> None:
    info = SegmentStageInfo(("bunny",), 256, 0.1, "1.0")
    assert SegmentStageInfo.from_metadata(info.metadata()) == info
    with pytest.raises(ValueError, match="not on \\['gear'\\]"):
        SegmentStage(_NearCentreMask(), info, ["bunny", "gear"])
    with pytest.raises(ValueError, match="lacks 'ball_points'"):
        SegmentStageInfo.from_metadata({"class_names": '["bunny"]', "margin_factor": "0.1"})
    with pytest.raises(ValueError, match="malformed"):
        SegmentStageInfo.from_metadata({"class_names": "[", "ball_points": "8", "margin_factor": "0.1"})


class _Ball:
    """A sphere part (the catalog's object protocol: a name, surface samples, a mesh)."""

    name = "ball"

    def __init__(self, radius_m: float) -> None:
        self.mesh = trimesh.creation.icosphere(subdivisions=4, radius=radius_m)

    def load_mesh(self) -> trimesh.Trimesh:
        return self.mesh

    def sample_surface_with_normals(self, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        points, faces = trimesh.sample.sample_surface_even(self.mesh, n, seed=seed)
        return np.asarray(points), np.asarray(self.mesh.face_normals[faces])


def test_a_camera_sees_a_sphere_s_near_half_whose_centroid_lies_half_a_radius_in_front() -> None:
    # The centroid of a hemispherical shell lies r/2 from the centre; from 0.6 m a camera sees slightly
    # less than the half of a 4 cm sphere, whose centroid lies a little farther in front.
    surface = SurfaceCache(2000).get(_Ball(0.04))
    depth = surface.typical_centre_depth()
    assert 0.5 * 0.04 < depth < 0.54 * 0.04
    assert surface.typical_centre_depth() == depth  # cached


def test_later_passes_cut_the_ball_around_the_centre_the_last_mask_implies() -> None:
    """A first-stage centre 0.3 diameters beside a sphere's: its ball misses the far side of what the
    camera sees; the second pass is cut around the marked points' centroid moved back by the depth of the
    centre behind the visible side, and takes in more of the part; a ball the last mask moved by less than
    0.02 diameters is not cut again."""
    from slprnet.pipeline.config import PostprocessConfig
    from slprnet.pipeline.postprocess import ClassSpec
    from slprnet.pipeline.refine import SceneCloud
    from slprnet.pipeline.segments import Segmenter
    from slprnet.pipeline.types import Instance

    radius, diameter = 0.04, 0.08
    part = _Ball(radius)
    centre = np.array([0.0, 0.0, 0.7])
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(20000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    seen = centre + radius * directions[directions[:, 2] < 0]  # the near half, facing the camera
    info = SegmentStageInfo(("ball",), ball_points=256, margin_factor=0.1)
    # Every ball point is marked: what a ball takes in is what the pass's centre decides.
    network = _NearCentreMask(reach=1.0)
    stage = SegmentStage(network, info, ["ball"])
    instance = Instance(
        class_name="ball",
        class_index=1,
        R=np.eye(3),
        t=centre + np.array([0.3 * diameter, 0.0, 0.0]),
        score=1.0,
        visibility=1.0,
        support=10,
    )
    classes = [ClassSpec(index=1, name="ball", symmetry=Symmetry.none(), diameter_m=diameter)]
    covered, calls = [], []
    for passes in (1, 2, 8):
        model = ModelClasses(tuple(classes), {"ball": part}, SurfaceCache(2000))
        segmenter = Segmenter(model, PostprocessConfig(segment_passes=passes), stage)
        network.calls = 0
        (out,) = segmenter.learned(SceneCloud(seen), [instance])
        np.testing.assert_array_equal(out.t, instance.t)  # the instance keeps its centre
        assert out.segment is not None
        covered.append(len(out.segment) / len(seen))
        calls.append(network.calls)
    # Each pass moves the ball part of the way (a mask holds only what its ball held), until it holds all.
    assert covered[0] < 0.55 and covered[0] + 0.04 < covered[1] < covered[2] - 0.3 and covered[2] > 0.99
    assert calls == [1, 2, 8]
    # Around the right centre the first mask implies that centre: no second ball is cut.
    network.calls = 0
    segmenter.learned(SceneCloud(seen), [instance.replace(t=centre)])
    assert network.calls == 1
    with pytest.raises(ValueError, match="segment_passes must be >= 1, got 0"):
        PostprocessConfig(segment_passes=0)
