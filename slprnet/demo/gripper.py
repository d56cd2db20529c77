"""The Robotiq 2F-85's opening as a function of its finger joint, measured on the kinematic model.

Conventions: metres, radians; the ``tcp`` frame of :mod:`slprnet.demo.robot_model` (z along the
approach, x along the closing direction, origin between the pads); finger angle 0 = open, 0.8 = closed.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from slprnet.demo.grasping import FingerGeometry
from slprnet.demo.kinematics import Kinematics
from slprnet.demo.robot_model import FINGER_CLOSED, FINGER_OPEN, PAD_LINKS, link_indices

__all__ = ["FingerOpenings", "pads_hold"]

FloatArray = npt.NDArray[np.float64]


class FingerOpenings:
    """Finger angle, opening between the pads and the pads' reach, tabulated over the stroke.

    Args:
        kin: the kinematics client (its arm is set to zeros and the fingers swept while measuring).
        geometry: the fingers' dimensions (pad thickness, the open pads' reach past the tcp).
    """

    def __init__(self, kin: Kinematics, geometry: FingerGeometry) -> None:
        self.table = self._measure(kin, geometry)

    @staticmethod
    def _measure(kin: Kinematics, geometry: FingerGeometry) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(finger angles, opening between the pads' inner faces, how far the pads' tips reach past the
        tcp along the approach) measured on the kinematic model.

        The 2F-85's pads ride a parallel four-bar linkage: they stay parallel but move along the
        approach as they close (about 9 mm between wide open and a 60 mm part), so the reach is a
        function of the opening, anchored at the open gripper's ``FingerGeometry.tip_below_tcp_m``.
        """
        p = kin.p
        links = link_indices(p, kin.body, kin.cid)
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
            openings.append(float(np.linalg.norm(a - b)) - geometry.pad_thickness_m)
            along.append(float((0.5 * (a + b) - tcp[:3, 3]) @ tcp[:3, 2]))
        reach = geometry.tip_below_tcp_m + (np.asarray(along) - along[0])
        return fingers, np.asarray(openings), reach

    def finger_for(self, opening_m: float) -> float:
        """Finger joint angle that leaves ``opening_m`` between the pads."""
        fingers, openings, _ = self.table
        return float(np.interp(opening_m, openings[::-1], fingers[::-1]))

    def reach_for(self, opening_m: float) -> float:
        """How far past the tcp, along the approach, the pads' tips are when ``opening_m`` apart."""
        _, openings, reach = self.table
        return float(np.interp(opening_m, openings[::-1], reach[::-1]))


def pads_hold(depth_m: float, back_m: float, reach_m: float, min_overlap_m: float = 0.008) -> bool:
    """Whether pads still overlap a part of ``depth_m`` along the approach by ``min_overlap_m`` when the
    tcp sits ``back_m`` before the part's centre (pads span from 28 mm before the tcp to ``reach_m``
    past it, :meth:`FingerOpenings.reach_for`)."""
    lo = max(-depth_m / 2.0, -back_m - FingerGeometry.pad_top_m)
    hi = min(depth_m / 2.0, -back_m + reach_m)
    return hi - lo >= min(min_overlap_m, 0.6 * depth_m)
