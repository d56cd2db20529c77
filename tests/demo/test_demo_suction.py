"""The suction tool: when its cup seals, when a held part tears off, grasps from the mesh, and the
episode's recovery when no part can be taken.

The seal and the hold are pure functions of geometry and load (checked on meshes built here); the
episodes run the real planner and the physics simulation with the simulation's poses (the pose service
is not involved: ``test_demo_episode.py`` runs the real chain).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from slprnet.demo.suction import SuctionCup, hold_margin, mesh_caster, seal_on
from slprnet.demo.suction_grasps import suction_candidates, suction_sites, tcp_frame
from slprnet.geometry.rotations import random_rotations

CUP = SuctionCup()


def _down(z: float, x: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = tcp_frame([0.0, 0.0, -1.0])
    T[:3, 3] = [x, 0.0, z]
    return T


def _seal(mesh: trimesh.Trimesh, T_tcp: np.ndarray):
    return seal_on(mesh_caster(mesh.vertices, mesh.faces, np.eye(4)), T_tcp, CUP)


def test_a_flat_face_seals() -> None:
    box = trimesh.creation.box([0.06, 0.04, 0.025])
    seal = _seal(box, _down(0.0125))
    assert seal.ok, seal.reason
    assert seal.tilt_deg == pytest.approx(0.0, abs=0.5)
    assert np.allclose(seal.normal, [0.0, 0.0, 1.0], atol=1e-3)


def test_a_too_curved_patch_does_not_seal() -> None:
    # The lip's circle sits 5 mm below the top of a 12 mm ball: more than the bellows' stroke.
    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.012)
    seal = _seal(ball, _down(0.012))
    assert not seal.ok and "curved" in seal.reason
    # A thin rod across the cup: the footprint hangs off both sides.
    rod = trimesh.creation.cylinder(radius=0.006, height=0.1)
    rod.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    assert not _seal(rod, _down(0.006)).ok
    # The same curvature on a large ball is within the bellows' compliance.
    big = trimesh.creation.icosphere(subdivisions=4, radius=0.06)
    assert _seal(big, _down(0.06)).ok


def test_a_lip_folded_round_a_rod_does_not_seal() -> None:
    # A rod a little wider than the cup: its curve under the lip is within the bellows' stroke, but the
    # lip would meet the surface steeper than it can fold.
    radius = 1.55 * CUP.radius_m
    rod = trimesh.creation.cylinder(radius=radius, height=0.1, sections=128)
    rod.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    sag = radius - np.sqrt(radius**2 - CUP.radius_m**2)
    assert sag < CUP.compliance_m
    seal = _seal(rod, _down(radius))
    assert not seal.ok and "under the lip" in seal.reason, seal.reason
    # A rod of twice the cup's diameter in radius seals.
    wide = trimesh.creation.cylinder(radius=4 * CUP.radius_m, height=0.1, sections=128)
    wide.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    assert _seal(wide, _down(4 * CUP.radius_m)).ok


def test_an_edge_or_a_tilt_breaks_the_seal() -> None:
    box = trimesh.creation.box([0.06, 0.04, 0.025])
    edge = _seal(box, _down(0.0125, x=0.026))  # the lip hangs over the face's end
    assert not edge.ok and "footprint" in edge.reason
    tilted = _down(0.0125)
    turn = trimesh.transformations.rotation_matrix(np.radians(35), [1, 0, 0])[:3, :3]
    tilted[:3, :3] = tilted[:3, :3] @ turn
    seal = _seal(box, tilted)
    assert not seal.ok and "tilted" in seal.reason


def test_an_overweight_offset_tears_the_part_off() -> None:
    lip = _down(0.0)
    # A light part hanging right under the cup holds, through a transfer's acceleration too.
    assert hold_margin(CUP, 0.05, lip, [0.0, 0.0, -0.01], [0.0, 0.0, 3.0]) > 0.5
    # With its centre 4 cm to the side it holds; six times the mass peels the lip (the moment leaves the
    # lip's kern).
    assert hold_margin(CUP, 0.05, lip, [0.04, 0.0, -0.01]) > 0.0
    assert hold_margin(CUP, 0.3, lip, [0.04, 0.0, -0.01]) <= 0.0
    # More than the vacuum force pulls it straight off.
    assert hold_margin(CUP, 1.1 * CUP.force_n / 9.81, lip, [0.0, 0.0, -0.01]) <= 0.0
    # Acceleration matters: what holds at rest tears off when swung sideways.
    at_rest = hold_margin(CUP, 0.2, lip, [0.0, 0.0, -0.03])
    swung = hold_margin(CUP, 0.2, lip, [0.0, 0.0, -0.03], [12.0, 0.0, 0.0])
    assert at_rest > 0.0 >= swung


def test_sites_are_the_same_whichever_symmetric_pose_is_reported() -> None:
    from slprnet.objects.catalog import load_catalog

    spec = load_catalog(include_user=False).get("brick")
    mesh = spec.load_mesh()
    sites = suction_sites(mesh.vertices, mesh.faces, spec.symmetry, CUP)
    assert len(sites) > 10
    T = np.eye(4)
    T[:3, :3] = random_rotations(1, np.random.default_rng(3))[0]
    Tg = T.copy()
    Tg[:3, :3] = T[:3, :3] @ spec.symmetry.group[1]

    def points(T_obj: np.ndarray) -> np.ndarray:
        cands = suction_candidates(sites, T_obj, CUP, 0.05, min_top_down=0.0, min_hold_margin=-1e9)
        return np.array([c.T_world_tcp[:3, 3] for c in cands])

    a, b = points(T), points(Tg)
    assert len(a) > 0 and len(b) > 0
    # Every site seen from one pose has a twin from the other, most exactly, all within the sites'
    # spacing (thinning the expanded set keeps one of two neighbours, not always the same one).
    d = np.linalg.norm(a[:, None] - b[None], axis=2)
    for nearest in (d.min(axis=1), d.min(axis=0)):
        assert np.median(nearest) < 1e-6 and nearest.max() < 0.0065


def test_sites_that_tolerate_a_pose_error_keep_the_lip_off_the_edges() -> None:
    """A site must seal with the lip a pose's error off it: on a 40 x 25 mm face the 16 mm cup then keeps
    its centre that much further from the face's edges."""
    from slprnet.geometry.symmetry import parse_symmetry

    box = trimesh.creation.box([0.06, 0.04, 0.025])
    none = parse_symmetry("none")
    exact = suction_sites(box.vertices, box.faces, none, CUP)
    tolerant = suction_sites(box.vertices, box.faces, none, CUP, tolerance_m=0.003)
    assert 0 < len(tolerant) < len(exact)
    on_top = tolerant.points[tolerant.normals[:, 2] > 0.99]
    assert len(on_top) > 0
    # Within the 60 x 40 top face, the centre stays radius + tolerance (11 mm) from every edge.
    assert np.all(np.abs(on_top[:, 0]) <= 0.03 - 0.011 + 1e-6)
    assert np.all(np.abs(on_top[:, 1]) <= 0.02 - 0.011 + 1e-6)


def test_the_gear_has_no_site_that_tolerates_the_planners_pose_error() -> None:
    """The 16 mm lip fits the gear's face between its bore and its teeth only where it is exactly: with
    the planner's tolerance for a pose's error no site is left (gears go to another tool), with none
    there are some."""
    from slprnet.demo.pick_types import PickerConfig
    from slprnet.objects.catalog import load_catalog

    spec = load_catalog(include_user=False).get("gear")
    mesh = spec.load_mesh()
    tolerance = PickerConfig().suction_site_tolerance_m
    assert len(suction_sites(mesh.vertices, mesh.faces, spec.symmetry, CUP, n_samples=600)) > 0
    tolerant = suction_sites(
        mesh.vertices, mesh.faces, spec.symmetry, CUP, n_samples=600, tolerance_m=tolerance
    )
    assert len(tolerant) == 0


def test_user_meshes_get_sites_and_a_ball_gets_none() -> None:
    plate = trimesh.creation.box([0.05, 0.05, 0.004])
    from slprnet.geometry.symmetry import parse_symmetry

    none = parse_symmetry("none")
    assert len(suction_sites(plate.vertices, plate.faces, none, CUP)) > 10
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.01)
    assert len(suction_sites(ball.vertices, ball.faces, none, CUP)) == 0


@pytest.mark.sim
def test_suction_clears_bricks_and_bunnies_into_the_tote(tmp_path) -> None:
    pytest.importorskip("pybullet")
    pytest.importorskip("ompl")
    pytest.importorskip("airo_models")
    from slprnet.demo.episode import DemoConfig, run_episode
    from slprnet.demo.perception import SimulatedPoses
    from slprnet.objects.catalog import load_catalog

    report = run_episode(
        SimulatedPoses(("brick", "bunny")),
        tmp_path,
        DemoConfig(picks=4, seed=2, n_parts=(4, 4), tool="suction", snapshots=False),
        catalog=load_catalog(include_user=False),
    )
    detail = json.dumps(report["picks_detail"], indent=1)[:3000]
    assert report["tool"] == "suction"
    assert report["successes"] >= 3, detail
    for entry in report["picks_detail"]:
        if entry["success"]:
            assert entry["grip"]["sealed"] and entry["gripped_target"], detail
            assert entry["grip"]["seal_lost"] is None and entry["grip"]["min_hold_margin"] > 0
    assert report["clearance"] == pytest.approx(report["parts_delivered"] / report["parts_in_bin_at_start"])
    assert report["parts_in_tote"] == report["parts_delivered"] + report["parts_in_tote_unpicked"]
    assert set(report["time_per_pick_s"]) == {"perception", "planning", "motion_simulated", "motion_wall"}


@pytest.mark.sim
def test_recovery_runs_when_no_grasp_is_feasible(tmp_path) -> None:
    """The 16 mm cup has no site on a gear that tolerates the planner's pose error: nothing is feasible,
    so the episode captures again, stirs the pile, and gives up saying why for every part left."""
    pytest.importorskip("pybullet")
    pytest.importorskip("ompl")
    pytest.importorskip("airo_models")
    from slprnet.demo.episode import DemoConfig, run_episode
    from slprnet.demo.perception import SimulatedPoses
    from slprnet.objects.catalog import load_catalog

    report = run_episode(
        SimulatedPoses(("gear",)),
        tmp_path,
        DemoConfig(picks=3, seed=0, n_parts=(3, 3), tool="suction", max_stuck=1, snapshots=False),
        catalog=load_catalog(include_user=False),
    )
    steps = [c.get("recovery") for c in report["captures"]]
    assert steps[:2] == ["capture again", "stir the pile"], report["captures"]
    assert report["recoveries"]["stirs"] >= 1 and report["captures"][1]["stir"]["done"] in (True, False)
    assert report["stop_reason"].startswith("no feasible pick in 3 captures")
    left = report["parts_left"]
    assert len(left) == report["parts_left_in_bin"] > 0
    assert all(part["reason"] for part in left)
    assert all("seals a 16 mm cup" in part["reason"] for part in left), left
