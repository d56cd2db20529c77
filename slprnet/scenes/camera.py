"""The scenes' camera: the default depth sensor and its look-down pose above the bin.

The camera model itself (intrinsics, back-projection, projection, depth scaling and their conventions:
OpenCV optical frame, metres, depth = z) is :mod:`slprnet.geometry.camera`; its names are re-exported
here for the scene code and tests that import them from this module.

``T_world_camera`` maps camera points to the world: ``p_world = R @ p_camera + t``. The world frame is the
bin's: origin at the centre of the bin floor's top face, z up.
"""

from __future__ import annotations

import numpy as np

from slprnet.geometry.camera import CameraIntrinsics, FloatArray, backproject, pixel_directions, project

__all__ = [
    "KINECT_V2_DEPTH",
    "CameraIntrinsics",
    "backproject",
    "look_down_pose",
    "pixel_directions",
    "project",
]


# A Kinect-v2-like depth camera (512 x 424, ~70 x 60 degrees field of view): the sensor of the paper's
# real-world experiment. Typical calibrations give fx = fy = 365 +- 1 px and a near-centred principal point.
KINECT_V2_DEPTH = CameraIntrinsics(fx=365.0, fy=365.0, cx=255.5, cy=211.5, width=512, height=424)


def look_down_pose(height_m: float) -> FloatArray:
    """The camera straight above the bin centre, looking down at the floor.

    Camera x is world x and camera y is world -y, so the optical axis (camera z) is world -z and the
    frame stays right-handed.

    Args:
        height_m: height of the optical centre above the bin floor, metres.

    Returns:
        ``(4, 4)`` ``T_world_camera``.
    """
    if not height_m > 0:
        raise ValueError(f"camera height must be positive, got {height_m}")
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] = height_m
    return T
