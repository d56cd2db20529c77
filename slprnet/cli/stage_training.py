"""What ``slprnet rotation train`` and ``slprnet segment train`` share: the run's config (from the
checkpoint when resuming, else ``--config`` or the defaults), progress lines, and the JSON summary."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from slprnet.cli.errors import CliError


def add_training_arguments(parser: argparse.ArgumentParser, data: str, config: str) -> None:
    """The options of a stage's ``train`` subcommand: ``data`` names its files (``crop``), ``config`` its
    config class."""
    parser.add_argument(
        "--train", required=True, type=Path, action="append", help=f"{data} file (repeatable)"
    )
    parser.add_argument("--val", type=Path, default=None, help=f"validation {data} file")
    parser.add_argument("--out", required=True, type=Path, help="run directory")
    parser.add_argument("--config", type=Path, default=None, help=f"JSON of {config} fields")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    parser.add_argument("--minutes", type=float, default=None, help="stop this invocation after M minutes")
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="with --resume: the run's new total of steps (its cosine schedule follows the new total from "
        "the step it is at)",
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def run_stage_training(
    args: argparse.Namespace,
    config_of: Callable[[dict[str, Any] | None], Any],
    load_checkpoint: Callable[[Any], dict[str, Any]],
    train: Callable[[Any, Callable[[dict[str, Any]], None]], dict[str, Any]],
    describe_val: Callable[[dict[str, Any]], str],
) -> int:
    """Train one stage from the parsed ``args`` (``out``, ``config``, ``resume``, ``steps``, ``threads``,
    ``quiet``).

    Args:
        config_of: the stage's config from a JSON dict (None: the defaults).
        load_checkpoint: the stage's checkpoint loader (for a resumed run's config).
        train: runs the training with the config and a progress callback; returns the summary.
        describe_val: one line of a validation record.
    """
    import torch

    from slprnet.training.stage_loop import resumed_config

    torch.set_num_threads(max(1, args.threads))
    if args.steps is not None and not args.resume:
        raise CliError("--steps sets a resumed run's total: it needs --resume")
    try:
        if args.resume:
            config = resumed_config(
                config_of(load_checkpoint(args.out / "checkpoints" / "last.pt")["config"]), args.steps
            )
        elif args.config:
            config = config_of(json.loads(args.config.read_text()))
        else:
            config = config_of(None)
    except (OSError, ValueError) as exc:
        raise CliError(str(exc)) from None

    def log(record: dict[str, Any]) -> None:
        if args.quiet:
            return
        line = f"step {record['step']}/{config.steps} loss {record['loss']:.3f} {record['wall_s']:.0f} s"
        if "val" in record:
            line += " | " + describe_val(record["val"])
        print(line, file=sys.stderr, flush=True)

    try:
        summary = train(config, log)
    except (FileExistsError, FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    print(json.dumps(summary))
    return 0
