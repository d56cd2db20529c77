"""Turning a raw mesh into a catalog object's mesh: load, clean, re-express in the inertial frame, check.

Conventions: metres; frames as in :mod:`slprnet.objects.catalog`. A source mesh is mapped to the object
frame by ``p_object = R @ (scale * p_source - centroid)``, with ``centroid`` the surface centroid of the
scaled mesh and ``R`` (3,3) a proper rotation whose rows are the object axes in source coordinates.

:mod:`slprnet.objects.object_dir` describes the result (``object.json``) and writes the object directory.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import trimesh

from slprnet.geometry.inertia import bounding_sphere, surface_inertia
from slprnet.geometry.symmetry import Symmetry

__all__ = [
    "SOURCE_SUFFIXES",
    "CanonicalMesh",
    "MeshError",
    "canonicalize",
    "check_name",
    "check_source_file",
    "clean_mesh",
    "decimate",
    "load_source_mesh",
    "symmetry_residual",
]

FloatArray = npt.NDArray[np.float64]

SOURCE_SUFFIXES = (".stl", ".obj", ".ply")
_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,63}$")


class MeshError(ValueError):
    """An input mesh that cannot become a catalog object; the message says why, for the user."""


def check_name(name: str) -> str:
    """``name`` if it is a valid object name (lower case letters, digits, ``_``, ``-``; at most 64)."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise MeshError(
            f"invalid object name {name!r}: use 1-64 lower-case letters, digits, '_' or '-', "
            "starting with a letter or digit"
        )
    return name


def clean_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Geometry-only copy with merged vertices and no degenerate, duplicate or unreferenced elements.

    Vertices that differ only in texture coordinates or normals are merged, which is what closes the
    seams of textured OBJ files (e.g. pybullet_data's duck).
    """
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False)
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    trimesh.repair.fix_normals(mesh, multibody=True)
    return trimesh.Trimesh(mesh.vertices.copy(), mesh.faces.copy(), process=False)


def check_source_file(path: str | os.PathLike[str]) -> Path:
    """``path`` if it names a non-empty file with a supported mesh extension; MeshError otherwise."""
    path = Path(path)
    if not path.exists():
        raise MeshError(f"mesh file {path} does not exist")
    if not path.is_file():
        raise MeshError(f"{path} is not a file")
    if path.stat().st_size == 0:
        raise MeshError(f"mesh file {path} is empty")
    suffix = path.suffix.lower()
    if suffix not in SOURCE_SUFFIXES:
        raise MeshError(
            f"{path.name}: unsupported mesh format {suffix or '(no extension)'!r}; use "
            + ", ".join(s[1:].upper() for s in SOURCE_SUFFIXES)
        )
    return path


def load_source_mesh(path: str | os.PathLike[str]) -> trimesh.Trimesh:
    """Read an STL, OBJ or PLY file as one cleaned triangle mesh (units unchanged).

    Raises:
        MeshError: missing, empty or unreadable file, unsupported format, no faces, non-finite vertices.
    """
    path = check_source_file(path)
    kind = path.suffix[1:].upper()
    try:
        loaded = trimesh.load(path, skip_materials=True, process=False)
        if isinstance(loaded, trimesh.Scene) and len(loaded.geometry) > 0:
            loaded = loaded.to_mesh()  # several bodies or a node graph: one mesh with transforms applied
    except Exception as exc:  # trimesh raises many types for malformed files
        raise MeshError(f"could not read {path.name} as {kind}: {exc}") from None
    if isinstance(loaded, trimesh.PointCloud) and len(loaded.vertices) > 0:
        raise MeshError(
            f"{path.name} has {len(loaded.vertices)} vertices but no faces "
            "(a point cloud is not a part model)"
        )
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.vertices) == 0:
        raise MeshError(f"{path.name} is not a valid {kind} file: no vertices or faces found in it")
    if len(loaded.faces) == 0:
        raise MeshError(f"{path.name} has {len(loaded.vertices)} vertices but no faces")
    if not np.all(np.isfinite(loaded.vertices)):
        raise MeshError(f"{path.name} has non-finite vertex coordinates")
    mesh = clean_mesh(loaded)
    if len(mesh.faces) == 0:
        raise MeshError(f"{path.name} has only degenerate (zero-area) faces")
    return mesh


def decimate(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    """Quadric-error decimation (Open3D) down to at most ``max_faces`` faces; unchanged if already fewer."""
    if len(mesh.faces) <= max_faces:
        return mesh
    import open3d as o3d

    legacy = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, dtype=np.int32)),
    )
    legacy = legacy.simplify_quadric_decimation(target_number_of_triangles=int(max_faces))
    legacy.remove_degenerate_triangles()
    legacy.remove_duplicated_triangles()
    legacy.remove_unreferenced_vertices()
    return clean_mesh(
        trimesh.Trimesh(np.asarray(legacy.vertices), np.asarray(legacy.triangles), process=False)
    )


def _second_moments(vertices: FloatArray, faces: npt.NDArray[np.int64]) -> tuple[FloatArray, FloatArray]:
    """Surface centroid (3,) and second-moment matrix (3,3) about it, via geometry.surface_inertia."""
    frame = surface_inertia(vertices, faces)
    axes = np.asarray(frame.axes, dtype=np.float64)
    moments = axes @ np.diag(np.asarray(frame.Lambda, dtype=np.float64)) @ axes.T
    return np.asarray(frame.centroid, dtype=np.float64), moments


def _axis_to_z(symmetry: Symmetry) -> FloatArray:
    """Cyclic permutation (3,3) that maps the symmetry's coordinate axis onto z (identity for z or none).

    A cyclic permutation keeps the spec grammar's 'next axis' flip convention: x->z sends y->x.
    """
    axis = np.asarray(symmetry.axis)
    if np.linalg.norm(axis) < 1e-12 or abs(abs(axis[2]) - 1.0) < 1e-9:
        return np.eye(3)
    k = int(np.argmax(np.abs(axis)))
    if abs(abs(axis[k]) - 1.0) > 1e-9:
        raise MeshError(f"symmetry axis {axis.tolist()} is not a coordinate axis; give it as x, y or z")
    rows = [(k + 1) % 3, (k + 2) % 3, k]
    return np.eye(3)[rows]


@dataclass(frozen=True)
class CanonicalMesh:
    """A mesh re-expressed in its inertial frame, with what the catalog records about it.

    Attributes:
        mesh: the mesh in the object frame (metres).
        symmetry: the symmetry in that frame (axis moved to z where it was x or y).
        rotation: ``(3,3)`` R of ``p_object = R @ (p_scaled - centroid)``.
        centroid: ``(3,)`` surface centroid of the scaled source mesh.
        Lambda: ``(3,)`` diagonal of the surface second-moment matrix in the object frame.
        off_diagonal: largest |off-diagonal| of that matrix over max(Lambda): ~0 when the frame is principal.
        diameter_m: smallest bounding-sphere diameter; ``sphere_center`` its ``(3,)`` centre.
        extents_m: ``(3,)`` bounding-box size in the object frame.
    """

    mesh: trimesh.Trimesh
    symmetry: Symmetry
    rotation: FloatArray
    centroid: FloatArray
    Lambda: FloatArray
    off_diagonal: float
    diameter_m: float
    sphere_center: FloatArray
    extents_m: FloatArray


def canonicalize(mesh: trimesh.Trimesh, symmetry: Symmetry) -> CanonicalMesh:
    """Move ``mesh`` (metres) into its inertial frame, as the catalog stores it.

    Objects without symmetry are rotated onto their principal axes as
    :func:`slprnet.geometry.inertia.surface_inertia` orders and orients them (increasing Lambda).
    Symmetric objects keep the axes their symmetry spec refers to (only a permutation bringing the
    symmetry axis to z), since a rotation of a degenerate eigenbasis would move the group;
    ``off_diagonal`` then tells whether those axes are principal.
    """
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    centroid, _ = _second_moments(vertices, faces)
    centred = vertices - centroid
    if symmetry.kind == "none":
        # The geometry module's frame rules (ascending Lambda, fixed signs) make the stored mesh a fixed
        # point: surface_inertia of a catalog mesh returns the identity frame.
        rotation = np.asarray(surface_inertia(vertices, faces).axes, dtype=np.float64).T.copy()
        new_symmetry = symmetry
    else:
        rotation = _axis_to_z(symmetry)
        group = rotation @ np.asarray(symmetry.group) @ rotation.T
        if symmetry.kind == "revolution":
            new_symmetry = Symmetry.revolution(rotation @ symmetry.axis, flip=symmetry.flip)
        else:
            axis = rotation @ symmetry.axis
            new_symmetry = Symmetry.finite(group, axis=axis if np.linalg.norm(axis) > 0 else None)
    # Quantised as the PLY file stores it (float32), so that every recorded number describes exactly the
    # mesh a reader loads.
    local = (centred @ rotation.T).astype(np.float32).astype(np.float64)
    out = trimesh.Trimesh(local, faces, process=False)
    _, local_moments = _second_moments(local, faces)
    lam = np.diag(local_moments).copy()
    off = local_moments - np.diag(lam)
    center, radius = bounding_sphere(local)
    return CanonicalMesh(
        mesh=out,
        symmetry=new_symmetry,
        rotation=rotation,
        centroid=centroid,
        Lambda=lam,
        off_diagonal=float(np.abs(off).max() / max(float(lam.max()), 1e-300)),
        diameter_m=2.0 * float(radius),
        sphere_center=np.asarray(center, dtype=np.float64),
        extents_m=local.max(axis=0) - local.min(axis=0),
    )


def _symmetry_rotations(symmetry: Symmetry, revolution_steps: int = 7) -> FloatArray:
    """(G,3,3) rotations that should leave the object unchanged; for revolution a sample of angles."""
    from slprnet.geometry.rotations import axis_angle_to_matrix

    group = np.asarray(symmetry.group)
    if symmetry.kind != "revolution":
        return group
    # 7 steps: a prime, so an N-fold (non-revolution) part never passes by accident for N < 7.
    angles = 2.0 * np.pi * np.arange(1, revolution_steps) / revolution_steps
    turns = axis_angle_to_matrix(np.asarray(symmetry.axis)[None, :] * angles[:, None])
    return np.concatenate([group, (turns[:, None] @ group[None]).reshape(-1, 3, 3)])


def symmetry_residual(mesh: trimesh.Trimesh, symmetry: Symmetry, n: int = 3000, seed: int = 0) -> float:
    """How far ``mesh`` is from invariant under ``symmetry``, as a fraction of its diameter.

    Samples ``n`` surface points, applies every group element (for revolution: turns by multiples of
    2pi/7, with the flip if any) and returns the 99th percentile of the exact point-to-surface distance
    (Open3D raycasting) divided by the bounding-sphere diameter. 0 for ``none``; ~1e-3 or less for a
    correctly declared symmetry of a tessellated part, several percent for a wrong one.
    """
    rotations = _symmetry_rotations(symmetry)[1:]
    if len(rotations) == 0:
        return 0.0
    import open3d as o3d

    points, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.faces, dtype=np.uint32)),
    )
    moved = np.einsum("gij,nj->gni", rotations, points).reshape(-1, 3).astype(np.float32)
    distance = scene.compute_distance(o3d.core.Tensor.from_numpy(moved), nthreads=1).numpy()
    _, radius = bounding_sphere(np.asarray(mesh.vertices))
    return float(np.percentile(distance, 99.0) / (2.0 * radius))
