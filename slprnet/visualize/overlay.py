"""A picture of an answer: the depth frame with each detection's outline, axes, class and score.

Conventions: the camera of :mod:`slprnet.geometry.camera` (OpenCV optical frame, metres); a detection's
pose is ``T_camera_object``. The depth is drawn in grey (near is bright, no data black); each detection's
model mesh is ray-cast at its pose (Open3D), its silhouette tinted and outlined in its class's colour, its
object axes drawn from the centre (x red, y green, z blue, half the class's diameter long) and labelled
``class score`` at the centre. A cloud without a camera is first seen through a pinhole view that frames
it (:func:`cloud_view`).

Drawn with Pillow and numpy only (no matplotlib): the service renders these and never imports plotting
libraries.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.geometry.camera import CameraIntrinsics, pixel_directions, project

__all__ = ["OverlayItem", "cloud_view", "overlay_png", "render_overlay"]

# One colour per class index (cycled), chosen to stay apart on a grey background.
PALETTE = (
    (230, 25, 75),
    (60, 180, 75),
    (255, 225, 25),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
    (210, 245, 60),
    (250, 190, 212),
)
AXIS_COLOURS = ((255, 40, 40), (40, 220, 40), (60, 120, 255))


@dataclass(frozen=True)
class OverlayItem:
    """One detection to draw: class (name and index 1..C), pose ``R (3, 3)``, ``t (3,)`` and score."""

    class_name: str
    class_index: int
    R: npt.NDArray[np.float64]
    t: npt.NDArray[np.float64]
    score: float


def cloud_view(points: npt.ArrayLike, width: int = 640) -> tuple[npt.NDArray[np.float32], CameraIntrinsics]:
    """A depth image of a camera-frame cloud ``(N, 3)`` from the camera's own origin, framed to ``width``
    pixels: the focal length fits the cloud's angular extent, the nearest point of each pixel wins.

    Raises:
        ValueError: ``points`` is not ``(N, 3)`` or has no point in front of the camera.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    pts = pts[np.isfinite(pts).all(axis=1) & (pts[:, 2] > 1e-6)]
    if not len(pts):
        raise ValueError("no point in front of the camera to draw")
    q = pts[:, :2] / pts[:, 2:3]
    lo, hi = q.min(axis=0), q.max(axis=0)
    span = np.maximum(hi - lo, 1e-6)
    f = 0.95 * width / span[0]
    height = int(np.clip(np.ceil(span[1] * f / 0.95), 16, 4 * width))
    f = min(f, 0.95 * height / span[1])
    cx = width / 2 - f * (lo[0] + hi[0]) / 2
    cy = height / 2 - f * (lo[1] + hi[1]) / 2
    cam = CameraIntrinsics(fx=float(f), fy=float(f), cx=float(cx), cy=float(cy), width=width, height=height)
    uv = np.rint(project(pts, cam)).astype(np.int64)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    flat = uv[inside, 1] * width + uv[inside, 0]
    depth = np.full(width * height, np.inf)
    np.minimum.at(depth, flat, pts[inside, 2])
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(height, width).astype(np.float32), cam


def _silhouettes(
    items: Sequence[OverlayItem],
    meshes: Mapping[str, tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]],
    camera: CameraIntrinsics,
) -> npt.NDArray[np.int64]:
    """``(H, W)`` index of the detection each pixel sees (``-1``: none), nearest first."""
    import importlib

    # Open3D's stubs type its tensors narrower than numpy's arrays; the scene is used as render.py does.
    o3d: Any = importlib.import_module("open3d")
    scene = o3d.t.geometry.RaycastingScene(nthreads=1)
    ids: list[int] = []
    for i, item in enumerate(items):
        if item.class_name not in meshes:
            continue
        vertices, faces = meshes[item.class_name]
        placed = np.asarray(vertices, dtype=np.float64) @ np.asarray(item.R).T + np.asarray(item.t)
        scene.add_triangles(
            o3d.core.Tensor(placed.astype(np.float32)), o3d.core.Tensor(np.asarray(faces, dtype=np.uint32))
        )
        ids.append(i)
    out = np.full((camera.height, camera.width), -1, dtype=np.int64)
    if not ids:
        return out
    dirs = pixel_directions(camera).reshape(-1, 3)
    rays = np.zeros((len(dirs), 6), dtype=np.float32)
    rays[:, 3:] = dirs
    hit = scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    valid = np.isfinite(hit["t_hit"].numpy()) & (gid < len(ids))
    flat = np.full(len(dirs), -1, dtype=np.int64)
    flat[valid] = np.asarray(ids, dtype=np.int64)[gid[valid]]
    return flat.reshape(camera.height, camera.width)


def render_overlay(
    depth_m: npt.ArrayLike,
    camera: CameraIntrinsics,
    items: Sequence[OverlayItem],
    meshes: Mapping[str, tuple[npt.NDArray[np.float64], npt.NDArray[np.int32]]],
    diameters: Mapping[str, float] | None = None,
    title: str | None = None,
) -> object:
    """The overlay as a Pillow RGB image.

    Args:
        depth_m: ``(H, W)`` depth in metres, 0 or NaN = no data.
        camera: the camera, ``H x W`` like ``depth_m``.
        items: the detections.
        meshes: per class name, its model mesh ``(vertices (V, 3), faces (F, 3))`` in the object frame;
            a class without one is drawn as axes and label only.
        diameters: per class name, the axes' length is half of it (default 5 cm).
        title: a line drawn at the top.

    Raises:
        ValueError: ``depth_m`` is not ``(H, W)`` of the camera.
    """
    from PIL import Image, ImageDraw

    depth = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0)
    if depth.shape != (camera.height, camera.width):
        raise ValueError(f"depth has shape {depth.shape}, the camera is {camera.height}x{camera.width}")
    valid = depth > 0
    grey = np.zeros(depth.shape)
    if valid.any():
        near, far = np.percentile(depth[valid], [1, 99])
        grey[valid] = 1.0 - np.clip((depth[valid] - near) / max(far - near, 1e-6), 0.0, 1.0)
    rgb = np.repeat((40 + 180 * grey)[..., None] * valid[..., None], 3, axis=2)
    owner = _silhouettes(items, meshes, camera)
    colours = np.array([PALETTE[(it.class_index - 1) % len(PALETTE)] for it in items], dtype=np.float64)
    if len(items):
        mask = owner >= 0
        rgb[mask] = 0.65 * rgb[mask] + 0.35 * colours[owner[mask]]
        pad = np.pad(owner, 1, constant_values=-1)
        edge = np.zeros(owner.shape, dtype=bool)
        for dv, du in ((0, 1), (2, 1), (1, 0), (1, 2)):
            edge |= pad[dv : dv + owner.shape[0], du : du + owner.shape[1]] != owner
        edge &= mask
        rgb[edge] = colours[owner[edge]]
    # Framed to the data (the rest of a bin camera's image is empty) and enlarged to about 640 pixels
    # across by a whole factor, so outlines stay crisp and labels readable.
    rows, cols = np.nonzero(valid | (owner >= 0))
    if len(rows):
        v0, v1 = max(rows.min() - 8, 0), min(rows.max() + 9, depth.shape[0])
        u0, u1 = max(cols.min() - 8, 0), min(cols.max() + 9, depth.shape[1])
    else:
        v0, v1, u0, u1 = 0, depth.shape[0], 0, depth.shape[1]
    zoom = max(1, round(640 / max(u1 - u0, 1)))
    image = Image.fromarray(np.clip(rgb[v0:v1, u0:u1], 0, 255).astype(np.uint8), "RGB")
    if zoom > 1:
        image = image.resize((image.width * zoom, image.height * zoom), Image.Resampling.NEAREST)
    draw = ImageDraw.Draw(image)

    def at(uv: npt.NDArray[np.float64]) -> tuple[float, float]:
        return (float(uv[0] - u0 + 0.5) * zoom, float(uv[1] - v0 + 0.5) * zoom)

    for it in items:
        length = 0.5 * float((diameters or {}).get(it.class_name, 0.1))
        t = np.asarray(it.t, dtype=np.float64)
        if t[2] <= 1e-6:
            continue
        ends = t + length * np.asarray(it.R, dtype=np.float64).T
        if np.any(ends[:, 2] <= 1e-6):
            continue
        centre = at(project(t[None], camera)[0])
        for end, colour in zip(project(ends, camera), AXIS_COLOURS, strict=True):
            draw.line([centre, at(end)], fill=colour, width=2)
        label = f"{it.class_name} {it.score:.2f}"
        box = draw.textbbox((centre[0] + 4, centre[1] + 4), label)
        draw.rectangle(box, fill=(0, 0, 0))
        draw.text((box[0], box[1]), label, fill=PALETTE[(it.class_index - 1) % len(PALETTE)])
    if title:
        box = draw.textbbox((4, 4), title)
        draw.rectangle(box, fill=(0, 0, 0))
        draw.text((4, 4), title, fill=(255, 255, 255))
    return image


def overlay_png(*args: object, **kwargs: object) -> bytes:
    """:func:`render_overlay` encoded as PNG bytes (same arguments)."""
    image = render_overlay(*args, **kwargs)  # type: ignore[arg-type]
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")  # type: ignore[attr-defined]
    return buffer.getvalue()
