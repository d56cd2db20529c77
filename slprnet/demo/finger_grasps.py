"""Parallel-jaw grasps planned from a part's mesh: pairs of opposite faces the pads can squeeze.

Conventions: metres; object frame of the catalog mesh; a grasp is a
:class:`~slprnet.objects.catalog.GraspHint` (centre, approach, closing direction, width between the
pads), the form the catalog's own hints take, so :func:`~slprnet.demo.grasping.grasp_candidates`
expands both over the part's symmetry and turns them towards a vertical approach.

An *antipodal* pair: a surface point ``p`` with outward normal ``n``, the point ``q`` where a ray from
``p`` into the part leaves it again, with normal ``m``; the pads closing along ``c = (q - p) / |q - p|``
hold it when both normals lie within the pads' friction cone about that line (``|n . c|`` and ``|m . c|``
at least ``cos(cone)``) and the width fits the gripper. Pairs are thinned so that kept ones differ in
their centre or their closing direction; the approach is any direction across the closing line (the
candidates' swing picks the most vertical).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from slprnet.objects.catalog import GraspHint

__all__ = ["antipodal_grasps"]

FloatArray = npt.NDArray[np.float64]


def antipodal_grasps(
    vertices: npt.ArrayLike,
    faces: npt.ArrayLike,
    max_width_m: float,
    min_width_m: float = 0.008,
    cone_deg: float = 15.0,
    n_samples: int = 1500,
    max_grasps: int = 16,
    min_spacing_m: float = 0.008,
    min_axis_deg: float = 25.0,
    seed: int = 0,
) -> list[GraspHint]:
    """Antipodal grasps of the mesh ``(V, 3)``, ``(F, 3)`` (object frame), most antipodal first.

    Args:
        max_width_m: the widest the gripper closes around (its stroke less a margin).
        min_width_m: thinner features are not grasped (ears and plates slip from the pads).
        cone_deg: the pads' friction cone (rubber on plastic: 15 degrees is a coefficient of 0.27, well
            inside it).
        n_samples: surface points tried.
        max_grasps: most grasps kept.
        min_spacing_m, min_axis_deg: a kept grasp's centre or closing direction differs by this much
            from every other's.
    """
    import open3d as o3d
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    points, face_index = trimesh.sample.sample_surface(mesh, int(n_samples), seed=int(seed))
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(mesh.face_normals[face_index], dtype=np.float64)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor.from_numpy(np.ascontiguousarray(mesh.faces, dtype=np.uint32)),
    )
    inset = 1e-4  # rays start just inside the surface, so that they leave the part on its far side
    start = points - inset * normals
    rays = np.ascontiguousarray(np.concatenate([start, -normals], axis=1), dtype=np.float32)
    hit = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    t = hit["t_hit"].numpy().astype(np.float64) + inset
    m = hit["primitive_normals"].numpy().astype(np.float64)
    ok = np.isfinite(t) & (t >= min_width_m) & (t <= max_width_m)
    q = points - t[:, None] * normals
    c = np.zeros_like(points)
    c[ok] = (q[ok] - points[ok]) / np.linalg.norm(q[ok] - points[ok], axis=1, keepdims=True)
    cos = np.cos(np.radians(cone_deg))
    quality = np.minimum(np.abs(np.sum(normals * c, axis=1)), np.abs(np.sum(m * c, axis=1)))
    ok &= quality >= cos
    order = np.flatnonzero(ok)[np.argsort(-quality[ok], kind="stable")]
    kept: list[tuple[FloatArray, FloatArray, float]] = []
    cos_axis = np.cos(np.radians(min_axis_deg))
    for i in order:
        centre = 0.5 * (points[i] + q[i])
        if any(
            np.linalg.norm(centre - k[0]) < min_spacing_m and abs(float(c[i] @ k[1])) > cos_axis for k in kept
        ):
            continue
        kept.append((centre, c[i], float(t[i])))
        if len(kept) >= max_grasps:
            break
    hints = []
    for centre, closing, width in kept:
        helper = np.eye(3)[int(np.argmin(np.abs(closing)))]
        approach = np.cross(closing, helper)
        approach /= np.linalg.norm(approach)
        hints.append(GraspHint(position=centre, approach=approach, closing=closing, width_m=width))
    return hints
