"""Robot stack only, no perception: the kinematics client, IK reach over the bin, and OMPL paths that
stay collision-free around an obstacle."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("ompl")
pytest.importorskip("airo_models")

from slprnet.demo.kinematics import Kinematics
from slprnet.demo.pick_types import REST_Q
from slprnet.demo.planning import plan_joint_path, straight_line_path
from slprnet.demo.robot_model import RobotModel
from slprnet.scenes.container import BinSpec


@pytest.fixture(scope="module")
def kin(tmp_path_factory):
    model = RobotModel.build(tmp_path_factory.mktemp("robot"))
    k = Kinematics(model)
    for half, centre in BinSpec(0.25, 0.25, 0.3).slabs():
        k.add_box(half, centre)
    k.add_box([0.1, 0.1, 0.155], [-0.45, 0.0, 0.145], touching_links=sorted(k.base_links))
    yield k
    k.close()


def top_down(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [x, y, z]
    return T


def test_ik_reaches_the_bin_floor_top_down(kin) -> None:
    """With the pedestal and the tool extension, the middle of the bin is reachable down to its floor."""
    for x, y in ((0.0, 0.0), (0.05, 0.05), (-0.05, -0.05), (0.05, -0.05)):
        for z in (0.03, 0.15, 0.4):
            q = kin.ik(top_down(x, y, z), REST_Q, rest_q=REST_Q, restarts=4)
            assert q is not None, (x, y, z)
            reached = kin.tcp_pose(q)
            assert np.linalg.norm(reached[:3, 3] - [x, y, z]) < 1e-3
            assert np.allclose(reached[:3, :3], top_down(x, y, z)[:3, :3], atol=2e-2)
            assert not kin.in_collision(q, finger=0.4), (x, y, z)


def test_a_gripper_against_the_wall_is_a_collision(kin) -> None:
    q = kin.ik(top_down(0.11, 0.0, 0.05), REST_Q, rest_q=REST_Q, restarts=4)
    assert q is not None and kin.in_collision(q)


def test_planned_paths_avoid_an_obstacle(kin) -> None:
    qa = kin.ik(top_down(0.0, -0.08, 0.45), REST_Q, rest_q=REST_Q, restarts=4)
    qb = kin.ik(top_down(0.0, 0.08, 0.45), REST_Q, rest_q=REST_Q, restarts=4)
    assert qa is not None and qb is not None
    wall = kin.add_box([0.15, 0.01, 0.2], [0.0, 0.0, 0.5], static=False)  # between the two poses

    def free(q):
        return not kin.in_collision(q)

    try:
        assert any(not free(qa + (qb - qa) * s) for s in np.linspace(0, 1, 50)), (
            "the obstacle is not in the way"
        )
        result = plan_joint_path(kin, qa, qb, free, timeout_s=10.0, seed=3)
        assert result.ok, result.reason
        path = result.path
        assert np.allclose(path[0], qa) and np.allclose(path[-1], qb)
        assert np.abs(np.diff(path, axis=0)).max() <= 0.02 + 1e-9
        assert all(free(q) for q in path)
    finally:
        kin.clear_obstacles()
    del wall


def test_straight_line_motion_keeps_the_tool_on_the_line(kin) -> None:
    q0 = kin.ik(top_down(0.0, 0.0, 0.35), REST_Q, rest_q=REST_Q, restarts=4)
    path = straight_line_path(kin, q0, top_down(0.0, 0.0, 0.08), lambda q: not kin.in_collision(q))
    assert path is not None and len(path) > 10
    for q in path[:: max(1, len(path) // 10)]:
        p = kin.tcp_pose(q)[:3, 3]
        assert abs(p[0]) < 2e-3 and abs(p[1]) < 2e-3 and 0.079 < p[2] < 0.351
