"""ICP refinement on ray-cast views of catalog objects lying on a floor.

Started 1 cm / 5° off, matching the visible side of the model reaches well under 1 mm / 1°; matching the
whole model surface stays millimetres off or is rejected (the measurement over the whole catalog is in
the docstring of slprnet/pipeline/refine.py).
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import render

from slprnet.geometry.rotations import axis_angle_to_matrix, geodesic_angle
from slprnet.geometry.symmetry import Symmetry, rotation_error_deg
from slprnet.pipeline.config import IcpConfig
from slprnet.pipeline.model_surface import SurfaceCache, camera_facing
from slprnet.pipeline.refine import SceneCloud, point_cloud, refine_pose, scene_target


def perturb(R, t, deg, metres, seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return axis_angle_to_matrix(axis * np.deg2rad(deg)) @ R, t + metres * direction


@pytest.fixture(scope="module")
def view(bunny):
    R = axis_angle_to_matrix(np.array([0.4, -0.9, 0.3]))
    t = np.array([0.02, -0.01, 0.6])
    far = (np.asarray(bunny.load_mesh().vertices) @ R.T + t)[:, 2].max()
    frame = render([(bunny, R, t)], floor_z=far + 0.001)
    surface = SurfaceCache(2000).get(bunny)
    return R, t, SceneCloud(frame.points), surface, frame


def errors(R, t, R_true, t_true):
    return float(np.linalg.norm(t - t_true)), float(np.rad2deg(geodesic_angle(R, R_true)))


@pytest.mark.parametrize("source_normals", [False, True], ids=["estimated_normals", "mesh_normals"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_icp_from_1cm_5deg_reaches_1mm_1deg(view, bunny, seed: int, source_normals: bool) -> None:
    R_true, t_true, scene, surface, _ = view
    R0, t0 = perturb(R_true, t_true, 5.0, 0.01, seed)
    config = IcpConfig(source_normals=source_normals)
    R, t, ref = refine_pose(scene, R0, t0, surface, bunny.diameter_m, Symmetry.none(), config)
    dt, dr = errors(R, t, R_true, t_true)
    assert ref.converged and ref.method == "icp_generalized"
    assert dt < 1e-3 and dr < 1.0, (dt, dr)
    assert ref.fitness is not None and ref.fitness > 0.8
    # Point-to-point RMS to the nearest scene point: half the ~2.3 mm pixel footprint at 0.6 m, not error.
    assert ref.inlier_rmse_m is not None and ref.inlier_rmse_m < 2.5e-3


@pytest.mark.parametrize("name", ["bracket", "brick"])
def test_whole_surface_is_biased_camera_facing_is_not(catalog, name: str) -> None:
    obj = catalog.get(name)
    surface = SurfaceCache(2000).get(obj)
    rng = np.random.default_rng(0)
    visible, whole = [], []
    for trial in range(3):
        R_true = axis_angle_to_matrix(rng.normal(size=3))
        t_true = np.array([0.02, -0.01, 0.6])
        far = (np.asarray(obj.load_mesh().vertices) @ R_true.T + t_true)[:, 2].max()
        scene = SceneCloud(render([(obj, R_true, t_true)], floor_z=far + 0.001).points)
        R0, t0 = perturb(R_true, t_true, 5.0, 0.01, trial)
        for out, only_visible in ((visible, True), (whole, False)):
            R, t, _ = refine_pose(
                scene, R0, t0, surface, obj.diameter_m, obj.symmetry, IcpConfig(), visible_only=only_visible
            )
            out.append((np.linalg.norm(t - t_true), rotation_error_deg(R, R_true, obj.symmetry)))
    v, w = np.array(visible), np.array(whole)
    assert np.all(v[:, 0] < 1e-3) and np.all(v[:, 1] < 1.0), v
    # Matching the whole surface leaves millimetres / degrees of error (or is rejected and keeps the
    # 1 cm / 5 degree start): its mean error is several times that of the camera-facing side.
    assert w[:, 0].mean() > 2e-3 and w[:, 0].mean() > 5 * v[:, 0].mean(), (v, w)


def test_camera_facing_half_of_the_model(view) -> None:
    R_true, t_true, _, surface, _ = view
    facing = camera_facing(surface, R_true, t_true)
    assert 0.3 < facing.mean() < 0.7
    # Facing points are, on average, nearer to the camera than the rest.
    depth = (surface.points @ R_true.T + t_true)[:, 2]
    assert depth[facing].mean() < depth[~facing].mean()


def test_divergence_keeps_network_pose(view, bunny) -> None:
    R_true, t_true, scene, surface, _ = view
    # Started beside the object on the floor, ICP cannot explain the model: the network pose is kept.
    R0, t0 = R_true, t_true + np.array([0.12, 0.0, 0.0])
    R, t, ref = refine_pose(scene, R0, t0, surface, bunny.diameter_m, Symmetry.none(), IcpConfig())
    assert not ref.converged
    np.testing.assert_array_equal(R, R0)
    np.testing.assert_array_equal(t, t0)
    # Nothing to match at all: far from every scene point.
    R, t, ref = refine_pose(
        scene, R0, t0 + np.array([0, 0, -0.3]), surface, bunny.diameter_m, Symmetry.none(), IcpConfig()
    )
    assert not ref.converged and ref.fitness == 0.0
    np.testing.assert_array_equal(t, t0 + np.array([0, 0, -0.3]))


def test_move_limit_rejects_large_jumps(view, bunny) -> None:
    R_true, t_true, scene, surface, _ = view
    R0, t0 = perturb(R_true, t_true, 5.0, 0.01, 1)
    strict = IcpConfig(max_translation_factor=0.001)  # 0.1 mm for a 10 cm part: any real correction
    _, t, ref = refine_pose(scene, R0, t0, surface, bunny.diameter_m, Symmetry.none(), strict)
    assert not ref.converged
    np.testing.assert_array_equal(t, t0)
    # The reported fitness is that of the returned (network) pose, worse than the refined one's.
    _, _, good = refine_pose(scene, R0, t0, surface, bunny.diameter_m, Symmetry.none(), IcpConfig())
    assert ref.fitness is not None and good.fitness is not None and ref.fitness < good.fitness


def test_convergence_tolerance_stops_the_stages_early(view, bunny) -> None:
    R_true, t_true, scene, surface, _ = view
    R0, t0 = perturb(R_true, t_true, 5.0, 0.01, 2)
    # A tolerance of half the fitness and 0.5 m of RMSE stops a stage after its first iteration. One
    # fine stage (0.05 diameters) takes one generalized-ICP step from 1 cm / 5 degrees off and is left
    # millimetres short; run to Open3D's own 1e-6 it settles to a fraction of a millimetre.
    poses = {}
    for tolerance in (0.5, 1e-6):
        config = IcpConfig(
            convergence_tolerance=tolerance, distance_factors=(0.05,), min_fitness=0.0, max_rotation_deg=180.0
        )
        R, t, _ = refine_pose(scene, R0, t0, surface, bunny.diameter_m, Symmetry.none(), config)
        poses[tolerance] = errors(R, t, R_true, t_true)
    assert poses[1e-6][0] < 1e-3 and poses[1e-6][1] < 1.0, poses
    assert poses[0.5][0] > 2e-3 and poses[0.5][0] > 5 * poses[1e-6][0], poses
    for bad in (-1e-3, 1.0):
        with pytest.raises(ValueError, match="convergence_tolerance and search_convergence_tolerance"):
            IcpConfig(convergence_tolerance=bad)
        with pytest.raises(ValueError, match=r"must lie in \[0, 1\)"):
            IcpConfig(search_convergence_tolerance=bad)


def test_point_cloud_carries_normals_of_the_points_shape() -> None:
    points = np.random.default_rng(0).random((5, 3))
    normals = np.tile([0.0, 0.0, 1.0], (5, 1))
    pcd = point_cloud(points, normals)
    np.testing.assert_allclose(np.asarray(pcd.points), points)
    np.testing.assert_allclose(np.asarray(pcd.normals), normals)
    assert not point_cloud(points).has_normals()
    with pytest.raises(ValueError, match=r"normals must have the shape of points \(5, 3\), got \(4, 3\)"):
        point_cloud(points, normals[:4])


def test_the_search_target_is_thinned_alike_with_or_without_normals(view) -> None:
    *_, frame = view
    config = IcpConfig()
    with_normals = scene_target(frame.points, 0.1, 0.1, config)
    bare = scene_target(frame.points, 0.1, 0.1, config, normals=False)
    assert with_normals.has_normals() and not bare.has_normals()
    np.testing.assert_array_equal(np.asarray(bare.points), np.asarray(with_normals.points))
    assert len(bare.points) < len(frame.points)
