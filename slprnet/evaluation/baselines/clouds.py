"""The clouds the classical baselines work on: a scene's points, Open3D clouds, camera-oriented normals.

Conventions: metres; the camera frame is OpenCV's optical frame with the camera at the origin. Bin
removal, both searches and the overlap suppression all go through these, so they see the same cloud the
service builds from a camera frame.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from slprnet.geometry.camera import depth_to_points
from slprnet.scenes.shard import Scene

__all__ = ["oriented_normals", "point_cloud", "scene_points"]


def scene_points(scene: Scene) -> np.ndarray:
    """(M, 3) float64 camera-frame points of every valid pixel of the scene's stored depth image, by the
    pipeline's own back-projection (the same cloud the service builds from a camera frame)."""
    return depth_to_points(scene.depth, scene.camera, float(scene.depth_scale))


def point_cloud(points: np.ndarray, normals: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    """An Open3D cloud of (N, 3) points and optional (N, 3) normals."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.ascontiguousarray(pts))
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float64)
        if nrm.shape != pts.shape:
            raise ValueError(f"normals must have the points' shape {pts.shape}, got {nrm.shape}")
        pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(nrm))
    return pcd


def oriented_normals(points: np.ndarray, radius: float, max_nn: int = 30) -> np.ndarray:
    """(N, 3) unit normals of (N, 3) camera-frame points, oriented towards the camera at the origin.

    A depth camera only sees surfaces facing it, so the camera side is the outward side; object models
    carry outward normals, so features and point-pair angles of scene and model agree in sign.
    """
    pcd = point_cloud(points)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=int(max_nn)))
    pcd.orient_normals_towards_camera_location(np.zeros(3))
    return np.asarray(pcd.normals)
