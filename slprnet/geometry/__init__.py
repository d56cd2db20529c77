"""Pose geometry shared by training, evaluation and serving (numpy / scipy only, never torch).

Submodules, each stating its conventions once in its docstring:

- :mod:`~slprnet.geometry.rotations`: quaternions ``(x, y, z, w)``, the network's Euler convention
  ``R = Rx(a) @ Ry(b) @ Rz(c)``, axis-angle, random rotations, projection onto SO(3);
- :mod:`~slprnet.geometry.transforms`: 4x4 row-major rigid transforms, ``p' = R @ p + t``;
- :mod:`~slprnet.geometry.symmetry`: :class:`Symmetry` and its spec strings (``"revolution:z:flip"`` ...);
- :mod:`~slprnet.geometry.rotation_groups`: the finite rotation groups under it (cyclic, dihedral, box);
- :mod:`~slprnet.geometry.pose_distance`: the Brégier et al. (2018) pose distance;
- :mod:`~slprnet.geometry.inertia`: surface inertial frame (centroid, principal axes, ``Lambda``) and the
  smallest bounding sphere / diameter.
- :mod:`~slprnet.geometry.camera`: the pinhole depth camera (OpenCV optical frame, metres, depth = z):
  intrinsics, depth scaling, back-projection, projection.
"""

from slprnet.geometry.inertia import InertialFrame, bounding_sphere, diameter, surface_inertia
from slprnet.geometry.pose_distance import (
    canonicalize_rotation,
    pose_distance,
    pose_distance_matrix,
    pose_representative,
    pose_representatives,
    revolution_lambda,
)
from slprnet.geometry.symmetry import Symmetry, parse_symmetry

__all__ = [
    "InertialFrame",
    "Symmetry",
    "bounding_sphere",
    "canonicalize_rotation",
    "diameter",
    "parse_symmetry",
    "pose_distance",
    "pose_distance_matrix",
    "pose_representative",
    "pose_representatives",
    "revolution_lambda",
    "surface_inertia",
]
