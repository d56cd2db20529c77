"""Unit checks of the scene building blocks: camera, bin, noise, labels, seeds, Siléane depth encoding."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from slprnet.scenes.camera import KINECT_V2_DEPTH, CameraIntrinsics, backproject, look_down_pose, project
from slprnet.scenes.container import BinSpec
from slprnet.scenes.labels import label_cloud, visibility_from_instances
from slprnet.scenes.noise import NoiseConfig, apply_depth_noise, axial_sigma, depth_edges
from slprnet.scenes.render import DepthRenderer
from slprnet.scenes.scene_object import SceneObject, load_scene_objects
from slprnet.scenes.shard import SCENE_SEED_STRIDE, scene_seed, split_seed
from slprnet.scenes.sileane import NO_DATA, decode_depth, encode_depth

SMALL = CameraIntrinsics(width=64, height=48, fx=50.0, fy=52.0, cx=31.5, cy=23.5)


def test_backproject_inverts_projection() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 1.5, size=(SMALL.height, SMALL.width))
    depth[3, 7] = 0.0  # no data
    points, pixel = backproject(depth, SMALL)
    assert len(points) == SMALL.width * SMALL.height - 1
    assert 3 * SMALL.width + 7 not in set(pixel.tolist())
    uv = project(points, SMALL)
    v, u = np.divmod(pixel, SMALL.width)
    np.testing.assert_allclose(uv, np.stack([u, v], axis=1), atol=1e-9)
    np.testing.assert_allclose(points[:, 2], depth.reshape(-1)[pixel])


def test_look_down_pose_is_a_right_handed_camera_above_the_floor() -> None:
    T = look_down_pose(1.1)
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], [0.0, 0.0, -1.0])  # optical axis looks down
    # The floor centre is straight ahead at 1.1 m: it projects onto the principal point.
    p_cam = np.linalg.inv(T) @ np.array([0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(p_cam[:3], [0.0, 0.0, 1.1], atol=1e-12)


def test_renderer_depth_is_z_of_the_floor_and_walls_are_background() -> None:
    bin_spec = BinSpec(0.6, 0.6, 0.3)
    renderer = DepthRenderer(KINECT_V2_DEPTH, look_down_pose(1.1), bin_spec)
    frame = renderer.render([], np.zeros((0, 4, 4)))
    centre = frame.depth[212, 256]
    assert centre == pytest.approx(1.1, abs=1e-5)  # floor top at z=0, camera 1.1 m above
    assert np.all(frame.instance == -1)
    # Every floor pixel reads the same z (depth is z, not range along the ray).
    floor = np.isclose(frame.depth, 1.1, atol=1e-5)
    assert floor.sum() > 30000
    # Outside the bin's image nothing is hit.
    assert frame.depth[0, 0] == 0.0


def test_renderer_labels_and_alone_pixels_of_a_box() -> None:
    bin_spec = BinSpec(0.6, 0.6, 0.3)
    T_wc = look_down_pose(1.1)
    renderer = DepthRenderer(KINECT_V2_DEPTH, T_wc, bin_spec, max_part_diameter_m=0.2)
    box = trimesh.creation.box((0.1, 0.1, 0.05))
    T_co = np.eye(4)
    T_co[:3, 3] = [0.0, 0.0, 1.0]  # box centre 1.0 m in front of the camera
    frame = renderer.render([(box.vertices, box.faces)], T_co[None])
    px = int(np.count_nonzero(frame.instance == 0))
    # Its top face at z = 0.975 covers (0.1 * 365 / 0.975)^2 pixels.
    assert px == pytest.approx((0.1 * 365.0 / 0.975) ** 2, rel=0.06)
    assert np.allclose(frame.depth[frame.instance == 0], 0.975, atol=1e-5)
    alone = renderer.alone_pixels([(box.vertices, box.faces)], T_co[None])
    assert alone.tolist() == [px]  # nothing occludes it


def test_bin_slabs_enclose_the_cavity() -> None:
    b = BinSpec(0.4, 0.3, 0.2, wall=0.01)
    mesh = b.mesh()
    lo, hi = mesh.bounds
    np.testing.assert_allclose(lo, [-0.21, -0.16, -0.01])
    np.testing.assert_allclose(hi, [0.21, 0.16, 0.2])
    inside = b.inside(np.array([[0.0, 0.0, 0.1], [0.21, 0.0, 0.1], [0.0, 0.0, -0.02]]))
    assert inside.tolist() == [True, False, False]
    assert BinSpec.from_string("0.6,0.6,0.3") == BinSpec(0.6, 0.6, 0.3)
    with pytest.raises(ValueError, match="three numbers"):
        BinSpec.from_string("0.6,0.6")
    with pytest.raises(ValueError, match="positive"):
        BinSpec(0.6, -0.6, 0.3)


def test_noise_model_sigma_edges_and_dropout() -> None:
    cfg = NoiseConfig()
    assert axial_sigma(0.4, cfg) == pytest.approx(0.0012)
    assert axial_sigma(1.4, cfg) == pytest.approx(0.0012 + 0.0019)
    depth = np.full((100, 100), 1.0)
    depth[40:60, 40:60] = 0.8  # a step of 20 cm
    edges = depth_edges(depth, 0.01)
    assert edges[40, 50] and edges[39, 50] and not edges[50, 50] and not edges[20, 20]
    assert edges[0, 50]  # image border next to "nothing"
    rng = np.random.default_rng(1)
    noisy = apply_depth_noise(depth, rng, NoiseConfig(edge_dropout=1.0, pixel_dropout=0.1))
    assert np.all(noisy[edges] == 0.0)
    kept = noisy[~edges] > 0
    assert kept.mean() == pytest.approx(0.9, abs=0.02)
    flat = noisy[20:30, 5:95][noisy[20:30, 5:95] > 0] - 1.0
    assert flat.std() == pytest.approx(float(axial_sigma(1.0, cfg)), rel=0.1)


def test_visibility_is_count_over_max_count() -> None:
    ids = np.array([-1, 0, 0, 0, 1, 2, 2, -1])
    vis = visibility_from_instances(ids, 4)
    np.testing.assert_allclose(vis, [0, 1, 1, 1, 1 / 3, 2 / 3, 2 / 3, 0])


def test_label_cloud_resamples_without_replacement_when_it_can() -> None:
    depth = np.zeros((SMALL.height, SMALL.width))
    inst = np.full(depth.shape, -1, dtype=np.int32)
    depth[:20, :] = 1.0
    inst[:10, :] = 0
    inst[10:12, :] = 1
    rng = np.random.default_rng(2)
    cloud = label_cloud(depth, inst, np.array([2, 1]), SMALL, 500, rng)
    assert not cloud.with_replacement and cloud.n_valid_pixels == 20 * SMALL.width
    assert len(set(cloud.pixel_index.tolist())) == 500
    np.testing.assert_array_equal(cloud.instance_id, inst.reshape(-1)[cloud.pixel_index])
    np.testing.assert_array_equal(cloud.class_id[cloud.instance_id == 0], 2)
    np.testing.assert_array_equal(cloud.class_id[cloud.instance_id == -1], 0)
    more = label_cloud(depth, inst, np.array([2, 1]), SMALL, 5000, rng)
    assert more.with_replacement and len(more.points) == 5000
    with pytest.raises(ValueError, match="no valid pixel"):
        label_cloud(np.zeros_like(depth), inst, np.array([1, 1]), SMALL, 10, rng)


def test_split_seeds_never_share_a_scene_seed() -> None:
    seeds = {(b, s): split_seed(b, s) for b in range(50) for s in ("train", "val", "test")}
    assert len(set(seeds.values())) == len(seeds)
    assert scene_seed(3, SCENE_SEED_STRIDE - 1) < scene_seed(4, 0)
    with pytest.raises(ValueError, match="split"):
        split_seed(0, "dev")
    with pytest.raises(ValueError):
        split_seed(-1, "train")


def test_sileane_depth_encoding_round_trip() -> None:
    rng = np.random.default_rng(3)
    z = rng.uniform(0.5, 1.2, size=(20, 30))
    z[0, 0] = 0.0
    v = encode_depth(z, 0.4, 1.3)
    assert v[0, 0] == NO_DATA and v.dtype == np.uint16 and v[v != NO_DATA].max() < NO_DATA
    back = decode_depth(v, 0.4, 1.3)
    assert back[0, 0] == 0.0
    step = 0.9 / 65535
    assert np.abs(back - z)[z > 0].max() <= step / 2 + 1e-7
    with pytest.raises(ValueError, match="outside"):
        encode_depth(np.array([[2.0]]), 0.4, 1.3)


def test_scene_object_rejects_flat_meshes_and_names_unknown_objects() -> None:
    flat = trimesh.Trimesh(
        vertices=np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.1, 0.1, 0]]),
        faces=np.array([[0, 1, 2], [1, 3, 2]]),
    )
    with pytest.raises(ValueError, match=r"flat|hull"):
        SceneObject.from_mesh("sheet", flat)
    with pytest.raises(KeyError, match=r"known: .*bunny"):
        load_scene_objects(["bunny", "no_such_part"])
    obj = load_scene_objects(["gear"])[0]
    assert obj.symmetry.kind == "finite" and obj.Lambda is not None
    assert len(obj.hull_vertices) <= 96
    assert obj.spawn_radius_m >= obj.diameter_m / 2 - 1e-9


def test_interior_roi_crops_the_bin_away_and_keeps_its_cavity() -> None:
    bin_spec = BinSpec(0.6, 0.6, 0.3)
    T_wc = look_down_pose(1.1)
    roi = bin_spec.interior_roi(T_wc, wall_margin=0.002, floor_margin=0.004)
    np.testing.assert_allclose(roi, [[-0.298, -0.298, 0.5], [0.298, 0.298, 1.096]], atol=1e-12)
    frame = DepthRenderer(KINECT_V2_DEPTH, T_wc, bin_spec).render([], np.zeros((0, 4, 4)))
    cloud, _ = backproject(frame.depth, KINECT_V2_DEPTH)
    assert len(cloud) > 30000  # floor and walls
    kept = np.all((cloud >= roi[0]) & (cloud <= roi[1]), axis=1)
    assert kept.sum() == 0
    # A point 5 cm above the floor near a corner of the cavity stays.
    world = np.array([0.29, -0.29, 0.05, 1.0])
    cam = (np.linalg.inv(T_wc) @ world)[:3]
    assert np.all((cam >= roi[0]) & (cam <= roi[1]))
    tilted = T_wc.copy()
    tilted[:3, :3] = tilted[:3, :3] @ np.array(
        [[1, 0, 0], [0, np.cos(0.2), -np.sin(0.2)], [0, np.sin(0.2), np.cos(0.2)]]
    )
    with pytest.raises(ValueError, match="not axis-aligned"):
        bin_spec.interior_roi(tilted)
    with pytest.raises(ValueError, match=r"leaves no cavity"):
        bin_spec.interior_roi(T_wc, wall_margin=0.4)
