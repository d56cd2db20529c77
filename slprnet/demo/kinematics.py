"""The kinematics client: the robot, the static cell and obstacles in a pybullet client without dynamics.

Conventions: those of :mod:`slprnet.demo.robot_model` (metres, radians, world frame of the bin, ``tcp``
between the finger pads, joint vectors ``(6,)`` in :data:`~slprnet.demo.robot_model.ARM_JOINTS` order).
It answers forward and inverse kinematics and collision queries by resetting joints freely, which the
physics client (:class:`slprnet.demo.robot.Robot`) must not do while it holds a part.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from slprnet.demo.robot_model import (
    ARM_JOINTS,
    ARM_LOWER,
    ARM_UPPER,
    CUP_LINK,
    DRIVE_JOINT,
    FINGER_OPEN,
    GRIPPER_PREFIX,
    MIMIC_JOINTS,
    TCP_LINK,
    FloatArray,
    RobotModel,
    joint_indices,
    link_indices,
    load_robot,
    matrix_to_pose,
    pose_to_matrix,
)
from slprnet.scenes.physics import import_pybullet

__all__ = ["Kinematics"]


class Kinematics:
    """A kinematics-only pybullet client: the robot, the static scene and obstacles, no dynamics.

    Args:
        model: the same robot model as the physics client's.
    """

    def __init__(self, model: RobotModel) -> None:
        self.p = import_pybullet()
        p = self.p
        self.cid = int(p.connect(p.DIRECT))
        self.model = model
        self.body = load_robot(p, model, self.cid, flags=p.URDF_USE_SELF_COLLISION)
        joints = joint_indices(p, self.body, self.cid)
        links = link_indices(p, self.body, self.cid)
        self.arm = [joints[name] for name in ARM_JOINTS]
        # The suction tool has no moving joint: no drive, no linkage, no pads.
        self.drive: int | None = joints.get(DRIVE_JOINT)
        self.mimic = [(joints[name], m) for name, m in MIMIC_JOINTS if name in joints]
        self.tcp = links[TCP_LINK]
        self.gripper_links = [i for name, i in links.items() if name.startswith(GRIPPER_PREFIX)] + [self.tcp]
        # Links that give way to parts (the suction cup's bellows): checked against the cell only, as in
        # the physics client; the observed cloud's clearance test covers them near parts.
        self.soft_links = {links[CUP_LINK]} if CUP_LINK in links else set()
        self.n_joints = p.getNumJoints(self.body, physicsClientId=self.cid)
        self.static: list[int] = []
        self.obstacles: list[int] = []
        # Collision shapes loaded from files, by path: a planner places a part's shape once per grasp
        # it checks, and pybullet shares one shape between bodies.
        self._file_shapes: dict[str, int] = {}
        # Robot links allowed to touch a given static body (the base stands on its pedestal).
        self._touching: dict[int, set[int]] = {}
        self.base_links = {-1} | {
            links[n] for n in ("base_link_inertia", "base", "shoulder_link") if n in links
        }
        self._allowed: set[tuple[int, int]] = self._adjacent_pairs()
        self.movable = [
            j
            for j in range(self.n_joints)
            if p.getJointInfo(self.body, j, physicsClientId=self.cid)[2] != p.JOINT_FIXED
        ]
        self.arm_slots = [self.movable.index(j) for j in self.arm]
        self.held: tuple[int, FloatArray] | None = None
        self.held_tolerance_m = 0.004

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.p.disconnect(physicsClientId=self.cid)

    def _adjacent_pairs(self) -> set[tuple[int, int]]:
        """Link pairs of the robot that touch by construction, excluded from the self-collision test.

        Links joined by fixed joints form one rigid group; two links may touch when they are in one
        group or in groups joined by a moving joint (neighbours in the chain). The gripper's linkage
        overlaps itself by design, so all its links are mutually allowed.
        """
        p, cid = self.p, self.cid
        info = [p.getJointInfo(self.body, j, physicsClientId=cid) for j in range(self.n_joints)]
        group = {-1: -1}
        for j, ji in enumerate(info):  # pybullet lists a parent before its children
            group[j] = group[ji[16]] if ji[2] == p.JOINT_FIXED else j
        neighbours = {(group[ji[16]], group[j]) for j, ji in enumerate(info) if ji[2] != p.JOINT_FIXED}
        links = list(group)
        pairs = set()
        gripper = set(self.gripper_links)
        for a in links:
            for b in links:
                if a >= b:
                    continue
                ga, gb = group[a], group[b]
                if (
                    ga == gb
                    or (ga, gb) in neighbours
                    or (gb, ga) in neighbours
                    or (a in gripper and b in gripper)
                ):
                    pairs.add((a, b))
        return pairs

    # -- scene ---------------------------------------------------------------------------------------

    def add_box(
        self,
        half_extents: Sequence[float],
        position: Sequence[float],
        static: bool = True,
        touching_links: Sequence[int] = (),
    ) -> int:
        """A box obstacle; ``touching_links`` are robot links allowed to touch it (e.g. the base)."""
        p, cid = self.p, self.cid
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half_extents), physicsClientId=cid)
        body = int(p.createMultiBody(0.0, shape, -1, list(position), physicsClientId=cid))
        (self.static if static else self.obstacles).append(body)
        if touching_links:
            self._touching[body] = set(touching_links)
        return body

    def add_hull(self, vertices: npt.ArrayLike, T_world: npt.ArrayLike) -> int:
        """An obstacle with the convex hull of ``vertices`` (V, 3) at pose ``T_world`` (4, 4)."""
        p, cid = self.p, self.cid
        shape = p.createCollisionShape(
            p.GEOM_MESH, vertices=np.asarray(vertices, dtype=np.float64).tolist(), physicsClientId=cid
        )
        pos, quat = matrix_to_pose(T_world)
        body = int(p.createMultiBody(0.0, shape, -1, pos, quat, physicsClientId=cid))
        self.obstacles.append(body)
        return body

    def add_shape_file(self, path: str, T_world: npt.ArrayLike) -> int:
        """An obstacle whose shape is a mesh file (a compound of convex pieces) at ``T_world`` (4, 4)."""
        p, cid = self.p, self.cid
        shape = self._file_shapes.get(str(path))
        if shape is None:
            shape = int(p.createCollisionShape(p.GEOM_MESH, fileName=str(path), physicsClientId=cid))
            self._file_shapes[str(path)] = shape
        pos, quat = matrix_to_pose(T_world)
        body = int(p.createMultiBody(0.0, shape, -1, pos, quat, physicsClientId=cid))
        self.obstacles.append(body)
        return body

    def remove_obstacle(self, body: int) -> None:
        if body in self.obstacles:
            self.obstacles.remove(body)
            self.p.removeBody(body, physicsClientId=self.cid)

    def clear_obstacles(self) -> None:
        for body in self.obstacles:
            self.p.removeBody(body, physicsClientId=self.cid)
        self.obstacles = []

    # -- queries -------------------------------------------------------------------------------------

    def set_q(self, q: npt.ArrayLike, finger: float = FINGER_OPEN) -> None:
        p, cid = self.p, self.cid
        for j, v in zip(self.arm, np.asarray(q, dtype=np.float64), strict=True):
            p.resetJointState(self.body, j, float(v), physicsClientId=cid)
        if self.drive is not None:
            p.resetJointState(self.body, self.drive, finger, physicsClientId=cid)
        for j, m in self.mimic:
            p.resetJointState(self.body, j, m * finger, physicsClientId=cid)

    def tcp_pose(self, q: npt.ArrayLike) -> FloatArray:
        """``(4, 4)`` ``T_world_tcp`` at joint positions ``q`` (6,)."""
        self.set_q(q)
        state = self.p.getLinkState(
            self.body, self.tcp, computeForwardKinematics=True, physicsClientId=self.cid
        )
        return pose_to_matrix(state[4], state[5])

    def ik(
        self,
        T_world_tcp: npt.ArrayLike,
        seed_q: npt.ArrayLike,
        tol_m: float = 1e-3,
        tol_rad: float = 1e-2,
        restarts: int = 3,
        rng: np.random.Generator | None = None,
        rest_q: npt.ArrayLike | None = None,
    ) -> FloatArray | None:
        """Joint positions ``(6,)`` that put the ``tcp`` at ``T_world_tcp``, or ``None``.

        pybullet's damped least squares IK is run from ``seed_q`` (and, if it misses the tolerance, from
        ``restarts`` random starts). With ``rest_q`` its first iterations pull the null space towards
        that configuration (e.g. elbow up, wrist down), then plain iterations refine to the tolerance.
        Solutions outside the planning limits are wrapped by 2 pi or rejected.
        """
        p, cid = self.p, self.cid
        target = np.asarray(T_world_tcp, dtype=np.float64)
        if target.shape != (4, 4):
            raise ValueError(f"T_world_tcp must have shape (4, 4), got {target.shape}")
        pos, quat = matrix_to_pose(target)
        rng = rng or np.random.default_rng(0)
        starts = [np.asarray(seed_q, dtype=np.float64)] + [
            rng.uniform(ARM_LOWER / 2, ARM_UPPER / 2) for _ in range(restarts)
        ]
        null = {}
        if rest_q is not None:
            rest = [0.0] * len(self.movable)
            for slot, value in zip(self.arm_slots, np.asarray(rest_q, dtype=np.float64), strict=True):
                rest[slot] = float(value)
            lower = [-2 * np.pi] * len(self.movable)
            upper = [2 * np.pi] * len(self.movable)
            for slot, lo, hi in zip(self.arm_slots, ARM_LOWER, ARM_UPPER, strict=True):
                lower[slot], upper[slot] = float(lo), float(hi)
            ranges = [hi - lo for lo, hi in zip(lower, upper, strict=True)]
            null = {"lowerLimits": lower, "upperLimits": upper, "jointRanges": ranges, "restPoses": rest}
        for start in starts:
            self.set_q(start)
            q = start
            for it in range(6):  # each call starts from the previous solution
                extra = null if it < 2 else {}
                sol = p.calculateInverseKinematics(
                    self.body,
                    self.tcp,
                    pos,
                    quat,
                    maxNumIterations=200,
                    residualThreshold=1e-6,
                    physicsClientId=cid,
                    **extra,
                )
                q = np.array([sol[i] for i in self.arm_slots])
                self.set_q(q)
            wrapped = _wrap_into(q, ARM_LOWER, ARM_UPPER)
            if wrapped is None:
                continue
            reached = self.tcp_pose(wrapped)
            err_t = float(np.linalg.norm(reached[:3, 3] - target[:3, 3]))
            cos = (np.trace(reached[:3, :3].T @ target[:3, :3]) - 1.0) / 2.0
            err_r = float(np.arccos(np.clip(cos, -1.0, 1.0)))
            if err_t <= tol_m and err_r <= tol_rad:
                return wrapped
        return None

    # -- a part held by the gripper -----------------------------------------------------------------

    def attach(self, hull_vertices: npt.ArrayLike, T_tcp_object: npt.ArrayLike) -> None:
        """Make a part (its convex hull, at ``T_tcp_object`` (4, 4)) move with the tool in the checks."""
        self.detach()
        p, cid = self.p, self.cid
        shape = p.createCollisionShape(
            p.GEOM_MESH, vertices=np.asarray(hull_vertices, dtype=np.float64).tolist(), physicsClientId=cid
        )
        self.held = (
            int(p.createMultiBody(0.0, shape, -1, [0, 0, -10], physicsClientId=cid)),
            np.asarray(T_tcp_object),
        )

    def detach(self) -> None:
        if self.held is not None:
            self.p.removeBody(self.held[0], physicsClientId=self.cid)
            self.held = None

    def in_collision(
        self,
        q: npt.ArrayLike,
        finger: float = FINGER_OPEN,
        ignore: Sequence[int] = (),
        margin_m: float = 0.0,
        held_vs_obstacles: bool = True,
    ) -> bool:
        """Whether the robot at ``q`` (6,), or the part it holds, touches the cell, an obstacle (except
        those in ``ignore``) or the robot itself.

        ``held_vs_obstacles=False`` checks the held part against the static cell only: a part lifted out
        of a pile rubs its neighbours on the way up, which is no reason to refuse the lift.
        """
        p, cid = self.p, self.cid
        self.set_q(q, finger)
        held = None
        if self.held is not None:
            held = self.held[0]
            state = p.getLinkState(self.body, self.tcp, computeForwardKinematics=True, physicsClientId=cid)
            pos, quat = matrix_to_pose(pose_to_matrix(state[4], state[5]) @ self.held[1])
            p.resetBasePositionAndOrientation(held, pos, quat, physicsClientId=cid)
        p.performCollisionDetection(physicsClientId=cid)
        for body in self.static + self.obstacles:
            if body in ignore:
                continue
            allowed = self._touching.get(body, ())
            soft = self.soft_links if body in self.obstacles else set()
            for c in p.getClosestPoints(self.body, body, margin_m, physicsClientId=cid):
                if c[3] not in allowed and c[3] not in soft:
                    return True
            check_held = held is not None and (held_vs_obstacles or body in self.static)
            # The held part rests against its neighbours and the walls where it was picked: contacts
            # shallower than held_tolerance_m are that, not a collision of the motion.
            if check_held and any(
                c[8] < -self.held_tolerance_m
                for c in p.getClosestPoints(held, body, 0.0, physicsClientId=cid)
            ):
                return True
        if held is not None:
            grip = set(self.gripper_links)
            for c in p.getClosestPoints(self.body, held, 0.0, physicsClientId=cid):
                if c[3] not in grip:
                    return True
        for a, b in ((c[3], c[4]) for c in p.getContactPoints(self.body, self.body, physicsClientId=cid)):
            if (min(a, b), max(a, b)) not in self._allowed:
                return True
        return False

    def contacts(
        self, q: npt.ArrayLike, finger: float = FINGER_OPEN, ignore: Sequence[int] = ()
    ) -> list[tuple[int, str]]:
        """``(body, robot link name)`` pairs in contact at ``q``, for diagnostics (``body`` -1: itself)."""
        p, cid = self.p, self.cid
        names = {v: k for k, v in link_indices(p, self.body, cid).items()}
        names[-1] = "base"
        self.set_q(q, finger)
        p.performCollisionDetection(physicsClientId=cid)
        out = []
        for body in self.static + self.obstacles:
            if body in ignore:
                continue
            allowed = self._touching.get(body, ())
            out += [
                (body, names[c[3]])
                for c in p.getClosestPoints(self.body, body, 0.0, physicsClientId=cid)
                if c[3] not in allowed
            ]
        for c in p.getContactPoints(self.body, self.body, physicsClientId=cid):
            if (min(c[3], c[4]), max(c[3], c[4])) not in self._allowed:
                out.append((-1, f"{names[c[3]]}/{names[c[4]]}"))
        return sorted(set(out))


def _wrap_into(q: FloatArray, lower: FloatArray, upper: FloatArray) -> FloatArray | None:
    """``q`` with each angle shifted by multiples of 2 pi into ``[lower, upper]``, or None if impossible."""
    out = q.copy()
    for i in range(len(out)):
        while out[i] > upper[i]:
            out[i] -= 2 * np.pi
        while out[i] < lower[i]:
            out[i] += 2 * np.pi
        if out[i] > upper[i]:
            return None
    return out
