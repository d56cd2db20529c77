"""Planning a pick with the Robotiq 2F-85: grasps across the part from the catalog's hints.

Conventions: those of :mod:`slprnet.demo.pick_planning` (metres, radians, world frame of the bin); the
``tcp`` between the pads, x the closing direction (:mod:`slprnet.demo.robot_model`).

Grasps come from the catalog hints and the mesh's antipodal pairs
(:func:`~slprnet.demo.finger_grasps.antipodal_grasps`), expanded over the part's symmetry, most top-down
first (:func:`~slprnet.demo.grasping.grasp_candidates`); each is centred on the part's material between the
pads, must keep the open fingers' sweep free of observed points (other than the target's own) and close
without the pads meeting the floor; where the fingers would hit something the grasp is tried shallower.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.demo.finger_grasps import antipodal_grasps
from slprnet.demo.grasping import FingerGeometry, GraspCandidate, finger_clearance, grasp_candidates
from slprnet.demo.gripper import FingerOpenings, pads_hold
from slprnet.demo.pick_planning import PickPlanner
from slprnet.demo.pick_types import ObservedPart, PickPlan
from slprnet.demo.robot_model import GRIPPER_MAX_OPENING_M

__all__ = ["FingerPlanner"]

FloatArray = npt.NDArray[np.float64]


class FingerPlanner(PickPlanner):
    """Plans 2F-85 picks (arguments of :class:`~slprnet.demo.pick_planning.PickPlanner`)."""

    def _prepare(self) -> None:
        self.geometry = FingerGeometry()
        self.openings = FingerOpenings(self.kin, self.geometry)
        self._hints: dict[str, tuple[list[Any], list[Any]]] = {}

    def hints(self, name: str) -> tuple[list[Any], list[Any]]:
        """The class's grasps: the catalog's hints, and antipodal pairs of its mesh (computed once)."""
        if name not in self._hints:
            spec = self.specs[name]
            mesh = spec.load_mesh()
            max_width = GRIPPER_MAX_OPENING_M - self.config.min_margin_m
            self._hints[name] = (list(spec.grasps), antipodal_grasps(mesh.vertices, mesh.faces, max_width))
        return self._hints[name]

    def _closing_free(self, target_body: int, f_open: float, f_closed: float) -> Callable[[FloatArray], bool]:
        """The closing stroke's collision test at the grasp.

        The 2F-85's pads travel on a four-bar linkage: closing from wide open they sweep about 10 mm
        further along the approach before they meet the part. A part lying flat on the floor is
        otherwise grasped with pads that close onto the floor and stall there, so the closing stroke is
        checked too (the part itself is allowed: the pads stop on it).
        """
        closing = np.linspace(f_open, max(f_open, f_closed), 5)

        def free(q: FloatArray) -> bool:
            return not any(self.kin.in_collision(q, float(f), ignore=(target_body,)) for f in closing)

        return free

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

    def _plan_target(
        self, target: ObservedPart, target_body: int, cloud: FloatArray, q0: FloatArray
    ) -> tuple[PickPlan | None, str, int]:
        cfg, spec = self.config, self.specs[target.name]
        max_width = GRIPPER_MAX_OPENING_M - cfg.min_margin_m
        # The catalog's hints first (across the part's body: measured to hold better), then the mesh's
        # antipodal pairs, each set most top-down first.
        catalog, mesh = self.hints(target.name)
        candidates = [
            gc
            for hints in (catalog, mesh)
            for gc in grasp_candidates(
                hints, spec.symmetry, spec.extents_m, target.T_world_object, max_width, cfg.min_top_down
            )
        ]
        if not candidates:
            return None, "no grasp hint fits the gripper with a top-down approach", 0
        others = cloud[~(self._target_mask(cloud, target) | self.bin_mask(cloud))]
        counts = dict.fromkeys(
            (
                "failed_before",
                "contact",
                "clearance",
                "ik",
                "grasp_collision",
                "approach",
                "lift",
                "path",
                "transfer",
            ),
            0,
        )
        tried = 0
        for base in candidates[: cfg.max_grasps]:
            tried += 1
            if self.failed_before(base.T_world_tcp, radius_m=0.01):
                counts["failed_before"] += 1
                continue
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
                plan, failed = self._motions(
                    gc,
                    target,
                    target_body,
                    q0,
                    opening,
                    f_open,
                    f_closed,
                    self._closing_free(target_body, f_open, f_closed),
                )
                if plan is not None:
                    return plan, "", tried
                counts[failed] += 1
                if failed != "grasp_collision":
                    break  # shallower, IK and paths are alike: next candidate
        worst = max(counts, key=lambda k: counts[k])
        return None, f"no feasible grasp ({tried} tried; most failed at {worst}: {counts})", tried
