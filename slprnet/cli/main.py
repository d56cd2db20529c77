"""Entry point of the ``slprnet`` command.

Each subcommand group lives in its own module exposing ``register(subparsers)``; modules are imported
lazily by name so that ``slprnet objects list`` does not pay for torch or open3d imports.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from slprnet import __version__
from slprnet.cli.errors import CliError

# (subcommand, module, one-line help). The module registers its own parser and handler.
SUBCOMMANDS: list[tuple[str, str, str]] = [
    ("objects", "slprnet.cli.objects", "list, inspect and register catalog objects"),
    ("data", "slprnet.cli.data", "generate, inspect and convert synthetic bin-picking scenes"),
    ("train", "slprnet.cli.train", "train SLPRNet on generated scenes"),
    ("rotation", "slprnet.cli.rotation", "build crops for, train and export the per-instance rotation stage"),
    ("segment", "slprnet.cli.segment", "build balls for, train and export the instance-mask stage"),
    ("eval", "slprnet.cli.evaluate", "evaluate a model or a baseline with the Siléane protocol"),
    ("fit", "slprnet.cli.fit", "one command from your part's mesh to a model folder that serves it"),
    ("calibrate", "slprnet.cli.calibrate", "fit the score calibration of a model on held-out bins"),
    ("export", "slprnet.cli.export", "export a checkpoint to ONNX with the sampler fused in"),
    ("serve", "slprnet.cli.serve", "run the HTTP + gRPC pose service"),
    ("demo", "slprnet.cli.demo", "run the simulated UR5 bin-picking demo"),
    ("bench", "slprnet.cli.bench", "benchmark a running service"),
    ("ros2", "slprnet.cli.ros2", "send a ROS 2 bag's depth frames to a running service, detections to a bag"),
]


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="slprnet", description="SLPRNet bin-picking pose estimation")
    parser.add_argument("--version", action="version", version=f"slprnet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name, help_text in SUBCOMMANDS:
        if only is not None and name != only:
            sub.add_parser(name, help=help_text, add_help=False)
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue  # subcommand not built yet
        module.register(sub.add_parser(name, help=help_text, description=help_text))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(sys.argv[1:] if argv is None else argv)
    first = next((a for a in args_list if not a.startswith("-")), None)
    known = {name for name, _, _ in SUBCOMMANDS}
    parser = build_parser(only=first if first in known else None)
    args = parser.parse_args(args_list)
    handler = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 0 if not args_list else 2
    try:
        return int(handler(args) or 0)
    except CliError as exc:
        print(f"slprnet {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
