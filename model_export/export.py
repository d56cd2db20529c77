"""Export an SLPRNet checkpoint to one ONNX graph, with the learned sampler fused in.

The graph is ``points [B, N, 3] float32`` -> learned sampler -> matching of the generated points to
``K`` distinct input points -> PointNet++ -> heads, with the outputs of docs/ARCHITECTURE.md ("Model
outputs") named exactly ``sample_index`` (int64 ``[B, K]``), ``class_logits [B, K, C+1]``, ``center
[B, K, 3]``, ``rotation [B, K, 3, 3]`` and ``visibility [B, K]``. ``B`` is dynamic; ``N`` is the model's
own (the service resamples every cloud to it) and is fixed in the graph. Nothing runs in Python between
the stages: the farthest point sampling inside PointNet++ is one ONNX ``Loop`` per level
(``torch._higher_order_ops.while_loop`` exported by the dynamo exporter), ball queries use ``TopK``.

An export is only written once it is known to be good: :mod:`model_export.verified_write` writes the
model and its card only after the parity check passes.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import io
import logging
import os
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import onnx
import torch

from model_export.errors import ExportError
from model_export.metadata import build_metadata, model_info_from_checkpoint, set_metadata
from model_export.optimize import OptimizeReport, optimize_model
from model_export.parity import OUTPUT_NAMES, ParityTolerance, synthetic_clouds
from model_export.verified_write import ExportResult, check_target, sha256_file, write_verified

if TYPE_CHECKING:
    from slprnet.network.checkpoint import Checkpoint
    from slprnet.network.model import SLPRNet

SUPPORTED_OPSETS = range(18, 22)
DEFAULT_OPSET = 18
# Samplers whose output is a deterministic function of the input (``random`` draws noise per call).
EXPORTABLE_SAMPLERS = ("learned", "fps")


def load_exportable(path: str | os.PathLike[str]) -> Checkpoint:
    """Load a checkpoint and check that its weights, config and classes make an exportable model.

    Raises:
        ExportError: missing file, not an SLPRNet checkpoint, weights that do not fit the recorded
            architecture (a checkpoint of another config or network version), classes the model
            metadata cannot describe, or a non-deterministic sampler.
    """
    from slprnet.network.checkpoint import CheckpointError, load_checkpoint
    from slprnet.network.model import SLPRNetConfig

    try:
        ckpt = load_checkpoint(path)
    except FileNotFoundError as exc:
        raise ExportError(f"checkpoint not found: {exc}") from None
    except CheckpointError as exc:
        raise ExportError(str(exc)) from None
    where = ckpt.path or Path(path)
    model_section = ckpt.config.get("model") if isinstance(ckpt.config, Mapping) else None
    if model_section is not None:
        try:
            recorded = SLPRNetConfig.from_dict(dict(model_section))
        except (TypeError, ValueError) as exc:
            raise ExportError(
                f"{where}: the recorded training config's model section is invalid ({exc})"
            ) from None
        if recorded != ckpt.model_config:
            raise ExportError(
                f"{where}: the checkpoint's model_config differs from the model section of its training "
                "config (a file assembled from another run)"
            )
    if ckpt.model_config.sampler not in EXPORTABLE_SAMPLERS:
        raise ExportError(
            f"{where}: sampler {ckpt.model_config.sampler!r} draws random points on every call, so no graph "
            f"can match it; export needs one of {EXPORTABLE_SAMPLERS}"
        )
    try:
        model_info_from_checkpoint(ckpt, None, "0")
    except ValueError as exc:
        raise ExportError(f"{where}: {exc}") from None
    try:
        ckpt.build_model()
    except RuntimeError as exc:  # load_state_dict: missing / unexpected keys, size mismatches
        detail = str(exc).strip().splitlines()
        lines = "; ".join(line.strip() for line in detail[:4])
        raise ExportError(
            f"{where}: its weights do not fit its recorded architecture (a checkpoint of another config "
            f"or network version): {lines}"
        ) from None
    return ckpt


class ExportGraph(torch.nn.Module):
    """The module that is traced: ``model`` with its outputs as a tuple in :data:`OUTPUT_NAMES` order."""

    def __init__(self, model: SLPRNet) -> None:
        super().__init__()
        self.net = model

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.net(points)
        return tuple(out[name] for name in OUTPUT_NAMES)


def quiet_onnx_export(module: torch.nn.Module, args: tuple[Any, ...], **options: Any) -> Any:
    """``torch.onnx.export(dynamo=True, optimize=True)`` with the exporter's log and warnings held back
    (shown only in the :class:`ExportError` of a failed export); returns its program or None."""
    log = io.StringIO()
    loggers = [logging.getLogger(name) for name in ("torch.onnx", "torch._dynamo", "torch.export")]
    levels = [lg.level for lg in loggers]
    try:
        for lg in loggers:
            lg.setLevel(logging.ERROR)
        with contextlib.redirect_stdout(log), warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            return torch.onnx.export(module, args, dynamo=True, optimize=True, verbose=False, **options)
    except Exception as exc:  # the exporter raises many internal error types
        tail = log.getvalue()[-1500:]
        raise ExportError(f"torch.onnx.export failed: {type(exc).__name__}: {exc}\n{tail}") from None
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def trace_to_onnx(
    model: SLPRNet, opset: int = DEFAULT_OPSET, optimize: bool = True
) -> tuple[onnx.ModelProto, OptimizeReport]:
    """Trace ``model`` (eval mode) to an ONNX graph with a dynamic batch and its own fixed ``N``.

    Args:
        model: the network; its ``config.num_points`` is the graph's ``N``.
        opset: ONNX opset (18..21).
        optimize: apply the exact onnxruntime rewrites of :mod:`model_export.optimize`.

    Returns:
        ``(model_proto, rewrites)``; the proto has no metadata yet.

    Raises:
        ExportError: the exporter failed (its captured log is in the message).
    """
    if opset not in SUPPORTED_OPSETS:
        raise ExportError(
            f"opset must be in {SUPPORTED_OPSETS.start}..{SUPPORTED_OPSETS.stop - 1}, got {opset}"
        )
    n = model.config.num_points
    example = torch.from_numpy(np.stack(synthetic_clouds(2, n, seed=1)[:2]))
    graph = ExportGraph(model.eval()).eval()
    batch = torch.export.Dim("batch", min=1, max=4096)
    program = quiet_onnx_export(
        graph,
        (example,),
        input_names=["points"],
        output_names=list(OUTPUT_NAMES),
        dynamic_shapes={"points": {0: batch}},
        opset_version=opset,
    )
    if program is None:
        raise ExportError("torch.onnx.export returned no program")
    proto = program.model_proto
    count = len(proto.graph.node)
    report = optimize_model(proto) if optimize else OptimizeReport(nodes_before=count, nodes_after=count)
    _check_interface(proto, n)
    return proto, report


def _check_interface(proto: onnx.ModelProto, n: int) -> None:
    onnx.checker.check_model(proto)
    inputs = [i.name for i in proto.graph.input]
    outputs = [o.name for o in proto.graph.output]
    if inputs != ["points"] or outputs != list(OUTPUT_NAMES):
        raise ExportError(
            f"exported graph has inputs {inputs} and outputs {outputs}, expected points, {OUTPUT_NAMES}"
        )
    dims = proto.graph.input[0].type.tensor_type.shape.dim
    if len(dims) != 3 or dims[1].dim_value != n or dims[2].dim_value != 3 or dims[0].dim_value:
        raise ExportError(f"exported input is not [batch, {n}, 3]: {dims}")


def export_checkpoint(
    checkpoint: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    name: str | None = None,
    version: str | None = None,
    opset: int = DEFAULT_OPSET,
    clouds: Sequence[np.ndarray] | None = None,
    skip_parity: bool = False,
    tolerance: ParityTolerance | None = None,
    optimize: bool = True,
    threads: int = 1,
    overwrite: bool = False,
    card_context: Mapping[str, Any] | None = None,
) -> ExportResult:
    """Checkpoint -> verified ONNX model + model card (see the module docstring).

    Args:
        checkpoint: ``.pt`` checkpoint or run directory.
        out: target ``.onnx`` path; the card is ``<stem>.card.json`` beside it.
        name, version: model name (default ``slprnet-<classes>``) and version (default: slprnet's).
        opset: ONNX opset.
        clouds: parity clouds (default: :func:`model_export.parity.synthetic_clouds`).
        skip_parity: write without the parity check.
        tolerance: parity thresholds.
        optimize: apply :mod:`model_export.optimize`.
        threads: onnxruntime threads of the parity check.
        overwrite: replace an existing file.
        card_context: extra model-card sections (``training``, ``data``, ``metrics``, ``export``).

    Raises:
        ExportError: bad checkpoint or options; ParityError: the graph disagrees with torch.
    """
    import slprnet

    start = time.perf_counter()
    check_target(Path(out), overwrite)
    ckpt = load_exportable(checkpoint)
    try:
        info = model_info_from_checkpoint(ckpt, name, version or slprnet.__version__)
    except ValueError as exc:
        raise ExportError(str(exc)) from None
    model = ckpt.build_model()
    t0 = time.perf_counter()
    proto, rewrites = trace_to_onnx(model, opset=opset, optimize=optimize)
    trace_s = time.perf_counter() - t0
    exported_at = _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")
    metadata = build_metadata(
        info,
        ckpt,
        opset=opset,
        torch_version=str(torch.__version__),
        slprnet_version=slprnet.__version__,
        exported_at=exported_at,
        output_names=OUTPUT_NAMES,
        graph_rewrites={
            "split_reductions": rewrites.split_reductions,
            "hoisted_nodes": rewrites.hoisted_nodes,
        },
    )
    set_metadata(proto, metadata)
    proto.producer_name = "slprnet model_export"
    proto.producer_version = slprnet.__version__
    proto.doc_string = (
        f"SLPRNet {info.name} {info.version}: points [B, {info.n_points}, 3] -> per-point poses"
    )
    context = dict(card_context or {})
    export_section = dict(context.get("export", {}))
    export_section.update(
        {
            "exported_at": exported_at,
            "checkpoint": str(ckpt.path),
            "checkpoint_sha256": sha256_file(ckpt.path) if ckpt.path else None,
            "opset": opset,
            "torch_version": str(torch.__version__),
            "onnx_version": onnx.__version__,
            "trace_seconds": round(trace_s, 2),
            "graph_rewrites": rewrites.to_dict(),
        }
    )
    context["export"] = export_section
    result = write_verified(
        proto,
        out,
        ckpt,
        clouds,
        tolerance=tolerance,
        skip_parity=skip_parity,
        threads=threads,
        card_context=context,
        overwrite=overwrite,
    )
    result.rewrites = rewrites.to_dict()
    result.seconds = time.perf_counter() - start
    return result
