"""Synthetic bin-picking scenes: drop parts into a bin, render depth, label points, write shards.

Conventions: metres; camera frame OpenCV optical; poses ``T_camera_object``; classes ``1..C`` in the order
of the generator's object list (``0`` = background); see :mod:`slprnet.scenes.shard` for the stored
format.

One scene, given its seed (``scene_seed(seed, index)``, so a scene does not depend on the worker count):

1. the number of instances ``n ~ U{min_objects..max_objects}`` and their classes — ``single`` mode: every
   instance of class ``index % C`` (Siléane-style bins of one part, balanced over the classes);
   ``mixed`` mode: 2 to ``max_classes_per_scene`` classes drawn per scene, each instance uniform among them;
2. the physics drop (:mod:`slprnet.scenes.physics`), which may reject a few instances that escape;
3. the noise-free render of depth and instance labels from the camera straight above the bin;
4. occlusion per instance, ``1 - visible pixels / pixels rendered alone``;
5. optional sensor noise and real sensors' artefacts (:mod:`slprnet.scenes.noise`), quantisation to
   ``depth_scale``;
6. back-projection of the stored depth, resampling to ``n_points`` and labels (:mod:`slprnet.scenes.labels`).

Optional distractors (:mod:`slprnet.scenes.distractors`) are dropped with the parts and labelled
background. Physics, noise, resampling and distractors draw from independent streams of the scene seed,
so switching noise on or off, or changing ``n_points``, leaves the poses of a scene unchanged, and a
configuration without distractors makes the same scenes as before they existed.

The named configurations (``easy``, ``hard``, ``cell``) are :mod:`slprnet.scenes.presets`.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet import __version__
from slprnet.geometry.camera import CameraIntrinsics, depth_to_metres
from slprnet.geometry.transforms import invert_transform
from slprnet.scenes.camera import KINECT_V2_DEPTH, look_down_pose
from slprnet.scenes.container import BinSpec
from slprnet.scenes.distractors import DistractorConfig, draw_distractors
from slprnet.scenes.labels import label_cloud
from slprnet.scenes.noise import NoiseConfig, apply_depth_noise
from slprnet.scenes.physics import PhysicsConfig, PhysicsWorld, check_objects_fit
from slprnet.scenes.render import DepthRenderer
from slprnet.scenes.scene_object import SceneObject, load_scene_objects
from slprnet.scenes.shard import MAX_SCENES, scene_seed, split_seed
from slprnet.scenes.shard_writer import SceneWriter, write_scene_file

__all__ = [
    "MODES",
    "GeneratorConfig",
    "SceneGenerator",
    "generate_dataset",
]

MODES = ("single", "mixed")
# How far distractors may stick out above the rim (bounds the renderer's cast region): the largest
# procedural clutter's diagonal.
DISTRACTOR_REACH_M = 0.2
MAX_DEPTH_UNITS = np.iinfo(np.uint16).max


@dataclasses.dataclass(frozen=True)
class GeneratorConfig:
    """Everything that defines how scenes are made (recorded in the manifest)."""

    mode: str = "single"
    min_objects: int = 5
    max_objects: int = 45
    n_points: int = 16384
    bin: BinSpec = dataclasses.field(default_factory=BinSpec)
    intrinsics: CameraIntrinsics = KINECT_V2_DEPTH
    camera_height_m: float = 1.1
    noise: NoiseConfig | None = None
    depth_scale: float = 1e-4
    physics: PhysicsConfig = dataclasses.field(default_factory=PhysicsConfig)
    max_classes_per_scene: int = 3
    preset: str | None = None
    distractors: DistractorConfig | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.min_objects < 1:
            raise ValueError(f"min_objects must be at least 1, got {self.min_objects}")
        if self.max_objects < self.min_objects:
            raise ValueError(
                f"min_objects ({self.min_objects}) is larger than max_objects ({self.max_objects})"
            )
        if self.n_points < 1:
            raise ValueError(f"n_points must be positive, got {self.n_points}")
        if not 0 < self.depth_scale <= 0.01:
            raise ValueError(f"depth_scale must be in (0, 0.01] metres per unit, got {self.depth_scale}")
        top = self.camera_height_m - self.bin.inner_z
        if top <= 0.05:
            raise ValueError(
                f"the camera ({self.camera_height_m} m) must be more than 5 cm above the bin rim"
                f" ({self.bin.inner_z} m)"
            )
        if self.camera_height_m > MAX_DEPTH_UNITS * self.depth_scale:
            raise ValueError(
                f"depth_scale {self.depth_scale} m cannot encode depths up to {self.camera_height_m} m"
                " in 16 bits"
            )
        if self.max_classes_per_scene < 2:
            raise ValueError(f"max_classes_per_scene must be at least 2, got {self.max_classes_per_scene}")

    @property
    def T_world_camera(self) -> npt.NDArray[np.float64]:
        return look_down_pose(self.camera_height_m)

    def to_dict(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "min_objects": self.min_objects,
            "max_objects": self.max_objects,
            "n_points": self.n_points,
            "bin": self.bin.to_dict(),
            "intrinsics": self.intrinsics.to_dict(),
            "camera_height_m": self.camera_height_m,
            "noise": None if self.noise is None else self.noise.to_dict(),
            "depth_scale": self.depth_scale,
            "physics": self.physics.to_dict(),
            "max_classes_per_scene": self.max_classes_per_scene,
            "preset": self.preset,
            "distractors": None if self.distractors is None else self.distractors.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GeneratorConfig:
        return cls(
            mode=data["mode"],
            min_objects=int(data["min_objects"]),
            max_objects=int(data["max_objects"]),
            n_points=int(data["n_points"]),
            bin=BinSpec.from_dict(data["bin"]),
            intrinsics=CameraIntrinsics.from_dict(data["intrinsics"]),
            camera_height_m=float(data["camera_height_m"]),
            noise=None if data.get("noise") is None else NoiseConfig.from_dict(data["noise"]),
            depth_scale=float(data["depth_scale"]),
            physics=PhysicsConfig.from_dict(data.get("physics", {})),
            max_classes_per_scene=int(data.get("max_classes_per_scene", 3)),
            preset=data.get("preset"),
            distractors=None
            if data.get("distractors") is None
            else DistractorConfig.from_dict(data["distractors"]),
        )


class SceneGenerator:
    """Makes scenes of a fixed object list with one physics client and one renderer.

    Args:
        objects: the dataset's objects; ``objects[c - 1]`` is class ``c``.
        config: the generator configuration.
        nthreads: Open3D threads (0 = all; 1 in worker processes).
    """

    def __init__(self, objects: Sequence[SceneObject], config: GeneratorConfig, nthreads: int = 0) -> None:
        if not objects:
            raise ValueError("at least one object is needed")
        self.objects = list(objects)
        self.config = config
        self.T_world_camera = config.T_world_camera
        self.T_camera_world = invert_transform(self.T_world_camera)
        self.world = PhysicsWorld(config.physics)
        names = {o.name for o in self.objects}
        dcfg = config.distractors
        self.catalog_distractors = (
            []
            if dcfg is None or dcfg.max_count == 0
            else load_scene_objects([n for n in dcfg.catalog if n not in names])
            if any(n not in names for n in dcfg.catalog)
            else []
        )
        reach = max(o.diameter_m for o in self.objects)
        if dcfg is not None and dcfg.max_count > 0:
            reach = max([reach, DISTRACTOR_REACH_M, *(o.diameter_m for o in self.catalog_distractors)])
        self.renderer = DepthRenderer(
            config.intrinsics, self.T_world_camera, config.bin, max_part_diameter_m=reach, nthreads=nthreads
        )

    def close(self) -> None:
        self.world.close()

    def _classes(self, index: int, rng: np.random.Generator) -> npt.NDArray[np.int64]:
        cfg, C = self.config, len(self.objects)
        n = int(rng.integers(cfg.min_objects, cfg.max_objects + 1))
        if cfg.mode == "single" or C == 1:
            return np.full(n, index % C, dtype=np.int64)
        k = int(rng.integers(2, min(C, cfg.max_classes_per_scene) + 1))
        subset = rng.choice(C, size=k, replace=False)
        return rng.choice(subset, size=n).astype(np.int64)

    def generate(self, index: int, seed: int) -> dict[str, Any]:
        """Make scene ``index`` of a dataset with ``seed``; returns the shard arrays."""
        cfg = self.config
        s = scene_seed(seed, index)
        # Children of a SeedSequence depend only on their index: the fourth stream (distractors) leaves
        # the first three, and so every scene made without distractors, as they were.
        rng_physics, rng_noise, rng_sample, rng_distract = (
            np.random.default_rng(c) for c in np.random.SeedSequence(s).spawn(4)
        )
        wanted = self._classes(index, rng_physics)
        C = len(self.objects)
        distractors = (
            []
            if cfg.distractors is None
            else draw_distractors(cfg.distractors, rng_distract, self.catalog_distractors, self.objects)
        )
        everything = self.objects + distractors
        if distractors:
            # Among the later half of the drop, so that the clutter lies in view on the pile the way a
            # cell's does, not buried under it.
            order = list(wanted)
            for j in range(len(distractors)):
                order.insert(int(rng_distract.integers(len(order) // 2, len(order) + 1)), C + j)
            wanted = np.asarray(order, dtype=np.int64)
        drop = self.world.drop(everything, wanted, cfg.bin, rng_physics)
        is_part = drop.object_index < C
        part_index = drop.object_index[is_part]
        M = len(part_index)
        T_all = self.T_camera_world[None] @ drop.T_world_object
        T_co = T_all[is_part]
        meshes = [(self.objects[k].vertices, self.objects[k].faces) for k in part_index]
        kept = drop.object_index[~is_part]
        clutter = [(everything[k].vertices, everything[k].faces) for k in kept]
        frame = self.renderer.render(
            meshes + clutter,
            np.concatenate([T_co, T_all[~is_part]]),
            distractors=len(clutter),
            shadow_baseline_m=0.0 if cfg.noise is None else cfg.noise.shadow_baseline_m,
        )
        visible_px = np.bincount(frame.instance[frame.instance >= 0], minlength=M).astype(np.int32)
        total_px = self.renderer.alone_pixels(meshes, T_co)
        occlusion = np.ones(M, dtype=np.float64)
        seen = total_px > 0
        occlusion[seen] = np.clip(1.0 - visible_px[seen] / total_px[seen], 0.0, 1.0)

        if cfg.noise is None:
            depth = frame.depth
        elif not cfg.noise.artefacts:
            depth = apply_depth_noise(frame.depth, rng_noise, cfg.noise)
        else:
            depth = apply_depth_noise(
                frame.depth,
                rng_noise,
                cfg.noise,
                shadow=frame.shadow,
                surfaces=(frame.instance >= 0) | (frame.instance <= -2),
                fx=cfg.intrinsics.fx,
            )
        units = np.rint(depth.astype(np.float64) / cfg.depth_scale)
        depth_u16 = np.where((units > 0) & (units <= MAX_DEPTH_UNITS), units, 0).astype(np.uint16)
        inst_class = (part_index + 1).astype(np.int16)
        cloud = label_cloud(
            depth_to_metres(depth_u16, cfg.depth_scale),
            frame.instance,
            inst_class,
            cfg.intrinsics,
            cfg.n_points,
            rng_sample,
        )
        info = {
            "index": int(index),
            "seed": int(s),
            "n_requested": int(np.sum(wanted < C)),
            "n_rejected": int(np.sum(drop.rejected_object_index < C)),
            "n_overflow": int(np.sum(drop.overflow_object_index < C)),
            "rejected_class": (drop.rejected_object_index[drop.rejected_object_index < C] + 1).tolist(),
            "physics_steps": int(drop.steps),
            "settled": bool(drop.settled),
            "max_penetration_m": round(drop.max_penetration_m, 6),
            "n_valid_pixels": int(cloud.n_valid_pixels),
            "resampled_with_replacement": bool(cloud.with_replacement),
        }
        if cfg.distractors is not None:
            # Distractor j of the instance image (-2 - j) is distractors[j] here.
            info["distractors"] = [everything[k].name for k in kept]
        return {
            "points": cloud.points,
            "class_id": cloud.class_id,
            "instance_id": cloud.instance_id,
            "visibility": cloud.visibility,
            "pixel_index": cloud.pixel_index,
            "inst_class": inst_class,
            "inst_R": np.ascontiguousarray(T_co[:, :3, :3]),
            "inst_t": np.ascontiguousarray(T_co[:, :3, 3]),
            "inst_occlusion": occlusion.astype(np.float32),
            "inst_visible_points": cloud.instance_points,
            "inst_visible_pixels": visible_px,
            "inst_total_pixels": total_px,
            "depth": depth_u16,
            "instance_image": frame.instance.astype(np.int16),
            "depth_scale": np.float64(cfg.depth_scale),
            "intrinsics": cfg.intrinsics.vector,
            "image_size": cfg.intrinsics.image_size,
            "T_world_camera": self.T_world_camera.copy(),
            "scene_info": np.str_(json.dumps(info, sort_keys=True)),
        }


# -- datasets, optionally over worker processes --------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _init_worker(objects: Sequence[SceneObject], config: GeneratorConfig, root: str) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _WORKER["generator"] = SceneGenerator(objects, config, nthreads=1)
    _WORKER["root"] = root


def _work(job: tuple[int, int]) -> dict[str, Any]:
    index, seed = job
    arrays = _WORKER["generator"].generate(index, seed)
    return write_scene_file(_WORKER["root"], index, arrays)


def generate_dataset(
    out_dir: str | os.PathLike[str],
    objects: Sequence[SceneObject],
    config: GeneratorConfig,
    n_scenes: int,
    base_seed: int,
    split: str = "train",
    workers: int = 1,
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Generate a dataset directory (scenes, object meshes, then the manifest).

    Args:
        out_dir: the dataset directory (new or empty, unless ``overwrite``).
        objects: the objects; class ``c`` is ``objects[c - 1]``.
        config: how scenes are made.
        n_scenes: number of scenes, ``1 .. 1_000_000``.
        base_seed: the user's seed; the split's seed is ``split_seed(base_seed, split)``.
        split: ``train``, ``val`` or ``test``.
        workers: processes (spawned, each with its own pybullet client); 1 runs in this process.
        overwrite: replace a dataset already in ``out_dir``.
        progress: called with the number of scenes finished so far, after each scene.

    Returns:
        The manifest written.

    Raises:
        ValueError: bad arguments. FileExistsError / OSError: the output cannot be written.
        PhysicsError: a mesh makes the physics explode (no manifest is written and this run's scene files
        are removed).
    """
    if not 1 <= n_scenes <= MAX_SCENES:
        raise ValueError(f"number of scenes must be in 1..{MAX_SCENES}, got {n_scenes}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    names = [o.name for o in objects]
    if len(set(names)) != len(names):
        raise ValueError(f"object names must be unique, got {names}")
    seed = split_seed(base_seed, split)
    check_objects_fit(objects, config.bin)  # before anything is written or spawned
    writer = SceneWriter(out_dir, overwrite=overwrite)
    writer.prepare()
    root = str(Path(out_dir))
    jobs = [(i, seed) for i in range(n_scenes)]
    done = 0
    try:
        object_entries = []
        for c, obj in enumerate(objects, start=1):
            rel, digest = writer.write_object(obj.name, obj.vertices, obj.faces)
            object_entries.append(
                {
                    "name": obj.name,
                    "class_index": c,
                    "diameter_m": obj.diameter_m,
                    "symmetry": obj.symmetry.to_dict()["spec"],
                    "symmetry_dict": obj.symmetry.to_dict(),
                    "Lambda": None if obj.Lambda is None else [float(x) for x in obj.Lambda],
                    "mesh_file": rel,
                    "mesh_sha256": digest,
                }
            )
        if workers == 1:
            gen = SceneGenerator(objects, config)
            try:
                for index, s in jobs:
                    writer.write_scene(index, gen.generate(index, s))
                    done += 1
                    if progress:
                        progress(done)
            finally:
                gen.close()
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(
                processes=min(workers, n_scenes),
                initializer=_init_worker,
                initargs=(list(objects), config, root),
            ) as pool:
                for entry in pool.imap_unordered(_work, jobs, chunksize=1):
                    writer.add_entry(entry)
                    done += 1
                    if progress:
                        progress(done)
        manifest = {
            "created_by": f"slprnet {__version__}",
            "objects": object_entries,
            "class_names": {o.name: c for c, o in enumerate(objects, start=1)},
            "camera": {
                "intrinsics": config.intrinsics.to_dict(),
                "T_world_camera": config.T_world_camera.tolist(),
                "height_m": config.camera_height_m,
            },
            "depth_scale": config.depth_scale,
            "n_points": config.n_points,
            "generator": config.to_dict(),
            "split": split,
            "base_seed": int(base_seed),
            "seed": seed,
        }
        return writer.finish(manifest)
    except BaseException:
        writer.abort()
        raise
