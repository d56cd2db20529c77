"""``slprnet demo``: the simulated UR5 bin-picking demo, a client of the pose service.

Without ``--server`` the service is started here (``slprnet serve`` with the shipped model, on free
loopback ports) and stopped at the end; with it, the demo talks to that server. Either way every pose
comes from the service through the SDK.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from slprnet.cli.errors import CliError
from slprnet.demo.robot_model import TOOL_SETS


def _parts(text: str) -> tuple[int, int]:
    try:
        lo, _, hi = text.partition("-")
        bounds = (int(lo), int(hi or lo))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or MIN-MAX parts, got {text!r}") from None
    if not 1 <= bounds[0] <= bounds[1]:
        raise argparse.ArgumentTypeError(f"parts must be 1 <= MIN <= MAX, got {text!r}")
    return bounds


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--server",
        metavar="URL",
        help="pose service to use, http://HOST:PORT or grpc://HOST:PORT (default: start one with the model)",
    )
    parser.add_argument(
        "--model", type=Path, help="ONNX model for the service started here (default: shipped)"
    )
    parser.add_argument(
        "--api-key", default=os.environ.get("SLPRNET_API_KEY"), help="API key ($SLPRNET_API_KEY)"
    )
    parser.add_argument("--picks", type=_positive, default=10, help="most picks to attempt (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bin, the noise and the planner")
    parser.add_argument(
        "--out", type=Path, default=Path("demo_out"), help="output directory (default demo_out)"
    )
    parser.add_argument(
        "--objects", help="comma-separated classes to drop into the bin (default: all the model's classes)"
    )
    parser.add_argument(
        "--parts", type=_parts, default=(8, 10), help="parts dropped, N or MIN-MAX (default 8-10)"
    )
    parser.add_argument(
        "--min-score",
        type=float,
        default=None,
        help="lowest detection score picked (default 0.6, slprnet.demo.episode.DemoConfig.min_score)",
    )
    parser.add_argument(
        "--tool",
        choices=tuple(TOOL_SETS),
        default=None,
        help="the robot's tool: a 16 mm or 10 mm bellows suction cup, the Robotiq 2F-85, or all three on a"
        " tool changer"
        " (default: slprnet.demo.episode.DemoConfig.tool)",
    )
    parser.add_argument("--gui", action="store_true", help="show pybullet's GUI (needs a display)")
    parser.add_argument("--no-pictures", action="store_true", help="skip the episode strip and GIF")
    parser.add_argument("--json", action="store_true", help="print the report as JSON instead of a table")
    parser.set_defaults(handler=_demo)


def _row(entry: dict[str, Any]) -> str:
    t = entry["target"]
    err = entry["pose_error"]
    e_t = "   -  " if err is None else f"{err['translation_mm']:6.1f}"
    e_r = "   -  " if err is None else f"{err['rotation_deg']:6.1f}"
    result = "ok" if entry["success"] else "FAILED"
    return (
        f"{entry['pick']:>4}  {t['class_name']:<12} {t['score']:5.2f}  {e_t} {e_r}  "
        f"{entry['planning_time_s']:6.2f}  {result}"
    )


HEADER = "pick  target       score  err_mm err_deg  plan_s  result"


def _run(args: argparse.Namespace, url: str) -> dict[str, Any]:
    from slprnet_client import PoseClient, PoseServiceError

    from slprnet.demo.episode import DemoConfig, run_episode
    from slprnet.demo.perception import ServicePoses

    objects = None if not args.objects else tuple(o.strip() for o in args.objects.split(",") if o.strip())
    try:
        config = DemoConfig(
            picks=args.picks,
            seed=args.seed,
            objects=objects,
            n_parts=args.parts,
            **({} if args.min_score is None else {"min_score": args.min_score}),
            **({} if args.tool is None else {"tool": args.tool}),
            snapshots=not args.no_pictures,
            gui=args.gui,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    try:
        with PoseClient(url, api_key=args.api_key, timeout=180.0) as client:
            health = client.health()
            if not health.live:
                raise CliError(f"cannot reach the pose service at {url}: {health.detail}")
            try:
                client.wait_ready(timeout=60.0)
                poses = ServicePoses(client)
            except PoseServiceError as exc:
                raise CliError(f"the pose service at {url} is not usable: {exc}") from None
            if not args.json:
                print(
                    f"pose service {url}: model {poses.info.name} {poses.info.version},"
                    f" classes {', '.join(poses.class_names)}"
                )
                print(HEADER)

            def show(entry: dict[str, Any]) -> None:
                if not args.json:
                    print(_row(entry), flush=True)

            try:
                return run_episode(poses, args.out, config, on_pick=show)
            except PoseServiceError as exc:
                raise CliError(f"the pose service failed: {exc}") from None
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _demo(args: argparse.Namespace) -> int:
    if args.server:
        report = _run(args, args.server)
    else:
        from service.settings import shipped_model_path

        model = args.model or shipped_model_path()
        if not Path(model).is_file():
            raise CliError(
                f"no trained model at {model}: pass --model PATH, or --server URL of a running pose service"
            )
        from slprnet.demo.service import local_service

        try:
            with local_service(model, Path(args.out) / "service.log") as service:
                report = _run(args, service.http_url)
        except RuntimeError as exc:
            raise CliError(str(exc).splitlines()[0] + f" (log: {Path(args.out) / 'service.log'})") from None
    if args.json:
        json.dump(report, sys.stdout, indent=1)
        print()
    else:
        print(
            f"{report['parts_delivered']}/{report['parts_in_bin_at_start']} parts delivered"
            f" ({100 * report['clearance']:.0f} % cleared) with the {report['tool']} tool;"
            f" {report['successes']}/{report['picks']} picks succeeded"
            f" ({100 * report['success_rate']:.0f} %); stopped: {report['stop_reason']}"
        )
        for part in report["parts_left"]:
            print(f"  left: {part['class_name']} (body {part['body']}): {part['reason']}")
        print(
            f"report: {Path(args.out) / 'report.json'}; pictures: {Path(args.out) / 'camera_view.png'}, "
            f"{Path(args.out) / 'episode_strip.png'}, {Path(args.out) / 'episode.gif'}"
        )
    return 0
