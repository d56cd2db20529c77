"""Training samples from scene datasets, and the per-class information training needs.

A sample is one scene's stored cloud randomly subsampled to the model's ``N`` points (without
replacement when the scene has enough points), with per-point targets: ``class_id`` (int64),
``visibility`` and the pose ``R [N, 3, 3]``, ``t [N, 3]`` of the point's instance (identity and zero on
background). Optional augmentation: Gaussian jitter of the points, and a random rotation about the
camera's optical axis applied consistently to points and poses.

The randomness of a sample depends only on ``(seed, epoch, scene index)``, so a resumed run draws the
same samples as an uninterrupted one.

Scenes come from any *scene source*: ``len(source)`` and ``source.arrays(i)`` returning the arrays
``points, class_id, instance_id, visibility, inst_R, inst_t`` of ``slprnet.scenes.shard``. A shard
``Dataset`` is wrapped by :class:`ShardSource`; tests may pass a :class:`ListSource` of hand-built scenes.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from slprnet.network.symmetry import SymmetryTable
from slprnet.pipeline.preprocess import roi_mask

SCENE_ARRAYS = ("points", "class_id", "instance_id", "visibility", "inst_R", "inst_t")


class SceneSource(Protocol):
    """Anything that yields scene arrays by index."""

    def __len__(self) -> int: ...

    def arrays(self, index: int) -> Mapping[str, np.ndarray]: ...


class ListSource:
    """Scenes held in memory, each a mapping with the keys of ``SCENE_ARRAYS``."""

    def __init__(self, scenes: Sequence[Mapping[str, np.ndarray]]) -> None:
        for i, s in enumerate(scenes):
            missing = [k for k in SCENE_ARRAYS if k not in s]
            if missing:
                raise ValueError(f"scene {i} lacks arrays {missing}")
        self.scenes = list(scenes)

    def __len__(self) -> int:
        return len(self.scenes)

    def arrays(self, index: int) -> Mapping[str, np.ndarray]:
        return self.scenes[index]


class ShardSource:
    """A ``slprnet.scenes.shard.Dataset`` (or a range of its scenes), reading only the needed arrays.

    Args:
        dataset: the loaded dataset.
        indices: which of its scenes (default all).
        cache: keep decoded arrays in memory.
    """

    def __init__(self, dataset: Any, indices: Sequence[int] | None = None, cache: bool = False) -> None:
        self.dataset = dataset
        self.indices = list(range(len(dataset))) if indices is None else list(indices)
        self.cache: dict[int, Mapping[str, np.ndarray]] | None = {} if cache else None

    def __len__(self) -> int:
        return len(self.indices)

    def arrays(self, index: int) -> Mapping[str, np.ndarray]:
        if self.cache is not None and index in self.cache:
            return self.cache[index]
        out = self.dataset.read_arrays(self.indices[index], SCENE_ARRAYS)
        if self.cache is not None:
            self.cache[index] = out
        return out

    def subset(self, indices: Sequence[int]) -> ShardSource:
        """The scenes at positions ``indices`` of this source."""
        return ShardSource(self.dataset, [self.indices[i] for i in indices], cache=self.cache is not None)


@dataclass(frozen=True)
class ClassInfo:
    """Object classes of a model: names (class ``i + 1`` is ``names[i]``), symmetries, Lambda, diameters.

    ``symmetries`` are the JSON dicts of ``slprnet.geometry.symmetry.Symmetry.to_dict`` (or spec strings).
    """

    names: tuple[str, ...]
    symmetries: tuple[Any, ...]
    Lambda: tuple[tuple[float, float, float], ...]
    diameters: tuple[float, ...]

    def __post_init__(self) -> None:
        c = len(self.names)
        if c == 0:
            raise ValueError("ClassInfo needs at least one object class")
        if not (len(self.symmetries) == len(self.Lambda) == len(self.diameters) == c):
            raise ValueError(
                "ClassInfo: names, symmetries, Lambda and diameters must have one entry per class"
            )

    @property
    def num_classes(self) -> int:
        return len(self.names)

    def symmetry_objects(self) -> list[Any]:
        """The ``slprnet.geometry.symmetry.Symmetry`` of every class."""
        from slprnet.geometry.symmetry import Symmetry, parse_symmetry

        return [parse_symmetry(s) if isinstance(s, str) else Symmetry.from_dict(s) for s in self.symmetries]

    def table(self) -> SymmetryTable:
        """The tensors the losses and metrics use."""
        return SymmetryTable.from_symmetries(self.symmetry_objects(), np.asarray(self.Lambda), self.diameters)

    def to_dict(self) -> dict[str, Any]:
        return {
            "names": list(self.names),
            "symmetries": list(self.symmetries),
            "Lambda": [list(x) for x in self.Lambda],
            "diameters": list(self.diameters),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ClassInfo:
        return cls(
            names=tuple(d["names"]),
            symmetries=tuple(d["symmetries"]),
            Lambda=tuple(tuple(float(v) for v in x) for x in d["Lambda"]),  # type: ignore[misc]
            diameters=tuple(float(x) for x in d["diameters"]),
        )

    @classmethod
    def from_manifest(cls, manifest: Mapping[str, Any]) -> ClassInfo:
        """From a dataset manifest's ``objects`` list (name, class_index, symmetry, Lambda, diameter_m).

        Raises:
            ValueError: a missing field or class indices that are not ``1..C``.
        """
        try:
            objs = sorted(manifest["objects"], key=lambda o: int(o["class_index"]))
            if [int(o["class_index"]) for o in objs] != list(range(1, len(objs) + 1)):
                raise ValueError(f"class indices must be 1..C, got {[o['class_index'] for o in objs]}")
            symmetries = []
            for o in objs:
                s = o["symmetry"]
                symmetries.append(s if isinstance(s, str) else dict(s))
            return cls(
                names=tuple(str(o["name"]) for o in objs),
                symmetries=tuple(symmetries),
                Lambda=tuple(tuple(float(v) for v in o["Lambda"]) for o in objs),  # type: ignore[misc]
                diameters=tuple(float(o["diameter_m"]) for o in objs),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"dataset manifest: malformed 'objects' entry ({exc!r})") from None


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_sample(
    scene: Mapping[str, np.ndarray],
    num_points: int,
    rng: np.random.Generator,
    jitter_std: float = 0.0,
    rotate_optical_axis: bool = False,
    roi: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """One training sample from one scene's arrays.

    Args:
        scene: arrays ``points (M,3), class_id (M,), instance_id (M,), visibility (M,), inst_R (I,3,3),
            inst_t (I,3)``.
        num_points: ``N``.
        rng: randomness of the subsampling and augmentation.
        roi: optional ``(2, 3)`` box ``[min_xyz, max_xyz]``; points outside are dropped first.

    Returns:
        ``points [N,3] float32, class_id [N] int64, visibility [N] float32, R [N,3,3] float32,
        t [N,3] float32``.
    """
    pts = np.asarray(scene["points"], dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"scene points must be (M,3) with M > 0, got {pts.shape}")
    if roi is None:
        kept = np.arange(len(pts))
    else:
        kept = np.flatnonzero(roi_mask(pts, roi))
        if len(kept) == 0:
            raise ValueError(f"no point of the scene lies in the roi {np.asarray(roi).tolist()}")
    m = len(kept)
    idx = kept[rng.choice(m, size=num_points, replace=m < num_points)]
    inst = np.asarray(scene["instance_id"])[idx].astype(np.int64)
    inst_R = np.asarray(scene["inst_R"], dtype=np.float64).reshape(-1, 3, 3)
    inst_t = np.asarray(scene["inst_t"], dtype=np.float64).reshape(-1, 3)
    fg = inst >= 0
    if np.any(inst >= len(inst_R)):
        raise ValueError(f"instance_id {int(inst.max())} out of range for {len(inst_R)} instances")
    R = np.tile(np.eye(3), (num_points, 1, 1))
    t = np.zeros((num_points, 3))
    R[fg] = inst_R[inst[fg]]
    t[fg] = inst_t[inst[fg]]
    points = pts[idx].astype(np.float64)
    if rotate_optical_axis:
        rz = _rotation_z(rng.uniform(-np.pi, np.pi))
        points = points @ rz.T
        R = rz @ R
        t = t @ rz.T
    if jitter_std > 0:
        points = points + rng.normal(0.0, jitter_std, size=points.shape)
    return {
        "points": points.astype(np.float32),
        "class_id": np.asarray(scene["class_id"])[idx].astype(np.int64),
        "visibility": np.asarray(scene["visibility"], dtype=np.float32)[idx],
        "R": R.astype(np.float32),
        "t": t.astype(np.float32),
    }


class SampleBatcher:
    """Full-size batches of samples in a seeded order, epoch by epoch.

    An epoch is ``ceil(len / batch_size)`` batches over a permutation of the scenes; the last batch is
    completed from the start of the permutation, so every batch has the same shape (batch-norm and the
    exported loop see one shape).

    Args:
        source: the scenes.
        num_points: ``N`` per sample.
        batch_size: scenes per batch.
        seed: base seed.
        jitter_std, rotate_optical_axis: augmentation (off for validation).
    """

    def __init__(
        self,
        source: SceneSource,
        num_points: int,
        batch_size: int,
        seed: int,
        jitter_std: float = 0.0,
        rotate_optical_axis: bool = False,
        roi: np.ndarray | None = None,
    ) -> None:
        if len(source) == 0:
            raise ValueError("no scenes to train on")
        self.source = source
        self.num_points = num_points
        self.batch_size = batch_size
        self.seed = seed
        self.jitter_std = jitter_std
        self.rotate = rotate_optical_axis
        self.roi = roi

    def batches_per_epoch(self) -> int:
        return -(-len(self.source) // self.batch_size)

    def epoch_order(self, epoch: int) -> np.ndarray:
        """Scene order of ``epoch``, ``batches_per_epoch() * batch_size`` long."""
        n = len(self.source)
        order = np.random.default_rng([self.seed, epoch]).permutation(n)
        total = self.batches_per_epoch() * self.batch_size
        return np.resize(order, total)

    def batch(self, epoch: int, index: int) -> dict[str, torch.Tensor]:
        """Batch ``index`` of ``epoch`` (shuffled): tensors ``points [B,N,3]``, ``class_id [B,N]``,
        ``visibility [B,N]``, ``R [B,N,3,3]``, ``t [B,N,3]``."""
        order = self.epoch_order(epoch)
        return self._make(order[index * self.batch_size : (index + 1) * self.batch_size], epoch, index)

    def eval_batches(self) -> Iterator[dict[str, torch.Tensor]]:
        """Every scene once, in order, with fixed subsampling; the last batch may be smaller."""
        n = len(self.source)
        for index, start in enumerate(range(0, n, self.batch_size)):
            yield self._make(np.arange(start, min(start + self.batch_size, n)), 0, index)

    def _make(self, scenes: np.ndarray, epoch: int, index: int) -> dict[str, torch.Tensor]:
        samples = []
        for slot, s in enumerate(scenes):
            rng = np.random.default_rng([self.seed, epoch, index, slot, int(s)])
            samples.append(
                make_sample(
                    self.source.arrays(int(s)), self.num_points, rng, self.jitter_std, self.rotate, self.roi
                )
            )
        return {k: torch.from_numpy(np.stack([smp[k] for smp in samples])) for k in samples[0]}
