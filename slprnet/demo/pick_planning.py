"""Planning one pick, completely, before the robot moves: target, grasp, and every motion.

Conventions: metres, radians, seconds; world frame of the bin; poses ``T_world_frame`` (4, 4). The planner
only knows what it is told about the parts (:class:`~slprnet.demo.pick_types.ObservedPart`: class and
pose, from the pose service in the demo) and the depth cloud; the simulation truth is used by the caller
to score the outcome, never here.

1. targets by height in the pile (the top first), then score;
2. grasps from the catalog hints, expanded over the part's symmetry, most top-down first; each must
   keep the open fingers' sweep free of observed points (other than the target's own), reach by IK
   with the gripper clear of the cell and the other parts, and allow a straight approach from 10 cm
   back and a straight lift out of the bin with the part in hand;
3. joint-space paths (OMPL RRTConnect) from the current configuration to the pre-grasp and from the
   lift to the release pose above the tote, the held part checked with the tool.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.demo.grasping import FingerGeometry, GraspCandidate, finger_clearance, grasp_candidates
from slprnet.demo.gripper import FingerOpenings, pads_hold
from slprnet.demo.pick_types import REST_Q, ObservedPart, PickerConfig, PickPlan
from slprnet.demo.planning import plan_joint_path, straight_line_path
from slprnet.demo.robot_model import GRIPPER_MAX_OPENING_M
from slprnet.demo.world import BinPickingCell
from slprnet.geometry.transforms import invert_transform

__all__ = ["PickPlanner"]

FloatArray = npt.NDArray[np.float64]


class PickPlanner:
    """Plans picks in a :class:`BinPickingCell` with its kinematics client.

    Args:
        cell: the work cell.
        specs: catalog ``ObjectSpec`` by class name (grasp hints, symmetry, extents, surface samples).
        config: picking parameters.
        seed: seed of the planner.
        rng: source of the IK restarts (shared with the caller, whose own IK queries draw from it too).
        geometry: the fingers' dimensions.
    """

    def __init__(
        self,
        cell: BinPickingCell,
        specs: dict[str, Any],
        config: PickerConfig,
        seed: int,
        rng: np.random.Generator,
        geometry: FingerGeometry,
    ) -> None:
        self.cell = cell
        self.kin = cell.kin
        self.robot = cell.robot
        self.specs = specs
        self.config = config
        self.seed = seed
        self.rng = rng
        self.geometry = geometry
        self._samples: dict[str, FloatArray] = {}
        self._hulls = {o.name: o.hull_vertices for o in cell.objects}
        self.openings = FingerOpenings(self.kin, geometry)
        # Parts released so far: successive releases spread over the tote (the executor counts them).
        self.place_count = 0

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

    def _centre_on_part(
        self, gc: GraspCandidate, target: ObservedPart, opening: float, reach: float
    ) -> tuple[GraspCandidate, float, int]:
        """Centre the grasp on the part's material between the pads.

        The hints grasp across the bounding box; where the part is thinner there (a candlestick's stem)
        the pads would close off-centre and push it sideways. The model's surface points inside the
        pads' strip (22 mm wide, pad height) give the width actually held and its centre, to which the
        tcp is moved along the closing axis.

        Returns:
            The re-centred grasp, the held width (metres) and the number of model points held.
        """
        T = target.T_world_object
        model = self._model_points(target.name) @ T[:3, :3].T + T[:3, 3]
        R, t = gc.T_world_tcp[:3, :3], gc.T_world_tcp[:3, 3]
        local = (model - t) @ R
        top = self.geometry.pad_top_m
        strip = (np.abs(local[:, 1]) <= 0.011) & (local[:, 2] >= -top) & (local[:, 2] <= reach)
        strip &= np.abs(local[:, 0]) <= opening / 2.0
        if not strip.any():
            return gc, 0.0, 0
        x = local[strip, 0]
        centre = 0.5 * (float(x.max()) + float(x.min()))
        T_new = gc.T_world_tcp.copy()
        T_new[:3, 3] = t + centre * R[:, 0]
        return dataclasses.replace(gc, T_world_tcp=T_new), float(x.max() - x.min()), int(strip.sum())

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
        cfg, spec = self.config, self.specs[target.name]
        max_width = GRIPPER_MAX_OPENING_M - cfg.min_margin_m
        candidates = grasp_candidates(
            spec.grasps, spec.symmetry, spec.extents_m, target.T_world_object, max_width, cfg.min_top_down
        )
        if not candidates:
            return None, "no grasp hint fits the gripper with a top-down approach", 0
        others = cloud[~(self._target_mask(cloud, target) | self.bin_mask(cloud))]
        counts = dict.fromkeys(
            ("contact", "clearance", "ik", "grasp_collision", "approach", "lift", "path", "transfer"), 0
        )
        tried = 0
        for base in candidates[: cfg.max_grasps]:
            tried += 1
            opening = min(GRIPPER_MAX_OPENING_M, base.width_m + cfg.opening_margin_m)
            f_open = self.openings.finger_for(opening)
            reach = self.openings.reach_for(base.width_m)
            for back in cfg.shallower_steps_m:
                if back > 0 and not pads_hold(base.depth_m, back, reach):
                    break
                gc, contact_width, n_contact = self._centre_on_part(
                    base.shifted(back), target, opening, reach
                )
                if n_contact < cfg.min_contact_points:
                    counts["contact"] += 1
                    continue
                f_closed = self.openings.finger_for(max(0.0, contact_width - 0.004))
                if (
                    finger_clearance(others, gc.T_world_tcp, opening, cfg.approach_m, self.geometry)
                    > cfg.clearance_points
                ):
                    counts["clearance"] += 1
                    continue
                plan, failed = self._motions(gc, target, target_body, q0, opening, f_open, f_closed)
                if plan is not None:
                    return plan, "", tried
                counts[failed] += 1
                if failed != "grasp_collision":
                    break  # shallower, IK and paths are alike: next candidate
        worst = max(counts, key=lambda k: counts[k])
        return None, f"no feasible grasp ({tried} tried; most failed at {worst}: {counts})", tried

    def _motions(
        self,
        gc: GraspCandidate,
        target: ObservedPart,
        target_body: int,
        q0: FloatArray,
        opening: float,
        f_open: float,
        f_closed: float,
    ) -> tuple[PickPlan | None, str]:
        cfg, kin = self.config, self.kin
        kin.detach()

        def free_open(q: FloatArray) -> bool:
            return not kin.in_collision(q, f_open)

        def free_open_but_target(q: FloatArray) -> bool:
            return not kin.in_collision(q, f_open, ignore=(target_body,))

        q_grasp = kin.ik(gc.T_world_tcp, REST_Q, rest_q=REST_Q, restarts=2, rng=self.rng)
        if q_grasp is None:
            return None, "ik"
        # The 2F-85's pads travel on a four-bar linkage: closing from wide open they sweep about 10 mm
        # further along the approach before they meet the part. A part lying flat on the floor is
        # otherwise grasped with pads that close onto the floor and stall there, so the closing stroke
        # is checked too (the part itself is allowed: the pads stop on it).
        closing = np.linspace(f_open, max(f_open, f_closed), 5)
        if any(kin.in_collision(q_grasp, float(f), ignore=(target_body,)) for f in closing):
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
