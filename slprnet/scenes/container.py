"""The bin: an open box of five axis-aligned slabs (floor and four walls) in the world frame.

Conventions: metres; world frame origin at the centre of the floor's top face, z up; the inner cavity is
``[-x/2, x/2] x [-y/2, y/2] x [0, z]``. Walls stand on the floor's outer rim, so every slab is a box and
the same boxes serve the physics (static collision boxes) and the renderer (triangle meshes).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import numpy.typing as npt
import trimesh

__all__ = ["BinSpec"]


@dataclasses.dataclass(frozen=True)
class BinSpec:
    """Inner size of the bin (metres) and the thickness of its floor and walls."""

    inner_x: float = 0.6
    inner_y: float = 0.6
    inner_z: float = 0.3
    wall: float = 0.01

    def __post_init__(self) -> None:
        for name in ("inner_x", "inner_y", "inner_z", "wall"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"bin {name} must be a positive number of metres, got {value}")

    @classmethod
    def from_string(cls, text: str) -> BinSpec:
        """``"X,Y,Z"`` inner size in metres, e.g. ``"0.6,0.6,0.3"``."""
        parts = [p for p in text.replace("x", ",").split(",") if p.strip()]
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise ValueError(
                f"bin size must be three numbers in metres like 0.6,0.6,0.3, got {text!r}"
            ) from None
        if len(values) != 3:
            raise ValueError(f"bin size must be three numbers in metres like 0.6,0.6,0.3, got {text!r}")
        return cls(*values)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BinSpec:
        return cls(**{k: float(data[k]) for k in ("inner_x", "inner_y", "inner_z", "wall")})

    def slabs(self) -> list[tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]]:
        """The five slabs as ``(half_extents (3,), centre (3,))`` pairs: floor, -x, +x, -y, +y walls."""
        w, hx, hy, z = self.wall, self.inner_x / 2, self.inner_y / 2, self.inner_z
        out = [(np.array([hx + w, hy + w, w / 2]), np.array([0.0, 0.0, -w / 2]))]
        for s in (-1.0, 1.0):
            out.append((np.array([w / 2, hy + w, z / 2]), np.array([s * (hx + w / 2), 0.0, z / 2])))
        for s in (-1.0, 1.0):
            out.append((np.array([hx, w / 2, z / 2]), np.array([0.0, s * (hy + w / 2), z / 2])))
        return out

    def mesh(self) -> trimesh.Trimesh:
        """All five slabs as one triangle mesh in the world frame (for rendering)."""
        parts = []
        for half, centre in self.slabs():
            box = trimesh.creation.box(extents=2 * half)
            box.apply_translation(centre)
            parts.append(box)
        merged = trimesh.util.concatenate(parts)
        assert isinstance(merged, trimesh.Trimesh)
        return merged

    def outer_corners(self) -> npt.NDArray[np.float64]:
        """``(8, 3)`` corners of the bin's outer bounding box in the world frame."""
        w = self.wall
        xs = (-self.inner_x / 2 - w, self.inner_x / 2 + w)
        ys = (-self.inner_y / 2 - w, self.inner_y / 2 + w)
        zs = (-w, self.inner_z)
        return np.array([[x, y, z] for x in xs for y in ys for z in zs])

    def interior_roi(
        self,
        T_world_camera: npt.ArrayLike,
        wall_margin: float = 0.002,
        floor_margin: float = 0.004,
    ) -> npt.NDArray[np.float64]:
        """The inner cavity as an axis-aligned box in the camera frame (a ROI of the pipeline).

        The cavity shrunk by ``wall_margin`` from the walls and raised by ``floor_margin`` above the floor
        (so that the depth noise of the floor and walls stays outside), and extended upwards to twice the
        wall height (parts may pile above the rim). Cropping a cloud to it removes the bin itself: in the
        hard preset 50-70 % of the points, which would otherwise take the same share of the network's
        samples.

        Args:
            T_world_camera: ``(4, 4)`` camera pose; its rotation must map camera axes onto world axes
                (a camera looking straight down or sideways), else the cavity is no axis-aligned box there.
            wall_margin, floor_margin: metres, >= 0.

        Returns:
            ``(2, 3)`` ``[min_xyz, max_xyz]`` in the camera frame.

        Raises:
            ValueError: a pose that is not ``(4, 4)`` or not axis-aligned, or negative margins.
        """
        T = np.asarray(T_world_camera, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_world_camera must have shape (4, 4), got {T.shape}")
        if wall_margin < 0 or floor_margin < 0:
            raise ValueError(f"margins must be >= 0, got wall {wall_margin}, floor {floor_margin}")
        R = T[:3, :3]
        if not np.allclose(np.abs(R), np.round(np.abs(R)), atol=1e-6) or not np.allclose(
            np.abs(R).sum(0), 1.0, atol=1e-6
        ):
            raise ValueError(f"the camera's rotation is not axis-aligned with the bin: {R.round(4).tolist()}")
        hx, hy = self.inner_x / 2 - wall_margin, self.inner_y / 2 - wall_margin
        if hx <= 0 or hy <= 0:
            raise ValueError(
                f"wall_margin {wall_margin} leaves no cavity in a {self.inner_x} x {self.inner_y} bin"
            )
        corners = np.array(
            [[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (floor_margin, 2 * self.inner_z)]
        )
        # camera <- world is the inverse pose; an axis-aligned box stays one under it.
        cam = (corners - T[:3, 3]) @ R
        return np.stack([cam.min(0), cam.max(0)])

    def inside(self, points: npt.ArrayLike, margin: float = 0.0) -> npt.NDArray[np.bool_]:
        """Which world points lie in the inner cavity, grown by ``margin`` (may be negative).

        Args:
            points: ``(N, 3)`` world points.

        Returns:
            ``(N,)`` bool.
        """
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {p.shape}")
        return (
            (np.abs(p[:, 0]) <= self.inner_x / 2 + margin)
            & (np.abs(p[:, 1]) <= self.inner_y / 2 + margin)
            & (p[:, 2] >= -margin)
            & (p[:, 2] <= self.inner_z + margin)
        )


def dataset_bin_roi(manifest: dict[str, Any]) -> npt.NDArray[np.float64]:
    """:meth:`BinSpec.interior_roi` of a scene dataset, from its manifest's bin and camera pose.

    Args:
        manifest: a dataset manifest (``generator.bin`` and ``camera.T_world_camera``).

    Returns:
        ``(2, 3)`` ``[min_xyz, max_xyz]`` in the camera frame.

    Raises:
        ValueError: the manifest lacks the bin or the camera pose, or the camera is not axis-aligned.
    """
    try:
        spec = BinSpec.from_dict(manifest["generator"]["bin"])
        pose = manifest["camera"]["T_world_camera"]
    except (KeyError, TypeError) as exc:
        raise ValueError(f"the dataset manifest names no bin or camera pose ({exc!r})") from None
    return spec.interior_roi(pose)
