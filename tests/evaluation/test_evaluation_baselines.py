"""The classical baselines find parts in small ray-cast bins, and their building blocks behave."""

from __future__ import annotations

import json

import numpy as np
import pytest

from slprnet.evaluation.baselines import make_detector
from slprnet.evaluation.baselines.bin_removal import BinRemovalConfig, remove_bin
from slprnet.evaluation.baselines.clouds import scene_points
from slprnet.evaluation.baselines.common import Deadline, suppress_overlaps
from slprnet.evaluation.baselines.fpfh import FpfhConfig, FpfhDetector
from slprnet.evaluation.baselines.ppf import PpfConfig, PpfDetector
from slprnet.evaluation.runner import Detection
from slprnet.geometry.pose_distance import pose_distance
from slprnet.geometry.rotations import random_rotations
from slprnet.geometry.transforms import invert_transform
from slprnet.objects.catalog import ObjectSpec, load_catalog
from slprnet.scenes.camera import CameraIntrinsics, look_down_pose
from slprnet.scenes.container import BinSpec
from slprnet.scenes.render import DepthRenderer
from slprnet.scenes.shard import Scene

# A small camera 0.6 m above the floor: ~2 mm per pixel there, a 10 cm part covers ~2000 pixels.
CAMERA = CameraIntrinsics(width=320, height=240, fx=300.0, fy=300.0, cx=159.5, cy=119.5)
HEIGHT_M = 0.6
BIN = BinSpec(0.3, 0.3, 0.12)
DEPTH_SCALE = 1e-4


@pytest.fixture(scope="module")
def catalog():
    return load_catalog(include_user=False)


def _resting_pose(spec: ObjectSpec, R_world: np.ndarray, xy: tuple[float, float]) -> np.ndarray:
    """T_world_object of ``spec`` turned by ``R_world`` and lowered onto the floor (z = 0) at ``xy``."""
    v = np.asarray(spec.load_mesh().vertices) @ R_world.T
    T = np.eye(4)
    T[:3, :3] = R_world
    T[:3, 3] = [xy[0], xy[1], -v[:, 2].min() + 1e-4]
    return T


def render_scene(parts: list[tuple[ObjectSpec, np.ndarray]]) -> Scene:
    """A Scene record of the bin holding ``parts`` (spec, T_world_object): depth, camera and poses; the
    point/label arrays the baselines do not read are left empty."""
    T_wc = look_down_pose(HEIGHT_M)
    T_cw = invert_transform(T_wc)
    T_co = np.stack([T_cw @ T for _, T in parts])
    meshes = [(np.asarray(s.load_mesh().vertices), np.asarray(s.load_mesh().faces)) for s, _ in parts]
    renderer = DepthRenderer(CAMERA, T_wc, BIN, max_part_diameter_m=0.15, nthreads=1)
    frame = renderer.render(meshes, T_co)
    units = np.rint(frame.depth / DEPTH_SCALE).astype(np.uint16)
    M = len(parts)
    return Scene(
        points=np.zeros((0, 3), np.float32),
        class_id=np.zeros(0, np.int16),
        instance_id=np.zeros(0, np.int32),
        visibility=np.zeros(0, np.float32),
        inst_class=np.ones(M, np.int16),
        inst_R=T_co[:, :3, :3].copy(),
        inst_t=T_co[:, :3, 3].copy(),
        inst_occlusion=np.zeros(M, np.float32),
        inst_visible_points=np.zeros(M, np.int32),
        inst_visible_pixels=np.zeros(M, np.int32),
        inst_total_pixels=np.zeros(M, np.int32),
        depth=units,
        instance_image=frame.instance.astype(np.int16),
        depth_scale=DEPTH_SCALE,
        intrinsics=CAMERA.vector,
        image_size=CAMERA.image_size,
        T_world_camera=T_wc,
        pixel_index=np.zeros(0, np.int32),
        info={},
    )


def _errors(spec: ObjectSpec, dets: list[Detection], scene: Scene, m: int) -> float:
    """Smallest pose distance (x diameter) of a detection to instance ``m``."""
    return (
        min(
            pose_distance(d.R, d.t, scene.inst_R[m], scene.inst_t[m], spec.Lambda, spec.symmetry)
            for d in dets
        )
        / spec.diameter_m
    )


@pytest.fixture(scope="module")
def bunny_scene(catalog) -> tuple[ObjectSpec, Scene]:
    bunny = catalog.get("bunny")
    R = random_rotations(1, np.random.default_rng(3))[0]
    return bunny, render_scene([(bunny, _resting_pose(bunny, R, (0.03, -0.02)))])


def test_bin_removal_keeps_the_part_and_drops_floor_and_walls(bunny_scene) -> None:
    _, scene = bunny_scene
    pts = scene_points(scene)
    on_part = (scene.instance_image >= 0)[scene.depth > 0]
    keep, planes = remove_bin(pts, 0.1, BinRemovalConfig())
    assert len(planes) >= 3  # floor and the walls in view
    assert np.mean(keep[on_part]) > 0.95
    assert np.sum(keep & ~on_part) < 0.01 * np.sum(~on_part)


def test_fpfh_finds_a_part_on_the_floor(bunny_scene) -> None:
    bunny, scene = bunny_scene
    detector = FpfhDetector()
    dets = detector.detect(scene, ["bunny"])
    assert dets, "no detection"
    best = max(dets, key=lambda d: d.score)
    assert _errors(bunny, [best], scene, 0) < 0.1
    assert 0.5 < best.score <= 1.0  # ICP fitness
    assert detector.describe()["stats"]["scenes"] == 1


def test_ppf_finds_a_part_on_the_floor(bunny_scene) -> None:
    bunny, scene = bunny_scene
    detector = PpfDetector(PpfConfig(sampling_factor=0.06, max_refined=10))
    dets = detector.detect(scene, ["bunny"])
    assert dets, "no detection"
    best = max(dets, key=lambda d: d.score)
    assert _errors(bunny, [best], scene, 0) < 0.1
    assert np.linalg.det(best.R) == pytest.approx(1.0, abs=1e-9)


def test_fpfh_tells_parts_of_a_mixed_bin_apart(catalog) -> None:
    rng = np.random.default_rng(5)
    parts = [
        (catalog.get(name), _resting_pose(catalog.get(name), random_rotations(1, rng)[0], xy))
        for name, xy in (("bunny", (-0.07, -0.06)), ("duck", (0.07, -0.05)))
    ]
    scene = render_scene(parts)
    dets = FpfhDetector().detect(scene, ["bunny", "duck", "candlestick"])
    for m, (spec, _) in enumerate(parts):
        near = [d for d in dets if np.linalg.norm(d.t - scene.inst_t[m]) < 0.5 * spec.diameter_m]
        # One detection per part, of the right class, within the protocol's threshold.
        assert [d.class_name for d in near] == [spec.name]
        assert _errors(spec, near, scene, m) < 0.1


def test_overlapping_detections_keep_the_better_one(catalog, bunny_scene) -> None:
    bunny, scene = bunny_scene
    duck = catalog.get("duck")
    detector = FpfhDetector()
    pts = scene_points(scene)
    keep, _ = remove_bin(pts, 0.1)
    R, t = scene.inst_R[0], scene.inst_t[0]
    right = detector.candidate(bunny, R, t, 0.9)
    # Another class on the same part, and a near-copy 1 cm off (beyond the pose de-duplication).
    wrong_class = detector.candidate(duck, R, t, 0.7)
    copy = detector.candidate(bunny, R, t + np.array([0.01, 0.0, 0.0]), 0.5)
    elsewhere = detector.candidate(bunny, R, t + np.array([0.2, 0.0, 0.0]), 0.4)  # explains nothing
    kept = suppress_overlaps([wrong_class, copy, right, elsewhere], pts[keep])
    assert [c.fitness for c in kept] == [0.9, 0.4]
    # The better fitness wins whatever the class.
    worse_right = detector.candidate(bunny, R, t, 0.6)
    assert [c.detection.class_name for c in suppress_overlaps([worse_right, wrong_class], pts[keep])] == [
        "duck"
    ]


def test_time_cap_is_counted(bunny_scene) -> None:
    _, scene = bunny_scene
    detector = FpfhDetector(FpfhConfig(time_budget_s=1e-6))
    assert detector.detect(scene, ["bunny"]) == []
    stats = detector.describe()["stats"]
    assert stats["scenes"] == 1 and stats["capped_scenes"] == 1
    assert json.loads(json.dumps(detector.describe()))["parameters"]["time_budget_s"] == 1e-6


def test_deadline_shares_what_is_left() -> None:
    assert Deadline(None).share(3).seconds is None
    share = Deadline(9.0).share(3).seconds
    assert share is not None and 2.9 < share <= 3.0


def test_make_detector() -> None:
    assert make_detector("fpfh").name == "fpfh"
    assert make_detector("ppf", icp=False).name == "ppf (no ICP)"
    with pytest.raises(ValueError, match="unknown baseline 'sift'"):
        make_detector("sift")
