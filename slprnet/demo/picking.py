"""One pick: choose a target and a grasp, plan every motion, execute it in the physics simulation.

Conventions: metres, radians, seconds; world frame of the bin; poses ``T_world_frame`` (4, 4). The picker
only knows what it is told about the parts (:class:`ObservedPart`: class and pose, from the pose
service in the demo) and the depth cloud; the simulation truth is used by the caller to score the
outcome, never here.

A pick, planned completely before the robot moves:

1. targets by height in the pile (the top first), then score;
2. grasps from the catalog hints, expanded over the part's symmetry, most top-down first; each must
   keep the open fingers' sweep free of observed points (other than the target's own), reach by IK
   with the gripper clear of the cell and the other parts, and allow a straight approach from 10 cm
   back and a straight lift out of the bin with the part in hand;
3. joint-space paths (OMPL RRTConnect) from the current configuration to the pre-grasp and from the
   lift to the release pose above the tote, the held part checked with the tool.

Execution: move, approach, close the fingers until they stall, lift, transfer, open, return home.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.demo.grasping import FingerGeometry, GraspCandidate, finger_clearance, grasp_candidates
from slprnet.demo.planning import plan_joint_path, straight_line_path
from slprnet.demo.robot import FINGER_CLOSED, FINGER_OPEN, GRIPPER_MAX_OPENING_M, PAD_LINKS
from slprnet.demo.world import BinPickingCell
from slprnet.geometry.transforms import invert_transform

__all__ = ["ExecutionResult", "ObservedPart", "PickPlan", "Picker", "PickerConfig"]

FloatArray = npt.NDArray[np.float64]

# Top-down, elbow up, wrist over the tool: the configuration IK's null space is pulled towards.
REST_Q = np.array([-0.3, -1.0, 2.0, -2.57, -1.571, 0.0])


@dataclasses.dataclass(frozen=True)
class PickerConfig:
    """Parameters of grasp choice, planning and execution.

    Attributes:
        approach_m: pre-grasp distance back along the approach.
        lift_z_m: tcp height (world) the part is lifted to before the transfer.
        opening_margin_m: the fingers open this much wider than the part, when the stroke allows (6 mm
            a side: poses are within 1-2 mm; ``benchmarks/demo/run_demo_benchmark.py --robot-stack-only
            --objects bunny,candlestick,gear,brick,bracket --min-picks 1000 --max-seeds 8 [--picker
            '{"opening_margin_m": 0.022}']``: 21 of 23 picks with 22 mm, 28 of 29 with 12 mm, the
            narrower fingers fitting between more neighbours).
        min_margin_m: the least extra opening a grasp needs (wider parts are not grasped that way).
        min_top_down: cosine of the largest approach tilt from vertical.
        shallower_steps_m: tcp shifts back along the approach tried when the fingers would hit
            something (grasp higher on the part).
        clearance_points: observed points tolerated in the fingers' way (sensor noise, dropouts).
        min_contact_points: model surface samples (of 1500) that must lie between the pads.
        target_exclusion_m: cloud points this close to the target's model belong to the target.
        max_targets: targets tried per pick before giving up.
        max_grasps: grasp candidates tried per target.
        planning_timeout_s: time limit of one RRTConnect query.
        joint_speed_rad_s: speed of the fastest joint along a path.
        transfer_speed_rad_s: the same while a part is held (slower: less inertia on the grip).
        close_force: torque limit of the finger motor (sets the grip force).
    """

    approach_m: float = 0.08
    lift_z_m: float = 0.45
    opening_margin_m: float = 0.012
    min_margin_m: float = 0.01
    min_top_down: float = 0.5
    shallower_steps_m: tuple[float, ...] = (0.0, 0.005, 0.01, 0.015, 0.02)
    clearance_points: int = 4
    min_contact_points: int = 15
    target_exclusion_m: float = 0.008
    max_targets: int = 6
    max_grasps: int = 24
    planning_timeout_s: float = 2.0
    joint_speed_rad_s: float = 1.2
    close_force: float = 200.0
    transfer_speed_rad_s: float = 0.8


@dataclasses.dataclass
class ObservedPart:
    """What the picker knows about a part.

    Attributes:
        name: catalog class name.
        T_world_object: ``(4, 4)`` pose (estimated by the service in the demo).
        score, visibility: the estimator's confidence and visibility (1 when not estimated).
        ref: the caller's reference (a detection id, a body id).
    """

    name: str
    T_world_object: FloatArray
    score: float = 1.0
    visibility: float = 1.0
    ref: Any = None


@dataclasses.dataclass
class PickPlan:
    """Everything a pick needs, planned before the robot moves."""

    target: ObservedPart
    grasp: GraspCandidate
    opening_m: float
    q_grasp: FloatArray
    to_pregrasp: FloatArray
    approach: FloatArray
    lift: FloatArray
    transfer: FloatArray
    planning_time_s: float
    grasps_tried: int
    targets_tried: int


@dataclasses.dataclass
class ExecutionResult:
    """What happened in the simulation.

    Attributes:
        closed_on_part: both finger pads touched the target body when the fingers stalled (None when the
            caller gave no body to check).
        finger_stall: finger joint position when the fingers stopped.
        lifted: the target body rose with the gripper (None without a body).
        sim_time_s: simulated seconds of the pick.
    """

    closed_on_part: bool | None
    finger_stall: float
    lifted: bool | None
    sim_time_s: float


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
        self._samples: dict[str, FloatArray] = {}
        self._hulls = {o.name: o.hull_vertices for o in cell.objects}
        self._opening_table = self._measure_openings()
        self.place_count = 0
        home = self._release_pose(0, height=0.1)
        q = self.kin.ik(home, REST_Q, rest_q=REST_Q, restarts=8, rng=self.rng)
        if q is None or self.kin.in_collision(q):
            raise RuntimeError("no collision-free home configuration above the tote: check the cell layout")
        self.home_q = q
        self.robot.reset(q)
        self.cell.step(24)

    # -- gripper geometry ----------------------------------------------------------------------------

    def _measure_openings(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(finger angles, opening between the pads' inner faces, how far the pads' tips reach past the
        tcp along the approach) measured on the kinematic model.

        The 2F-85's pads ride a parallel four-bar linkage: they stay parallel but move along the
        approach as they close (about 9 mm between wide open and a 60 mm part), so the reach is a
        function of the opening, anchored at the open gripper's ``FingerGeometry.tip_below_tcp_m``.
        """
        kin, p = self.kin, self.kin.p
        from slprnet.demo.robot import _link_indices

        links = _link_indices(p, kin.body, kin.cid)
        pads = [links[name] for name in PAD_LINKS]
        fingers = np.linspace(FINGER_OPEN, FINGER_CLOSED, 33)
        openings, along = [], []
        tcp = kin.tcp_pose(np.zeros(6))
        for f in fingers:
            kin.set_q(np.zeros(6), float(f))
            a, b = (
                np.array(
                    p.getLinkState(kin.body, j, computeForwardKinematics=True, physicsClientId=kin.cid)[4]
                )
                for j in pads
            )
            openings.append(float(np.linalg.norm(a - b)) - self.geometry.pad_thickness_m)
            along.append(float((0.5 * (a + b) - tcp[:3, 3]) @ tcp[:3, 2]))
        reach = self.geometry.tip_below_tcp_m + (np.asarray(along) - along[0])
        return fingers, np.asarray(openings), reach

    def finger_for(self, opening_m: float) -> float:
        """Finger joint angle that leaves ``opening_m`` between the pads."""
        fingers, openings, _ = self._opening_table
        return float(np.interp(opening_m, openings[::-1], fingers[::-1]))

    def reach_for(self, opening_m: float) -> float:
        """How far past the tcp, along the approach, the pads' tips are when ``opening_m`` apart."""
        _, openings, reach = self._opening_table
        return float(np.interp(opening_m, openings[::-1], reach[::-1]))

    # -- poses ---------------------------------------------------------------------------------------

    def _release_pose(self, index: int, height: float = 0.0) -> FloatArray:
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

    def _bin_mask(self, cloud: FloatArray, margin_m: float = 0.006) -> npt.NDArray[np.bool_]:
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
        others = cloud[~(self._target_mask(cloud, target) | self._bin_mask(cloud))]
        counts = dict.fromkeys(
            ("contact", "clearance", "ik", "grasp_collision", "approach", "lift", "path", "transfer"), 0
        )
        tried = 0
        for base in candidates[: cfg.max_grasps]:
            tried += 1
            opening = min(GRIPPER_MAX_OPENING_M, base.width_m + cfg.opening_margin_m)
            f_open = self.finger_for(opening)
            reach = self.reach_for(base.width_m)
            for back in cfg.shallower_steps_m:
                if back > 0 and not _pads_hold(base.depth_m, back, reach):
                    break
                gc, contact_width, n_contact = self._centre_on_part(
                    base.shifted(back), target, opening, reach
                )
                if n_contact < cfg.min_contact_points:
                    counts["contact"] += 1
                    continue
                f_closed = self.finger_for(max(0.0, contact_width - 0.004))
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
        release = self._release_pose(self.place_count)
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
        inner = cloud[~self._bin_mask(cloud, 0.01)]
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
        self.place_count += 1
        home = self.plan_home()
        if home is not None:
            self.follow(home)
        cell.settle(1.0)
        stage("home")
        return ExecutionResult(closed, stall, lifted, cell.sim_time - t0)


def _pads_hold(depth_m: float, back_m: float, reach_m: float, min_overlap_m: float = 0.008) -> bool:
    """Whether pads still overlap a part of ``depth_m`` along the approach by ``min_overlap_m`` when the
    tcp sits ``back_m`` before the part's centre (pads span from 28 mm before the tcp to ``reach_m``
    past it, :meth:`Picker.reach_for`)."""
    lo = max(-depth_m / 2.0, -back_m - FingerGeometry.pad_top_m)
    hi = min(depth_m / 2.0, -back_m + reach_m)
    return hi - lo >= min(min_overlap_m, 0.6 * depth_m)


def _yaw_like(R_target: FloatArray, T_current: FloatArray) -> FloatArray:
    """``R_target`` (top-down) turned about world z so its x axis follows the current tcp's x axis."""
    x = T_current[:3, 0].copy()
    x[2] = 0.0
    if np.linalg.norm(x) < 1e-6:
        return R_target
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, -1.0])
    return np.stack([x, np.cross(z, x), z], axis=1)
