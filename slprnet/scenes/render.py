"""Depth and instance rendering by ray casting (Open3D ``RaycastingScene``, Embree underneath).

Conventions: metres; the camera of :mod:`slprnet.geometry.camera` (OpenCV optical frame, depth = z). The
scene is built in the camera frame, so rays start at the origin with directions of unit z and the hit
parameter ``t`` *is* the depth. Label images use ``-1`` for the bin (floor and walls) and for pixels that
hit nothing; the depth image tells them apart (``0`` = no hit).

Only pixels inside the image of the bin's bounding box (grown by the tallest part above the rim) are cast:
nothing else is in the world, so the rest of the image is "no data" for free.

Why ray casting: measured here, Open3D casts a 512x424 frame with 45 parts in ~15 ms on one core and
returns per-pixel geometry ids, which are the instance labels; pybullet's TinyRenderer takes ~65 ms.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from slprnet.geometry.camera import CameraIntrinsics, pixel_directions, project
from slprnet.geometry.transforms import invert_transform, transform_points
from slprnet.scenes.container import BinSpec

__all__ = ["DepthRenderer", "RenderResult"]


@dataclasses.dataclass
class RenderResult:
    """A rendered frame.

    Attributes:
        depth: ``(H, W)`` float32 depth (z) in metres, ``0`` where no surface is hit.
        instance: ``(H, W)`` int32 index of the instance seen by each pixel, ``-1`` for bin / nothing,
            ``-2 - j`` for distractor ``j``.
        shadow: ``(H, W)`` bool, hit pixels a projector offset by the baseline cannot light (all ``False``
            without a baseline).
    """

    depth: npt.NDArray[np.float32]
    instance: npt.NDArray[np.int32]
    shadow: npt.NDArray[np.bool_]


def _o3d():  # type: ignore[no-untyped-def]
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


class DepthRenderer:
    """Renders bins of parts seen by one fixed camera.

    Args:
        intrinsics: the camera.
        T_world_camera: ``(4, 4)`` camera pose in the bin's world frame.
        bin_spec: the bin, rendered as background.
        max_part_diameter_m: how far parts may stick out above the rim (bounds the cast region).
        nthreads: Open3D threads per cast; 0 = all cores (use 1 inside worker processes).
    """

    def __init__(
        self,
        intrinsics: CameraIntrinsics,
        T_world_camera: npt.ArrayLike,
        bin_spec: BinSpec,
        max_part_diameter_m: float = 0.0,
        nthreads: int = 0,
    ) -> None:
        self.intrinsics = intrinsics
        self.T_world_camera = np.asarray(T_world_camera, dtype=np.float64)
        if self.T_world_camera.shape != (4, 4):
            raise ValueError(f"T_world_camera must have shape (4, 4), got {self.T_world_camera.shape}")
        self.T_camera_world = invert_transform(self.T_world_camera)
        self.nthreads = int(nthreads)
        self._o3d = _o3d()
        H, W = intrinsics.height, intrinsics.width
        self._dirs = pixel_directions(intrinsics).reshape(H, W, 3)

        corners = bin_spec.outer_corners()
        corners[corners[:, 2] > 0, 2] = bin_spec.inner_z + max_part_diameter_m
        cam = transform_points(self.T_camera_world, corners)
        if np.any(cam[:, 2] <= 1e-6):
            raise ValueError("the camera must be above the bin and its contents, looking at them")
        uv = project(cam, intrinsics)
        self._u0 = int(np.clip(np.floor(uv[:, 0].min()), 0, W))
        self._u1 = int(np.clip(np.ceil(uv[:, 0].max()) + 1, 0, W))
        self._v0 = int(np.clip(np.floor(uv[:, 1].min()), 0, H))
        self._v1 = int(np.clip(np.ceil(uv[:, 1].max()) + 1, 0, H))
        roi = self._dirs[self._v0 : self._v1, self._u0 : self._u1].reshape(-1, 3)
        self._roi_dirs = roi
        self._roi_rays = self._rays(roi)

        bin_mesh = bin_spec.mesh()
        self._bin_vertices = transform_points(self.T_camera_world, bin_mesh.vertices).astype(np.float32)
        self._bin_faces = np.asarray(bin_mesh.faces, dtype=np.uint32)

    def _rays(self, directions: npt.NDArray[np.float32]) -> object:
        rays = np.zeros((len(directions), 6), dtype=np.float32)
        rays[:, 3:] = directions
        return self._o3d.core.Tensor(rays)

    def render(
        self,
        meshes: Sequence[tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]],
        T_camera_object: npt.ArrayLike,
        distractors: int = 0,
        shadow_baseline_m: float = 0.0,
    ) -> RenderResult:
        """Render the bin and the instances.

        Args:
            meshes: per instance ``(vertices (V, 3), faces (F, 3))`` in the object frame; the last
                ``distractors`` of them are distractors (labelled ``-2 - j``), the others parts ``0..M-1``.
            T_camera_object: ``(M + D, 4, 4)`` poses.
            distractors: ``D``.
            shadow_baseline_m: a projector this far along the camera's +x; 0 = none (no shadow).

        Returns:
            Depth, instance and shadow images (:class:`RenderResult`).
        """
        poses = self._check_poses(meshes, T_camera_object)
        if not 0 <= distractors <= len(meshes):
            raise ValueError(f"distractors must be in 0..{len(meshes)}, got {distractors}")
        o3d = self._o3d
        scene = o3d.t.geometry.RaycastingScene(nthreads=self.nthreads)
        scene.add_triangles(self._bin_vertices, self._bin_faces)  # geometry id 0
        for (vertices, faces), T in zip(meshes, poses, strict=True):
            scene.add_triangles(
                transform_points(T, vertices).astype(np.float32), np.asarray(faces, dtype=np.uint32)
            )
        hit = scene.cast_rays(self._roi_rays, nthreads=self.nthreads)
        t = hit["t_hit"].numpy()
        gid = hit["geometry_ids"].numpy().astype(np.int64)
        H, W = self.intrinsics.height, self.intrinsics.width
        depth = np.zeros((H, W), dtype=np.float32)
        instance = np.full((H, W), -1, dtype=np.int32)
        shape = (self._v1 - self._v0, self._u1 - self._u0)
        valid = np.isfinite(t)
        depth[self._v0 : self._v1, self._u0 : self._u1] = np.where(valid, t, 0.0).reshape(shape)
        # geometry id 0 is the bin, 1..M the parts, M+1..M+D the distractors; misses carry an invalid id.
        parts = len(meshes) - distractors
        inst = np.where(valid & (gid >= 1) & (gid <= parts), gid - 1, -1)
        inst = np.where(valid & (gid > parts) & (gid <= len(meshes)), -1 - (gid - parts), inst)
        instance[self._v0 : self._v1, self._u0 : self._u1] = inst.reshape(shape)
        shadow = np.zeros((H, W), dtype=bool)
        if shadow_baseline_m > 0 and valid.any():
            shadow[self._v0 : self._v1, self._u0 : self._u1] = self._shadow(
                scene, t, valid, shadow_baseline_m
            ).reshape(shape)
        return RenderResult(depth=depth, instance=instance, shadow=shadow)

    def _shadow(
        self, scene: object, t: npt.NDArray[np.float32], valid: npt.NDArray[np.bool_], baseline_m: float
    ) -> npt.NDArray[np.bool_]:
        """``(R,)`` whether each cast ray's hit is hidden from a projector at ``(baseline_m, 0, 0)``."""
        hits = self._roi_dirs[valid] * t[valid, None]
        origin = np.array([baseline_m, 0.0, 0.0], dtype=np.float32)
        to_hit = hits - origin
        dist = np.linalg.norm(to_hit, axis=1)
        rays = np.zeros((len(hits), 6), dtype=np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = to_hit / dist[:, None]
        seen = scene.cast_rays(self._o3d.core.Tensor(rays), nthreads=self.nthreads)["t_hit"].numpy()  # type: ignore[attr-defined]
        out = np.zeros(len(t), dtype=bool)
        # 1 mm of slack: the projector's ray meets the surface it lights at its own distance.
        out[valid] = seen < dist - 1e-3
        return out

    def alone_pixels(
        self,
        meshes: Sequence[tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]],
        T_camera_object: npt.ArrayLike,
    ) -> npt.NDArray[np.int32]:
        """Pixels each instance covers when rendered alone (no bin, no other part).

        Each instance gets its own one-mesh scene and only the rays of its projected bounding box. Measured
        here on 29-45 part scenes: 0.05-0.08 s, against 0.10-0.11 s for one ``list_intersections`` over
        the bin's rays (counting each ray once per part it crosses), with identical counts.

        Returns:
            ``(M,)`` int32 pixel counts.
        """
        poses = self._check_poses(meshes, T_camera_object)
        o3d = self._o3d
        H, W = self.intrinsics.height, self.intrinsics.width
        counts = np.zeros(len(meshes), dtype=np.int32)
        for i, ((vertices, faces), T) in enumerate(zip(meshes, poses, strict=True)):
            cam = transform_points(T, vertices)
            if np.any(cam[:, 2] <= 1e-6):
                u0, u1, v0, v1 = 0, W, 0, H
            else:
                uv = project(cam, self.intrinsics)
                u0 = int(np.clip(np.floor(uv[:, 0].min()), 0, W))
                u1 = int(np.clip(np.ceil(uv[:, 0].max()) + 1, 0, W))
                v0 = int(np.clip(np.floor(uv[:, 1].min()), 0, H))
                v1 = int(np.clip(np.ceil(uv[:, 1].max()) + 1, 0, H))
            if u1 <= u0 or v1 <= v0:
                continue
            scene = o3d.t.geometry.RaycastingScene(nthreads=self.nthreads)
            scene.add_triangles(cam.astype(np.float32), np.asarray(faces, dtype=np.uint32))
            rays = self._rays(self._dirs[v0:v1, u0:u1].reshape(-1, 3))
            t = scene.cast_rays(rays, nthreads=self.nthreads)["t_hit"].numpy()
            counts[i] = int(np.count_nonzero(np.isfinite(t)))
        return counts

    @staticmethod
    def _check_poses(meshes: Sequence[object], T_camera_object: npt.ArrayLike) -> npt.NDArray[np.float64]:
        poses = np.asarray(T_camera_object, dtype=np.float64).reshape(-1, 4, 4)
        if len(poses) != len(meshes):
            raise ValueError(f"got {len(meshes)} meshes but {len(poses)} poses")
        return poses
