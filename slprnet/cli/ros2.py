"""``slprnet ros2``: a rosbag2's depth frames through a running service, the detections into a new bag.

A client of the service like any other, built on the SDK's ROS 2 bridge
(:mod:`slprnet_client.ros2`: sqlite3 and MCAP bags through ``rosbags``, no ROS install). Request options
are the SDK's :class:`~slprnet_client.options.EstimateOptions`, given as ``--option NAME=VALUE`` (the
value as JSON: ``--option max_instances=5 --option classes='["brick"]'``) and checked there.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from slprnet.cli.errors import CliError


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", type=Path, help="input rosbag2 folder (sqlite3 or MCAP storage)")
    parser.add_argument("--depth-topic", required=True, help="sensor_msgs/Image depth topic (16UC1 or 32FC1)")
    parser.add_argument("--camera-info-topic", required=True, help="its sensor_msgs/CameraInfo topic")
    parser.add_argument("--out", type=Path, required=True, help="output bag folder (must not exist)")
    parser.add_argument(
        "--output-topic",
        default="/slprnet/detections",
        help="topic of the vision_msgs/Detection3DArray messages (/slprnet/detections)",
    )
    parser.add_argument(
        "--url", default="http://127.0.0.1:8000", help="the service (http://, https://, grpc://)"
    )
    parser.add_argument("--api-key", default=None, help="API key, when the server requires one")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds per frame (120)")
    parser.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a request option of every frame (the SDK's EstimateOptions field, JSON value)",
    )
    parser.add_argument("--mcap", action="store_true", help="write MCAP storage (default sqlite3)")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(handler=run)


def _options(pairs: list[str]) -> Any:
    from slprnet_client import EstimateOptions

    values: dict[str, Any] = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        if not sep or not name:
            raise CliError(f"--option must be NAME=VALUE, got {pair!r}")
        try:
            values[name.strip()] = json.loads(text)
        except json.JSONDecodeError:
            values[name.strip()] = text  # a bare string, e.g. --option frame_id=camera
    try:
        return EstimateOptions(**values)
    except TypeError as exc:
        raise CliError(f"--option: {exc}") from None
    except ValueError as exc:
        raise CliError(f"--option: {exc}") from None


def run(args: argparse.Namespace) -> int:
    try:
        from slprnet_client import PoseClient, PoseServiceError
        from slprnet_client.ros2 import BagError, run_bag
    except ImportError as exc:
        raise CliError(str(exc)) from None
    options = _options(args.option)
    if args.out.exists():
        raise CliError(f"{args.out} exists; choose a new folder for the output bag")
    if not args.bag.exists():
        raise CliError(f"no bag at {args.bag}")
    try:
        with PoseClient(args.url, api_key=args.api_key, timeout=args.timeout) as client:
            summary = run_bag(
                client,
                args.bag,
                args.out,
                args.depth_topic,
                args.camera_info_topic,
                args.output_topic,
                options,
                mcap=args.mcap,
            )
    except (BagError, FileNotFoundError, FileExistsError) as exc:
        raise CliError(str(exc)) from None
    except PoseServiceError as exc:
        raise CliError(f"the service refused a frame: {exc}") from None
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(
            f"{summary['frames']} frames, {summary['detections']} detections -> {summary['out']}"
            f" ({summary['topic']}); {summary['ms_per_frame_p50']} ms per frame (median)"
        )
    return 0
