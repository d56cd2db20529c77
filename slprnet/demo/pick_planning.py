"""Planning one pick, completely, before the robot moves: target, grasp, and every motion, for any tool.

Conventions: metres, radians, seconds; world frame of the bin; poses ``T_world_frame`` (4, 4). The planner
only knows what it is told about the parts (:class:`~slprnet.demo.pick_types.ObservedPart`: class and
pose, from the pose service in the demo) and the depth cloud; the simulation truth is used by the caller
to score the outcome, never here.

1. targets by height in the pile (the top first), then score;
2. per target, the tool's grasps (:class:`~slprnet.demo.finger_planning.FingerPlanner`: catalog hints for
   the 2F-85; :class:`~slprnet.demo.suction_planning.SuctionPlanner`: sealing sites of the mesh), each
   checked against the observed cloud (other than the target's own points), by IK with the tool clear of
   the cell and the other parts, a straight approach from the pre-grasp and a straight lift out of the
   bin with the part in hand;
3. joint-space paths (OMPL RRTConnect) from the current configuration to the pre-grasp and from the
   lift to the release pose above the tote, the held part checked with the tool.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.demo.grasping import ToolPose
from slprnet.demo.pick_types import REST_Q, ObservedPart, PickerConfig, PickPlan
from slprnet.demo.planning import plan_joint_path, straight_line_path
from slprnet.demo.world import BinPickingCell
from slprnet.geometry.transforms import invert_transform

__all__ = ["PickPlanner"]

FloatArray = npt.NDArray[np.float64]


class PickPlanner:
    """What every tool's planner shares: targets, the cloud's masks, the motions of a pick.

    Args:
        cell: the work cell.
        specs: catalog ``ObjectSpec`` by class name (grasp hints, symmetry, extents, surface samples).
        config: picking parameters.
        seed: seed of the planner.
        rng: source of the IK restarts (shared with the caller, whose own IK queries draw from it too).
    """

    def __init__(
        self,
        cell: BinPickingCell,
        specs: dict[str, Any],
        config: PickerConfig,
        seed: int,
        rng: np.random.Generator,
    ) -> None:
        self.cell = cell
        self.kin = cell.kin
        self.robot = cell.robot
        self.specs = specs
        self.config = config
        self.seed = seed
        self.rng = rng
        self._samples: dict[str, FloatArray] = {}
        self._hulls = {o.name: o.hull_vertices for o in cell.objects}
        # Parts released so far: successive releases spread over the tote (the executor counts them).
        self.place_count = 0
        # Where the tool's own sensor (no vacuum, fingers closed on nothing) said a grasp failed: the
        # same grasp of an unmoved part would fail again, so the next plans skip it.
        self.failed_at: list[FloatArray] = []
        # Where the parts of those failures lay: a part whose grasps failed twice is left to the end
        # (its pose is off by more than its grasps tolerate, or it is stuck).
        self.failed_parts: list[FloatArray] = []
        self._prepare()

    def _prepare(self) -> None:
        """The tool's own set-up (a subclass's)."""

    def note_failure(self, plan: PickPlan) -> None:
        """Remember a grasp the tool's sensor says failed, and its part."""
        self.failed_at.append(plan.grasp.T_world_tcp[:3, 3].copy())
        self.failed_parts.append(plan.target.T_world_object[:3, 3].copy())

    def failures_on(self, part: ObservedPart, radius_m: float = 0.015) -> int:
        """How many failed grasps were on a part lying where ``part`` lies."""
        centre = part.T_world_object[:3, 3]
        return sum(float(np.linalg.norm(centre - p)) < radius_m for p in self.failed_parts)

    def failed_before(self, T_world_tcp: FloatArray, radius_m: float = 0.005) -> bool:
        """Whether a grasp at ``T_world_tcp`` (4, 4) failed before (its tcp within ``radius_m``)."""
        return any(float(np.linalg.norm(T_world_tcp[:3, 3] - p)) < radius_m for p in self.failed_at)

    # -- poses ---------------------------------------------------------------------------------------

    def release_pose(self, index: int, height: float = 0.0) -> FloatArray:
        """Top-down tcp pose above the tote; successive releases spread over a 3 x 3 grid."""
        lay = self.cell.layout
        tx, ty = lay.tote_center_xy
        spread = 0.3 * min(lay.tote.inner_x, lay.tote.inner_y)
        i, j = divmod(index % 9, 3)
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = [tx + (i - 1) * spread, ty + (j - 1) * spread, lay.release_height_m + height]
        return T

    def _model_points(self, name: str) -> FloatArray:
        if name not in self._samples:
            self._samples[name] = self.specs[name].sample_surface(1500, seed=0)
        return self._samples[name]

    def _target_mask(self, cloud: FloatArray, target: ObservedPart) -> npt.NDArray[np.bool_]:
        """Cloud points that belong to the target (near its model at the observed pose)."""
        from scipy.spatial import cKDTree

        T = target.T_world_object
        model = self._model_points(target.name) @ T[:3, :3].T + T[:3, 3]
        radius = 0.5 * float(self.specs[target.name].diameter_m) + self.config.target_exclusion_m
        near = np.linalg.norm(cloud - T[:3, 3], axis=1) <= radius
        mask = np.zeros(len(cloud), dtype=bool)
        if near.any():
            dist, _ = cKDTree(model).query(cloud[near], k=1)
            mask[np.flatnonzero(near)] = dist <= self.config.target_exclusion_m
        return mask

    def bin_mask(self, cloud: FloatArray, margin_m: float = 0.006) -> npt.NDArray[np.bool_]:
        """Cloud points on the bin's floor, walls and rim. The kinematic check tests the gripper's meshes
        against the bin's exact boxes, so the coarse finger volumes need not test them again."""
        b = self.cell.bin
        return (
            (cloud[:, 2] < margin_m)
            | (np.abs(cloud[:, 0]) > b.inner_x / 2 - margin_m)
            | (np.abs(cloud[:, 1]) > b.inner_y / 2 - margin_m)
        )

    # -- planning ------------------------------------------------------------------------------------

    def _set_obstacles(self, parts: Sequence[ObservedPart]) -> list[int]:
        self.kin.detach()
        self.kin.clear_obstacles()
        return [self.kin.add_hull(self._hulls[part.name], part.T_world_object) for part in parts]

    def plan(
        self,
        observed: Sequence[ObservedPart],
        cloud_world: npt.ArrayLike,
        q_start: npt.ArrayLike | None = None,
    ) -> tuple[PickPlan | None, list[dict[str, Any]]]:
        """Plan a pick of one of the ``observed`` parts.

        Args:
            observed: the parts the picker may grasp and must avoid.
            cloud_world: ``(P, 3)`` the depth cloud of the bin, world frame.
            q_start: the arm's configuration when the pick starts (default: its current one).

        Returns:
            The plan (None when no target is feasible) and a log of the targets tried and why each
            was rejected.
        """
        cfg = self.config
        start_t = time.perf_counter()
        cloud = np.asarray(cloud_world, dtype=np.float64)
        q0 = self.robot.q() if q_start is None else np.asarray(q_start, dtype=np.float64)
        parts = [part for part in observed if part.name in self.specs]
        bodies = self._set_obstacles(parts)
        order = sorted(range(len(parts)), key=lambda i: (-parts[i].T_world_object[2, 3], -parts[i].score))
        log: list[dict[str, Any]] = []
        for n_target, i in enumerate(order[: cfg.max_targets], start=1):
            failures = self.failures_on(parts[i])
            if failures >= cfg.max_failures_per_part:
                reason = f"{failures} grasps of it failed (the tool's sensor): left for the end"
                log.append(
                    {"target": parts[i].ref, "class_name": parts[i].name, "grasps_tried": 0, "reason": reason}
                )
                continue
            plan, reason, tried = self._plan_target(parts[i], bodies[i], cloud, q0)
            log.append(
                {"target": parts[i].ref, "class_name": parts[i].name, "grasps_tried": tried, "reason": reason}
            )
            if plan is not None:
                plan.planning_time_s = time.perf_counter() - start_t
                plan.targets_tried = n_target
                return plan, log
        self.kin.detach()
        return None, log

    def _plan_target(
        self, target: ObservedPart, target_body: int, cloud: FloatArray, q0: FloatArray
    ) -> tuple[PickPlan | None, str, int]:
        """A plan for one target, or why there is none, and how many grasps were tried."""
        raise NotImplementedError

    def _motions(
        self,
        gc: ToolPose,
        target: ObservedPart,
        target_body: int,
        q0: FloatArray,
        opening: float,
        f_open: float,
        f_closed: float,
        grasp_free: Callable[[FloatArray], bool] | None = None,
        before_lift: Callable[[], None] | None = None,
    ) -> tuple[PickPlan | None, str]:
        """Every motion of a pick with grasp ``gc``: the plan, or the stage that failed.

        ``f_open``/``f_closed`` are the tool's state on the way in and while holding; ``grasp_free``
        checks the tool at the grasp configuration beyond the approach's own test (the 2F-85's
        closing stroke); ``before_lift`` runs once the way in is checked (to take away obstacles that
        stand only for the way in).
        """
        cfg, kin = self.config, self.kin
        kin.detach()

        def free_open(q: FloatArray) -> bool:
            return not kin.in_collision(q, f_open)

        def free_open_but_target(q: FloatArray) -> bool:
            return not kin.in_collision(q, f_open, ignore=(target_body,))

        q_grasp = kin.ik(gc.T_world_tcp, REST_Q, rest_q=REST_Q, restarts=2, rng=self.rng)
        if q_grasp is None:
            return None, "ik"
        if not free_open_but_target(q_grasp) or (grasp_free is not None and not grasp_free(q_grasp)):
            return None, "grasp_collision"
        q_pre = kin.ik(gc.retreat(cfg.approach_m), q_grasp, restarts=0)
        if q_pre is None or not free_open(q_pre):
            return None, "ik"
        approach = straight_line_path(kin, q_pre, gc.T_world_tcp, free_open_but_target)
        if approach is None:
            return None, "approach"
        # Down to the pre-grasp from straight above it: the planner then only works in the free space
        # over the bin (a pre-grasp deep in the bin is a narrow passage for RRTConnect).
        T_hover = gc.retreat(cfg.approach_m)
        T_hover[2, 3] = max(T_hover[2, 3] + 0.02, cfg.lift_z_m)
        rise = straight_line_path(kin, q_pre, T_hover, free_open, step_m=0.02)
        if rise is None:
            return None, "approach"
        descend = rise[::-1].copy()
        if before_lift is not None:
            before_lift()
        T_lift = gc.T_world_tcp.copy()
        T_lift[2, 3] = max(T_lift[2, 3] + 0.05, cfg.lift_z_m)
        kin.attach(self._hulls[target.name], invert_transform(gc.T_world_tcp) @ target.T_world_object)

        def lifting(q: FloatArray) -> bool:
            return not kin.in_collision(q, f_closed, ignore=(target_body,), held_vs_obstacles=False)

        def free_holding(q: FloatArray) -> bool:
            return not kin.in_collision(q, f_closed, ignore=(target_body,))

        lift = straight_line_path(kin, approach[-1], T_lift, lifting, step_m=0.02)
        if lift is None:
            kin.detach()
            return None, "lift"
        release = self.release_pose(self.place_count)
        release[:3, :3] = _yaw_like(release[:3, :3], kin.tcp_pose(lift[-1]))
        q_release = kin.ik(release, lift[-1], rest_q=REST_Q, restarts=4, rng=self.rng)
        if q_release is None:
            kin.detach()
            return None, "transfer"
        transfer = plan_joint_path(
            kin, lift[-1], q_release, free_holding, cfg.planning_timeout_s, seed=self.seed
        )
        kin.detach()
        if not transfer.ok:
            return None, "transfer"
        to_pre = plan_joint_path(kin, q0, descend[0], free_open, cfg.planning_timeout_s, seed=self.seed)
        if not to_pre.ok:
            return None, "path"
        assert to_pre.path is not None and transfer.path is not None
        plan = PickPlan(
            target=target,
            grasp=gc,
            opening_m=opening,
            q_grasp=q_grasp,
            to_pregrasp=np.vstack([to_pre.path, descend[1:]]),
            approach=approach,
            lift=lift,
            transfer=transfer.path,
            planning_time_s=0.0,
            grasps_tried=0,
            targets_tried=0,
        )
        return plan, ""


def _yaw_like(R_target: FloatArray, T_current: FloatArray) -> FloatArray:
    """``R_target`` (top-down) turned about world z so its x axis follows the current tcp's x axis."""
    x = T_current[:3, 0].copy()
    x[2] = 0.0
    if np.linalg.norm(x) < 1e-6:
        return R_target
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, -1.0])
    return np.stack([x, np.cross(z, x), z], axis=1)
