"""``slprnet train``: train SLPRNet on generated scene datasets.

    slprnet train --data DIR --out RUN [--config FILE|NAME] [--resume] [--init CKPT [--init-sampler CKPT]]
                  [--val-data DIR] [--device cpu|cuda] [--max-steps N] [--stop-after N] [--seed N]
                  [--threads N] [--no-progress] [--json]

``--config`` takes a JSON file or the name of a shipped config (``smoke``, ``default``; default
``default``). With ``--resume`` and no ``--config`` the run's own config is used. ``--max-steps``
replaces the config's ``train.steps`` (the schedule's length) and is recorded in the run's config.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from slprnet.cli.errors import CliError


def register(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``slprnet train``."""
    parser.add_argument(
        "--data", required=True, type=Path, help="training dataset directory (slprnet data generate)"
    )
    parser.add_argument(
        "--out", required=True, type=Path, help="run directory (config, metrics, checkpoints)"
    )
    parser.add_argument(
        "--config",
        default=None,
        help="config JSON file or shipped config name (smoke, default); default: default",
    )
    parser.add_argument(
        "--resume", action="store_true", help="continue the run in --out from checkpoints/last.pt"
    )
    parser.add_argument(
        "--val-data", type=Path, default=None, help="validation dataset (default: hold out data.val_fraction)"
    )
    parser.add_argument(
        "--init",
        type=Path,
        default=None,
        help="start from this checkpoint's network weights (fine-tuning; fresh optimiser and schedule; "
        "another class list keeps the shared classes' channels and grows the rest)",
    )
    parser.add_argument(
        "--init-sampler",
        type=Path,
        default=None,
        help="with --init: take the learned sampler's weights from this checkpoint instead",
    )
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="torch device (default cpu)")
    parser.add_argument(
        "--max-steps", type=int, default=None, help="total optimisation steps (overrides train.steps)"
    )
    parser.add_argument(
        "--stop-after",
        type=int,
        default=None,
        help="stop after N steps of this invocation, keeping the schedule (continue later with --resume)",
    )
    parser.add_argument("--seed", type=int, default=None, help="override train.seed")
    parser.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print a JSON summary on stdout at the end")
    parser.set_defaults(handler=run)


def _load(path: Path, what: str) -> Any:
    from slprnet.scenes.shard import ShardError, load_dataset

    try:
        return load_dataset(path)
    except ShardError as exc:
        raise CliError(f"{what}: {exc}") from None


def _resolve_bin_roi(config: Any, dataset: Any, path: Path, flag: str) -> Any:
    """``config`` with ``data.roi = "bin"`` replaced by the dataset's bin cavity (camera frame)."""
    from dataclasses import replace

    from slprnet.scenes.container import dataset_bin_roi

    try:
        box = dataset_bin_roi(dataset.manifest)
    except ValueError as exc:
        raise CliError(f"{flag} {path}: data.roi 'bin': {exc}") from None
    return replace(config, data=replace(config.data, roi=tuple(float(v) for v in box.reshape(-1))))


def _check_same_roi(config: Any, dataset: Any, path: Path) -> None:
    import numpy as np

    from slprnet.scenes.container import dataset_bin_roi

    try:
        box = dataset_bin_roi(dataset.manifest)
    except ValueError:
        return  # a dataset without a bin: the configured box is all there is
    if not np.allclose(box.reshape(-1), config.data.roi_box().reshape(-1), atol=1e-6):
        raise CliError(
            f"--val-data {path}: its bin cavity {box.round(4).tolist()} differs from the training crop "
            f"{np.asarray(config.data.roi).round(4).tolist()}"
        )


def run(args: argparse.Namespace) -> int:
    """Handler of ``slprnet train``."""
    import torch

    from slprnet.network.checkpoint import CheckpointError, load_checkpoint
    from slprnet.training.config import TrainConfig, load_config
    from slprnet.training.data import ClassInfo, ShardSource
    from slprnet.training.loop import train
    from slprnet.training.run_start import TrainError

    if args.max_steps is not None and args.max_steps < 1:
        raise CliError(f"--max-steps must be >= 1, got {args.max_steps}")
    if args.stop_after is not None and args.stop_after < 1:
        raise CliError(f"--stop-after must be >= 1, got {args.stop_after}")
    if args.threads is not None:
        if args.threads < 1:
            raise CliError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        raise CliError("--device cuda: torch sees no CUDA device (this torch build or machine has none)")

    last = args.out / "checkpoints" / "last.pt"
    try:
        if args.config is None and args.resume:
            config = TrainConfig.from_dict(load_checkpoint(last).config)
        else:
            config = load_config(args.config or "default")
    except (FileNotFoundError, ValueError, CheckpointError) as exc:
        raise CliError(str(exc)) from None
    try:
        config = config.with_overrides(steps=args.max_steps, seed=args.seed)
    except ValueError as exc:
        raise CliError(str(exc)) from None

    dataset = _load(args.data, "--data")
    try:
        classes = ClassInfo.from_manifest(dataset.manifest)
        classes.table()  # symmetries and Lambda must parse before hours of training
    except ValueError as exc:
        raise CliError(f"--data {args.data}: {exc}") from None
    if config.data.roi == "bin":
        config = _resolve_bin_roi(config, dataset, args.data, "--data")
    source = ShardSource(dataset, cache=config.data.cache_scenes)
    val_source = None
    if args.val_data is not None:
        val_ds = _load(args.val_data, "--val-data")
        if config.data.roi is not None:
            # Validation on a differently framed bin would measure another task than the one trained.
            _check_same_roi(config, val_ds, args.val_data)
        try:
            val_classes = ClassInfo.from_manifest(val_ds.manifest)
        except ValueError as exc:
            raise CliError(f"--val-data {args.val_data}: {exc}") from None
        if val_classes.names != classes.names:
            raise CliError(
                f"--val-data has classes {list(val_classes.names)}, the training data {list(classes.names)}"
            )
        val_source = ShardSource(val_ds, cache=config.data.cache_scenes)
    elif config.data.val_fraction > 0 and len(source) >= 2:
        n_val = max(1, round(config.data.val_fraction * len(source)))
        n_train = len(source) - n_val
        val_source = source.subset(range(n_train, len(source)))
        source = source.subset(range(n_train))
    if len(source) == 0:
        raise CliError(f"--data {args.data}: the dataset has no scenes")

    def log(msg: str) -> None:
        print(msg, file=sys.stderr)

    try:
        result = train(
            config,
            source,
            classes,
            args.out,
            val_source=val_source,
            device=args.device,
            resume=args.resume,
            progress=not args.no_progress,
            log=log,
            stop_after=args.stop_after,
            init_from=args.init,
            init_sampler_from=args.init_sampler,
        )
    except (FileExistsError, FileNotFoundError, CheckpointError, FloatingPointError, TrainError) as exc:
        raise CliError(str(exc)) from None
    summary = result.to_dict()
    summary.update(config_hash=config.hash(), config_name=config.name, classes=list(classes.names))
    if args.json:
        print(json.dumps(_finite(summary), indent=1, sort_keys=True))
    else:
        print(
            f"trained {result.steps} steps in {result.wall_time_s:.0f} s ({result.s_per_step:.2f} s/step); "
            f"loss {result.first_train_loss:.4f} -> {result.final_train_loss:.4f}; "
            f"checkpoints in {args.out / 'checkpoints'}"
        )
    return 0


def _finite(value: Any) -> Any:
    # JSON has no NaN: report missing numbers as null.
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value
