"""Distractors: objects in the bin that are not parts of the dataset, labelled background.

Conventions: metres; a distractor is a :class:`~slprnet.scenes.scene_object.SceneObject` dropped with the
parts (same physics, same render) whose points get class ``0`` and instance ``-1``; in a scene's
``instance_image`` distractor ``j`` is ``-2 - j`` (``-1`` stays the bin or nothing), so the evaluation can
tell a false detection on a distractor from one on the bin.

A real cell's clutter is other parts, packaging and tools: catalog objects that are not among the
dataset's classes (by default the shipped duck, teddy, mug, bowl and pin) and procedural clutter made per
scene with random sizes — cartons (boxes: the flat faces that fool a brick or bracket fit), pens and
rods (cylinders), tiles (thin plates) and balls. A procedural shape with a face of a class's size (two of
its bounding box's extents within ``min_extent_difference`` of two of the class's) is drawn again: seen
from above, a carton with a brick's top face *is* a brick to any depth sensor, so calling it background
would teach the network to miss bricks.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
import trimesh

from slprnet.scenes.scene_object import SceneObject

__all__ = [
    "CLUTTER_KINDS",
    "DistractorConfig",
    "clutter_object",
    "draw_distractors",
    "shares_a_face",
    "sorted_extents",
]

CLUTTER_KINDS = ("carton", "rod", "tile", "ball")
DEFAULT_CATALOG_DISTRACTORS = ("duck", "teddy", "mug", "bowl", "pin")
ATTEMPTS = 200


@dataclasses.dataclass(frozen=True)
class DistractorConfig:
    """How many distractors a scene gets and where they come from.

    Attributes:
        min_count, max_count: distractors per scene, uniform in ``min_count..max_count``.
        catalog: catalog objects used as distractors (those that are also dataset classes are skipped).
        procedural_fraction: share of the distractors that are procedural clutter (the rest: catalog).
        min_extent_difference: no face of a procedural shape's bounding box may match one of a class's
            within this fraction of each side.
    """

    min_count: int = 2
    max_count: int = 8
    catalog: tuple[str, ...] = DEFAULT_CATALOG_DISTRACTORS
    procedural_fraction: float = 0.6
    min_extent_difference: float = 0.2

    def __post_init__(self) -> None:
        if self.min_count < 0 or self.max_count < self.min_count:
            raise ValueError(
                f"distractor counts must satisfy 0 <= min <= max, got {self.min_count}..{self.max_count}"
            )
        if not 0.0 <= self.procedural_fraction <= 1.0:
            raise ValueError(f"procedural_fraction must be in [0, 1], got {self.procedural_fraction}")
        if not self.catalog and self.procedural_fraction < 1.0 and self.max_count > 0:
            raise ValueError("no catalog distractors given: set procedural_fraction to 1")

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["catalog"] = list(self.catalog)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DistractorConfig:
        return cls(
            min_count=int(data["min_count"]),
            max_count=int(data["max_count"]),
            catalog=tuple(data.get("catalog", DEFAULT_CATALOG_DISTRACTORS)),
            procedural_fraction=float(data.get("procedural_fraction", 0.6)),
            min_extent_difference=float(data.get("min_extent_difference", 0.2)),
        )


def sorted_extents(vertices: np.ndarray) -> np.ndarray:
    """``(3,)`` extents of the axis-aligned box of ``vertices`` ``(V, 3)``, largest first."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
    return np.sort(np.ptp(v, axis=0))[::-1]


def shares_a_face(a: np.ndarray, b: np.ndarray, tolerance: float) -> bool:
    """Whether two boxes of extents ``a``, ``b`` ``(3,)`` have faces within ``tolerance`` (relative) of
    each other on both sides."""
    a, b = np.sort(np.asarray(a, dtype=np.float64)), np.sort(np.asarray(b, dtype=np.float64))
    if a.shape != (3,) or b.shape != (3,):
        raise ValueError(f"extents must have shape (3,), got {a.shape} and {b.shape}")
    pairs = ((0, 1), (0, 2), (1, 2))
    return any(
        np.all(np.abs(a[list(i)] - b[list(j)]) <= tolerance * b[list(j)]) for i in pairs for j in pairs
    )


def _clutter_mesh(kind: str, rng: np.random.Generator) -> trimesh.Trimesh:
    if kind == "carton":
        return trimesh.creation.box(extents=rng.uniform([0.08, 0.06, 0.015], [0.16, 0.12, 0.08]))
    if kind == "rod":
        return trimesh.creation.cylinder(
            radius=float(rng.uniform(0.004, 0.012)), height=float(rng.uniform(0.06, 0.15)), sections=24
        )
    if kind == "tile":
        return trimesh.creation.box(extents=rng.uniform([0.06, 0.05, 0.004], [0.13, 0.10, 0.008]))
    if kind == "ball":
        return trimesh.creation.icosphere(subdivisions=2, radius=float(rng.uniform(0.015, 0.035)))
    raise ValueError(f"clutter kind must be one of {', '.join(CLUTTER_KINDS)}, got {kind!r}")


def clutter_object(
    kind: str, rng: np.random.Generator, avoid: Sequence[SceneObject] = (), min_extent_difference: float = 0.2
) -> SceneObject:
    """One procedural clutter object of ``kind`` without a face of any ``avoid`` class's size.

    Raises:
        ValueError: an unknown kind, or no shape unlike ``avoid`` in 50 draws.
    """
    avoided = [sorted_extents(o.vertices) for o in avoid]
    for _ in range(ATTEMPTS):
        mesh = _clutter_mesh(kind, rng)
        ext = sorted_extents(mesh.vertices)
        if not any(shares_a_face(ext, a, min_extent_difference) for a in avoided):
            return SceneObject.from_mesh(f"distractor:{kind}", mesh)
    raise ValueError(f"no {kind} unlike the dataset's classes in {ATTEMPTS} draws")


def draw_distractors(
    config: DistractorConfig,
    rng: np.random.Generator,
    catalog_objects: Sequence[SceneObject],
    classes: Sequence[SceneObject],
) -> list[SceneObject]:
    """The distractors of one scene.

    Args:
        config: counts and sources.
        rng: the scene's distractor stream (the parts' physics draws from its own).
        catalog_objects: the catalog distractors available (already without the dataset's classes).
        classes: the dataset's objects, which procedural clutter must not resemble.
    """
    n = int(rng.integers(config.min_count, config.max_count + 1))
    out: list[SceneObject] = []
    for _ in range(n):
        if not catalog_objects or rng.random() < config.procedural_fraction:
            kind = CLUTTER_KINDS[int(rng.integers(len(CLUTTER_KINDS)))]
            out.append(clutter_object(kind, rng, classes, config.min_extent_difference))
        else:
            out.append(catalog_objects[int(rng.integers(len(catalog_objects)))])
    return out
