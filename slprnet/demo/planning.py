"""Collision-free joint-space motion for the arm: OMPL RRTConnect with a pybullet validity checker.

Conventions: joint vectors are ``(6,)`` radians in :data:`slprnet.demo.robot_model.ARM_JOINTS` order;
paths are ``(K, 6)`` arrays from start to goal. Validity is :meth:`Kinematics.in_collision` in the
kinematics-only client (arm and gripper against the cell, the known parts and themselves), with an
optional held part that moves with the tool. Straight tool motions (approach, lift) are IK chains
checked the same way.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from slprnet.demo.kinematics import Kinematics
from slprnet.demo.robot_model import ARM_LOWER, ARM_UPPER

__all__ = ["PlanResult", "plan_joint_path", "straight_line_path"]

FloatArray = npt.NDArray[np.float64]


@dataclasses.dataclass
class PlanResult:
    """A planned path, or why there is none.

    Attributes:
        path: ``(K, 6)`` joint waypoints (start first), or None.
        time_s: wall time spent planning.
        reason: why planning failed ("" on success).
    """

    path: FloatArray | None
    time_s: float
    reason: str = ""

    @property
    def ok(self) -> bool:
        return self.path is not None


def _ompl():  # type: ignore[no-untyped-def]
    try:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou
    except ImportError as exc:
        raise RuntimeError("the UR5 demo plans with OMPL: pip install 'slprnet[sim]'") from exc
    ou.setLogLevel(ou.LogLevel.LOG_ERROR)
    return ob, og, ou


_SEEDED: list[int] = []


def _seed_once(ou, seed: int) -> None:  # type: ignore[no-untyped-def]
    # OMPL's random generator takes its seed once per process, before its first use; later planning
    # continues that sequence, so a process that plans the same queries in the same order repeats itself.
    if not _SEEDED:
        ou.RNG.setSeed(int(seed) % (2**31 - 1) + 1)
        _SEEDED.append(int(seed))


def plan_joint_path(
    kin: Kinematics,
    q_start: npt.ArrayLike,
    q_goal: npt.ArrayLike,
    is_valid,  # type: ignore[no-untyped-def]
    timeout_s: float = 2.0,
    seed: int = 0,
    resolution_rad: float = 0.02,
) -> PlanResult:
    """A collision-free joint path from ``q_start`` to ``q_goal`` (RRTConnect, then shortcutting).

    Args:
        kin: the kinematics client (for its limits; validity is ``is_valid``).
        q_start, q_goal: ``(6,)`` joint positions.
        is_valid: ``callable((6,) array) -> bool``.
        timeout_s: planning time limit.
        seed: OMPL's random seed (paths are reproducible for a seed).
        resolution_rad: largest joint step between checked states along an edge.

    Returns:
        The path, densified so no joint moves more than ``resolution_rad`` between waypoints.
    """
    start_t = time.perf_counter()
    qs, qg = np.asarray(q_start, dtype=np.float64), np.asarray(q_goal, dtype=np.float64)
    for name, q in (("start", qs), ("goal", qg)):
        if q.shape != (6,):
            raise ValueError(f"q_{name} must have shape (6,), got {q.shape}")
        if not is_valid(q):
            return PlanResult(None, time.perf_counter() - start_t, f"{name} configuration in collision")
    if _edge_valid(qs, qg, is_valid, resolution_rad):
        return PlanResult(_densify(np.stack([qs, qg]), resolution_rad), time.perf_counter() - start_t)
    ob, og, ou = _ompl()
    _seed_once(ou, seed)
    space = ob.RealVectorStateSpace(6)
    bounds = ob.RealVectorBounds(6)
    lower = np.minimum(ARM_LOWER, np.minimum(qs, qg))
    upper = np.maximum(ARM_UPPER, np.maximum(qs, qg))
    for i in range(6):
        bounds.setLow(i, float(lower[i]))
        bounds.setHigh(i, float(upper[i]))
    space.setBounds(bounds)
    setup = og.SimpleSetup(space)
    setup.setStateValidityChecker(lambda s: bool(is_valid(np.array([s[i] for i in range(6)]))))
    info = setup.getSpaceInformation()
    extent = float(np.linalg.norm(upper - lower))
    info.setStateValidityCheckingResolution(resolution_rad / extent)
    start, goal = space.allocState(), space.allocState()
    for i in range(6):
        start[i] = float(qs[i])
        goal[i] = float(qg[i])
    setup.setStartAndGoalStates(start, goal)
    setup.setPlanner(og.RRTConnect(info))
    solved = setup.solve(float(timeout_s))
    if not (solved and setup.haveExactSolutionPath()):
        return PlanResult(None, time.perf_counter() - start_t, f"no path found within {timeout_s:g} s")
    setup.simplifySolution(0.5)
    path = setup.getSolutionPath()
    states = np.array([[path.getState(k)[i] for i in range(6)] for k in range(path.getStateCount())])
    return PlanResult(_densify(states, resolution_rad), time.perf_counter() - start_t)


def _edge_valid(a: FloatArray, b: FloatArray, is_valid, resolution_rad: float) -> bool:  # type: ignore[no-untyped-def]
    n = max(1, int(np.ceil(np.abs(b - a).max() / resolution_rad)))
    return all(is_valid(a + (b - a) * (k / n)) for k in range(1, n + 1))


def _densify(path: FloatArray, resolution_rad: float) -> FloatArray:
    out = [path[0]]
    for a, b in itertools.pairwise(path):
        n = max(1, int(np.ceil(np.abs(b - a).max() / resolution_rad)))
        out.extend(a + (b - a) * (k / n) for k in range(1, n + 1))
    return np.asarray(out)


def straight_line_path(
    kin: Kinematics,
    q_start: npt.ArrayLike,
    T_goal: npt.ArrayLike,
    is_valid,  # type: ignore[no-untyped-def]
    step_m: float = 0.01,
    max_joint_step: float = 0.15,
) -> FloatArray | None:
    """Joint waypoints that move the tcp along a straight line (and slerp) to ``T_goal``, or None.

    Each waypoint is IK seeded with the previous one, so the arm does not flip between IK branches; a
    waypoint that misses the line, jumps more than ``max_joint_step`` in a joint, or is invalid fails
    the whole motion.
    """
    from scipy.spatial.transform import Rotation, Slerp

    q = np.asarray(q_start, dtype=np.float64)
    T0 = kin.tcp_pose(q)
    T1 = np.asarray(T_goal, dtype=np.float64)
    n = max(1, int(np.ceil(np.linalg.norm(T1[:3, 3] - T0[:3, 3]) / step_m)))
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))
    path = [q]
    for k in range(1, n + 1):
        s = k / n
        T = np.eye(4)
        T[:3, :3] = slerp([s]).as_matrix()[0]
        T[:3, 3] = (1 - s) * T0[:3, 3] + s * T1[:3, 3]
        nxt = kin.ik(T, path[-1], restarts=0)
        if nxt is None or np.abs(nxt - path[-1]).max() > max_joint_step or not is_valid(nxt):
            return None
        path.append(nxt)
    return _densify(np.asarray(path), 0.02)


def path_is_valid(path: Sequence[npt.ArrayLike], is_valid) -> bool:  # type: ignore[no-untyped-def]
    """Every waypoint of ``path`` passes ``is_valid``."""
    return all(is_valid(np.asarray(q)) for q in path)
