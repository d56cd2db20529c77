"""One pick: a planned target and grasp (:mod:`~slprnet.demo.pick_planning`), executed in the physics
simulation.

Conventions: metres, radians, seconds; world frame of the bin; poses ``T_world_frame`` (4, 4). The picker
only knows what it is told about the parts (:class:`~slprnet.demo.pick_types.ObservedPart`: class and
pose, from the pose service in the demo) and the depth cloud; the simulation truth is used by the caller
to score the outcome, never here.

A pick is planned completely before the robot moves (:class:`~slprnet.demo.pick_planning.PickPlanner`);
execution: move, approach, close the fingers until they stall, lift, transfer, open, return home. A pile
that offers no feasible grasp is stirred (:meth:`Picker.stir`).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.demo.grasping import FingerGeometry
from slprnet.demo.pick_planning import PickPlanner
from slprnet.demo.pick_types import REST_Q, ExecutionResult, ObservedPart, PickerConfig, PickPlan
from slprnet.demo.planning import plan_joint_path, straight_line_path
from slprnet.demo.robot_model import FINGER_CLOSED, FINGER_OPEN
from slprnet.demo.world import BinPickingCell

__all__ = ["Picker"]

FloatArray = npt.NDArray[np.float64]


class Picker:
    """Plans and executes picks in a :class:`BinPickingCell`.

    Args:
        cell: the work cell.
        specs: catalog ``ObjectSpec`` by class name (grasp hints, symmetry, extents, surface samples).
        config: picking parameters.
        seed: seed of the planner and the IK restarts.
    """

    def __init__(
        self,
        cell: BinPickingCell,
        specs: Mapping[str, Any],
        config: PickerConfig | None = None,
        seed: int = 0,
    ) -> None:
        self.cell = cell
        self.kin = cell.kin
        self.robot = cell.robot
        self.specs = dict(specs)
        self.config = config or PickerConfig()
        self.seed = int(seed)
        self.rng = np.random.default_rng(seed)
        self.geometry = FingerGeometry()
        self.planner = PickPlanner(cell, self.specs, self.config, self.seed, self.rng, self.geometry)
        home = self.planner.release_pose(0, height=0.1)
        q = self.kin.ik(home, REST_Q, rest_q=REST_Q, restarts=8, rng=self.rng)
        if q is None or self.kin.in_collision(q):
            raise RuntimeError("no collision-free home configuration above the tote: check the cell layout")
        self.home_q = q
        self.robot.reset(q)
        self.cell.step(24)

    # -- planning (:class:`~slprnet.demo.pick_planning.PickPlanner`) --------------------------------

    def finger_for(self, opening_m: float) -> float:
        """Finger joint angle that leaves ``opening_m`` between the pads."""
        return self.planner.openings.finger_for(opening_m)

    def reach_for(self, opening_m: float) -> float:
        """How far past the tcp, along the approach, the pads' tips are when ``opening_m`` apart."""
        return self.planner.openings.reach_for(opening_m)

    def plan(
        self,
        observed: Sequence[ObservedPart],
        cloud_world: npt.ArrayLike,
        q_start: npt.ArrayLike | None = None,
    ) -> tuple[PickPlan | None, list[dict[str, Any]]]:
        """Plan a pick of one of the ``observed`` parts (:meth:`PickPlanner.plan`).

        Returns:
            The plan (None when no target is feasible) and a log of the targets tried and why each
            was rejected.
        """
        return self.planner.plan(observed, cloud_world, q_start)

    # -- stirring and going home ------------------------------------------------------------------

    def stir(self, cloud_world: npt.ArrayLike, rng: np.random.Generator) -> dict[str, Any]:
        """Rearrange a pile that offers no feasible grasp: push the closed gripper into its top and sweep.

        The gripper goes straight down over the highest part of the pile to 3 cm below its top, moves
        7 cm sideways (towards the bin's centre, or at random when over it) and rises again. Only the
        cell (bin, pedestal) is avoided: touching the parts is the point.

        Returns:
            What was done (``{"done": bool, ...}``).
        """
        cfg, kin, b = self.config, self.kin, self.cell.bin
        cloud = np.asarray(cloud_world, dtype=np.float64)
        inner = cloud[~self.planner.bin_mask(cloud, 0.01)]
        inner = inner[inner[:, 2] > 0.01]
        if len(inner) < 50:
            return {"done": False, "reason": "no pile seen"}
        high = inner[inner[:, 2] >= np.percentile(inner[:, 2], 80)]
        xy = np.median(high[:, :2], axis=0)
        limit = np.array([b.inner_x, b.inner_y]) / 2 - 0.06  # keep the palm off the walls
        xy = np.clip(xy, -limit, limit)
        near = inner[np.linalg.norm(inner[:, :2] - xy, axis=1) < 0.04]
        top = float(np.percentile(near[:, 2], 95)) if len(near) else float(high[:, 2].mean())
        direction = -xy if np.linalg.norm(xy) > 0.02 else rng.normal(size=2)
        direction = direction / np.linalg.norm(direction)
        end_xy = np.clip(xy + 0.07 * direction, -limit, limit)
        depth_z = max(top - 0.03, 0.035)
        kin.detach()
        kin.clear_obstacles()

        def free(q: FloatArray) -> bool:
            return not kin.in_collision(q, FINGER_CLOSED)

        def pose(x: float, y: float, z: float) -> FloatArray:
            T = np.eye(4)
            T[:3, :3] = np.diag([1.0, -1.0, -1.0])
            T[:3, 3] = [x, y, z]
            return T

        q_hover = kin.ik(pose(xy[0], xy[1], cfg.lift_z_m), REST_Q, rest_q=REST_Q, restarts=4, rng=self.rng)
        if q_hover is None or not free(q_hover):
            return {"done": False, "reason": "no IK above the pile"}
        down = straight_line_path(kin, q_hover, pose(xy[0], xy[1], depth_z), free, step_m=0.02)
        sweep = (
            None
            if down is None
            else straight_line_path(kin, down[-1], pose(end_xy[0], end_xy[1], depth_z), free, step_m=0.01)
        )
        up = (
            None
            if sweep is None
            else straight_line_path(
                kin, sweep[-1], pose(end_xy[0], end_xy[1], cfg.lift_z_m), free, step_m=0.02
            )
        )
        to_hover = plan_joint_path(kin, self.robot.q(), q_hover, free, cfg.planning_timeout_s, seed=self.seed)
        if down is None or sweep is None or up is None or not to_hover.ok:
            return {"done": False, "reason": "no collision-free stir motion"}
        assert to_hover.path is not None
        self.robot.set_gripper(FINGER_CLOSED, force=cfg.close_force)
        self.follow(np.vstack([self.robot.q()[None], to_hover.path]))
        self.follow(down, speed=0.3 * cfg.joint_speed_rad_s)
        self.follow(sweep, speed=0.3 * cfg.joint_speed_rad_s)
        self.follow(up, speed=0.5 * cfg.joint_speed_rad_s)
        home = self.plan_home()
        if home is not None:
            self.follow(home)
        self.robot.set_gripper(FINGER_OPEN, force=cfg.close_force)
        self.cell.settle(1.5)
        return {
            "done": True,
            "at_xy_m": [round(float(v), 3) for v in xy],
            "to_xy_m": [round(float(v), 3) for v in end_xy],
            "depth_z_m": round(depth_z, 3),
        }

    def plan_home(self) -> FloatArray | None:
        """A path from the arm's configuration back home (no part held)."""
        self.kin.detach()
        result = plan_joint_path(
            self.kin,
            self.robot.q(),
            self.home_q,
            lambda q: not self.kin.in_collision(q),
            self.config.planning_timeout_s,
        )
        return result.path

    # -- execution -----------------------------------------------------------------------------------

    def follow(self, path: npt.ArrayLike, speed: float | None = None, settle_s: float = 0.3) -> None:
        """Drive the arm along ``path`` (K, 6) at the joint speed limit, stepping the simulation."""
        cell, robot = self.cell, self.robot
        waypoints = np.asarray(path, dtype=np.float64)
        v = speed or self.config.joint_speed_rad_s
        dt = cell.time_step
        for a, b in itertools.pairwise(waypoints):
            steps = max(1, int(np.ceil(np.abs(b - a).max() / (v * dt))))
            for k in range(1, steps + 1):
                robot.hold(a + (b - a) * (k / steps))
                cell.step()
        goal = waypoints[-1]
        robot.hold(goal)
        for _ in range(max(1, round(settle_s / dt))):
            cell.step()
            if np.abs(robot.q() - goal).max() < 2e-3:
                break

    def execute(
        self, plan: PickPlan, target_body: int | None = None, on_stage: Callable[[str], None] | None = None
    ) -> ExecutionResult:
        """Run a planned pick in the physics simulation.

        Args:
            plan: from :meth:`plan`.
            target_body: the simulation body the caller believes is the target, to report contact and
                lifting (the motion itself does not depend on it).
            on_stage: called with ``"pregrasp"``, ``"grasp"``, ``"lift"``, ``"release"``, ``"home"``.
        """
        cell, robot, cfg = self.cell, self.robot, self.config
        t0 = cell.sim_time
        stage = on_stage or (lambda _name: None)
        robot.set_gripper(self.finger_for(plan.opening_m), force=cfg.close_force)
        self.follow(np.vstack([robot.q()[None], plan.to_pregrasp]))
        stage("pregrasp")
        self.follow(plan.approach, speed=0.4 * cfg.joint_speed_rad_s)
        robot.set_gripper(FINGER_CLOSED, force=cfg.close_force)
        last, still = robot.finger(), 0
        for _ in range(round(1.5 / cell.time_step)):
            cell.step()
            now = robot.finger()
            still = still + 1 if abs(now - last) < 2e-4 else 0
            last = now
            if still >= 24:
                break
        stall = robot.finger()
        closed = None
        if target_body is not None:
            touching = set(robot.contacts_with(target_body))
            closed = all(pad in touching for pad in (robot.pads[0], robot.pads[1]))
        stage("grasp")
        z0 = None if target_body is None else cell.pose_of_body(target_body)[2, 3]
        self.follow(plan.lift, speed=0.5 * cfg.joint_speed_rad_s)
        lifted = None
        if target_body is not None and z0 is not None:
            lifted = bool(cell.pose_of_body(target_body)[2, 3] > z0 + 0.1)
        stage("lift")
        self.follow(plan.transfer, speed=cfg.transfer_speed_rad_s)
        robot.set_gripper(FINGER_OPEN, force=cfg.close_force)
        for _ in range(round(0.6 / cell.time_step)):
            cell.step()
        stage("release")
        self.planner.place_count += 1
        home = self.plan_home()
        if home is not None:
            self.follow(home)
        cell.settle(1.0)
        stage("home")
        return ExecutionResult(closed, stall, lifted, cell.sim_time - t0)
