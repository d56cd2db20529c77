"""A Triton Inference Server (and KServe, which serves Triton repositories) model repository for the graph.

Layout, the one Triton's ``--model-repository`` expects::

    REPO/<name>/config.pbtxt
    REPO/<name>/1/model.onnx

``config.pbtxt`` names the onnxruntime backend, the fixed ``N`` (``points`` dims ``[N, 3]``; with
``max_batch_size > 0`` Triton adds the batch dimension itself), the five outputs with their shapes,
dynamic batching, CPU instances, and the model's metadata (classes, symmetries, N, K, version, ...) as
string ``parameters`` so a KServe v2 client can read them from the model's config endpoint.

The repository entry is built in a temporary directory beside its final place and renamed into place.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path

import onnx

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


class TritonError(ValueError):
    """A repository that cannot be written as asked."""


def _quote(text: str) -> str:
    return json.dumps(text)  # protobuf text format accepts JSON-style escapes in double quotes


def model_config_pbtxt(
    name: str,
    n_points: int,
    k: int,
    num_classes: int,
    max_batch_size: int = 8,
    instances: int = 1,
    parameters: Mapping[str, str] | None = None,
) -> str:
    """The ``config.pbtxt`` text.

    Args:
        name: the Triton model name (the repository folder's name).
        n_points: ``N``; ``k``: ``K``; ``num_classes``: ``C`` (logits have ``C + 1`` channels).
        max_batch_size: largest batch Triton forms (dynamic batching).
        instances: model instances on the CPU.
        parameters: string parameters (the ONNX metadata).
    """
    if not _NAME.match(name):
        raise TritonError(f"Triton model name {name!r} must be letters, digits, '_', '-' or '.'")
    if min(n_points, k, num_classes, max_batch_size, instances) < 1:
        raise TritonError("N, K, C, max_batch_size and instances must all be >= 1")
    outputs = [
        ("sample_index", "TYPE_INT64", [k]),
        ("class_logits", "TYPE_FP32", [k, num_classes + 1]),
        ("center", "TYPE_FP32", [k, 3]),
        ("rotation", "TYPE_FP32", [k, 3, 3]),
        ("visibility", "TYPE_FP32", [k]),
    ]

    def tensor(tname: str, dtype: str, dims: list[int]) -> str:
        shape = ", ".join(map(str, dims))
        return f"  {{\n    name: {_quote(tname)}\n    data_type: {dtype}\n    dims: [ {shape} ]\n  }}"

    lines = [
        f"name: {_quote(name)}",
        'backend: "onnxruntime"',
        f"max_batch_size: {max_batch_size}",
        "input [\n" + tensor("points", "TYPE_FP32", [n_points, 3]) + "\n]",
        "output [\n" + ",\n".join(tensor(*o) for o in outputs) + "\n]",
        "dynamic_batching {\n  max_queue_delay_microseconds: 2000\n}",
        f"instance_group [\n  {{\n    count: {instances}\n    kind: KIND_CPU\n  }}\n]",
    ]
    for key, value in sorted((parameters or {}).items()):
        lines.append(f"parameters {{\n  key: {_quote(key)}\n  value {{ string_value: {_quote(value)} }}\n}}")
    return "\n".join(lines) + "\n"


def check_repository_target(repo: str | os.PathLike[str], name: str | None, overwrite: bool) -> None:
    """Fail early (before a long export) when ``repo`` cannot take the model.

    Raises:
        TritonError: ``repo`` is a file, or ``repo/name`` exists and ``overwrite`` is false.
    """
    root = Path(repo)
    if root.exists() and not root.is_dir():
        raise TritonError(f"--triton-repo {root} is a file, not a directory")
    if name is not None:
        if not _NAME.match(name):
            raise TritonError(f"Triton model name {name!r} must be letters, digits, '_', '-' or '.'")
        if (root / name).exists() and not overwrite:
            raise TritonError(f"{root / name} exists; pass --overwrite to replace it")


def write_repository(
    onnx_path: str | os.PathLike[str],
    repo: str | os.PathLike[str],
    name: str | None = None,
    max_batch_size: int = 8,
    overwrite: bool = False,
) -> Path:
    """Put an exported model into a Triton model repository.

    Args:
        onnx_path: the exported ``.onnx`` file (its metadata gives N, K, classes and the default name).
        repo: the repository root (created).
        name: the Triton model name (default: the model's ``name`` metadata).
        max_batch_size: Triton's batch limit.
        overwrite: replace an existing ``repo/name``.

    Returns:
        The model's folder ``repo/name``.

    Raises:
        TritonError: bad name, existing target, or a model without the metadata.
    """
    from slprnet.pipeline.model_info import ModelInfo

    model = onnx.load(str(onnx_path), load_external_data=False)
    meta = {p.key: p.value for p in model.metadata_props}
    try:
        info = ModelInfo.from_metadata(meta)
    except ValueError as exc:
        raise TritonError(f"{onnx_path}: {exc}") from None
    name = name or info.name
    root = Path(repo)
    check_repository_target(root, name, overwrite)
    root.mkdir(parents=True, exist_ok=True)
    text = model_config_pbtxt(name, info.n_points, info.k, info.num_classes, max_batch_size, parameters=meta)
    target = root / name
    staging = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=root))
    try:
        (staging / "1").mkdir()
        shutil.copyfile(onnx_path, staging / "1" / "model.onnx")
        (staging / "config.pbtxt").write_text(text, encoding="utf-8")
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{name}.old.", dir=root))
            os.replace(target, old / name)
            os.replace(staging, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(staging, target)
    finally:
        with contextlib.suppress(FileNotFoundError):
            shutil.rmtree(staging)
    return target
