"""Robot stack only, no perception: grasp choice, IK, planning and pick-and-place of parts at the poses the
simulation gives (the pose service is not involved; ``test_demo_episode.py`` runs the real chain).

What is checked is what the simulation says happened: parts end in the tote, the report counts them,
every planned path is collision-free in the kinematics client.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("ompl")
pytest.importorskip("airo_models")

from slprnet.demo.episode import DemoConfig, rotation_error_deg, run_episode
from slprnet.demo.grasping import grasp_candidates, symmetry_rotations
from slprnet.demo.perception import MODE_SIMULATED, SimulatedPoses
from slprnet.geometry.rotations import random_rotations
from slprnet.geometry.symmetry import parse_symmetry
from slprnet.objects.catalog import load_catalog

OBJECTS = ("bunny", "brick", "bracket", "gear")


@pytest.fixture(scope="module")
def catalog():
    return load_catalog(include_user=False)


@pytest.fixture(scope="module")
def episode(tmp_path_factory, catalog):
    out = tmp_path_factory.mktemp("robot-stack")
    report = run_episode(
        SimulatedPoses(OBJECTS),
        out,
        DemoConfig(picks=2, seed=0, n_parts=(5, 5), max_stuck=1),
        catalog=catalog,
    )
    return out, report


def test_robot_stack_picks_parts_into_the_tote(episode) -> None:
    _, report = episode
    assert report["mode"] == MODE_SIMULATED
    assert 1 <= report["picks"] <= 2
    assert report["successes"] >= 1, json.dumps(report["picks_detail"], indent=1)[:3000]
    delivered = [d for entry in report["picks_detail"] for d in entry["delivered"]]
    assert report["parts_delivered"] == len(delivered) >= report["successes"]
    assert report["parts_left_in_bin"] == report["parts_in_bin_at_start"] - len(delivered)
    for entry in report["picks_detail"]:
        # Poses taken from the simulation: the matched part is the target itself, error ~0.
        assert entry["matched_part"] is not None and entry["pose_error"]["translation_mm"] < 1.0
        if entry["success"]:
            assert entry["part_lifted"] and entry["picked_target"]
        assert entry["planning_time_s"] > 0 and entry["grasp"]["tilt_deg"] <= 60.0


def test_report_and_pictures_are_written(episode) -> None:
    out, report = episode
    assert json.loads((out / "report.json").read_text()) == json.loads(json.dumps(report))
    for name in ("camera_view.png", "episode_strip.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "episode.gif").read_bytes()[:6] == b"GIF89a"
    from PIL import Image

    view = np.asarray(Image.open(out / "camera_view.png"))
    assert view.shape[2] == 3 and view.std() > 10  # a picture, not a blank


def test_grasps_do_not_depend_on_which_symmetric_pose_is_reported(catalog) -> None:
    """T and T @ g describe the same gear: the candidate grasps must be the same set."""
    spec = catalog.get("gear")
    rng = np.random.default_rng(1)
    T = np.eye(4)
    T[:3, :3] = random_rotations(1, rng)[0]
    T[:3, 3] = [0.01, -0.02, 0.05]
    g = spec.symmetry.group[5]
    Tg = T.copy()
    Tg[:3, :3] = T[:3, :3] @ g

    def poses(T_obj):
        cands = grasp_candidates(spec.grasps, spec.symmetry, spec.extents_m, T_obj, 0.075, min_top_down=0.0)
        return np.array(sorted(np.round(c.T_world_tcp[:3].reshape(-1), 6).tolist() for c in cands))

    a, b = poses(T), poses(Tg)
    assert len(a) > 0 and a.shape == b.shape and np.abs(a - b).max() < 1e-5


def test_candidates_are_most_top_down_first(catalog) -> None:
    spec = catalog.get("bunny")
    T = np.eye(4)
    T[:3, :3] = random_rotations(1, np.random.default_rng(4))[0]
    cands = grasp_candidates(spec.grasps, spec.symmetry, spec.extents_m, T, 0.075, min_top_down=0.5)
    tops = [c.top_down for c in cands]
    assert tops == sorted(tops, reverse=True) and tops[0] > 0.9
    for c in cands:
        R = c.T_world_tcp[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
        assert c.width_m <= 0.075


def test_symmetry_aware_rotation_error() -> None:
    R = random_rotations(1, np.random.default_rng(0))[0]
    box = parse_symmetry("box")
    for g in box.group:
        assert rotation_error_deg(R @ g, R, box) == pytest.approx(0.0, abs=1e-6)
    rev = parse_symmetry("revolution:z")
    spin = symmetry_rotations(rev, 8)[3]
    assert rotation_error_deg(R @ spin, R, rev) == pytest.approx(0.0, abs=1e-6)
    tilt = np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]])
    assert rotation_error_deg(R @ tilt, R, rev) == pytest.approx(np.degrees(0.3), abs=1e-6)
    flip = parse_symmetry("revolution:z:flip")
    upside = np.diag([1.0, -1.0, -1.0])
    assert rotation_error_deg(R @ upside, R, flip) == pytest.approx(0.0, abs=1e-6)
    assert rotation_error_deg(R @ upside, R, rev) == pytest.approx(180.0, abs=1e-6)


def test_flat_gears_are_held_between_the_pads(tmp_path, catalog) -> None:
    # Gears lying flat on the bin floor are only 12 mm tall: the 2F-85's pads sweep about 9 mm further
    # down while closing on them, so a grasp planned with the open gripper's reach closed onto the
    # floor (seed 0: picks 4 and 5 stalled there, one dropped). Planned with the reach at the gear's
    # width and the closing stroke checked, every pick closes both pads on the gear.
    report = run_episode(
        SimulatedPoses(("gear",)),
        tmp_path,
        DemoConfig(picks=5, seed=0, objects=("gear",), snapshots=False, tool="2f85"),
        catalog=catalog,
    )
    assert report["picks"] == 5, report["stop_reason"]
    detail = json.dumps(report["picks_detail"], indent=1)[:3000]
    assert all(entry["gripped_target"] for entry in report["picks_detail"]), detail
    # Closed on the gear, a pick may still lose it on the lift (seed 0: one of five since the parts
    # collide by their convex pieces, the teeth's, rather than one hull).
    assert report["successes"] >= 4, detail


def test_finger_grasps_from_the_mesh_squeeze_opposite_faces() -> None:
    import trimesh

    from slprnet.demo.finger_grasps import antipodal_grasps

    box = trimesh.creation.box([0.06, 0.04, 0.025])
    hints = antipodal_grasps(box.vertices, box.faces, max_width_m=0.05)
    assert hints
    for h in hints:
        # Across the 40 mm or the 25 mm side (the 60 mm one is wider than the gripper), through the box.
        axis = int(np.argmax(np.abs(h.closing)))
        assert abs(abs(h.closing[axis]) - 1.0) < 1e-6 and axis in (1, 2)
        assert h.width_m == pytest.approx([0.06, 0.04, 0.025][axis], abs=1e-4)
        assert np.all(np.abs(h.position) <= np.array([0.03, 0.02, 0.0125]) + 1e-9)
        assert abs(float(h.approach @ h.closing)) < 1e-9
    # On a ball every diameter is antipodal: its grasps span it.
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.02)
    spans = [h.width_m for h in antipodal_grasps(ball.vertices, ball.faces, 0.07)]
    assert spans and all(w == pytest.approx(0.04, abs=0.002) for w in spans)


def test_a_tool_changer_mounts_one_arm_and_parks_the_other(catalog) -> None:
    from slprnet.demo.episode import demo_scene_config
    from slprnet.demo.world import BinPickingCell
    from slprnet.scenes.scene_object import load_scene_objects

    objects = load_scene_objects(["brick"], catalog)
    with BinPickingCell(objects, demo_scene_config(objects), tool="changer") as cell:
        assert cell.tool == "suction" and set(cell.robots) == {"suction", "suction10", "2f85"}
        suction, fingers = cell.robots["suction"], cell.robots["2f85"]
        q = suction.q()
        cell.mount("2f85")
        assert cell.tool == "2f85" and cell.robot is fingers and cell.kin is cell.kins["2f85"]
        assert np.allclose(fingers.q(), q)
        # The arm without its tool waits far from the cell; the mounted one stands on the pedestal.
        assert suction.tcp_pose()[2, 3] < -10.0
        assert np.linalg.norm(fingers.tcp_pose()[:3, 3]) < 2.0
        with pytest.raises(ValueError, match="no 'vacuum' tool"):
            cell.mount("vacuum")
    with pytest.raises(ValueError, match="unknown tool"):
        DemoConfig(tool="magnet")


@pytest.mark.sim
def test_the_changer_takes_the_fingers_where_no_cup_seals(tmp_path, catalog) -> None:
    """Candlesticks lying on their side offer no sealing site that holds them: the changer mounts the
    2F-85, books the change on the pick, and the part is delivered."""
    report = run_episode(
        SimulatedPoses(("candlestick",)),
        tmp_path,
        DemoConfig(picks=2, seed=0, n_parts=(3, 3), tool="changer", max_stuck=1, snapshots=False),
        catalog=catalog,
    )
    detail = json.dumps(report["picks_detail"], indent=1)[:3000]
    first = report["picks_detail"][0]
    assert first["tool"] == "2f85" and first["tool_change_s"] > 0, detail
    assert report["tool_changes"] == 1 and report["picks_per_tool"]["2f85"] == report["picks"], detail
    assert report["successes"] >= 1, detail
