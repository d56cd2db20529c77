"""Describing and writing a catalog object: its ``object.json`` and the atomic write of its directory.

:func:`object_metadata` describes a :class:`~slprnet.objects.prepare.CanonicalMesh` in the
``slprnet-object`` format of :mod:`slprnet.objects.catalog` (which reads it back), with simple grasp hints;
:func:`write_object_dir` writes that description and the mesh. Conventions (metres, frames, the source
transform) are stated in :mod:`slprnet.objects.prepare` and :mod:`slprnet.objects.catalog`.

Object directories are written to a hidden temporary directory beside the target and renamed into place,
so a reader never sees a half-written object.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from slprnet.objects.catalog import FORMAT, FORMAT_VERSION, METADATA_NAME, GraspHint
from slprnet.objects.prepare import CanonicalMesh, check_name

__all__ = [
    "DEFAULT_GRIPPER_WIDTH_M",
    "FRAME_CONVENTIONS",
    "format_json",
    "grasp_hints",
    "object_metadata",
    "write_object_dir",
]

# Robotiq 2F-85 stroke: the gripper of the UR5 demo and of the paper's grasping experiment.
DEFAULT_GRIPPER_WIDTH_M = 0.085

FRAME_CONVENTIONS = (
    "Units: metres. Object frame = mesh frame = inertial frame: origin at the surface centroid, axes along "
    "the principal axes of the surface covariance (1/S) * integral of x x^T dS, which is diag(Lambda) in "
    "this frame. Without symmetry the axes follow slprnet.geometry.inertia.surface_inertia (increasing "
    "Lambda, so z is the direction of largest spread; signs from its rules); with a symmetry the axes are "
    "those of the symmetry spec, the revolution or N-fold axis being z. Poses are T_camera_object "
    "(p_camera = R @ p_object + t). The source mesh maps to this frame by p_object = rotation @ "
    "(scale * p_source - centroid_m) (source_transform)."
)


def grasp_hints(mesh: trimesh.Trimesh, max_width_m: float = DEFAULT_GRIPPER_WIDTH_M) -> list[GraspHint]:
    """Parallel-jaw grasp candidates from the principal axes and extents of a canonical mesh.

    For each frame axis ``i`` and side, the gripper approaches along ``-sign * e_i`` towards the bounding
    box centre and closes along the narrower of the two other axes, if the part's extent there fits
    ``max_width_m``. Ordered by axis and side; a simple hint for demos, not a grasp planner.
    """
    lo, hi = mesh.bounds
    centre, extents = (lo + hi) / 2.0, hi - lo
    eye = np.eye(3)
    hints: list[GraspHint] = []
    for i in range(3):
        others = [j for j in range(3) if j != i]
        j = min(others, key=lambda k: (extents[k], k))
        if extents[j] > max_width_m:
            continue
        for sign in (1.0, -1.0):
            hints.append(
                GraspHint(
                    position=centre.copy(),
                    approach=-sign * eye[i],
                    closing=eye[j].copy(),
                    width_m=float(extents[j]),
                )
            )
    return hints


def _tidy(value: Any) -> Any:
    """JSON-ready copy with floats at 10 significant digits and round-off noise (< 1e-12) set to 0.

    Fixed precision keeps ``object.json`` byte-identical across rebuilds on machines whose last-bit
    floating-point results differ.
    """
    if isinstance(value, dict):
        return {k: _tidy(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_tidy(v) for v in value]
    if isinstance(value, np.ndarray):
        return _tidy(value.tolist())
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        x = float(value)
        if not math.isfinite(x):
            raise ValueError(f"non-finite value {x} in object metadata")
        return 0.0 if abs(x) < 1e-12 else float(f"{x:.10g}")
    return value


def format_json(value: Any, indent: int = 0, width: int = 110) -> str:
    """JSON text, indented by 2, with lists of numbers (vectors, matrix rows, small matrices) on one line."""
    flat = json.dumps(value, ensure_ascii=False)
    pad = " " * indent
    if not isinstance(value, dict | list) or (
        isinstance(value, list) and len(pad) + len(flat) <= width and "{" not in flat
    ):
        return flat
    inner = " " * (indent + 2)
    if isinstance(value, dict):
        items = [f"{inner}{json.dumps(k)}: {format_json(v, indent + 2, width)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}" if items else "{}"
    items = [inner + format_json(v, indent + 2, width) for v in value]
    return "[\n" + ",\n".join(items) + "\n" + pad + "]" if items else "[]"


def object_metadata(
    canonical: CanonicalMesh,
    name: str,
    source: str,
    scale: float,
    notes: str = "",
    max_gripper_width_m: float = DEFAULT_GRIPPER_WIDTH_M,
) -> dict[str, Any]:
    """The ``object.json`` content for ``canonical`` (format ``slprnet-object`` v1)."""
    mesh = canonical.mesh
    watertight = bool(mesh.is_watertight)
    hull_ratio = None
    if watertight:
        hull_volume = float(mesh.convex_hull.volume)
        hull_ratio = float(mesh.volume) / hull_volume if hull_volume > 0 else None
    try:
        spec: str | None = canonical.symmetry.to_spec()
    except ValueError:
        spec = None
    grasps = grasp_hints(mesh, max_gripper_width_m)
    return _tidy(
        {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "name": name,
            "mesh": "mesh.ply",
            "symmetry": spec,
            "symmetry_dict": canonical.symmetry.to_dict(),
            "diameter_m": canonical.diameter_m,
            "bounding_sphere_center_m": canonical.sphere_center,
            "Lambda": canonical.Lambda,
            "extents_m": canonical.extents_m,
            "faces": len(mesh.faces),
            "vertices": len(mesh.vertices),
            "watertight": watertight,
            "surface_area_m2": float(mesh.area),
            "volume_m3": float(mesh.volume) if watertight else None,
            # Physics engines collide moving meshes as convex hulls; a low ratio (cavities, L shapes)
            # means the simulated part is much fatter than the real one.
            "convex_hull_volume_ratio": hull_ratio,
            "source": source,
            "source_transform": {
                "scale": float(scale),
                "centroid_m": canonical.centroid,
                "rotation": canonical.rotation,
            },
            "frame": FRAME_CONVENTIONS,
            "gripper_max_width_m": max_gripper_width_m,
            "grasps": [g.to_dict() for g in grasps],
            "notes": notes,
        }
    )


def write_object_dir(
    root: str | os.PathLike[str], metadata: dict[str, Any], mesh: trimesh.Trimesh, replace: bool = False
) -> Path:
    """Write ``root/<name>/`` (binary ``mesh.ply`` + ``object.json``) atomically and return its path.

    Everything is written into a hidden temporary directory in ``root`` and renamed into place; with
    ``replace`` an existing object is swapped out only after the new one is complete.

    Raises:
        FileExistsError: the object directory exists and ``replace`` is False.
    """
    name = check_name(str(metadata["name"]))
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    final = root / name
    if final.exists() and not replace:
        raise FileExistsError(f"{final} already exists")
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-", dir=root))
    try:
        ply = trimesh.exchange.ply.export_ply(
            mesh, encoding="binary", vertex_normal=False, include_attributes=False
        )
        (tmp / str(metadata.get("mesh", "mesh.ply"))).write_bytes(ply)
        (tmp / METADATA_NAME).write_text(format_json(metadata) + "\n", encoding="utf-8")
        os.chmod(tmp, 0o755)
        if final.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{name}.old-", dir=root))
            os.rename(final, old / name)
            os.rename(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
