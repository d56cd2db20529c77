"""``slprnet segment``: the segment stage that gives the rotation stage each instance's points.

    slprnet segment balls  --data DIR [--data DIR ...] --model slprnet.onnx --out balls.npz [--true-only]
    slprnet segment train  --train balls.npz [--train ...] --val balls.npz --out RUN [--config FILE]
                           [--resume] [--minutes M] [--threads N]
    slprnet segment export --checkpoint RUN/checkpoints/last.pt --model slprnet.onnx --check-balls balls.npz

``balls`` runs the first stage (the ONNX model, network and clustering) over every scene for the balls
around its detections, beside balls around the true centres. ``export`` writes ``slprnet_segment.onnx``
beside the first stage's graph, checked against torch on the given balls.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from slprnet.cli.errors import CliError
from slprnet.cli.stage_training import add_training_arguments


def register(parser: argparse.ArgumentParser) -> None:
    """Add the subcommands of ``slprnet segment``."""
    sub = parser.add_subparsers(dest="segment_command", metavar="STEP", required=True)

    balls = sub.add_parser("balls", help="balls around detected and true instance centres of datasets")
    balls.add_argument("--data", required=True, type=Path, action="append", help="dataset dir (repeatable)")
    balls.add_argument("--model", required=True, type=Path, help="the first stage's ONNX graph")
    balls.add_argument("--out", required=True, type=Path, help="ball file (.npz)")
    balls.add_argument("--true-only", action="store_true", help="no balls around detections")
    balls.add_argument("--margin", type=float, default=0.1, help="reach margin x diameter (default 0.1)")
    balls.add_argument("--limit", type=int, default=None, help="first N scenes of each dataset")
    balls.add_argument("--threads", type=int, default=1, help="CPU threads (default 1)")
    balls.add_argument("--seed", type=int, default=0)
    balls.add_argument("--no-progress", action="store_true")
    balls.set_defaults(handler=_balls)

    train = sub.add_parser("train", help="train the stage on ball files")
    add_training_arguments(train, "ball", "SegmentTrainConfig")
    train.set_defaults(handler=_train)

    export = sub.add_parser("export", help="export a trained stage to ONNX beside the first stage")
    export.add_argument("--checkpoint", required=True, type=Path)
    export.add_argument(
        "--model", required=True, type=Path, help="the first stage's graph (the stage is written beside it)"
    )
    export.add_argument("--check-balls", required=True, type=Path, help="balls for the parity check")
    export.add_argument("--version", default=None, help="version string (default: the first stage's)")
    export.add_argument("--overwrite", action="store_true")
    export.set_defaults(handler=_export)


def _balls(args: argparse.Namespace) -> int:
    from slprnet.evaluation.detectors import load_estimator
    from slprnet.training.segment_balls import BallSet, build_balls

    if args.margin < 0:
        raise CliError(f"--margin must be >= 0, got {args.margin}")
    try:
        # Without a segment stage: the balls are cut around the first stage's detections, which one
        # already beside the model would only relabel through its masks (and cut its passes for nothing).
        estimator = load_estimator(args.model, threads=args.threads, segment_stage=False)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    names = list(estimator.model_info.class_names)
    diameters = [spec.diameter_m for spec in estimator.classes]
    radii = [estimator.radius_m(n) for n in names]
    parts = []
    for k, root in enumerate(args.data):
        if not (root / "manifest.json").is_file():
            raise CliError(f"{root} is not a scene dataset (no manifest.json)")

        def progress(done: int, total: int, root: Path = root) -> None:
            if not args.no_progress and (done % 25 == 0 or done == total):
                print(f"{root}: {done}/{total} scenes", file=sys.stderr, flush=True)

        parts.append(
            build_balls(
                root,
                names,
                diameters,
                radii,
                args.margin,
                None if args.true_only else estimator,
                seed=args.seed + k,
                limit=args.limit,
                progress=progress,
            )
        )
    balls = BallSet.concatenate(parts)
    balls.save(args.out)
    detected = int(balls.arrays["detected"].sum())
    print(json.dumps({"out": str(args.out), "balls": len(balls), "detected": detected}))
    return 0


def _train(args: argparse.Namespace) -> int:
    from slprnet.cli.stage_training import run_stage_training
    from slprnet.training.segment_balls import BallSet
    from slprnet.training.segment_loop import (
        SegmentTrainConfig,
        load_segment_checkpoint,
        train_segment_stage,
    )

    try:
        train = BallSet.concatenate([BallSet.load(p) for p in args.train])
        val = BallSet.load(args.val) if args.val else None
    except (OSError, ValueError) as exc:
        raise CliError(str(exc)) from None
    return run_stage_training(
        args,
        lambda data: SegmentTrainConfig() if data is None else SegmentTrainConfig.from_dict(data),
        load_segment_checkpoint,
        lambda config, log: train_segment_stage(
            train, val, args.out, config, args.resume, args.minutes, log, steps=args.steps
        ),
        lambda val: ", ".join(f"{n} IoU {v['median_iou']:.2f}" for n, v in val.items()),
    )


def _export(args: argparse.Namespace) -> int:
    from model_export.segment_stage import SegmentExportError, export_segment_stage

    try:
        result = export_segment_stage(
            args.checkpoint, args.model, args.check_balls, version=args.version, overwrite=args.overwrite
        )
    except (FileNotFoundError, FileExistsError, ValueError, SegmentExportError) as exc:
        raise CliError(str(exc)) from None
    print(json.dumps(result))
    return 0
