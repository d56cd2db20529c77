"""What the pipeline must know about a trained model, and how it is stored in the ONNX file's metadata.

The class-index convention (``0`` background, ``1..C`` in the order of :attr:`ModelInfo.class_names`) is
stated once here; every stage of the pipeline uses it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from slprnet.geometry.symmetry import Symmetry, parse_symmetry
from slprnet.pipeline.postprocess import ClassSpec
from slprnet.pipeline.preprocess import roi_tuple

if TYPE_CHECKING:
    from slprnet.objects.catalog import ObjectSpec
    from slprnet.pipeline.model_surface import ModelSurface, SurfaceCache

log = logging.getLogger(__name__)

# Keys of the ONNX model's metadata_props (docs/ARCHITECTURE.md, "ONNX metadata").
METADATA_KEYS = ("name", "version", "class_names", "symmetries", "n_points", "k", "units", "config_hash")


@dataclass(frozen=True)
class ModelInfo:
    """What the pipeline must know about a trained model.

    Attributes:
        name: model name, e.g. ``"slprnet-bunny-duck"``.
        version: model version string.
        class_names: the C object classes, class index ``i + 1`` for ``class_names[i]`` (background is
            implicit, index 0).
        symmetries: (C,) symmetry spec strings (:func:`slprnet.geometry.symmetry.parse_symmetry`), the ones
            the model was trained with.
        n_points: N, the number of input points per cloud.
        k: K, the number of sampled points with predictions.
        units: length unit of inputs and outputs; only ``"m"`` is supported.
        config_hash: hash of the training configuration (provenance, may be empty).
        input_roi: ``(xmin, ymin, zmin, xmax, ymax, zmax)`` camera-frame box the training clouds were
            cropped to (the bin's cavity), or None; the pipeline crops a cloud that comes without a ROI
            to it, since the network never saw the bin's floor and walls.
    """

    name: str
    version: str
    class_names: tuple[str, ...]
    symmetries: tuple[str, ...]
    n_points: int
    k: int
    units: str = "m"
    config_hash: str = ""
    input_roi: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "class_names", tuple(str(c) for c in self.class_names))
        if self.input_roi is not None:
            object.__setattr__(self, "input_roi", roi_tuple(self.input_roi, "input_roi"))
        object.__setattr__(self, "symmetries", tuple(str(s) for s in self.symmetries))
        if not self.class_names:
            raise ValueError("class_names must list at least one object class")
        if len(set(self.class_names)) != len(self.class_names):
            raise ValueError(f"class_names has duplicates: {list(self.class_names)}")
        if len(self.symmetries) != len(self.class_names):
            raise ValueError(
                f"symmetries has {len(self.symmetries)} entries for {len(self.class_names)} classes "
                f"{list(self.class_names)}"
            )
        for name, spec in zip(self.class_names, self.symmetries, strict=True):
            try:
                parse_symmetry(spec)
            except ValueError as exc:
                raise ValueError(f"symmetry of class {name!r}: {exc}") from None
        for attr in ("n_points", "k"):
            value = getattr(self, attr)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{attr} must be a positive integer, got {value!r}")
        if self.units != "m":
            raise ValueError(f"units must be 'm' (metres), got {self.units!r}")

    @property
    def num_classes(self) -> int:
        """C, the number of object classes (without background)."""
        return len(self.class_names)

    def class_index(self, name: str) -> int:
        """Class index (1..C) of ``name``; KeyError naming the known classes."""
        try:
            return self.class_names.index(name) + 1
        except ValueError:
            raise KeyError(f"unknown class {name!r}; the model knows {list(self.class_names)}") from None

    def symmetry(self, class_index: int) -> Symmetry:
        """Parsed symmetry of class ``class_index`` (1..C)."""
        if not 1 <= class_index <= self.num_classes:
            raise ValueError(f"class_index must be in 1..{self.num_classes}, got {class_index}")
        return parse_symmetry(self.symmetries[class_index - 1])

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly form (lists for the tuples)."""
        out = dataclasses.asdict(self)
        out["class_names"] = list(self.class_names)
        out["symmetries"] = list(self.symmetries)
        out["input_roi"] = None if self.input_roi is None else list(self.input_roi)
        return out

    def to_metadata(self) -> dict[str, str]:
        """The ONNX ``metadata_props`` (all values strings) that :meth:`from_metadata` reads back."""
        return {
            "name": self.name,
            "version": self.version,
            "class_names": json.dumps(list(self.class_names)),
            "symmetries": json.dumps(list(self.symmetries)),
            "n_points": str(int(self.n_points)),
            "k": str(int(self.k)),
            "units": self.units,
            "config_hash": self.config_hash,
            # Only models trained on crops carry the key, so older readers see the metadata they know.
            **({"input_roi": json.dumps(list(self.input_roi))} if self.input_roi is not None else {}),
        }

    @classmethod
    def from_metadata(cls, meta: Mapping[str, str]) -> ModelInfo:
        """Read :meth:`to_metadata`'s keys; ValueError naming a missing or malformed key."""
        required = ("name", "version", "class_names", "symmetries", "n_points", "k")
        missing = [key for key in required if key not in meta]
        if missing:
            raise ValueError(f"model metadata lacks {missing}; present keys: {sorted(meta)}")

        def json_list(key: str) -> list[str]:
            try:
                value = json.loads(meta[key])
            except json.JSONDecodeError as exc:
                raise ValueError(f"model metadata {key!r} is not JSON: {exc}") from None
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise ValueError(f"model metadata {key!r} must be a JSON list of strings, got {meta[key]!r}")
            return value

        def integer(key: str) -> int:
            try:
                return int(meta[key])
            except ValueError:
                raise ValueError(f"model metadata {key!r} must be an integer, got {meta[key]!r}") from None

        def input_roi() -> tuple[float, ...] | None:
            if "input_roi" not in meta:
                return None
            try:
                value = json.loads(meta["input_roi"])
            except json.JSONDecodeError as exc:
                raise ValueError(f"model metadata 'input_roi' is not JSON: {exc}") from None
            if not isinstance(value, list) or len(value) != 6:
                raise ValueError(
                    f"model metadata 'input_roi' must be a JSON list of six numbers, "
                    f"got {meta['input_roi']!r}"
                )
            return tuple(value)

        return cls(
            name=meta["name"],
            version=meta["version"],
            class_names=tuple(json_list("class_names")),
            symmetries=tuple(json_list("symmetries")),
            n_points=integer("n_points"),
            k=integer("k"),
            units=meta.get("units", "m"),
            config_hash=meta.get("config_hash", ""),
            input_roi=input_roi(),
        )


def class_specs(
    model_info: ModelInfo, objects: Mapping[str, ObjectSpec] | Sequence[ObjectSpec]
) -> tuple[dict[str, ObjectSpec], list[ClassSpec]]:
    """The catalog objects of the model's classes by name (index order) and their :class:`ClassSpec` (see
    :class:`~slprnet.pipeline.estimator.PoseEstimator`'s ``objects``).

    Raises:
        ValueError: an object of a model class is missing, or its diameter is not positive.
    """
    by_name = dict(objects) if isinstance(objects, Mapping) else {obj.name: obj for obj in objects}
    missing = [name for name in model_info.class_names if name not in by_name]
    if missing:
        raise ValueError(
            f"no catalog object for the model classes {missing}; objects given: {sorted(by_name)}"
        )
    named = {name: by_name[name] for name in model_info.class_names}
    classes: list[ClassSpec] = []
    for index, name in enumerate(model_info.class_names, start=1):
        obj = named[name]
        symmetry = model_info.symmetry(index)
        if getattr(obj, "symmetry", symmetry) != symmetry:
            # The model's symmetry decides how its rotations are read; the catalog should agree.
            log.warning(
                "class %r: catalog symmetry %r differs from the model's %r; using the model's",
                name,
                obj.symmetry,
                symmetry,
            )
        diameter = float(obj.diameter_m)
        if not (np.isfinite(diameter) and diameter > 0):
            raise ValueError(f"object {name!r} has an invalid diameter_m {diameter}")
        lam = getattr(obj, "Lambda", None)
        classes.append(
            ClassSpec(
                index=index,
                name=name,
                symmetry=symmetry,
                diameter_m=diameter,
                Lambda=None if lam is None else np.asarray(lam, dtype=np.float64),
            )
        )
    return named, classes


@dataclass(frozen=True)
class ModelClasses:
    """A model's classes as every step after the network sees them (the segmenter, the pose search).

    Attributes:
        specs: the :class:`ClassSpec` of each class, index ``i + 1`` at ``specs[i]``.
        objects: the catalog object of each class name (its mesh gives the model samples).
        surfaces: the objects' sampled model surfaces, one cache shared by the steps.
    """

    specs: tuple[ClassSpec, ...]
    objects: Mapping[str, ObjectSpec]
    surfaces: SurfaceCache

    def spec(self, index: int) -> ClassSpec:
        """The class of index ``index`` (``1..C``)."""
        return self.specs[index - 1]

    def surface(self, name: str) -> ModelSurface:
        """The sampled model surface of class ``name``."""
        return self.surfaces.get(self.objects[name])
