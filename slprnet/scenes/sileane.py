"""The Siléane dataset layout (Brégier et al. 2017): its files, their encodings, and the export of our shards.

Siléane folders are read back as scenes by :mod:`slprnet.scenes.sileane_import`.

Conventions: metres, radians. In the layout, poses and the camera pose are expressed in a *world* frame
(for our data: the bin frame, floor centre, z up); ``camera_params.txt`` gives the camera pose in it as
``location`` (x y z) and ``rotation`` (unit quaternion **w x y z**), the camera axes being OpenCV's (x
right, y down, z forward), so ``p_world = R(rotation) @ p_camera + location``. Object poses are those of
the object's inertial frame, which is our mesh frame, hence ``Rref2i = I`` and ``tref2i = 0``.

One folder per object::

    OUT/<object>/camera_params.txt     "key<TAB>value[<TAB>value...]" lines: width, height, fu, fv, cu, cv,
                                       clip_start, clip_end, location (3), rotation (4, w x y z)
    OUT/<object>/mesh.ply              the object's mesh (metres, inertial frame)
    OUT/<object>/poseutils.json        pose-distance parameters (below)
    OUT/<object>/depth/<scene>.PNG     16-bit depth: z = clip_start + (clip_end - clip_start) * v / 65535,
                                       v = 65535 means no data
    OUT/<object>/segmentation/<scene>.PNG
                                       8-bit instance ids (``segmentation_id``), 255 = background
    OUT/<object>/gt/<scene>.json       [{"R": 3x3, "t": [x, y, z], "occlusion_rate", "segmentation_id"}]

``poseutils.json`` is ``{"type": "AffinePoseUtils", "Lambda": diag(sqrt(Lambda)), "G": [3x3, ...], "Rref2i",
"tref2i", "distance_threshold"}`` for objects without or with a finite symmetry group and
``{"type": "RevolutionPoseUtils", "lambda", "rotoreflection_symmetry", "Rref2i", "tref2i",
"distance_threshold"}`` for revolution objects (axis z); ``Lambda`` are the surface covariance eigenvalues
(m^2) of :mod:`slprnet.geometry.pose_distance`, ``lambda`` its :func:`revolution_lambda`, and
``distance_threshold = 0.1 * diameter``.

Single-class scenes go to their object's folder; a mixed scene goes to the folder of every class it
contains, each copy with that class's ground truth only (the depth is the whole scene). Scene names are the
source scene index, zero-padded to six digits, so copies of a mixed scene share their name.

The Siléane depth encoding spans ``[clip_start, clip_end]`` in 65535 steps; the export picks the range of
the whole dataset, so depth survives a round trip to within half a step (a few hundredths of a mm).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.geometry.camera import CameraIntrinsics
from slprnet.geometry.rotations import matrix_to_quaternion, quaternion_to_matrix
from slprnet.geometry.symmetry import Symmetry, parse_symmetry
from slprnet.scenes.shard import Dataset, ShardError
from slprnet.scenes.shard_writer import write_json_atomic

__all__ = [
    "NO_DATA",
    "SileaneCamera",
    "decode_depth",
    "encode_depth",
    "export_sileane",
    "poseutils_dict",
    "read_camera_params",
    "write_camera_params",
]

NO_DATA = 65535
SEGMENTATION_BACKGROUND = 255


@dataclasses.dataclass(frozen=True)
class SileaneCamera:
    """Contents of ``camera_params.txt``."""

    intrinsics: CameraIntrinsics
    clip_start: float
    clip_end: float
    T_world_camera: npt.NDArray[np.float64]


def encode_depth(depth_m: npt.ArrayLike, clip_start: float, clip_end: float) -> npt.NDArray[np.uint16]:
    """Siléane 16-bit depth from metres.

    Args:
        depth_m: ``(H, W)`` depth (z), ``0`` = no data.
        clip_start, clip_end: the encoded range; valid depths must lie inside it.

    Returns:
        ``(H, W)`` uint16, ``round((z - clip_start) / (clip_end - clip_start) * 65535)``, capped at 65534 so
        that only missing pixels read 65535.
    """
    if not clip_end > clip_start:
        raise ValueError(f"clip_end ({clip_end}) must exceed clip_start ({clip_start})")
    z = np.asarray(depth_m, dtype=np.float64)
    valid = z > 0
    if np.any(valid & ((z < clip_start) | (z > clip_end))):
        raise ValueError(f"depth outside [{clip_start}, {clip_end}] m cannot be encoded")
    v = np.rint((z - clip_start) / (clip_end - clip_start) * NO_DATA)
    return np.where(valid, np.minimum(v, NO_DATA - 1), NO_DATA).astype(np.uint16)


def decode_depth(values: npt.ArrayLike, clip_start: float, clip_end: float) -> npt.NDArray[np.float32]:
    """Metres from Siléane 16-bit depth: ``(H, W)`` uint16 in, ``(H, W)`` float32 out, ``0`` = no data."""
    v = np.asarray(values)
    z = clip_start + (clip_end - clip_start) * v.astype(np.float64) / NO_DATA
    return np.where(v == NO_DATA, 0.0, z).astype(np.float32)


def write_camera_params(path: str | os.PathLike[str], camera: SileaneCamera) -> None:
    k = camera.intrinsics
    T = np.asarray(camera.T_world_camera, dtype=np.float64)
    x, y, z, w = matrix_to_quaternion(T[:3, :3])
    rows: list[tuple[str, list[float]]] = [
        ("width", [k.width]),
        ("height", [k.height]),
        ("fu", [k.fx]),
        ("fv", [k.fy]),
        ("cu", [k.cx]),
        ("cv", [k.cy]),
        ("clip_start", [camera.clip_start]),
        ("clip_end", [camera.clip_end]),
        ("location", T[:3, 3].tolist()),
        ("rotation", [w, x, y, z]),
    ]
    text = "".join(key + "\t" + "\t".join(_num(v) for v in values) + "\n" for key, values in rows)
    _write_text_atomic(Path(path), text)


def _num(value: float) -> str:
    f = float(value)
    return str(int(f)) if f.is_integer() and abs(f) < 1e15 else repr(f)


def read_camera_params(path: str | os.PathLike[str]) -> SileaneCamera:
    """Parse ``camera_params.txt`` (tab- or space-separated ``key value...`` lines).

    Raises:
        ValueError: a required key is missing or not numeric.
    """
    values: dict[str, list[float]] = {}
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        parts = line.split()
        if not parts:
            continue
        try:
            values[parts[0]] = [float(p) for p in parts[1:]]
        except ValueError:
            raise ValueError(f"{path}: non-numeric value in line {line!r}") from None
    need = {"width": 1, "height": 1, "fu": 1, "fv": 1, "cu": 1, "cv": 1, "clip_start": 1, "clip_end": 1}
    need.update(location=3, rotation=4)
    for key, n in need.items():
        if len(values.get(key, [])) != n:
            raise ValueError(f"{path}: expected {n} value(s) for {key!r}, got {values.get(key)}")
    w, x, y, z = values["rotation"]
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(np.array([x, y, z, w]))
    T[:3, 3] = values["location"]
    intr = CameraIntrinsics(
        width=int(values["width"][0]),
        height=int(values["height"][0]),
        fx=values["fu"][0],
        fy=values["fv"][0],
        cx=values["cu"][0],
        cy=values["cv"][0],
    )
    return SileaneCamera(intr, values["clip_start"][0], values["clip_end"][0], T)


def poseutils_dict(symmetry: Symmetry, Lambda: npt.ArrayLike, diameter_m: float) -> dict[str, Any]:
    """Siléane ``poseutils.json`` content for an object whose mesh frame is its inertial frame.

    Args:
        symmetry: the object's symmetry (a revolution must be about z, Siléane's convention).
        Lambda: ``(3,)`` surface covariance eigenvalues, m^2.
        diameter_m: smallest bounding sphere diameter.
    """
    from slprnet.geometry.pose_distance import revolution_lambda

    lam = np.asarray(Lambda, dtype=np.float64).reshape(3)
    common = {
        "Rref2i": np.eye(3).tolist(),
        "tref2i": [0.0, 0.0, 0.0],
        "distance_threshold": 0.1 * float(diameter_m),
    }
    if symmetry.kind == "revolution":
        if not np.allclose(np.abs(symmetry.axis), [0.0, 0.0, 1.0], atol=1e-9):
            raise ValueError(
                f"Siléane revolution objects revolve about z; this one about {symmetry.axis.tolist()}"
            )
        return {
            "type": "RevolutionPoseUtils",
            "lambda": revolution_lambda(lam, symmetry.axis),
            "rotoreflection_symmetry": bool(symmetry.flip),
            **common,
        }
    return {
        "type": "AffinePoseUtils",
        "Lambda": np.diag(np.sqrt(lam)).tolist(),
        "G": np.asarray(symmetry.group, dtype=np.float64).tolist(),
        **common,
    }


# -- export ----------------------------------------------------------------------------------------------


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _write_png_atomic(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    tmp = path.with_name(f".{path.stem}.tmp.png")
    Image.fromarray(image).save(tmp, format="PNG")
    os.replace(tmp, path)


def _object_lambda(dataset: Dataset, info: dict[str, Any]) -> np.ndarray:
    if info.get("Lambda") is not None:
        return np.asarray(info["Lambda"], dtype=np.float64)
    # Objects made from bare meshes carry no Lambda; the surface covariance of the stored mesh is it.
    from slprnet.geometry.inertia import surface_inertia

    vertices, faces = dataset.object_mesh(info["name"])
    return np.asarray(surface_inertia(vertices, faces).Lambda, dtype=np.float64)


def export_sileane(
    dataset: Dataset,
    out_dir: str | os.PathLike[str],
    overwrite: bool = False,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Write ``dataset`` in the Siléane layout, one folder per object (see the module docstring).

    Args:
        dataset: a loaded shard dataset.
        out_dir: new or empty directory (or any, with ``overwrite``: the object folders are replaced).
        overwrite: replace existing object folders.
        progress: called with the number of source scenes done.

    Returns:
        ``{"objects": {name: number of scenes}, "clip_start", "clip_end", "out": path}``.
    """
    import trimesh

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out} is not empty (pass --overwrite to replace the object folders there)")
    names = dataset.object_names
    # One depth range for the whole dataset: camera_params.txt is per folder and a folder mixes scenes.
    zmin, zmax = np.inf, 0.0
    for i in range(len(dataset)):
        a = dataset.read_arrays(i, ("depth", "depth_scale"))
        d = a["depth"][a["depth"] > 0].astype(np.float64) * float(a["depth_scale"])
        if d.size:
            zmin, zmax = min(zmin, float(d.min())), max(zmax, float(d.max()))
    if not np.isfinite(zmin):
        raise ShardError("the dataset has no valid depth pixel to export")
    clip_start = float(np.floor((zmin - 0.01) * 100.0) / 100.0)
    clip_end = float(np.ceil((zmax + 0.01) * 100.0) / 100.0)
    camera_T = np.asarray(dataset.manifest["camera"]["T_world_camera"], dtype=np.float64)
    camera = SileaneCamera(dataset.camera, max(clip_start, 1e-3), clip_end, camera_T)

    folders: dict[int, Path] = {}
    for c, name in enumerate(names, start=1):
        folder = out / name
        if folder.exists():
            shutil.rmtree(folder)
        for sub in ("depth", "gt", "segmentation"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        info = dataset.object_info(name)
        write_camera_params(folder / "camera_params.txt", camera)
        vertices, faces = dataset.object_mesh(name)
        mesh_tmp = folder / ".mesh.tmp.ply"
        trimesh.Trimesh(vertices, faces, process=False).export(mesh_tmp, file_type="ply")
        os.replace(mesh_tmp, folder / "mesh.ply")
        symmetry = (
            Symmetry.from_dict(info["symmetry_dict"])
            if info.get("symmetry_dict")
            else parse_symmetry(str(info["symmetry"]))
        )
        write_json_atomic(
            folder / "poseutils.json",
            poseutils_dict(symmetry, _object_lambda(dataset, info), info["diameter_m"]),
        )
        folders[c] = folder

    counts = dict.fromkeys(names, 0)
    for i in range(len(dataset)):
        scene = dataset[i]
        if scene.num_instances > SEGMENTATION_BACKGROUND:
            raise ValueError(f"scene {i} has {scene.num_instances} instances; 8-bit segmentation holds 255")
        if not np.allclose(scene.T_world_camera, camera_T) or scene.camera != dataset.camera:
            raise ShardError(f"scene {i} has another camera than the manifest; Siléane folders need one")
        stem = f"{i:06d}"
        depth = encode_depth(scene.depth_m(), camera.clip_start, camera.clip_end)
        seg = np.where(scene.instance_image >= 0, scene.instance_image, SEGMENTATION_BACKGROUND).astype(
            np.uint8
        )
        T_world_object = scene.T_world_camera[None] @ scene.T_camera_object()
        for c in sorted(set(scene.inst_class.tolist())):
            folder = folders[c]
            gt = [
                {
                    "R": T_world_object[m, :3, :3].tolist(),
                    "t": T_world_object[m, :3, 3].tolist(),
                    "occlusion_rate": float(scene.inst_occlusion[m]),
                    "segmentation_id": int(m),
                }
                for m in np.flatnonzero(scene.inst_class == c)
            ]
            _write_png_atomic(folder / "depth" / f"{stem}.PNG", depth)
            _write_png_atomic(folder / "segmentation" / f"{stem}.PNG", seg)
            write_json_atomic(folder / "gt" / f"{stem}.json", gt)
            counts[names[c - 1]] += 1
        if progress:
            progress(i + 1)
    return {"out": str(out), "objects": counts, "clip_start": camera.clip_start, "clip_end": camera.clip_end}
