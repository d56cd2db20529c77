"""The synthetic depth frame ``slprnet bench`` (and the service soak) sends: a rendered bin of parts.

A physics drop of the served model's classes into a bin, rendered to a 16-bit depth image by
:mod:`slprnet.scenes` with a fixed camera, and its PNG encoding, the bytes every request carries. The
camera's intrinsics and depth scale live here beside the rendering, so that the requests describe the
frame with the same numbers it was rendered with.
"""

from __future__ import annotations

import numpy as np

WIDTH, HEIGHT = 640, 480
FX = FY = 554.0  # ~60 degrees horizontal field of view
CX, CY = 319.5, 239.5
DEPTH_SCALE = 0.0001
INTRINSICS = {"fx": FX, "fy": FY, "cx": CX, "cy": CY, "width": WIDTH, "height": HEIGHT}


def render_bin(classes: list[str], n_objects: int, seed: int) -> tuple[np.ndarray, int]:
    """A rendered bin: (depth (480, 640) uint16 in DEPTH_SCALE units, number of parts)."""
    from slprnet.objects.catalog import load_catalog
    from slprnet.scenes.camera import CameraIntrinsics
    from slprnet.scenes.generator import SceneGenerator
    from slprnet.scenes.presets import apply_preset
    from slprnet.scenes.scene_object import SceneObject

    catalog = load_catalog()
    objects = [SceneObject.from_spec(catalog.get(name)) for name in classes]
    intrinsics = CameraIntrinsics(width=WIDTH, height=HEIGHT, fx=FX, fy=FY, cx=CX, cy=CY)
    # The hard preset: a pile in the bin, the distribution the shipped model was trained on (on the easy
    # preset's flat, spread-out parts it proposes other instances, and the timing would not be the real one).
    config = apply_preset(
        "hard",
        objects,
        {
            "min_objects": n_objects,
            "max_objects": n_objects,
            "intrinsics": intrinsics,
            "depth_scale": DEPTH_SCALE,
            "mode": "mixed" if len(objects) > 1 else "single",
        },
    )
    generator = SceneGenerator(objects, config, nthreads=1)
    try:
        scene = generator.generate(0, seed)
    finally:
        generator.close()
    return scene["depth"], len(scene["inst_class"])


def encode_png(depth: np.ndarray) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(depth.astype(np.uint16)).save(buf, format="PNG")
    return buf.getvalue()
