"""The ``metadata_props`` of an exported SLPRNet ONNX model.

The keys the serving side requires are those of :meth:`slprnet.pipeline.model_info.ModelInfo.to_metadata`
(docs/ARCHITECTURE.md, "ONNX metadata"); this module builds a :class:`ModelInfo` from a checkpoint and
writes exactly that dictionary, plus provenance keys the pipeline ignores (:data:`EXTRA_KEYS`). All
values are strings; lists and numbers inside them are JSON.

Conventions: class ``i + 1`` of the model is ``class_names[i]`` (0 = background); ``Lambda`` is the
(3,) inertia eigenvalues per class used by the Brégier pose distance; diameters are metres (smallest
bounding sphere); the input is ``points [B, N, 3]`` with a dynamic batch ``B`` and the model's fixed ``N``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import onnx

from slprnet.geometry.symmetry import Symmetry, parse_symmetry
from slprnet.pipeline.model_info import ModelInfo

if TYPE_CHECKING:
    from slprnet.network.checkpoint import Checkpoint

# Keys written beside ModelInfo's; the pipeline does not need them, people and tools do.
EXTRA_KEYS = (
    "Lambda",
    "diameters",
    "sampler",
    "rotation_parameterisation",
    "input_shape",
    "dynamic_axes",
    "outputs",
    "opset",
    "torch_version",
    "slprnet_version",
    "exported_at",
    "training_steps",
    "graph_rewrites",
)

ROTATION_DESCRIPTIONS = {
    "euler": "euler: R = Rx(a) @ Ry(b) @ Rz(c), radians (output 'rotation' is the matrix)",
    "6d": "6d: first two columns of R, Gram-Schmidt (Zhou et al. 2019; output 'rotation' is the matrix)",
}


def symmetry_specs(symmetries: Sequence[Any]) -> list[str]:
    """Spec strings of checkpoint symmetries (each a spec string or a ``Symmetry.to_dict()`` dict).

    Raises:
        ValueError: an entry does not parse, or has no spec string (the metadata carries spec strings).
    """
    specs = []
    for i, sym in enumerate(symmetries):
        try:
            parsed = parse_symmetry(sym) if isinstance(sym, str) else Symmetry.from_dict(sym)
            specs.append(parsed.to_spec())
        except (ValueError, TypeError) as exc:
            raise ValueError(f"symmetry of class {i + 1}: {exc}") from None
    return specs


def default_model_name(class_names: Sequence[str]) -> str:
    """``slprnet-<class>-<class>...``, e.g. ``slprnet-bunny-duck``."""
    return "slprnet-" + "-".join(class_names)


def model_info_from_checkpoint(checkpoint: Checkpoint, name: str | None, version: str) -> ModelInfo:
    """The :class:`ModelInfo` of a checkpoint's model.

    Raises:
        ValueError: the checkpoint's classes cannot be described (bad symmetry, duplicate names...).
    """
    cfg = checkpoint.model_config
    return ModelInfo(
        name=name or default_model_name(checkpoint.class_names),
        version=version,
        class_names=tuple(checkpoint.class_names),
        symmetries=tuple(symmetry_specs(checkpoint.symmetries)),
        n_points=int(cfg.num_points),
        k=int(cfg.num_samples),
        units="m",
        config_hash=str(checkpoint.config_hash),
        input_roi=checkpoint.input_roi,
    )


def build_metadata(
    info: ModelInfo,
    checkpoint: Checkpoint,
    *,
    opset: int,
    torch_version: str,
    slprnet_version: str,
    exported_at: str,
    output_names: Sequence[str],
    graph_rewrites: Mapping[str, int] | None = None,
) -> dict[str, str]:
    """``info.to_metadata()`` plus the :data:`EXTRA_KEYS`.

    Args:
        info: from :func:`model_info_from_checkpoint`.
        checkpoint: the exported checkpoint (Lambda, diameters, architecture, steps).
        opset: ONNX opset of the graph.
        torch_version, slprnet_version: versions that produced the graph.
        exported_at: ISO-8601 UTC time of the export.
        output_names: the graph outputs, in order.
        graph_rewrites: counts of :mod:`model_export.optimize` rewrites.
    """
    cfg = checkpoint.model_config
    meta = info.to_metadata()
    extra = {
        "Lambda": json.dumps([[float(v) for v in lam] for lam in checkpoint.Lambda]),
        "diameters": json.dumps([float(d) for d in checkpoint.diameters]),
        "sampler": json.dumps(
            {
                "kind": cfg.sampler,
                "k": cfg.num_samples,
                "matching": {"candidates": cfg.match_candidates, "rounds": cfg.match_rounds},
            }
        ),
        "rotation_parameterisation": ROTATION_DESCRIPTIONS.get(cfg.rotation, cfg.rotation),
        "input_shape": json.dumps(["batch", int(cfg.num_points), 3]),
        "dynamic_axes": json.dumps({"points": {"0": "batch"}}),
        "outputs": json.dumps(list(output_names)),
        "opset": str(int(opset)),
        "torch_version": torch_version,
        "slprnet_version": slprnet_version,
        "exported_at": exported_at,
        "training_steps": str(int(checkpoint.step)),
        "graph_rewrites": json.dumps(dict(graph_rewrites or {}), sort_keys=True),
    }
    clash = set(extra) & set(meta)
    if clash:  # the pipeline's keys must never be overwritten by provenance
        raise ValueError(f"extra metadata keys {sorted(clash)} collide with ModelInfo's")
    meta.update(extra)
    return meta


def set_metadata(model: onnx.ModelProto, metadata: Mapping[str, str]) -> None:
    """Replace ``model.metadata_props`` by ``metadata`` (in place; keys sorted for stable files)."""
    for key, value in metadata.items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise ValueError(f"metadata keys and values must be strings, got {key!r}: {value!r}")
    del model.metadata_props[:]
    for key in sorted(metadata):
        entry = model.metadata_props.add()
        entry.key = key
        entry.value = metadata[key]


def get_metadata(model: onnx.ModelProto) -> dict[str, str]:
    """``model.metadata_props`` as a dict."""
    return {p.key: p.value for p in model.metadata_props}
