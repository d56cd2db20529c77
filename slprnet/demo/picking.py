"""One pick: a planned target and grasp (:mod:`~slprnet.demo.pick_planning`), executed in the physics
simulation.

Conventions: metres, radians, seconds; world frame of the bin; poses ``T_world_frame`` (4, 4). The picker
only knows what it is told about the parts (:class:`~slprnet.demo.pick_types.ObservedPart`: class and
pose, from the pose service in the demo) and the depth cloud; the simulation truth is used by the caller
to score the outcome, never here.

A pick is planned completely before the robot moves (:func:`make_planner`:
the robot's tool decides how); execution: move, approach, take hold (the 2F-85 closes its fingers until
they stall; the suction tool switches its vacuum on, :class:`~slprnet.demo.suction_grip.SuctionGrip`),
lift, transfer, let go, return home. A pile that offers no feasible grasp is stirred
(:meth:`Picker.stir`).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.demo.finger_planning import FingerPlanner
from slprnet.demo.pick_planning import PickPlanner
from slprnet.demo.pick_types import REST_Q, ExecutionResult, ObservedPart, PickerConfig, PickPlan
from slprnet.demo.planning import plan_joint_path, straight_line_path
from slprnet.demo.robot_model import CUPS, FINGER_CLOSED, FINGER_OPEN, TOOLS
from slprnet.demo.suction_planning import SuctionPlanner
from slprnet.demo.world import BinPickingCell

__all__ = ["Picker", "make_planner"]

FloatArray = npt.NDArray[np.float64]


def make_planner(
    tool: str,
    cell: BinPickingCell,
    specs: dict[str, Any],
    config: PickerConfig,
    seed: int,
    rng: np.random.Generator,
) -> PickPlanner:
    """The planner of ``tool`` (a suction tool of :data:`~slprnet.demo.robot_model.CUPS` or ``"2f85"``)."""
    if tool in CUPS:
        return SuctionPlanner(cell, specs, config, seed, rng)
    if tool == "2f85":
        return FingerPlanner(cell, specs, config, seed, rng)
    raise ValueError(f"unknown tool {tool!r}; expected one of {', '.join(TOOLS)}")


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
        self.tool = cell.robot.model.tool
        self.planner = make_planner(self.tool, cell, self.specs, self.config, self.seed, self.rng)
        self._stirs = 0
        self.suction = None
        if self.tool in CUPS:
            from slprnet.demo.suction_grip import SuctionGrip

            self.suction = SuctionGrip(cell, cell.robot.model.cup)
        home = self.planner.release_pose(0, height=0.1)
        q = self.kin.ik(home, REST_Q, rest_q=REST_Q, restarts=8, rng=self.rng)
        if q is None or self.kin.in_collision(q):
            raise RuntimeError("no collision-free home configuration above the tote: check the cell layout")
        self.home_q = q
        self.robot.reset(q)
        self.cell.step(24)

    # -- planning (:class:`~slprnet.demo.pick_planning.PickPlanner`) --------------------------------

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

    def stir(
        self,
        cloud_world: npt.ArrayLike,
        rng: np.random.Generator,
        parts: Sequence[ObservedPart] = (),
        wall_m: float = 0.07,
    ) -> dict[str, Any]:
        """Rearrange a pile that offers no feasible grasp: push the closed tool into it and sweep.

        Parts against a wall are the usual reason (the tool's body meets the wall before it reaches
        them): when one of ``parts`` lies within ``wall_m`` of a wall, the tool goes down on it (as near
        the wall as the tool can) and drags it towards the bin's centre; otherwise it pushes into the
        highest part of the pile. Either way it goes 3 cm below the top there, moves 7 cm sideways
        (towards the centre, or at random when over it) and rises again. Only the cell (bin, pedestal)
        is avoided: touching the parts is the point.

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
        half = np.array([b.inner_x, b.inner_y]) / 2
        walled = [part for part in parts if float((half - np.abs(part.T_world_object[:2, 3])).min()) < wall_m]
        if walled:
            # The highest of them, taken in turn over successive stirs.
            walled.sort(key=lambda part: -part.T_world_object[2, 3])
            xy = walled[self._stirs % len(walled)].T_world_object[:2, 3].copy()
        self._stirs += 1
        limit = half - 0.06  # keep the palm off the walls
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
            "against_wall": bool(walled),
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

    def follow(
        self,
        path: npt.ArrayLike,
        speed: float | None = None,
        settle_s: float = 0.3,
        accel: float | None = None,
    ) -> None:
        """Drive the arm along ``path`` (K, 6), stepping the simulation.

        Each stretch between sharp corners (turns over 20 degrees in joint space) is run with a
        trapezoidal speed profile: up to ``speed`` (the fastest joint, rad/s) at ``accel`` (rad/s²), down
        to rest at its end; a held part feels the profile's acceleration, not a step in speed.
        """
        cell, robot = self.cell, self.robot
        waypoints = np.asarray(path, dtype=np.float64)
        v = speed or self.config.joint_speed_rad_s
        a = accel or self.config.joint_accel_rad_s2
        dt = cell.time_step
        for stretch in _split_at_corners(waypoints):
            for q in _trapezoid(stretch, v, a, dt):
                robot.hold(q)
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
        if self.suction is not None:
            self.suction.soften()
        else:
            assert isinstance(self.planner, FingerPlanner)
            robot.set_gripper(self.planner.openings.finger_for(plan.opening_m), force=cfg.close_force)
        self.follow(np.vstack([robot.q()[None], plan.to_pregrasp]))
        stage("pregrasp")
        self.follow(plan.approach, speed=0.4 * cfg.joint_speed_rad_s)
        grip = self._take_hold(target_body)
        if not grip["held"]:
            self.planner.note_failure(plan)
        stage("grasp")
        z0 = None if target_body is None else cell.pose_of_body(target_body)[2, 3]
        held_accel = cfg.transfer_accel_rad_s2 * plan.motion_scale
        self.follow(plan.lift, speed=0.5 * cfg.joint_speed_rad_s, accel=held_accel)
        lifted = None
        if target_body is not None and z0 is not None:
            lifted = bool(cell.pose_of_body(target_body)[2, 3] > z0 + 0.1)
        stage("lift")
        self.follow(plan.transfer, speed=cfg.transfer_speed_rad_s, accel=held_accel)
        # Still holding? The vacuum switch, or fingers that closed all the way once the part slipped out.
        still = self.suction.held is not None if self.suction is not None else self._fingers_hold()
        grip["held_to_the_tote"] = bool(grip["held"] and still)
        if grip["held"] and not still:
            self.planner.note_failure(plan)
        if self.suction is not None:
            grip["seal_lost"] = self.suction.lost
            grip["min_hold_margin"] = (
                None if not np.isfinite(self.suction.min_margin) else round(self.suction.min_margin, 3)
            )
            self.suction.release()
        else:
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
        return ExecutionResult(grip.get("on_target"), robot.finger(), lifted, cell.sim_time - t0, grip)

    def _take_hold(self, target_body: int | None) -> dict[str, Any]:
        """Close the fingers until they stall, or switch the vacuum on; what happened.

        ``held``: what the tool's own sensor says (the vacuum switch; the fingers stalled before closing
        all the way). ``on_target``: both pads touch the target body, or the cup sealed on it, from the
        simulation (None without a body).
        """
        cell, robot = self.cell, self.robot
        if self.suction is not None:
            out = self.suction.engage()
            out["on_target"] = (
                None if target_body is None else bool(out["sealed"] and out["body"] == target_body)
            )
            out["held"] = bool(out["sealed"])  # the vacuum switch
            return out
        robot.set_gripper(FINGER_CLOSED, force=self.config.close_force)
        last, still = robot.finger(), 0
        for _ in range(round(1.5 / cell.time_step)):
            cell.step()
            now = robot.finger()
            still = still + 1 if abs(now - last) < 2e-4 else 0
            last = now
            if still >= 24:
                break
        closed = None
        if target_body is not None:
            touching = set(robot.contacts_with(target_body))
            closed = all(pad in touching for pad in (robot.pads[0], robot.pads[1]))
        return {"finger_stall": round(robot.finger(), 4), "on_target": closed, "held": self._fingers_hold()}

    def _fingers_hold(self) -> bool:
        """The gripper's position feedback: fingers that closed all the way hold nothing."""
        return bool(self.robot.finger() < FINGER_CLOSED - 0.02)


def _split_at_corners(path: FloatArray, max_turn_deg: float = 20.0) -> list[FloatArray]:
    """``path`` (K, 6) cut at the waypoints where its direction turns by more than ``max_turn_deg``."""
    if len(path) < 3:
        return [path]
    steps = np.diff(path, axis=0)
    norms = np.linalg.norm(steps, axis=1)
    cuts = [0]
    for i in range(1, len(steps)):
        if norms[i - 1] < 1e-9 or norms[i] < 1e-9:
            continue
        cos = float(steps[i - 1] @ steps[i]) / (norms[i - 1] * norms[i])
        if cos < np.cos(np.radians(max_turn_deg)):
            cuts.append(i)
    cuts.append(len(path) - 1)
    return [path[i : j + 1] for i, j in itertools.pairwise(cuts) if j > i]


def _trapezoid(stretch: FloatArray, v_max: float, a_max: float, dt: float) -> list[FloatArray]:
    """Set points every ``dt`` along ``stretch`` (K, 6): from rest to rest, the fastest joint at most
    ``v_max`` and accelerating at most ``a_max`` (distance in the max-norm over joints)."""
    d = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(stretch, axis=0)).max(axis=1))])
    length = float(d[-1])
    if length < 1e-9:
        return []
    v = min(v_max, float(np.sqrt(a_max * length)))
    t_ramp = v / a_max
    total = length / v + t_ramp
    out = []
    for k in range(1, int(np.ceil(total / dt)) + 1):
        t = min(k * dt, total)
        if t < t_ramp:
            s = 0.5 * a_max * t * t
        elif t > total - t_ramp:
            s = length - 0.5 * a_max * (total - t) ** 2
        else:
            s = 0.5 * a_max * t_ramp**2 + v * (t - t_ramp)
        out.append(np.array([np.interp(s, d, stretch[:, j]) for j in range(stretch.shape[1])]))
    return out
