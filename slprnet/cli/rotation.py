"""``slprnet rotation``: the per-instance rotation stage (crops, training, export).

    slprnet rotation crops  --data DIR [--data DIR ...] --model slprnet.onnx --out crops.npz [--true-only]
    slprnet rotation train  --train crops.npz [--train ...] --val crops.npz --out RUN [--config FILE]
                            [--resume] [--minutes M] [--threads N]
    slprnet rotation export --checkpoint RUN/checkpoints/last.pt --model slprnet.onnx --check-crops crops.npz

``crops`` runs the first stage (the ONNX model, network and clustering) over every scene to get the
segments the stage sees at inference, beside the true ones. ``export`` writes ``slprnet_rotation.onnx``
beside the first stage's graph, checked against torch on the given crops.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from slprnet.cli.errors import CliError
from slprnet.cli.stage_training import add_training_arguments


def register(parser: argparse.ArgumentParser) -> None:
    """Add the subcommands of ``slprnet rotation``."""
    sub = parser.add_subparsers(dest="rotation_command", metavar="STEP", required=True)

    crops = sub.add_parser("crops", help="per-instance crops (true and first-stage segments) of datasets")
    crops.add_argument("--data", required=True, type=Path, action="append", help="dataset dir (repeatable)")
    crops.add_argument("--model", required=True, type=Path, help="the first stage's ONNX graph")
    crops.add_argument("--out", required=True, type=Path, help="crop file (.npz)")
    crops.add_argument("--true-only", action="store_true", help="no first-stage segments")
    crops.add_argument("--limit", type=int, default=None, help="first N scenes of each dataset")
    crops.add_argument("--threads", type=int, default=1, help="CPU threads (default 1)")
    crops.add_argument("--seed", type=int, default=0)
    crops.add_argument("--no-progress", action="store_true")
    crops.set_defaults(handler=_crops)

    train = sub.add_parser("train", help="train the stage on crop files")
    add_training_arguments(train, "crop", "RotationTrainConfig")
    train.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch device (default cpu)")
    train.set_defaults(handler=_train)

    export = sub.add_parser("export", help="export a trained stage to ONNX beside the first stage")
    export.add_argument("--checkpoint", required=True, type=Path)
    export.add_argument(
        "--model", required=True, type=Path, help="the first stage's graph (the stage is written beside it)"
    )
    export.add_argument("--check-crops", required=True, type=Path, help="crops for the parity check")
    export.add_argument("--version", default=None, help="version string (default: the first stage's)")
    export.add_argument("--overwrite", action="store_true")
    export.add_argument(
        "--train-summary", type=Path, default=None, help="`rotation train` output, for the card"
    )
    export.add_argument(
        "--crops-summary", type=Path, default=None, help="`rotation crops` output, for the card"
    )
    export.add_argument(
        "--stage-report",
        type=Path,
        default=None,
        help="benchmarks/model/rotation_stage.py report, for the card",
    )
    export.add_argument(
        "--eval-report",
        type=Path,
        action="append",
        default=[],
        help="`slprnet eval` report.json (repeatable)",
    )
    export.set_defaults(handler=_export)

    card = sub.add_parser(
        "card",
        help="measure a kept stage anew in the model card (a new first stage, the same rotation stage)",
        description="Write the rotation error and the pipeline's evaluations into the card section of "
        "the rotation stage beside --model, without re-exporting the stage (it must be the file the "
        "section describes).",
    )
    card.add_argument("--model", required=True, type=Path, help="the first stage's graph")
    card.add_argument(
        "--stage-report", type=Path, default=None, help="benchmarks/model/rotation_stage.py report"
    )
    card.add_argument(
        "--eval-report",
        type=Path,
        action="append",
        default=[],
        help="`slprnet eval` report.json (repeatable)",
    )
    card.set_defaults(handler=_card)


def _crops(args: argparse.Namespace) -> int:
    from slprnet.evaluation.detectors import load_estimator
    from slprnet.training.rotation_crops import CropSet, build_crops

    try:
        estimator = load_estimator(args.model, threads=args.threads)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    names = list(estimator.model_info.class_names)
    symmetries = list(estimator.model_info.symmetries)
    diameters = [spec.diameter_m for spec in estimator.classes]
    parts = []
    for k, root in enumerate(args.data):
        if not (root / "manifest.json").is_file():
            raise CliError(f"{root} is not a scene dataset (no manifest.json)")

        def progress(done: int, total: int, root: Path = root) -> None:
            if not args.no_progress and (done % 25 == 0 or done == total):
                print(f"{root}: {done}/{total} scenes", file=sys.stderr, flush=True)

        parts.append(
            build_crops(
                root,
                names,
                symmetries,
                diameters,
                None if args.true_only else estimator,
                seed=args.seed + k,
                limit=args.limit,
                progress=progress,
            )
        )
    crops = CropSet.concatenate(parts)
    crops.save(args.out)
    predicted = int(crops.arrays["predicted"].sum())
    print(
        json.dumps(
            {
                "out": str(args.out),
                "crops": len(crops),
                "predicted": predicted,
                "true": len(crops) - predicted,
            }
        )
    )
    return 0


def _train(args: argparse.Namespace) -> int:
    from slprnet.cli.stage_training import run_stage_training
    from slprnet.training.rotation_crops import CropSet
    from slprnet.training.rotation_loop import (
        RotationTrainConfig,
        load_rotation_checkpoint,
        train_rotation_stage,
    )

    try:
        train = CropSet.concatenate([CropSet.load(p) for p in args.train])
        val = CropSet.load(args.val) if args.val else None
    except (OSError, ValueError) as exc:
        raise CliError(str(exc)) from None
    return run_stage_training(
        args,
        lambda data: RotationTrainConfig() if data is None else RotationTrainConfig.from_dict(data),
        load_rotation_checkpoint,
        lambda config, log: train_rotation_stage(
            train, val, args.out, config, args.resume, args.minutes, log, device=args.device, steps=args.steps
        ),
        lambda val: ", ".join(
            f"{n} {v['median_deg']:.1f} deg {100 * v['within_30']:.0f}%" for n, v in val.items()
        ),
    )


def _read_json(path: Path | None) -> Any:
    if path is None:
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise CliError(f"cannot read {path}: {exc}") from None


def _card(args: argparse.Namespace) -> int:
    from model_export.rotation_stage import refresh_card_section

    context = {
        "stage_report": _read_json(args.stage_report),
        "eval_reports": [_read_json(p) for p in args.eval_report],
    }
    try:
        section = refresh_card_section(args.model, context)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    print(
        json.dumps(
            {"file": section["file"], "sha256": section["sha256"], "evaluations": len(section["evaluations"])}
        )
    )
    return 0


def _export(args: argparse.Namespace) -> int:
    from model_export.rotation_stage import RotationExportError, export_rotation_stage

    context = {
        "train_summary": _read_json(args.train_summary),
        "crops_summary": _read_json(args.crops_summary),
        "stage_report": _read_json(args.stage_report),
        "eval_reports": [_read_json(p) for p in args.eval_report],
    }
    try:
        result = export_rotation_stage(
            args.checkpoint,
            args.model,
            args.check_crops,
            version=args.version,
            overwrite=args.overwrite,
            card_context=context,
        )
    except (FileNotFoundError, FileExistsError, ValueError, RotationExportError) as exc:
        raise CliError(str(exc)) from None
    print(json.dumps(result))
    return 0
