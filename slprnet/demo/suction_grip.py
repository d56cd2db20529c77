"""The suction cup in the physics client: it seals where the part's true surface allows, holds the part
by a constraint while the seal holds, and lets go when the load tears it off.

Conventions: those of :mod:`slprnet.demo.suction` (metres, newtons; the suction tool's ``tcp`` at its
cup's lip, z along the approach). This is the simulation's side: what lies under the cup and where the
part really is come from pybullet (the planner never sees them).

The bellows is soft: the cup link does not collide with the parts (the stem and the vacuum generator do),
so a lip pressed onto a part is stopped by the seal test, not by the part's convex collision hull, which
bridges concave faces a real cup reaches. While a part is held its acceleration is measured every
physics step over a short window and the hold's margin (:func:`~slprnet.demo.suction.hold_margin`)
checked; the constraint is removed when it reaches zero.
"""

from __future__ import annotations

import collections
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.demo.robot_model import CUP_LINK, link_indices, matrix_to_pose
from slprnet.demo.suction import Caster, SuctionCup, hold_margin, mesh_caster, seal_on
from slprnet.demo.world import BinPickingCell, Part
from slprnet.geometry.transforms import invert_transform

__all__ = ["SuctionGrip"]

FloatArray = npt.NDArray[np.float64]


class SuctionGrip:
    """The vacuum of the suction tool on ``cell``'s robot.

    Args:
        cell: the work cell (its robot carries the suction tool).
        cup: the cup (the robot model's).
        window_s: the span over which a held part's acceleration is measured (the constraint's stiffness
            makes single-step differences ring).
    """

    def __init__(self, cell: BinPickingCell, cup: SuctionCup, window_s: float = 0.025) -> None:
        self.cell = cell
        self.p = cell.p
        self.cup = cup
        # The arm carrying the cup (a cell with a tool changer has one arm per tool).
        self.robot = robot = cell.robot
        self.cup_link = link_indices(self.p, robot.body, cell.cid)[CUP_LINK]
        self.window = max(2, round(window_s / cell.time_step))
        self.held: tuple[Part, int, float] | None = None
        self._velocities: collections.deque[FloatArray] = collections.deque(maxlen=self.window + 1)
        self.min_margin = float("inf")
        self.lost: dict[str, Any] | None = None
        self._soft: set[int] = set()
        cell.step_hooks.append(self._on_step)

    def soften(self) -> None:
        """No collision between the cup (the bellows) and any part."""
        for part in self.cell.parts:
            if part.body not in self._soft:
                self.p.setCollisionFilterPair(
                    self.robot.body, part.body, self.cup_link, -1, 0, physicsClientId=self.cell.cid
                )
                self._soft.add(part.body)

    def _part_under_cup(self, T_tcp: FloatArray) -> tuple[Part, Caster] | None:
        """The part whose true surface the cup's axis meets first within the lip's reach."""
        cell = self.cell
        a, z = T_tcp[:3, 3], T_tcp[:3, 2]
        best: tuple[float, Part, Caster] | None = None
        for part in cell.parts:
            obj = cell.objects[part.object_index]
            T_obj = cell.pose(part)
            if np.linalg.norm(T_obj[:3, 3] - a) > obj.diameter_m:
                continue
            cast = mesh_caster(obj.vertices, obj.faces, T_obj)
            t = float(cast((a - 0.02 * z)[None], z[None])[0]) - 0.02
            if t <= self.cup.reach_m + 0.01 and (best is None or t < best[0]):
                best = (t, part, cast)
        return None if best is None else (best[1], best[2])

    def engage(self) -> dict[str, Any]:
        """Switch the vacuum on where the cup is: seal and hold the part under it, or say why not."""
        cell = self.cell
        T_tcp = self.robot.tcp_pose()
        under = self._part_under_cup(T_tcp)
        if under is None:
            return {"sealed": False, "reason": "no part under the cup", "body": None}
        part, cast = under
        T_obj = cell.pose(part)
        seal = seal_on(cast, T_tcp, self.cup)
        out: dict[str, Any] = {
            "sealed": seal.ok,
            "reason": seal.reason,
            "body": part.body,
            "tilt_deg": None if not np.isfinite(seal.tilt_deg) else round(seal.tilt_deg, 1),
        }
        if not seal.ok:
            return out
        p, cid = self.p, cell.cid
        pos, quat = matrix_to_pose(invert_transform(T_obj) @ T_tcp)
        constraint = p.createConstraint(
            self.robot.body,
            self.robot.tcp,
            part.body,
            -1,
            p.JOINT_FIXED,
            [0, 0, 0],
            parentFramePosition=[0, 0, 0],
            childFramePosition=pos,
            childFrameOrientation=quat,
            physicsClientId=cid,
        )
        p.changeConstraint(constraint, maxForce=20.0 * self.cup.force_n, physicsClientId=cid)
        mass = float(p.getDynamicsInfo(part.body, -1, physicsClientId=cid)[0])
        self.held = (part, constraint, mass)
        self._velocities.clear()
        self.min_margin, self.lost = float("inf"), None
        out["com_offset_mm"] = round(float(np.linalg.norm(T_obj[:3, 3] - T_tcp[:3, 3])) * 1000.0, 1)
        return out

    def release(self) -> None:
        """Vent the cup: the part, if held, is let go."""
        if self.held is not None:
            self.p.removeConstraint(self.held[1], physicsClientId=self.cell.cid)
            self.held = None

    def _on_step(self) -> None:
        if self.held is None:
            return
        part, _, mass = self.held
        cell = self.cell
        self._velocities.append(np.asarray(self.p.getBaseVelocity(part.body, physicsClientId=cell.cid)[0]))
        if len(self._velocities) <= self.window:
            return
        acc = (self._velocities[-1] - self._velocities[0]) / (self.window * cell.time_step)
        T_tcp = self.robot.tcp_pose()
        com = cell.pose(part)[:3, 3]
        margin = hold_margin(self.cup, mass, T_tcp, com, acc)
        self.min_margin = min(self.min_margin, margin)
        if margin <= 0.0:
            self.lost = {
                "at_sim_time_s": round(cell.sim_time, 3),
                "acceleration_m_s2": round(float(np.linalg.norm(acc)), 2),
                "com_offset_mm": round(float(np.linalg.norm(com - T_tcp[:3, 3])) * 1000.0, 1),
            }
            self.release()
