"""Planning a pick with the suction tool: a sealing site of the part's mesh, taken from above.

Conventions: those of :mod:`slprnet.demo.pick_planning` (metres, radians, world frame of the bin); the
suction tool's ``tcp`` at its cup's lip, z along the approach (:mod:`slprnet.demo.suction`).

Per target, the mesh's sealing sites mapped through the estimated pose, ranked by the hold's margin and
how vertical the approach is (:func:`~slprnet.demo.suction_grasps.suction_candidates`); each must lie on
a face the camera sees (observed points of the target under the cup), sweep the cup, stem and vacuum
generator through observed space free of other points, and pass the motions' checks; the lip is driven
``suction_press_m`` past the surface to compress the bellows.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from slprnet.demo.pick_planning import PickPlanner
from slprnet.demo.pick_types import ObservedPart, PickPlan
from slprnet.demo.suction_grasps import (
    SuctionSites,
    cup_clearance,
    suction_candidates,
    suction_sites,
    worst_hold_margin,
)
from slprnet.geometry.transforms import invert_transform

__all__ = ["SuctionPlanner"]

FloatArray = npt.NDArray[np.float64]


class SuctionPlanner(PickPlanner):
    """Plans suction picks (arguments of :class:`~slprnet.demo.pick_planning.PickPlanner`)."""

    def _prepare(self) -> None:
        cell = self.cell
        self.cup = cell.robot.model.cup
        self._sites: dict[str, SuctionSites] = {}
        # The part's weight is what an integrator knows of it: the nominal mass of its type.
        density = cell.config.physics.density_kg_m3
        self.mass = {o.name: max(density * o.hull_volume_m3, 1e-3) for o in cell.objects}

    def sites(self, name: str) -> SuctionSites:
        """The class's sealing sites (object frame), computed once."""
        if name not in self._sites:
            spec = self.specs[name]
            mesh = spec.load_mesh()
            self._sites[name] = suction_sites(
                mesh.vertices,
                mesh.faces,
                spec.symmetry,
                self.cup,
                tolerance_m=self.config.suction_site_tolerance_m,
            )
        return self._sites[name]

    def _seen(self, own: FloatArray, T_world_tcp: FloatArray) -> int:
        """Observed points of the target on the lip's plane inside the cup's footprint."""
        local = (own - T_world_tcp[:3, 3]) @ T_world_tcp[:3, :3]
        under = (np.hypot(local[:, 0], local[:, 1]) <= self.cup.radius_m) & (np.abs(local[:, 2]) <= 0.004)
        return int(np.count_nonzero(under))

    def _plan_target(
        self, target: ObservedPart, target_body: int, cloud: FloatArray, q0: FloatArray
    ) -> tuple[PickPlan | None, str, int]:
        cfg = self.config
        sites = self.sites(target.name)
        if not len(sites):
            cup_mm, off_mm = 2000 * self.cup.radius_m, 1000 * cfg.suction_site_tolerance_m
            why = f"no surface of a {target.name} seals a {cup_mm:.0f} mm cup {off_mm:.0f} mm off its site"
            return None, why, 0
        candidates = suction_candidates(
            sites,
            target.T_world_object,
            self.cup,
            self.mass[target.name],
            cfg.min_top_down,
            cfg.suction_design_acceleration_m_s2,
            cfg.suction_min_hold_margin,
            centre_world=np.array([0.0, 0.0, self.cell.bin.inner_z / 2]),
        )
        if not candidates:
            return None, "no sealing site faces up with the hold to lift the part", 0
        mine = self._target_mask(cloud, target)
        own = cloud[mine]
        others = cloud[~(mine | self.bin_mask(cloud))]
        # The target's own shape (its convex pieces, not the hull the other checks ignore) for the way
        # in: the stem and the vacuum generator must clear the rest of the part; the cup, soft, may
        # touch it.
        k = next(i for i, o in enumerate(self.cell.objects) if o.name == target.name)
        shape_file = str(self.cell.collision_file(k))
        stages = ("failed_before", "unseen", "clearance", "ik", "grasp_collision", "approach", "lift", "path")
        counts = dict.fromkeys((*stages, "transfer", "hold_in_transfer"), 0)
        tried = 0
        for gc in candidates[: cfg.max_grasps]:
            tried += 1
            if self.failed_before(gc.T_world_tcp):
                counts["failed_before"] += 1
                continue
            if self._seen(own, gc.T_world_tcp) < cfg.min_seen_points:
                counts["unseen"] += 1
                continue
            if cup_clearance(others, gc.T_world_tcp, self.cup, cfg.approach_m) > cfg.clearance_points:
                counts["clearance"] += 1
                continue
            pressed = gc.shifted(-cfg.suction_press_m)
            own_shape = self.kin.add_shape_file(shape_file, target.T_world_object)

            def drop_own_shape(body: int = own_shape) -> None:
                self.kin.remove_obstacle(body)

            try:
                plan, failed = self._motions(
                    pressed, target, target_body, q0, 0.0, 0.0, 0.0, before_lift=drop_own_shape
                )
            finally:
                self.kin.remove_obstacle(own_shape)
            if plan is not None and self._holds_on_the_way(plan, gc.acceleration_m_s2):
                plan.motion_scale = gc.acceleration_m_s2 / cfg.suction_design_acceleration_m_s2
                return plan, "", tried
            counts[failed or "hold_in_transfer"] += 1
        worst = max(counts, key=lambda k: counts[k])
        return None, f"no feasible suction grasp ({tried} tried; most failed at {worst}: {counts})", tried

    def _holds_on_the_way(self, plan: PickPlan, acceleration_m_s2: float) -> bool:
        """Whether the cup holds the part all along the lift and the transfer: the arm turns the tool on
        the way, and a part hanging under a tilted cup loads it with a moment it did not have at the
        pick."""
        T_grasp = plan.grasp.T_world_tcp
        com_in_tcp = invert_transform(T_grasp) @ np.append(plan.target.T_world_object[:3, 3], 1.0)
        mass = self.mass[plan.target.name]
        path = np.vstack([plan.lift, plan.transfer])
        for q in path[:: max(1, len(path) // 40)]:
            T = self.kin.tcp_pose(q)
            com = (T @ com_in_tcp)[:3]
            if (
                worst_hold_margin(self.cup, mass, T, com, acceleration_m_s2)
                < self.config.suction_min_hold_margin
            ):
                return False
        return True
