"""An object model's surface samples and what a camera sees of them under a pose (``docs/ARCHITECTURE.md``).

Conventions: poses are ``T_camera_object`` (``p_camera = R @ p_object + t``), metres; the camera sits at the
origin of the camera frame. Model surface samples are in the object frame with outward unit normals.

A sample is *visible* under a pose when its normal faces the camera and no other part of the model hides it
(a ray cast against the mesh: a mug's inside, a bowl's far wall). The pose search, ICP, the segment stage's
passes and the score features all judge poses by these samples; :class:`SurfaceCache` keeps one set per
object.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Protocol

import numpy as np
import open3d as o3d
import trimesh

from slprnet.geometry.rotations import super_fibonacci_rotations


class _SampledObject(Protocol):
    """What the cache needs of a catalog ``ObjectSpec``."""

    @property
    def name(self) -> str: ...

    def sample_surface_with_normals(self, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]: ...

    def load_mesh(self) -> trimesh.Trimesh: ...


class ModelSurface:
    """Surface samples of an object model, and which of them a camera sees.

    Args:
        points: (S, 3) object-frame points, metres.
        normals: (S, 3) outward unit normals.
        mesh: the model mesh, for the self-occlusion test; None to judge by normals only.
    """

    def __init__(self, points: np.ndarray, normals: np.ndarray, mesh: trimesh.Trimesh | None = None) -> None:
        self.points = np.asarray(points, dtype=np.float64)
        self.normals = np.asarray(normals, dtype=np.float64)
        if self.points.ndim != 2 or self.points.shape[1] != 3 or self.normals.shape != self.points.shape:
            raise ValueError(
                f"points and normals must both have shape (S, 3), got {self.points.shape} and "
                f"{self.normals.shape}"
            )
        self._mesh = mesh
        # Area each sample stands for: comparing fits of different objects by explained surface needs it.
        self.area_per_sample_m2 = (
            float(mesh.area) / len(self.points)
            if mesh is not None and len(self.points)
            else 1.0 / max(len(self.points), 1)
        )
        self._raycaster: o3d.t.geometry.RaycastingScene | None = None
        self._mesh_arrays: tuple[np.ndarray, np.ndarray] | None = None
        self._lock = threading.Lock()
        # Per-object figures over typical views (typical_visible, typical_centre_depth), by their arguments.
        self._typical: dict[tuple[object, ...], float] = {}

    def typical_visible(self, cos_min: float = 0.0, views: int = 64, distance_m: float = 0.6) -> float:
        """Median number of samples :meth:`visible` keeps over ``views`` rotations spread over SO(3), the
        object ``distance_m`` in front of the camera: how much of it a camera usually sees.

        Computed once per ``(cos_min, views, distance_m)`` and cached.
        """

        def median_count() -> float:
            counts = np.count_nonzero(self._typical_views(views, distance_m, cos_min)[1], axis=1)
            return float(np.median(counts)) if len(counts) else 0.0

        return self._cached(("visible", float(cos_min), int(views), float(distance_m)), median_count)

    def typical_centre_depth(self, views: int = 64, distance_m: float = 0.6) -> float:
        """Mean depth of the object's origin behind the centroid of the samples :meth:`visible` keeps, over
        the rotations of :meth:`typical_visible`.

        Why: a depth camera sees one side of a part, so the centroid of its observed points lies in front of
        the part's centre by about this much whatever its pose; that centroid moved this far along the view
        estimates the centre from the observed points alone. Computed once per ``(views, distance_m)``.
        """

        def mean_depth() -> float:
            rotations, masks = self._typical_views(views, distance_m, 0.0)
            depths = [
                -float((R @ self.points[mask].mean(axis=0))[2])
                for R, mask in zip(rotations, masks, strict=True)
                if mask.any()
            ]
            return float(np.mean(depths)) if depths else 0.0

        return self._cached(("centre_depth", int(views), float(distance_m)), mean_depth)

    def _typical_views(self, views: int, distance_m: float, cos_min: float) -> tuple[np.ndarray, np.ndarray]:
        """``views`` rotations spread over SO(3) and the :meth:`visible` masks of the object under them,
        ``distance_m`` in front of the camera."""
        rotations = super_fibonacci_rotations(views)
        centres = np.tile([0.0, 0.0, distance_m], (len(rotations), 1))
        return rotations, self.visible_many(rotations, centres, cos_min)

    def _cached(self, key: tuple[object, ...], compute: Callable[[], float]) -> float:
        with self._lock:
            cached = self._typical.get(key)
        if cached is None:
            cached = compute()  # outside the lock: visible_many takes it
            with self._lock:
                self._typical[key] = cached
        return cached

    def visible(
        self, R: np.ndarray, t: np.ndarray, cos_min: float = 0.0, tol_m: float = 5e-4, step: int = 1
    ) -> np.ndarray:
        """Which samples a camera at the origin sees under pose ``(R, t)``: facing it and not hidden by
        another part of the model (a mug's inside, a bowl's far wall).

        Args:
            R: (3, 3), t: (3,) ``T_camera_object``.
            cos_min: minimum cosine between the normal and the direction to the camera.
            tol_m: a sample counts as unoccluded when the first surface hit on its ray from the camera lies
                within this distance of it.
            step: judge only every ``step``-th sample (``points[::step]``), e.g. the pose search's subset;
                the same as slicing the full mask, with ``step`` times fewer rays cast.

        Returns:
            (ceil(S / step),) bool.
        """
        R, t = np.asarray(R), np.asarray(t)
        if R.shape != (3, 3) or t.shape != (3,):
            raise ValueError(f"R must have shape (3, 3) and t (3,), got {R.shape} and {t.shape}")
        return self.visible_many(R[None], t[None], cos_min, tol_m, step)[0]

    def visible_many(
        self, R: np.ndarray, t: np.ndarray, cos_min: float = 0.0, tol_m: float = 5e-4, step: int = 1
    ) -> np.ndarray:
        """:meth:`visible` of H poses at once, with one batch of rays for all of them.

        Why batched: the pose search judges dozens of poses of one part per round, and one call per pose
        spent more time in Python than in the ray casting.

        Args:
            R: (H, 3, 3), t: (H, 3) poses ``T_camera_object``.
            cos_min, tol_m, step: as for :meth:`visible`.

        Returns:
            (H, ceil(S / step)) bool.
        """
        if int(step) != step or step < 1:
            raise ValueError(f"step must be a positive integer, got {step!r}")
        points = self.points[:: int(step)]
        masks = facing_masks(points, self.normals[:: int(step)], R, t, cos_min)
        if self._mesh is None or not np.any(masks):
            return masks
        # Cast from the camera centre, expressed in the object frame (-R^T t), towards each facing
        # sample. The direction is unnormalised, so the hit parameter is 1 exactly at the sample.
        cameras = -np.einsum("hji,hj->hi", np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64))
        pose, sample = np.nonzero(masks)
        origins = cameras[pose]
        dirs = points[sample] - origins
        t_hit = self._cast(origins, dirs)
        hidden = t_hit < 1.0 - tol_m / np.linalg.norm(dirs, axis=1)
        masks[pose[hidden], sample[hidden]] = False
        return masks

    def in_silhouette(self, R: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Which camera-frame ``points`` (P, 3) lie on a ray from the camera (the origin) that meets the
        model under pose ``(R, t)``: inside its outline in the image, whatever their depth.

        Returns:
            (P,) bool; without a mesh, every point (nothing to cast against).
        """
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (P, 3), got {pts.shape}")
        if self._mesh is None or not len(pts):
            return np.ones(len(pts), dtype=bool)
        R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
        origin = -R.T @ t
        dirs = pts @ R  # R^T p, object frame, unnormalised: the hit parameter is 1 at the point
        return np.isfinite(self._cast(np.broadcast_to(origin, dirs.shape), dirs))

    def _cast(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Hit parameters of object-frame rays on the mesh (inf where a ray misses)."""
        assert self._mesh is not None
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        with self._lock:
            if self._raycaster is None:
                # Kept alive beside the scene: from_numpy shares memory rather than copying.
                self._mesh_arrays = (
                    np.ascontiguousarray(self._mesh.vertices, dtype=np.float32),
                    np.ascontiguousarray(self._mesh.faces, dtype=np.uint32),
                )
                scene = o3d.t.geometry.RaycastingScene()
                scene.add_triangles(*(o3d.core.Tensor.from_numpy(a) for a in self._mesh_arrays))
                self._raycaster = scene
            return self._raycaster.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=1)["t_hit"].numpy()


def sample_model_surface(mesh: trimesh.Trimesh, n_points: int, seed: int = 0) -> ModelSurface:
    """Area-uniform surface samples of ``mesh`` with the normals of their faces.

    Args:
        mesh: the object's mesh, in its own frame, metres, outward-oriented faces.
        n_points: number of samples S.
        seed: sampling seed (the same mesh and seed give the same samples).

    Returns:
        :class:`ModelSurface` with (S, 3) points and normals, and the mesh for occlusion tests.
    """
    if len(mesh.faces) == 0:
        raise ValueError("mesh has no faces to sample")
    points, face_index = trimesh.sample.sample_surface(mesh, int(n_points), seed=seed)
    normals = np.asarray(mesh.face_normals, dtype=np.float64)[face_index]
    return ModelSurface(points, normals, mesh)


class SurfaceCache:
    """Thread-safe cache of :class:`ModelSurface` per object name (loading and sampling a mesh costs
    milliseconds to tens of milliseconds; a bin holds the same few objects frame after frame)."""

    def __init__(self, n_points: int, seed: int = 0) -> None:
        self.n_points = int(n_points)
        self.seed = int(seed)
        self._surfaces: dict[str, ModelSurface] = {}
        self._lock = threading.Lock()

    def get(self, obj: _SampledObject) -> ModelSurface:
        """Samples of an ``ObjectSpec`` (``name``, ``sample_surface_with_normals``, ``load_mesh``)."""
        with self._lock:
            surface = self._surfaces.get(obj.name)
            if surface is None:
                points, normals = obj.sample_surface_with_normals(self.n_points, self.seed)
                surface = ModelSurface(points, normals, obj.load_mesh())
                self._surfaces[obj.name] = surface
            return surface


def facing_masks(
    points: np.ndarray, normals: np.ndarray, R: np.ndarray, t: np.ndarray, cos_min: float = 0.0
) -> np.ndarray:
    """Which object-frame samples ``points`` (S, 3) with unit ``normals`` (S, 3) face a camera at the
    origin under each of H poses ``(R (H, 3, 3), t (H, 3))``: cosine between normal and direction to the
    camera above ``cos_min``. Returns (H, S) bool."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (len(R), 3):
        raise ValueError(f"R must have shape (H, 3, 3) and t (H, 3), got {R.shape} and {t.shape}")
    p_cam = np.einsum("hij,sj->hsi", R, points) + t[:, None]
    n_cam = np.einsum("hij,sj->hsi", R, normals)
    # cos = n . (-p / |p|), without dividing every vector.
    return -np.sum(n_cam * p_cam, axis=2) > cos_min * np.linalg.norm(p_cam, axis=2)


def facing_mask(
    points: np.ndarray, normals: np.ndarray, R: np.ndarray, t: np.ndarray, cos_min: float = 0.0
) -> np.ndarray:
    """:func:`facing_masks` of one pose ``(R (3, 3), t (3,))``. Returns (S,) bool."""
    return facing_masks(points, normals, np.asarray(R)[None], np.asarray(t)[None], cos_min)[0]


def camera_facing(surface: ModelSurface, R: np.ndarray, t: np.ndarray, cos_min: float = 0.0) -> np.ndarray:
    """Which model samples face a camera at the origin under pose ``(R, t)``.

    Args:
        surface: the model samples.
        R: (3, 3), t: (3,) ``T_camera_object``.
        cos_min: minimum cosine between the normal and the direction to the camera.

    Returns:
        (S,) bool.
    """
    return facing_mask(surface.points, surface.normals, R, t, cos_min)
