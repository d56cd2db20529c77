"""The named scene configurations: ``easy``, ``hard`` (the project's standard splits) and ``cell``.

- ``easy``: 5-15 parts in the paper's 60 x 60 x 30 cm bin, no noise;
- ``hard``: 20-45 parts in a bin shrunk until they pile up in several layers, sensor noise on;
- ``cell``: a real cell's frame, ``hard`` with distractors and a structured-light sensor's artefacts.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from slprnet.geometry.camera import CameraIntrinsics
from slprnet.scenes.camera import KINECT_V2_DEPTH
from slprnet.scenes.container import BinSpec
from slprnet.scenes.distractors import DistractorConfig
from slprnet.scenes.generator import GeneratorConfig
from slprnet.scenes.noise import NoiseConfig
from slprnet.scenes.scene_object import SceneObject

__all__ = ["CELL_NOISE", "PRESETS", "apply_preset", "hard_bin", "rim_view_height"]

PRESETS = ("easy", "hard", "cell")
# The structured-light sensor of the ``cell`` preset: a 5 cm projector baseline (RealSense D4xx class),
# 1/10-pixel disparity steps, mixed returns on a third of the outline pixels, 3 % of object pixels lost
# in dark or shiny patches.
CELL_NOISE = NoiseConfig(shadow_baseline_m=0.05, flying_pixels=0.3, hole_fraction=0.03, disparity_step_px=0.1)


def hard_bin(objects: Sequence[SceneObject], max_objects: int = 45, fill: float = 1.3) -> BinSpec:
    """A 30 cm deep bin whose footprint makes ``max_objects`` parts fill ``fill`` of its height.

    A part's bulk volume in a random pile is taken as its bounding-box volume (inertial frame) over a
    packing density of 0.5, and the footprint is chosen so that ``max_objects`` parts of the objects' mean
    bulk would fill ``fill`` of the height (over 1: that estimate is pessimistic, parts nest; the drop
    stops at the rim anyway). For the shipped 6-14 cm parts this gives 25-52 cm (e.g. ~27 cm for the
    bunny, ~52 cm for the mug); footprints below 25 cm or above the paper's 60 cm are clipped.
    """
    depth = 0.3
    bulk = float(np.mean([np.prod(np.ptp(o.vertices, axis=0)) / 0.5 for o in objects])) if objects else 1e-3
    side = float(np.sqrt(max_objects * bulk / (fill * depth)))
    side = float(np.clip(side, 0.25, 0.6))
    side = max(side, 1.25 * max((o.diameter_m for o in objects), default=0.0))
    return BinSpec(round(side, 3), round(side, 3), depth)


def rim_view_height(bin_spec: BinSpec, intrinsics: CameraIntrinsics, clearance: float = 0.5) -> float:
    """Camera height above the floor that keeps the whole rim in the image, and ``clearance`` above it."""
    half_x = bin_spec.inner_x / 2 + bin_spec.wall
    half_y = bin_spec.inner_y / 2 + bin_spec.wall
    # Distance above the rim at which the rim's half-extent fits the half-image (5 % margin).
    need_x = 1.05 * half_x * intrinsics.fx / min(intrinsics.cx, intrinsics.width - intrinsics.cx)
    need_y = 1.05 * half_y * intrinsics.fy / min(intrinsics.cy, intrinsics.height - intrinsics.cy)
    return round(bin_spec.inner_z + max(clearance, need_x, need_y), 3)


def apply_preset(
    preset: str, objects: Sequence[SceneObject], overrides: dict[str, Any] | None = None
) -> GeneratorConfig:
    """A preset's configuration with explicit ``overrides`` (GeneratorConfig field names) on top.

    - ``easy``: 5-15 parts, 60 x 60 x 30 cm bin, camera 1.1 m above the floor, no noise.
    - ``hard``: 20-45 parts, a bin sized by :func:`hard_bin` so that they pile several layers deep, the
      camera at least 0.5 m above the rim with the whole rim in view, sensor noise on. Meant to give a
      Siléane-like occlusion distribution (mean >= 0.3, a quarter of the instances above 0.5; measured
      0.44 / 45 % on mixed bins of all shipped objects); ``slprnet data inspect`` reports what a split
      reached.
    - ``cell``: ``hard`` with 2-8 distractors per bin (:class:`DistractorConfig`) and a structured-light
      sensor's artefacts (:data:`CELL_NOISE`): a real cell's frame.
    """
    over = dict(overrides or {})
    if preset == "easy":
        base: dict[str, Any] = {
            "min_objects": 5,
            "max_objects": 15,
            "bin": BinSpec(0.6, 0.6, 0.3),
            "camera_height_m": 1.1,
            "noise": None,
        }
    elif preset in ("hard", "cell"):
        max_objects = int(over.get("max_objects", 45))
        bin_spec = over.get("bin") or hard_bin(objects, max_objects=max_objects)
        base = {
            "min_objects": 20,
            "max_objects": 45,
            "bin": bin_spec,
            "camera_height_m": rim_view_height(bin_spec, over.get("intrinsics", KINECT_V2_DEPTH)),
            "noise": NoiseConfig() if preset == "hard" else CELL_NOISE,
        }
        if preset == "cell":
            base["distractors"] = DistractorConfig()
    else:
        raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    base.update(over)
    base["preset"] = preset
    return GeneratorConfig(**base)
