"""Pictures of the demo: the camera view with the estimated poses drawn, and a strip of an episode.

Conventions: images are ``(H, W, 3)`` uint8 RGB; poses are ``T_camera_object`` in the camera's OpenCV
optical frame; points are projected with the pinhole model of :mod:`slprnet.geometry.camera`. Drawing uses
Pillow (a core dependency); the depth colour map is a hand-written 5-stop ramp because Pillow has none
and matplotlib is not a dependency of the demo.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.geometry.camera import CameraIntrinsics, project

__all__ = ["camera_view", "colorize_depth", "save_gif", "save_png", "strip"]

# Dark blue (near) -> cyan -> green -> yellow -> red (far).
_RAMP = np.array(
    [[48, 18, 59], [40, 150, 230], [60, 210, 120], [240, 210, 40], [200, 40, 20]], dtype=np.float64
)


def colorize_depth(depth: npt.ArrayLike, depth_scale: float) -> npt.NDArray[np.uint8]:
    """``(H, W)`` depth in units of ``depth_scale`` -> ``(H, W, 3)`` RGB; no-data pixels black."""
    d = np.asarray(depth, dtype=np.float64) * depth_scale
    if d.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {d.shape}")
    valid = d > 0
    out = np.zeros((*d.shape, 3), dtype=np.uint8)
    if not valid.any():
        return out
    lo, hi = np.percentile(d[valid], [1.0, 99.0])
    s = np.clip((d - lo) / max(hi - lo, 1e-6), 0.0, 1.0) * (len(_RAMP) - 1)
    i = np.minimum(s.astype(int), len(_RAMP) - 2)
    f = (s - i)[..., None]
    rgb = _RAMP[i] * (1 - f) + _RAMP[i + 1] * f
    out[valid] = rgb[valid].astype(np.uint8)
    return out


def camera_view(
    depth: npt.ArrayLike,
    depth_scale: float,
    intrinsics: CameraIntrinsics,
    detections: Sequence[dict[str, Any]],
    highlight: int | None = None,
    scale: int = 2,
) -> npt.NDArray[np.uint8]:
    """The depth image with each detection's model points and axes projected at its estimated pose.

    Args:
        depth: ``(H, W)`` the frame sent to the service.
        depth_scale: metres per depth unit.
        intrinsics: the camera.
        detections: dicts with ``T`` (4, 4) ``T_camera_object``, ``points`` (P, 3) model points (object
            frame), ``label`` (text), ``color`` (RGB tuple), ``axis_m`` (axis length).
        highlight: index of the chosen target (drawn with a ring).
        scale: upscaling of the image before drawing (thin lines stay readable).
    """
    from PIL import Image, ImageDraw

    img = Image.fromarray(colorize_depth(depth, depth_scale)).resize(
        (intrinsics.width * scale, intrinsics.height * scale), Image.Resampling.NEAREST
    )
    draw = ImageDraw.Draw(img)
    for index, det in enumerate(detections):
        T = np.asarray(det["T"], dtype=np.float64)
        color = tuple(int(c) for c in det.get("color", (255, 255, 255)))
        pts = np.asarray(det["points"], dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
        pts = pts[pts[:, 2] > 1e-3]
        if len(pts):
            uv = project(pts, intrinsics) * scale
            for u, v in uv[:: max(1, len(uv) // 400)]:
                draw.point((float(u), float(v)), fill=color)
        length = float(det.get("axis_m", 0.03))
        origin = project(T[None, :3, 3], intrinsics)[0] * scale
        for axis, rgb in zip(range(3), ((230, 30, 30), (30, 200, 30), (40, 90, 255)), strict=True):
            tip = project((T[:3, 3] + length * T[:3, axis])[None], intrinsics)[0] * scale
            draw.line([tuple(origin), tuple(tip)], fill=rgb, width=2)
        draw.text(
            (float(origin[0]) + 6, float(origin[1]) - 12), str(det.get("label", "")), fill=(255, 255, 255)
        )
        if highlight is not None and index == highlight:
            r = 16 * scale
            draw.ellipse(
                [origin[0] - r, origin[1] - r, origin[0] + r, origin[1] + r], outline=(255, 255, 255), width=3
            )
    return np.asarray(img, dtype=np.uint8)


def strip(
    frames: Sequence[npt.ArrayLike], labels: Sequence[str] | None = None, columns: int = 6
) -> npt.NDArray[np.uint8]:
    """Frames of equal size tiled left to right, ``columns`` per row, each with its label."""
    from PIL import Image, ImageDraw

    if not frames:
        raise ValueError("no frames to tile")
    arrays = [np.asarray(f, dtype=np.uint8) for f in frames]
    h, w = arrays[0].shape[:2]
    cols = min(columns, len(arrays))
    rows = -(-len(arrays) // cols)
    canvas = Image.new("RGB", (cols * w, rows * h), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for k, a in enumerate(arrays):
        if a.shape[:2] != (h, w):
            raise ValueError(f"frame {k} has shape {a.shape}, expected {(h, w)}")
        x, y = (k % cols) * w, (k // cols) * h
        canvas.paste(Image.fromarray(a[..., :3]), (x, y))
        if labels is not None and k < len(labels):
            draw.rectangle([x, y, x + w, y + 14], fill=(0, 0, 0))
            draw.text((x + 3, y + 1), labels[k], fill=(255, 255, 255))
    return np.asarray(canvas, dtype=np.uint8)


def save_png(image: npt.ArrayLike, path: str | Path) -> Path:
    """Write ``image`` to ``path`` via a temporary file (never a half-written PNG under the name)."""
    from PIL import Image

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(tmp, format="PNG")
    tmp.replace(out)
    return out


def save_gif(frames: Sequence[npt.ArrayLike], path: str | Path, frame_ms: int = 400) -> Path:
    """An animated GIF of ``frames``, written via a temporary file."""
    from PIL import Image

    if not frames:
        raise ValueError("no frames for the GIF")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=frame_ms, loop=0)
    tmp.replace(out)
    return out
