"""Recipes of the shipped catalog objects and the deterministic build behind ``slprnet objects build``.

Conventions: metres; objects are written in their inertial frame (see :mod:`slprnet.objects.catalog`).
Sizes follow the Siléane bin-picking parts (4-15 cm). Meshes taken from the ``pybullet_data`` package
are scaled as below (the scale is recorded in each ``object.json``):

======  ===========================================  =====  =====================================
name    source file in pybullet_data                 scale  diameter, extents in the object frame
======  ===========================================  =====  =====================================
bunny   bunny.obj (Stanford bunny)                   0.05   100 mm; 46 x 71 x 96 mm
duck    duck.obj (visual mesh of duck_vhacd.urdf)    0.05   97 mm; 58 x 74 x 94 mm (URDF scale)
mug     objects/mug.obj                              1      142 mm; 82 mm wide, 100 mm tall body
teddy   teddy2_VHACD_CHs.obj                         0.1    98 mm; 62 x 75 x 95 mm (URDF scale)
======  ===========================================  =====  =====================================

``duck_vhacd.obj`` and ``teddy2_VHACD_CHs.obj`` are convex decompositions (5 and 15 overlapping convex
pieces). Their internal faces would bias the surface centroid and inertia and put model points inside
the part, so the duck uses the visual mesh of the same URDF, and the teddy (which has no other mesh) is
turned into one closed outer surface: surface samples that lie inside another piece are dropped and the
rest is meshed by Poisson reconstruction (Open3D), then decimated.

Everything is seeded and single-threaded, so a rebuild reproduces the shipped ``object.json`` files.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from slprnet.geometry.symmetry import parse_symmetry
from slprnet.objects import procedural
from slprnet.objects.catalog import SHIPPED_DIR, ObjectSpec, read_object_dir
from slprnet.objects.object_dir import object_metadata, write_object_dir
from slprnet.objects.prepare import canonicalize, clean_mesh, decimate, symmetry_residual

__all__ = ["MAX_FACES", "RECIPES", "Recipe", "build_object", "build_shipped", "pybullet_mesh"]

MAX_FACES = 5000
# Shipped symmetric parts must be invariant to this fraction of their diameter (checked at build time).
SYMMETRY_TOLERANCE = 2e-3
# Off-diagonal surface second moment, relative to the largest: the frame must be principal.
PRINCIPAL_TOLERANCE = 1e-6


def pybullet_mesh(relative_path: str) -> trimesh.Trimesh:
    """A mesh file of the installed ``pybullet_data`` package, cleaned (units unchanged)."""
    import pybullet_data

    path = Path(pybullet_data.getDataPath()) / relative_path
    loaded = trimesh.load(path, force="mesh", skip_materials=True, process=False)
    if not isinstance(loaded, trimesh.Trimesh):
        raise RuntimeError(f"{path} did not load as a triangle mesh")
    return clean_mesh(loaded)


def convex_union_shell(
    pieces: trimesh.Trimesh, samples_per_piece: int = 8000, depth: int = 7
) -> trimesh.Trimesh:
    """Closed outer surface of a union of (nearly) convex pieces, e.g. a V-HACD decomposition.

    Without a boolean library the union is rebuilt from its surface: points sampled on every piece are
    kept only if they are not inside (or within 0.5 mm of) another piece's convex hull, and Open3D's
    screened Poisson reconstruction meshes the kept oriented points into one watertight surface.
    """
    import open3d as o3d

    parts = pieces.split(only_watertight=False)
    planes = []
    for part in parts:
        hull = part.convex_hull
        planes.append((hull.face_normals, np.einsum("ij,ij->i", hull.face_normals, hull.triangles[:, 0])))
    margin = 5e-4
    kept_points, kept_normals = [], []
    for i, part in enumerate(parts):
        points, face_index = trimesh.sample.sample_surface(part, samples_per_piece, seed=i)
        keep = np.ones(len(points), dtype=bool)
        for j, (normals, offsets) in enumerate(planes):
            if j != i:
                keep &= ~np.all(points @ normals.T - offsets < margin, axis=1)
        kept_points.append(points[keep])
        kept_normals.append(part.face_normals[face_index[keep]])
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(kept_points)))
    cloud.normals = o3d.utility.Vector3dVector(np.concatenate(kept_normals))
    surface, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=depth, n_threads=1)
    shell = clean_mesh(
        trimesh.Trimesh(np.asarray(surface.vertices), np.asarray(surface.triangles), process=False)
    )
    if not shell.is_watertight or shell.body_count != 1:
        raise RuntimeError("Poisson reconstruction did not give one closed surface")
    return shell


@dataclass(frozen=True)
class Recipe:
    """How to make one shipped object: geometry in source units, then ``scale`` to metres."""

    name: str
    symmetry: str
    make: Callable[[], trimesh.Trimesh]
    source: str
    scale: float
    notes: str


def _teddy() -> trimesh.Trimesh:
    # Scale before the shell so the 0.5 mm containment margin is in metres.
    return convex_union_shell(pybullet_mesh("teddy2_VHACD_CHs.obj").apply_scale(0.1))


RECIPES: tuple[Recipe, ...] = (
    Recipe(
        "bunny",
        "none",
        lambda: pybullet_mesh("bunny.obj"),
        "pybullet_data:bunny.obj",
        0.05,
        "Stanford bunny from pybullet_data, scaled by 0.05 to a ~10 cm part.",
    ),
    Recipe(
        "duck",
        "none",
        lambda: pybullet_mesh("duck.obj"),
        "pybullet_data:duck.obj",
        0.05,
        "Duck of pybullet_data's duck_vhacd.urdf at its URDF scale 0.05. The visual mesh duck.obj is used: "
        "duck_vhacd.obj is a 5-piece convex decomposition with internal faces.",
    ),
    Recipe(
        "mug",
        "none",
        lambda: pybullet_mesh("objects/mug.obj"),
        "pybullet_data:objects/mug.obj",
        1.0,
        "Mug from pybullet_data (already in metres). The handle breaks the revolution symmetry. Body and "
        "handle are separate shells; the handle ends are open inside the wall (not watertight).",
    ),
    Recipe(
        "teddy",
        "none",
        _teddy,
        "pybullet_data:teddy2_VHACD_CHs.obj",
        1.0,
        "Teddy of pybullet_data's teddy_vhacd.urdf at its URDF scale 0.1 (applied before meshing, hence "
        "scale 1 here); the 15 convex pieces are merged into one closed surface by Poisson reconstruction.",
    ),
    Recipe(
        "candlestick",
        "revolution:z",
        procedural.candlestick,
        "procedural",
        1.0,
        "Turned candlestick, 7 cm base, 12.5 cm tall, with a candle socket; revolved profile, 64 sections.",
    ),
    Recipe(
        "bowl",
        "revolution:z",
        procedural.bowl,
        "procedural",
        1.0,
        "Spherical bowl, 13 cm across, 4.5 cm tall, 4 mm wall; revolved profile, 64 sections.",
    ),
    Recipe(
        "pin",
        "revolution:z:flip",
        procedural.pin,
        "procedural",
        1.0,
        "Chamfered cylindrical pin, 120 mm long, 8 mm diameter; revolved profile, 32 sections.",
    ),
    Recipe(
        "gear",
        "dihedral:z:12",
        procedural.gear,
        "procedural",
        1.0,
        "Spur gear, 12 trapezoidal teeth, 60 mm tip diameter, 12 mm thick, 16 mm bore; a tooth is centred "
        "on +x, so the flips of the dihedral group (180 deg about x and its turns) map teeth onto teeth.",
    ),
    Recipe(
        "brick",
        "box",
        procedural.brick,
        "procedural",
        1.0,
        "Rectangular block 60 x 40 x 25 mm (x, y, z), sharp edges.",
    ),
    Recipe(
        "bracket",
        "none",
        procedural.bracket,
        "procedural",
        1.0,
        "Angle bracket: L profile with 70 mm and 45 mm legs, 5 mm thick, 30 mm wide. Its convex hull is a "
        "wedge, so physics engines that collide convex hulls see a much fatter part.",
    ),
)


def build_object(recipe: Recipe, out_dir: str | os.PathLike[str]) -> ObjectSpec:
    """Make, canonicalise, check and write one shipped object to ``out_dir/<name>/``.

    Raises:
        RuntimeError: the result breaks a catalog invariant (too many faces, frame not principal,
            declared symmetry not satisfied).
    """
    symmetry = parse_symmetry(recipe.symmetry)
    mesh = recipe.make()
    if recipe.scale != 1.0:
        mesh = mesh.copy()
        mesh.apply_scale(recipe.scale)
    mesh = decimate(mesh, MAX_FACES)
    canonical = canonicalize(mesh, symmetry)
    if canonical.off_diagonal > PRINCIPAL_TOLERANCE:
        raise RuntimeError(
            f"{recipe.name}: frame is not principal (off-diagonal {canonical.off_diagonal:.2e})"
        )
    residual = symmetry_residual(canonical.mesh, canonical.symmetry)
    if residual > SYMMETRY_TOLERANCE:
        raise RuntimeError(f"{recipe.name}: not invariant under {recipe.symmetry} (residual {residual:.2e})")
    metadata = object_metadata(canonical, recipe.name, recipe.source, recipe.scale, recipe.notes)
    path = write_object_dir(out_dir, metadata, canonical.mesh, replace=True)
    return read_object_dir(path, shipped=Path(out_dir).resolve() == SHIPPED_DIR)


def build_shipped(
    out_dir: str | os.PathLike[str] = SHIPPED_DIR, names: Sequence[str] | None = None, progress: bool = False
) -> list[ObjectSpec]:
    """Build the shipped objects (all, or ``names``) into ``out_dir``; returns their specs in order.

    Raises:
        KeyError: a name in ``names`` has no recipe.
    """
    by_name = {r.name: r for r in RECIPES}
    unknown = [n for n in names or [] if n not in by_name]
    if unknown:
        raise KeyError(f"no recipe for {unknown}; shipped objects: {', '.join(by_name)}")
    recipes = [by_name[n] for n in names] if names else list(RECIPES)
    from tqdm import tqdm

    specs = []
    for recipe in tqdm(recipes, desc="objects", unit="obj", disable=not progress):
        specs.append(build_object(recipe, out_dir))
    return specs
