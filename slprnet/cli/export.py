"""``slprnet export``: a checkpoint to one verified ONNX graph with the learned sampler fused in.

    slprnet export --checkpoint CKPT --out model.onnx [--name NAME] [--version V] [--opset 18]
                   [--check-data DIR] [--check-scenes 4] [--skip-parity] [--eval-report report.json]
                   [--train-summary train.json] [--train-data DIR] [--triton-repo DIR] [--overwrite]
                   [--weights-out FILE.pt] [--threads N] [--json]
    slprnet export --parity-only --checkpoint CKPT --onnx FILE [--data DIR] [--json]

The model is written (atomically) only after onnxruntime and torch agree on the parity clouds (held-out
scenes from ``--check-data``, else synthetic bin-like clouds); its model card ``<stem>.card.json`` goes
beside it; ``--weights-out`` writes the same weights as a checkpoint without training state (what
``slprnet train --init`` fine-tunes from). Exit status: 0 done, 1 parity failed (nothing written),
2 bad input.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any

from slprnet.cli.errors import CliError

PARITY_FAILED = 1


def register(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``slprnet export``."""
    parser.add_argument("--checkpoint", type=Path, required=True, help="training checkpoint (.pt) or run dir")
    parser.add_argument("--out", type=Path, default=None, help="ONNX file to write (.onnx)")
    parser.add_argument("--name", default=None, help="model name (default: slprnet-<class>-<class>...)")
    parser.add_argument("--version", default=None, help="model version (default: the slprnet version)")
    parser.add_argument("--opset", type=int, default=18, help="ONNX opset, 18..21 (default 18)")
    parser.add_argument(
        "--check-data",
        "--data",
        dest="check_data",
        type=Path,
        default=None,
        help="held-out scene dataset for the parity check (default: synthetic clouds)",
    )
    parser.add_argument(
        "--check-scenes", type=int, default=4, help="scenes of --check-data to compare on (default 4)"
    )
    parser.add_argument("--skip-parity", action="store_true", help="write without the parity check")
    parser.add_argument(
        "--parity-only", action="store_true", help="only compare --onnx with --checkpoint; write nothing"
    )
    parser.add_argument("--onnx", type=Path, default=None, help="the ONNX model of --parity-only")
    parser.add_argument("--rtol", type=float, default=1e-4, help="parity: relative output tolerance (1e-4)")
    parser.add_argument(
        "--index-agreement", type=float, default=0.99, help="parity: equal sample_index fraction (0.99)"
    )
    parser.add_argument(
        "--pose-atol", type=float, default=1e-4, help="parity: instance pose tolerance (1e-4)"
    )
    parser.add_argument(
        "--eval-report", type=Path, default=None, help="slprnet eval report.json for the card"
    )
    parser.add_argument(
        "--train-summary", type=Path, default=None, help="slprnet train --json output for the card"
    )
    parser.add_argument("--train-data", type=Path, default=None, help="training dataset, for the card")
    parser.add_argument(
        "--triton-repo", type=Path, default=None, help="also write a Triton/KServe model repository here"
    )
    parser.add_argument(
        "--weights-out",
        type=Path,
        default=None,
        help="also write the exported weights as a checkpoint without optimiser state (.pt)",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace existing output files")
    parser.add_argument("--no-optimize", action="store_true", help="skip the onnxruntime graph rewrites")
    parser.add_argument("--threads", type=int, default=1, help="torch and onnxruntime threads (default 1)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.set_defaults(handler=run)


def _check_clouds(args: argparse.Namespace) -> tuple[list[Any] | None, dict[str, Any]]:
    """Parity clouds from ``--check-data`` (None: synthetic) and their description for the card."""
    if args.check_data is None:
        return None, {"source": "synthetic", "clouds": 6, "seed": 0}
    from slprnet.scenes.shard import ShardError, load_dataset

    if args.check_scenes < 1:
        raise CliError(f"--check-scenes must be >= 1, got {args.check_scenes}")
    try:
        dataset = load_dataset(args.check_data)
        count = min(args.check_scenes, len(dataset))
        if count == 0:
            raise CliError(f"--check-data {args.check_data}: the dataset has no scenes")
        clouds = [dataset.read_arrays(i, ("points",))["points"] for i in range(count)]
    except ShardError as exc:
        raise CliError(f"--check-data: {exc}") from None
    return clouds, {"source": str(args.check_data), "clouds": count, "split": dataset.manifest.get("split")}


def _command_line(args: argparse.Namespace) -> str:
    """The export command as parsed (every option spelled out), for the model card."""
    words = ["slprnet", "export"]
    for key, value in sorted(vars(args).items()):
        if key in ("handler", "command") or value is None or value is False:
            continue
        flag = "--" + key.replace("_", "-")
        words += [flag] if value is True else [flag, str(value)]
    return " ".join(shlex.quote(w) for w in words)


def _tolerance(args: argparse.Namespace) -> Any:
    from model_export.parity import ParityTolerance

    try:
        return ParityTolerance(rel=args.rtol, index_agreement=args.index_agreement, pose_atol=args.pose_atol)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _print_parity(report: Any, as_json: bool) -> None:
    if as_json:
        print(json.dumps(report.to_dict(), indent=1))
    else:
        print(report.summary())


def run(args: argparse.Namespace) -> int:
    """Handler of ``slprnet export``."""
    if args.threads < 1:
        raise CliError(f"--threads must be >= 1, got {args.threads}")
    import torch

    torch.set_num_threads(args.threads)
    if args.parity_only:
        return _parity_only(args)
    if args.out is None:
        raise CliError("--out is required (or pass --parity-only with --onnx)")
    if args.onnx is not None:
        raise CliError("--onnx belongs to --parity-only; the export writes --out")
    return _export(args)


def _parity_only(args: argparse.Namespace) -> int:
    from model_export.errors import ExportError
    from model_export.export import load_exportable
    from model_export.parity import check_parity
    from slprnet.pipeline.onnx_runner import ModelLoadError

    if args.onnx is None:
        raise CliError("--parity-only needs --onnx FILE")
    if not args.onnx.is_file():
        raise CliError(f"--onnx {args.onnx}: no such file")
    tolerance = _tolerance(args)
    try:
        ckpt = load_exportable(args.checkpoint)
    except ExportError as exc:
        raise CliError(str(exc)) from None
    clouds, _ = _check_clouds(args)
    if clouds is None:
        from model_export.parity import synthetic_clouds

        clouds = synthetic_clouds(6, ckpt.model_config.num_points)
    try:
        report = check_parity(ckpt, args.onnx, clouds, tolerance=tolerance, threads=args.threads)
    except ModelLoadError as exc:
        raise CliError(str(exc)) from None
    except ValueError as exc:
        raise CliError(f"parity clouds: {exc}") from None
    _print_parity(report, args.json)
    return 0 if report.passed else PARITY_FAILED


def _export(args: argparse.Namespace) -> int:
    from model_export.errors import ExportError, ParityError
    from model_export.export import export_checkpoint
    from model_export.model_card import dataset_summary, eval_metrics, training_summary

    tolerance = _tolerance(args)
    context: dict[str, Any] = {
        "export": {"command": _command_line(args)},
        "data": {},
    }
    try:
        if args.eval_report is not None:
            context["metrics"] = eval_metrics(args.eval_report)
        if args.train_summary is not None:
            context["training"] = training_summary(args.train_summary)
        if args.train_data is not None:
            context["data"]["train"] = dataset_summary(args.train_data)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    if args.triton_repo is not None:
        from model_export.triton import TritonError, check_repository_target

        try:
            check_repository_target(args.triton_repo, args.name, args.overwrite)
        except TritonError as exc:
            raise CliError(str(exc)) from None
    if args.weights_out is not None:
        if args.weights_out.suffix != ".pt":
            raise CliError(f"--weights-out {args.weights_out}: expected a .pt file")
        if args.weights_out.exists() and not args.overwrite:
            raise CliError(f"--weights-out {args.weights_out} exists (pass --overwrite to replace it)")
    clouds, described = _check_clouds(args)
    context["data"]["parity_check"] = None if args.skip_parity else described
    try:
        result = export_checkpoint(
            args.checkpoint,
            args.out,
            name=args.name,
            version=args.version,
            opset=args.opset,
            clouds=clouds,
            skip_parity=args.skip_parity,
            tolerance=tolerance,
            optimize=not args.no_optimize,
            threads=args.threads,
            overwrite=args.overwrite,
            card_context=context,
        )
    except ParityError as exc:
        _print_parity(exc.report, args.json)
        print(f"slprnet export: parity check failed; nothing written to {args.out}", file=sys.stderr)
        return PARITY_FAILED
    except ExportError as exc:
        raise CliError(str(exc)) from None
    summary = result.to_dict()
    if args.weights_out is not None:
        from slprnet.network.checkpoint import load_checkpoint, save_checkpoint, weights_only

        # Written only after the graph passed parity, so the two files always hold the same weights.
        save_checkpoint(weights_only(load_checkpoint(args.checkpoint)), args.weights_out)
        summary["weights_out"] = str(args.weights_out)
    if args.triton_repo is not None:
        from model_export.triton import TritonError, write_repository

        try:
            summary["triton_repo"] = str(
                write_repository(result.path, args.triton_repo, overwrite=args.overwrite)
            )
        except TritonError as exc:
            raise CliError(str(exc)) from None
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        parity = "skipped" if result.parity is None else result.parity.summary()
        print(
            f"wrote {result.path} ({result.size_bytes / 1e6:.1f} MB, sha256 {result.sha256[:12]}) in "
            f"{result.seconds:.0f} s; card {result.card_path}; {parity}"
        )
        if "weights_out" in summary:
            print(f"weights (no training state): {summary['weights_out']}")
        if "triton_repo" in summary:
            print(f"Triton model repository: {summary['triton_repo']}")
    return 0
