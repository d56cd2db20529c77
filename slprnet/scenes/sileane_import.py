"""Reading a Siléane object folder (layout: :mod:`slprnet.scenes.sileane`) as ``Scene`` records.

The layout's encodings and the export of our shards live in :mod:`slprnet.scenes.sileane`; this module is
the other direction: a folder (one of our exports, or one of the original dataset, in mm with
``unit_scale=0.001``) opened like a shard ``Dataset``, so the same code can run on both.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from slprnet.geometry.camera import CameraIntrinsics, backproject
from slprnet.geometry.symmetry import Symmetry
from slprnet.geometry.transforms import invert_transform
from slprnet.scenes.labels import visibility_from_instances
from slprnet.scenes.shard import Scene
from slprnet.scenes.sileane import SileaneCamera, decode_depth, read_camera_params

__all__ = ["SileaneDataset", "import_sileane"]


def _read_png(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.array(im)


class SileaneDataset:
    """A Siléane object folder read as scenes: ``len``, ``[i] -> Scene``, iteration.

    Scenes hold every valid depth pixel back-projected (or ``n_points`` of them, resampled like our shards),
    class ``1`` for pixels of this object's instances (from ``segmentation/`` when present, else ``0``
    everywhere), poses converted to the camera frame, and ``depth`` as float32 metres with
    ``depth_scale = 1``. ``inst_total_pixels`` is ``-1`` (unknown: Siléane stores only the occlusion rate).

    Like :class:`slprnet.scenes.shard.Dataset` it offers ``object_names``, ``camera`` (intrinsics),
    ``object_mesh(name)`` and ``object_info(name)`` (diameter, symmetry, Lambda from ``poseutils.json``),
    for a folder whose mesh is in its inertial frame (``Rref2i = I``, ``tref2i = 0``, as in our exports).

    Attributes:
        folder: the object folder. object_name: its name. sileane_camera: :class:`SileaneCamera`.
        poseutils: the parsed ``poseutils.json`` (or ``None``). scene_names: sorted scene names.
    """

    def __init__(self, folder: Path, n_points: int | None, seed: int, unit_scale: float) -> None:
        self.folder = folder
        self.object_name = folder.name
        self.n_points = n_points
        self.seed = seed
        self.unit_scale = unit_scale
        cam = read_camera_params(folder / "camera_params.txt")
        T = cam.T_world_camera.copy()
        T[:3, 3] *= unit_scale
        self.sileane_camera = SileaneCamera(
            cam.intrinsics, cam.clip_start * unit_scale, cam.clip_end * unit_scale, T
        )
        pu = folder / "poseutils.json"
        self.poseutils: dict[str, Any] | None = (
            json.loads(pu.read_text(encoding="utf-8")) if pu.is_file() else None
        )
        depth_dir = folder / "depth"
        if not depth_dir.is_dir():
            raise ValueError(f"{folder}: no depth/ folder, not a Siléane object folder")
        self.scene_names = sorted(p.stem for p in depth_dir.iterdir() if p.suffix.lower() == ".png")
        self.mesh_path = folder / "mesh.ply"

    def __len__(self) -> int:
        return len(self.scene_names)

    @property
    def camera(self) -> CameraIntrinsics:
        return self.sileane_camera.intrinsics

    @property
    def object_names(self) -> list[str]:
        return [self.object_name]

    def object_mesh(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(vertices (V,3) float64 metres, faces (F,3) int32)`` of ``mesh.ply``."""
        import trimesh

        if name != self.object_name:
            raise KeyError(f"no object {name!r} in this folder; it has {self.object_name!r}")
        mesh = trimesh.load(self.mesh_path, force="mesh", process=False)
        if not isinstance(mesh, trimesh.Trimesh):
            raise ValueError(f"{self.mesh_path} does not hold a triangle mesh")
        return np.asarray(mesh.vertices, dtype=np.float64) * self.unit_scale, np.asarray(
            mesh.faces, dtype=np.int32
        )

    def object_info(self, name: str) -> dict[str, Any]:
        """Name, class 1, ``diameter_m``, ``symmetry`` (spec or None), ``symmetry_dict`` and ``Lambda``.

        Raises:
            ValueError: no ``poseutils.json``, or one whose reference frame is not the inertial frame.
        """
        from slprnet.geometry.inertia import surface_inertia

        vertices, faces = self.object_mesh(name)
        pu = self.poseutils
        if pu is None:
            raise ValueError(f"{self.folder}: no poseutils.json, so the symmetry is unknown")
        if not (np.allclose(pu["Rref2i"], np.eye(3)) and np.allclose(np.reshape(pu["tref2i"], 3), 0.0)):
            raise ValueError(
                f"{self.folder}: the mesh is not in its inertial frame (Rref2i / tref2i are not I / 0); "
                "re-express mesh and poses in that frame first"
            )
        if pu["type"] == "RevolutionPoseUtils":
            symmetry = Symmetry.revolution([0.0, 0.0, 1.0], flip=bool(pu["rotoreflection_symmetry"]))
            lam = np.asarray(surface_inertia(vertices, faces).Lambda, dtype=np.float64)
        else:
            symmetry = Symmetry.finite(np.asarray(pu["G"], dtype=np.float64))
            lam = np.diag(np.asarray(pu["Lambda"], dtype=np.float64)) ** 2 * self.unit_scale**2
        sym = symmetry.to_dict()
        return {
            "name": self.object_name,
            "class_index": 1,
            "diameter_m": 10.0 * float(pu["distance_threshold"]) * self.unit_scale,
            "symmetry": sym["spec"],
            "symmetry_dict": sym,
            "Lambda": lam.tolist(),
        }

    def __iter__(self) -> Iterator[Scene]:
        for i in range(len(self)):
            yield self[i]

    def _find(self, sub: str, stem: str, suffixes: tuple[str, ...]) -> Path | None:
        for suffix in suffixes:
            p = self.folder / sub / f"{stem}{suffix}"
            if p.is_file():
                return p
        return None

    def __getitem__(self, index: int) -> Scene:
        stem = self.scene_names[index]
        cam = self.sileane_camera
        raw = _read_png(self._find("depth", stem, (".PNG", ".png")))  # type: ignore[arg-type]
        if raw.shape != (cam.intrinsics.height, cam.intrinsics.width):
            raise ValueError(
                f"{self.folder}/depth/{stem}: image {raw.shape} but camera_params say "
                f"{cam.intrinsics.height}x{cam.intrinsics.width}"
            )
        depth = decode_depth(raw, cam.clip_start, cam.clip_end)
        gt_path = self._find("gt", stem, (".json",))
        gt = json.loads(gt_path.read_text(encoding="utf-8")) if gt_path else []
        M = len(gt)
        T_camera_world = invert_transform(cam.T_world_camera)
        T_co = np.zeros((M, 4, 4))
        for m, g in enumerate(gt):
            T = np.eye(4)
            T[:3, :3] = np.asarray(g["R"], dtype=np.float64).reshape(3, 3)
            T[:3, 3] = np.asarray(g["t"], dtype=np.float64).reshape(3) * self.unit_scale
            T_co[m] = T_camera_world @ T
        seg_ids = np.array([int(g.get("segmentation_id", -1)) for g in gt], dtype=np.int64)
        seg_path = self._find("segmentation", stem, (".PNG", ".png"))
        instance_image = np.full(depth.shape, -1, dtype=np.int16)
        if seg_path is not None:
            seg = _read_png(seg_path).astype(np.int64)
            if seg.ndim == 3:
                seg = seg[..., 0]
            for m, sid in enumerate(seg_ids):
                if sid >= 0:
                    instance_image[seg == sid] = m
        visible_px = np.bincount(instance_image[instance_image >= 0], minlength=M).astype(np.int32)
        if seg_path is None:
            visible_px[:] = -1

        points, pixel_index = backproject(depth, cam.intrinsics)
        if self.n_points is not None and len(pixel_index):
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, index]))
            pick = rng.choice(len(pixel_index), size=self.n_points, replace=len(pixel_index) < self.n_points)
            points, pixel_index = points[pick], pixel_index[pick]
        inst = instance_image.reshape(-1)[pixel_index].astype(np.int32)
        counts = np.bincount(inst[inst >= 0], minlength=M).astype(np.int32)
        return Scene(
            points=points.astype(np.float32),
            class_id=(inst >= 0).astype(np.int16),
            instance_id=inst,
            visibility=visibility_from_instances(inst, M),
            inst_class=np.ones(M, dtype=np.int16),
            inst_R=T_co[:, :3, :3].copy(),
            inst_t=T_co[:, :3, 3].copy(),
            inst_occlusion=np.array([float(g.get("occlusion_rate", 0.0)) for g in gt], dtype=np.float32),
            inst_visible_points=counts,
            inst_visible_pixels=visible_px,
            inst_total_pixels=np.full(M, -1, dtype=np.int32),
            depth=depth,
            instance_image=instance_image,
            depth_scale=1.0,
            intrinsics=cam.intrinsics.vector,
            image_size=cam.intrinsics.image_size,
            T_world_camera=cam.T_world_camera.copy(),
            pixel_index=pixel_index.astype(np.int32),
            info={"source": "sileane", "folder": str(self.folder), "scene": stem},
            name=stem,
        )


def import_sileane(
    folder: str | os.PathLike[str], n_points: int | None = None, seed: int = 0, unit_scale: float = 1.0
) -> SileaneDataset:
    """Open one Siléane object folder: ``camera_params.txt``, ``depth/``, ``gt/``, optional ``segmentation/``.

    Args:
        folder: the object folder.
        n_points: resample every scene cloud to this many points (``None``: all valid pixels).
        seed: seed of that resampling (scene ``i`` uses ``SeedSequence([seed, i])``).
        unit_scale: metres per unit of the folder's lengths (1 for our exports; 0.001 for a folder in mm).

    Raises:
        ValueError: the folder lacks the layout's files or they are malformed.
    """
    path = Path(folder)
    if not (path / "camera_params.txt").is_file():
        raise ValueError(f"{path}: no camera_params.txt, not a Siléane object folder")
    return SileaneDataset(path, n_points, seed, unit_scale)
