"""Bin clearing by the UR5 demo over seeded episodes, per tool: ``benchmarks/demo/run_demo_benchmark.py``.

Runs demo episodes (``slprnet.demo.episode.run_episode``) on seeds 0, 1, 2, ... for each tool of
``--tools`` (the 16 mm suction cup, the 2F-85 and the tool changer with both cups and the fingers, in
one run by default) until at least ``--min-picks`` picks were attempted on at least ``--min-seeds``
seeds, then reports per tool the clearance (parts delivered over parts at the start), the success per
attempt, why every part left was not taken, the time per pick split into perception, planning and
motion, the tool changes, the pose errors and every failed pick with what the simulation saw (the tool
on the part? lifted? the seal lost?).
``--also-simulated-poses`` runs the same seeds with the simulation's poses after the service's: the robot
stack's own ceiling, in the same run.

Pose sources:

- default: the pose service with the shipped model (started here), or ``--server URL``: the real
  demo, every pose estimated from the depth frame;
- ``--stream``: the same over one gRPC ``StreamPoses`` call per episode, so that the service tracks the
  parts from one capture to the next (only what moved or appeared after a pick is searched again);
- ``--robot-stack-only``: the simulation's own poses. This measures grasping, planning and execution
  alone (no perception) and is labelled so in every output; it never stands in for the real number.

Output: ``OUT/summary.json`` and ``OUT/summary.md`` (every tool and pose source), one episode directory
per tool, pose source and seed (``--out``, default ``benchmarks/out/demo``, ignored by git).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[2]


def summarize(reports: list[dict[str, Any]], mode: str) -> dict[str, Any]:
    from slprnet.demo.episode_report import time_per_pick

    picks = sum(r["picks"] for r in reports)
    successes = sum(r["successes"] for r in reports)
    failures = []
    for r in reports:
        for d in r["picks_detail"]:
            if not d["success"]:
                grip = d.get("grip", {})
                failures.append(
                    {
                        "seed": r["seed"],
                        "pick": d["pick"],
                        "class_name": d["target"]["class_name"],
                        "pose_error": d["pose_error"],
                        "gripped_target": d["gripped_target"],
                        "part_lifted": d["part_lifted"],
                        "grip": {
                            k: v for k, v in grip.items() if k in ("reason", "seal_lost", "finger_stall")
                        },
                        "grasp": d["grasp"],
                    }
                )
    errors = [d["pose_error"] for r in reports for d in r["picks_detail"] if d["pose_error"]]
    at_start = sum(r["parts_in_bin_at_start"] for r in reports)
    delivered = sum(r["parts_delivered"] for r in reports)
    left: dict[str, int] = {}
    for r in reports:
        for part in r.get("parts_left", []):
            key = part["reason"].split(" (")[0]
            if key.startswith("detected at score"):
                key = "detected below the score picked"
            left[key] = left.get(key, 0) + 1
    details = [d for r in reports for d in r["picks_detail"]]
    return {
        "mode": mode,
        "tool": reports[0]["tool"] if reports else None,
        "episodes": len(reports),
        "seeds": [r["seed"] for r in reports],
        "parts_at_start": at_start,
        "delivered": delivered,
        "in_tote_unpicked": sum(r["parts_in_tote_unpicked"] for r in reports),
        "clearance": round(delivered / at_start, 4) if at_start else 0.0,
        "picks": picks,
        "successes": successes,
        "success_rate": round(successes / picks, 4) if picks else 0.0,
        "parts_left_by_reason": dict(sorted(left.items(), key=lambda kv: -kv[1])),
        "recoveries": {k: sum(r["recoveries"][k] for r in reports) for k in ("captures_again", "stirs")},
        "tool_changes": sum(r.get("tool_changes", 0) for r in reports),
        "picks_per_tool": {
            t: sum(r.get("picks_per_tool", {}).get(t, 0) for r in reports)
            for t in sorted({t for r in reports for t in r.get("picks_per_tool", {})})
        },
        "stop_reasons": [r["stop_reason"][:200] for r in reports],
        "pose_errors_of_picked_targets": {
            "n": len(errors),
            "correct_fraction": round(sum(e["correct"] for e in errors) / len(errors), 4) if errors else None,
            "median_translation_mm": _median([e["translation_mm"] for e in errors]),
            "median_rotation_deg": _median([e["rotation_deg"] for e in errors]),
        },
        "failures": failures,
        "time_per_pick_s": time_per_pick(details),
        "episode_wall_s": _median([r["wall_time_s"] for r in reports]),
        "detections_tracked_fraction": _fraction(
            sum(d.get("detections_tracked", 0) for d in details), sum(d.get("detections", 0) for d in details)
        ),
    }


def _fraction(part: int, whole: int) -> float | None:
    return round(part / whole, 4) if whole else None


def _median(values: list[float]) -> float | None:
    import numpy as np

    return None if not values else round(float(np.median(values)), 3)


def markdown(summaries: list[dict[str, Any]]) -> str:
    lines = [
        "# UR5 demo: bin clearing per tool",
        "",
        "| tool | poses | episodes | parts at start | delivered | clearance | attempts"
        " | success per attempt | perception s | planning s | motion s (sim) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        t = s["time_per_pick_s"]
        lines.append(
            f"| {s['tool']} | {s['mode'].split(':')[0]} | {s['episodes']} | {s['parts_at_start']} |"
            f" {s['delivered']} | **{100 * s['clearance']:.0f} %** | {s['picks']} |"
            f" {100 * s['success_rate']:.0f} % | {t['perception']} | {t['planning']}"
            f" | {t['motion_simulated']} |"
        )
    for s in summaries:
        lines += ["", f"## {s['tool']}, {s['mode']}", "", "Parts left, by reason:", ""]
        lines += [f"- {n} x {reason}" for reason, n in s["parts_left_by_reason"].items()] or ["- none"]
        if s["in_tote_unpicked"]:
            lines += ["", f"Parts in the tote without a pick (not counted): {s['in_tote_unpicked']}"]
        lines += ["", "| seed | pick | class | tool on part | lifted | grip | pose error (mm / deg) |"]
        lines += ["|---|---|---|---|---|---|---|"]
        for f in s["failures"]:
            e = f["pose_error"]
            err = "unmatched" if e is None else f"{e['translation_mm']} / {e['rotation_deg']}"
            lines.append(
                f"| {f['seed']} | {f['pick']} | {f['class_name']} | {f['gripped_target']}"
                f" | {f['part_lifted']} | {json.dumps(f['grip'])[:90]} | {err} |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--server", help="pose service URL (default: start one with --model)")
    parser.add_argument(
        "--model", type=Path, help="ONNX model for the service started here (default: shipped)"
    )
    parser.add_argument(
        "--tools",
        default="suction,2f85,changer",
        help="comma-separated tools of slprnet.demo.robot_model.TOOL_SETS (default suction,2f85,changer)",
    )
    parser.add_argument(
        "--robot-stack-only", action="store_true", help="simulation poses only, no perception"
    )
    parser.add_argument(
        "--also-simulated-poses",
        action="store_true",
        help="after the service's episodes, the same seeds with the simulation's poses (the ceiling)",
    )
    parser.add_argument(
        "--stream", action="store_true", help="one gRPC stream per episode: the service tracks the parts"
    )
    parser.add_argument("--min-picks", type=int, default=0)
    parser.add_argument("--min-seeds", type=int, default=10)
    parser.add_argument("--max-seeds", type=int, default=10)
    parser.add_argument("--picks-per-episode", type=int, default=20, help="attempts allowed per episode")
    parser.add_argument("--parts", default="10", help="parts per bin, N or MIN-MAX")
    parser.add_argument(
        "--objects",
        default="bunny,candlestick,gear,brick,bracket",
        help="comma-separated classes (default: the five shipped)",
    )
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out" / "demo")
    parser.add_argument(
        "--picker",
        default="{}",
        help="PickerConfig fields to change, JSON: grasp settings side by side",
    )
    args = parser.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    from slprnet.demo.episode import DemoConfig, run_episode
    from slprnet.demo.perception import ServicePoses, SimulatedPoses
    from slprnet.demo.pick_types import PickerConfig
    from slprnet.demo.robot_model import TOOL_SETS

    try:
        changes = json.loads(args.picker)
        picker = PickerConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in changes.items()})
    except (json.JSONDecodeError, TypeError, AttributeError) as exc:
        parser.error(f"--picker: expected a JSON object of PickerConfig fields ({exc})")
    tools = [t.strip() for t in args.tools.split(",") if t.strip()]
    if not tools or any(t not in TOOL_SETS for t in tools):
        parser.error(f"--tools: expected some of {', '.join(TOOL_SETS)}, got {args.tools!r}")
    lo, _, hi = args.parts.partition("-")
    n_parts = (int(lo), int(hi or lo))
    objects = tuple(o.strip() for o in args.objects.split(",") if o.strip())
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    summaries: list[dict[str, Any]] = []

    def episodes(poses: Any, tool: str, label: str) -> None:
        reports: list[dict[str, Any]] = []
        folder = out / f"{tool}_{label}"
        for seed in range(args.max_seeds):
            if sum(r["picks"] for r in reports) >= args.min_picks and len(reports) >= args.min_seeds:
                break
            start = time.perf_counter()
            config = DemoConfig(
                picks=args.picks_per_episode, seed=seed, objects=objects, n_parts=n_parts, tool=tool
            )
            report = run_episode(poses, folder / f"seed_{seed:02d}", config, picker_config=picker)
            reports.append(report)
            print(
                f"{tool} {label} seed {seed}: {report['parts_delivered']}/{report['parts_in_bin_at_start']}"
                f" delivered, {report['successes']}/{report['picks']} picks ok,"
                f" {time.perf_counter() - start:.0f} s; stopped: {report['stop_reason'][:100]}",
                flush=True,
            )
        # An earlier run into the same folder may have run more episodes than this one: its extra
        # seed_NN reports would sit beside this run's as if they were part of it.
        ran = {f"seed_{seed:02d}" for seed in range(len(reports))}
        for path in sorted(folder.glob("seed_[0-9][0-9]")):
            if path.name not in ran:
                shutil.rmtree(path)
        summaries.append(summarize(reports, poses.mode))
        (out / "summary.json").write_text(json.dumps(summaries, indent=1) + "\n")
        (out / "summary.md").write_text(markdown(summaries))

    def simulated() -> None:
        for tool in tools:
            episodes(SimulatedPoses(objects), tool, "simulated")

    if args.robot_stack_only:
        simulated()
    else:
        from slprnet_client import PoseClient

        def served(url: str) -> None:
            with PoseClient(url, timeout=120) as client:
                poses = ServicePoses(client, stream=args.stream)
                for tool in tools:
                    episodes(poses, tool, "service")

        if args.server:
            served(args.server)
        else:
            from service.settings import shipped_model_path
            from slprnet.demo.service import local_service

            model = args.model or shipped_model_path()
            if not Path(model).is_file():
                print(f"no trained model at {model}: the perception benchmark waits for it", file=sys.stderr)
                return 2
            with local_service(model, out / "service.log") as service:
                served(service.grpc_url if args.stream else service.http_url)
        if args.also_simulated_poses:
            simulated()
    print(markdown(summaries))
    return 0


if __name__ == "__main__":
    sys.exit(main())
