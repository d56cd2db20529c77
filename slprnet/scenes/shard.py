"""Shard format v1 of synthetic scene datasets: the format, its loader and the ``Scene`` record.

The writer is :mod:`slprnet.scenes.shard_writer`; this module defines what it writes and reads it back.

Conventions: metres; camera frame OpenCV optical; poses ``T_camera_object`` (``p_camera = R @ p_object +
t``); class ``0`` = background, ``1..C`` = the dataset's objects in manifest order; instance ``-1`` =
background.

Layout of a dataset directory::

    DIR/manifest.json             written last, atomically: its presence means "complete"
    DIR/scenes/scene_000000.npz   one scene per file (zip of .npy arrays, loadable by numpy.load)
    DIR/objects/<name>.npz        the exact mesh each object had when the data was made

``manifest.json``::

    format        "slprnet-scenes"            (anything else: not ours)
    version       1                           (a loader refuses versions it does not know)
    objects       [{name, class_index, diameter_m, symmetry (spec string, or null when the group has
                  none), symmetry_dict (Symmetry.to_dict), Lambda (m^2, or null), mesh_file, mesh_sha256}]
    class_names   {name: class_index}         (1..C, order of the generator's object list)
    camera        {intrinsics: {width, height, fx, fy, cx, cy}, T_world_camera: 4x4, height_m}
    depth_scale   metres per depth unit (0.0001: 0.1 mm)
    n_points      N, points per scene
    generator     the full generator configuration (mode, counts, bin, noise, physics, preset)
    split, base_seed, seed
                  ``seed = split_seed(base_seed, split)``; scene ``i`` uses ``seed * 1_000_003 + i``
    num_scenes    and ``scenes``: [{index, file, bytes, sha256, num_instances}, ...]

Arrays of a scene file (all little-endian, no pickled objects):

=========================  ==============  ====================================================
key                        shape / dtype   meaning
=========================  ==============  ====================================================
points                     (N,3) float32   camera frame, resampled to N
class_id                   (N,) int16      0 background, 1..C
instance_id                (N,) int32      -1 background
visibility                 (N,) float32    V_i = N_i / N_max (paper Eq. 7), 0 for background
pixel_index                (N,) int32      flat pixel ``v * W + u`` of each point (extension)
inst_class                 (M,) int16      class 1..C of each instance
inst_R, inst_t             (M,3,3), (M,3)  float64 T_camera_object (object frame = catalog mesh frame)
inst_occlusion             (M,) float32    1 - visible pixels / pixels when rendered alone
inst_visible_points        (M,) int32      points of the instance in ``points``
inst_visible_pixels        (M,) int32      pixels of the instance in the noise-free render
inst_total_pixels          (M,) int32      pixels of the instance rendered alone
depth                      (H,W) uint16    depth (z) = value * depth_scale metres; 0 = no data
instance_image             (H,W) int16     instance seen by each pixel in the noise-free render,
                                           -1 = bin or nothing (extension)
depth_scale                () float64      metres per unit (0.0001)
intrinsics                 (4,) float64    fx, fy, cx, cy
image_size                 (2,) int32      width, height
T_world_camera             (4,4) float64   camera pose in the bin frame (floor centre, z up)
scene_info                 () str          JSON: seed, requested / rejected instances, physics
=========================  ==============  ====================================================

``points`` are the back-projection of the *stored* ``depth`` (after noise and quantisation), so a depth
image sent to the service yields exactly the shard's cloud. Occlusion and visible pixels are geometric
(taken before sensor noise); a pixel dropped by the noise model has no point.

Files are written to a temporary name and renamed, so a crash never leaves a half-written file under a
final name; the zip entries carry a fixed timestamp, so the same seed gives byte-identical files.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.geometry.camera import CameraIntrinsics, depth_to_metres

__all__ = [
    "FORMAT",
    "SCENE_KEYS",
    "SPLITS",
    "VERSION",
    "Dataset",
    "Scene",
    "ShardError",
    "load_dataset",
    "read_npz",
    "scene_file_name",
    "scene_seed",
    "split_seed",
    "validate_scene_arrays",
]

FORMAT = "slprnet-scenes"
VERSION = 1
SPLITS = ("train", "val", "test")
SCENE_SEED_STRIDE = 1_000_003
MAX_SCENES = 1_000_000

# key -> (dtype, shape pattern); "N", "M", "H", "W" are per-scene sizes, ints are fixed.
SCENE_KEYS: dict[str, tuple[str, tuple[str | int, ...]]] = {
    "points": ("float32", ("N", 3)),
    "class_id": ("int16", ("N",)),
    "instance_id": ("int32", ("N",)),
    "visibility": ("float32", ("N",)),
    "pixel_index": ("int32", ("N",)),
    "inst_class": ("int16", ("M",)),
    "inst_R": ("float64", ("M", 3, 3)),
    "inst_t": ("float64", ("M", 3)),
    "inst_occlusion": ("float32", ("M",)),
    "inst_visible_points": ("int32", ("M",)),
    "inst_visible_pixels": ("int32", ("M",)),
    "inst_total_pixels": ("int32", ("M",)),
    "depth": ("uint16", ("H", "W")),
    "instance_image": ("int16", ("H", "W")),
    "depth_scale": ("float64", ()),
    "intrinsics": ("float64", (4,)),
    "image_size": ("int32", (2,)),
    "T_world_camera": ("float64", (4, 4)),
    "scene_info": ("str", ()),
}


class ShardError(ValueError):
    """A dataset directory or scene file that is not a complete, valid shard of this format."""


def split_seed(base_seed: int, split: str) -> int:
    """The seed of a split: distinct for every ``(base_seed, split)``, so splits never share a scene.

    Scene ``i`` of a split uses ``scene_seed(split_seed(base_seed, split), i)``; with ``i < 1_000_003`` no
    two ``(base_seed, split, i)`` give the same scene seed.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    if int(base_seed) != base_seed or base_seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {base_seed!r}")
    return int(base_seed) * len(SPLITS) + SPLITS.index(split)


def scene_seed(seed: int, index: int) -> int:
    """Seed of scene ``index`` of a dataset made with ``seed`` (independent of the worker count)."""
    if not 0 <= index < SCENE_SEED_STRIDE:
        raise ValueError(f"scene index must be in [0, {SCENE_SEED_STRIDE}), got {index}")
    return int(seed) * SCENE_SEED_STRIDE + int(index)


def scene_file_name(index: int) -> str:
    return f"scenes/scene_{index:06d}.npz"


def validate_scene_arrays(arrays: Mapping[str, Any], where: str = "scene") -> dict[str, np.ndarray]:
    """Check keys, dtypes and shapes of a scene; returns the arrays as numpy arrays.

    Raises:
        ShardError: naming the first key that is missing or has the wrong dtype or shape.
    """
    out: dict[str, np.ndarray] = {}
    sizes: dict[str, int] = {}
    for key, (dtype, pattern) in SCENE_KEYS.items():
        if key not in arrays:
            raise ShardError(f"{where}: array {key!r} is missing")
        value = np.asarray(arrays[key])
        if dtype == "str":
            if value.dtype.kind != "U" or value.shape != ():
                raise ShardError(f"{where}: {key!r} must be a 0-d string, got {value.dtype} {value.shape}")
        elif value.dtype != np.dtype(dtype):
            raise ShardError(f"{where}: {key!r} must have dtype {dtype}, got {value.dtype}")
        if len(value.shape) != len(pattern):
            raise ShardError(f"{where}: {key!r} must have shape {pattern}, got {value.shape}")
        for dim, want in zip(value.shape, pattern, strict=True):
            if isinstance(want, int):
                if dim != want:
                    raise ShardError(f"{where}: {key!r} must have shape {pattern}, got {value.shape}")
            elif sizes.setdefault(want, dim) != dim:
                raise ShardError(f"{where}: {key!r} has {want}={dim}, other arrays have {want}={sizes[want]}")
        out[key] = value
    W, H = (int(x) for x in out["image_size"])
    if (sizes.get("H"), sizes.get("W")) != (H, W):
        raise ShardError(f"{where}: depth is {sizes.get('H')}x{sizes.get('W')} but image_size says {H}x{W}")
    return out


# -- reading ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Scene:
    """One scene (see the module docstring for every field's shape and meaning)."""

    points: npt.NDArray[np.float32]
    class_id: npt.NDArray[np.int16]
    instance_id: npt.NDArray[np.int32]
    visibility: npt.NDArray[np.float32]
    inst_class: npt.NDArray[np.int16]
    inst_R: npt.NDArray[np.float64]
    inst_t: npt.NDArray[np.float64]
    inst_occlusion: npt.NDArray[np.float32]
    inst_visible_points: npt.NDArray[np.int32]
    inst_visible_pixels: npt.NDArray[np.int32]
    inst_total_pixels: npt.NDArray[np.int32]
    depth: npt.NDArray[Any]
    instance_image: npt.NDArray[np.int16]
    depth_scale: float
    intrinsics: npt.NDArray[np.float64]
    image_size: npt.NDArray[np.int32]
    T_world_camera: npt.NDArray[np.float64]
    pixel_index: npt.NDArray[np.int32]
    info: dict[str, Any]
    name: str = ""

    @property
    def num_instances(self) -> int:
        return len(self.inst_class)

    @property
    def camera(self) -> CameraIntrinsics:
        return CameraIntrinsics.from_arrays(self.intrinsics, self.image_size)

    def depth_m(self) -> npt.NDArray[np.float32]:
        """``(H, W)`` float32 depth in metres, ``0`` = no data."""
        return depth_to_metres(self.depth, self.depth_scale).astype(np.float32)

    def T_camera_object(self) -> npt.NDArray[np.float64]:
        """``(M, 4, 4)`` instance poses."""
        T = np.zeros((self.num_instances, 4, 4))
        T[:, :3, :3] = self.inst_R
        T[:, :3, 3] = self.inst_t
        T[:, 3, 3] = 1.0
        return T

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Any], name: str = "") -> Scene:
        a = validate_scene_arrays(arrays, where=name or "scene")
        try:
            info = json.loads(str(a["scene_info"]))
        except json.JSONDecodeError as exc:
            raise ShardError(f"{name or 'scene'}: scene_info is not JSON ({exc})") from None
        fields = {k: v for k, v in a.items() if k not in ("scene_info", "depth_scale")}
        return cls(**fields, depth_scale=float(a["depth_scale"]), info=info, name=name)


def read_npz(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz`` file, without pickles; ShardError if it is not a readable npz."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ShardError(f"{path}: not a readable .npz file ({exc})") from None


class Dataset:
    """A loaded dataset directory: ``len(ds)``, ``ds[i] -> Scene``, iteration, ``ds.manifest``."""

    def __init__(self, root: Path, manifest: dict[str, Any]) -> None:
        self.root = root
        self.manifest = manifest
        self._entries: list[dict[str, Any]] = manifest["scenes"]

    def __len__(self) -> int:
        return len(self._entries)

    def __getitem__(self, index: int) -> Scene:
        if not -len(self) <= index < len(self):
            raise IndexError(f"scene {index} out of range for a dataset of {len(self)}")
        entry = self._entries[index]
        path = self.root / entry["file"]
        return Scene.from_arrays(read_npz(path), name=Path(entry["file"]).stem)

    def __iter__(self) -> Iterator[Scene]:
        for i in range(len(self)):
            yield self[i]

    def read_arrays(self, index: int, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
        """Only some arrays of a scene (npz members decompress on access, so this skips the rest)."""
        path = self.root / self._entries[index]["file"]
        try:
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in keys}
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as exc:
            raise ShardError(f"{path}: cannot read {keys} ({exc})") from None

    @property
    def object_names(self) -> list[str]:
        """Object names in class order: ``object_names[c - 1]`` is class ``c``."""
        return [o["name"] for o in sorted(self.manifest["objects"], key=lambda o: o["class_index"])]

    @property
    def camera(self) -> CameraIntrinsics:
        return CameraIntrinsics.from_dict(self.manifest["camera"]["intrinsics"])

    def object_mesh(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(vertices (V,3) float64, faces (F,3) int32)`` of an object as it was when the data was made."""
        for obj in self.manifest["objects"]:
            if obj["name"] == name:
                arrays = read_npz(self.root / obj["mesh_file"])
                return arrays["vertices"], arrays["faces"]
        raise KeyError(f"no object {name!r} in this dataset; it has {', '.join(self.object_names)}")

    def object_info(self, name: str) -> dict[str, Any]:
        for obj in self.manifest["objects"]:
            if obj["name"] == name:
                return dict(obj)
        raise KeyError(f"no object {name!r} in this dataset; it has {', '.join(self.object_names)}")

    def verify(self) -> None:
        """Check every scene file's sha256 against the manifest (reads every byte)."""
        for entry in self._entries:
            path = self.root / entry["file"]
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
            if digest != entry["sha256"]:
                raise ShardError(f"{path}: content does not match the manifest (corrupt or replaced file)")


_MANIFEST_KEYS = ("objects", "class_names", "camera", "depth_scale", "n_points", "num_scenes", "scenes")


def load_dataset(root: str | os.PathLike[str], verify: bool = False) -> Dataset:
    """Open a dataset directory written by :class:`~slprnet.scenes.shard_writer.SceneWriter`.

    Checks the manifest (format, version, required keys) and that every listed scene file exists with
    the recorded size; ``verify=True`` also checks every file's sha256.

    Raises:
        ShardError: not a directory, no manifest (foreign or unfinished), another format or version, a
            malformed manifest, or missing / truncated / corrupt scene files.
    """
    path = Path(root)
    if not path.is_dir():
        raise ShardError(f"{path}: no such dataset directory")
    manifest_path = path / "manifest.json"
    if not manifest_path.is_file():
        raise ShardError(
            f"{path}: no manifest.json, so this is not a slprnet scene dataset or its generation"
            " did not finish"
        )
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ShardError(f"{manifest_path}: unreadable or not JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise ShardError(f"{manifest_path}: format is {found!r}, not {FORMAT!r}: a foreign dataset")
    if manifest.get("version") != VERSION:
        raise ShardError(
            f"{manifest_path}: format version {manifest.get('version')!r}; this slprnet reads"
            f" version {VERSION}"
        )
    missing = [k for k in _MANIFEST_KEYS if k not in manifest]
    if missing:
        raise ShardError(f"{manifest_path}: manifest lacks {', '.join(missing)}")
    scenes = manifest["scenes"]
    if not isinstance(scenes, list) or len(scenes) != manifest["num_scenes"]:
        raise ShardError(f"{manifest_path}: num_scenes does not match the scene list")
    for i, entry in enumerate(scenes):
        try:
            if int(entry["index"]) != i:
                raise ShardError(f"{manifest_path}: scene entry {i} has index {entry['index']}")
            f = path / str(entry["file"])
            size = int(entry["bytes"])
            str(entry["sha256"])
        except (KeyError, TypeError, ValueError):
            raise ShardError(f"{manifest_path}: scene entry {i} is malformed") from None
        if not f.is_file():
            raise ShardError(f"{f}: listed in the manifest but missing (partial dataset)")
        if f.stat().st_size != size:
            raise ShardError(
                f"{f}: {f.stat().st_size} bytes, the manifest says {size} (truncated or replaced)"
            )
    dataset = Dataset(path, manifest)
    if verify:
        dataset.verify()
    return dataset
