"""Shared fixtures of the pipeline tests: catalog objects, a tiny ray-cast depth camera and a stand-in
rotation-stage network."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import pytest

from slprnet.objects.catalog import ObjectSpec, load_catalog

# A small camera keeps ray casting at a few milliseconds: 320 x 240, ~63° horizontal field of view.
WIDTH, HEIGHT = 320, 240
FX = FY = 260.0
CX, CY = 159.5, 119.5


@dataclass
class Frame:
    depth: np.ndarray  # (H, W) float32 metres, 0 = no hit
    labels: np.ndarray  # (H, W) int32: instance index, -1 floor, -2 nothing
    points: np.ndarray  # (M, 3) float64 valid pixels, row-major
    point_labels: np.ndarray  # (M,)


def render(
    objects: Sequence[tuple[ObjectSpec, np.ndarray, np.ndarray]], floor_z: float | None = None
) -> Frame:
    """Ray-cast objects at poses (R, t) (camera frame), optionally in front of a floor at depth floor_z."""
    scene = o3d.t.geometry.RaycastingScene()
    ids = {}
    for i, (obj, R, t) in enumerate(objects):
        mesh = obj.load_mesh()
        verts = np.asarray(mesh.vertices) @ R.T + t
        gid = scene.add_triangles(
            o3d.core.Tensor(verts.astype(np.float32)),
            o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
        )
        ids[gid] = i
    if floor_z is not None:
        s = 2.0
        verts = np.array([[-s, -s, floor_z], [s, -s, floor_z], [s, s, floor_z], [-s, s, floor_z]], np.float32)
        gid = scene.add_triangles(
            o3d.core.Tensor(verts), o3d.core.Tensor(np.array([[0, 1, 2], [0, 2, 3]], np.uint32))
        )
        ids[gid] = -1
    u, v = np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT))
    dirs = np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u, dtype=float)], axis=-1).reshape(-1, 3)
    rays = np.concatenate([np.zeros_like(dirs), dirs], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)
    t_hit = hit["t_hit"].numpy()
    gids = hit["geometry_ids"].numpy().astype(np.int64)
    valid = np.isfinite(t_hit)
    labels = np.full(len(t_hit), -2, dtype=np.int32)
    labels[valid] = [ids[g] for g in gids[valid]]
    depth = np.where(valid, t_hit, 0.0).astype(np.float32)
    points = dirs[valid] * t_hit[valid, None]
    return Frame(depth.reshape(HEIGHT, WIDTH), labels.reshape(HEIGHT, WIDTH), points, labels[valid])


@pytest.fixture(scope="session")
def catalog():
    return load_catalog(include_user=False)


@pytest.fixture(scope="session")
def bunny(catalog) -> ObjectSpec:
    return catalog.get("bunny")


class PeakedRotationNetwork:
    """A stand-in rotation-stage network (the stage's injected dependency) whose logits peak at one grid
    rotation per class index: ``peaks[class] = grid row``."""

    def __init__(self, grid: np.ndarray, peaks: dict[int, int], crop_points: int = 64) -> None:
        self.grid, self.peaks, self.crop_points, self.calls = grid, peaks, crop_points, 0

    def __call__(self, points: np.ndarray, view: np.ndarray, classes: np.ndarray) -> np.ndarray:
        self.calls += 1
        assert points.shape[1:] == (self.crop_points, 3) and view.shape == (len(points), 3)
        logits = np.zeros((len(points), len(self.grid)))
        for i, c in enumerate(classes):
            logits[i, self.peaks[int(c)]] = 20.0
        return logits
