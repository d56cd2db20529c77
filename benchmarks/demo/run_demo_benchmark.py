"""Pick success of the UR5 demo over several seeds: ``python benchmarks/demo/run_demo_benchmark.py``.

Runs demo episodes (``slprnet.demo.episode.run_episode``) on seeds 0, 1, 2, ... until at least
``--min-picks`` picks were attempted on at least ``--min-seeds`` seeds, then reports the success rate,
the pose errors and every failed pick with what the simulation saw (fingers closed on the part? lifted?
delivered?). The goal is >= 90 % over >= 30 picks.

Pose sources:

- default: the pose service with the shipped model (started here), or ``--server URL``: the real
  demo, every pose estimated from the depth frame;
- ``--stream``: the same over one gRPC ``StreamPoses`` call per episode, so that the service tracks the
  parts from one capture to the next (only what moved or appeared after a pick is searched again);
- ``--robot-stack-only``: the simulation's own poses. This measures grasping, planning and execution
  alone (no perception) and is labelled so in every output; it never stands in for the real number.

Output: ``OUT/summary.json`` and ``OUT/summary.md``, one episode directory per seed (``--out``, default
``benchmarks/out/demo``, ignored by git).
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
    picks = sum(r["picks"] for r in reports)
    successes = sum(r["successes"] for r in reports)
    failures = []
    for r in reports:
        for d in r["picks_detail"]:
            if not d["success"]:
                failures.append(
                    {
                        "seed": r["seed"],
                        "pick": d["pick"],
                        "class_name": d["target"]["class_name"],
                        "pose_error": d["pose_error"],
                        "fingers_closed_on_part": d["fingers_closed_on_part"],
                        "part_lifted": d["part_lifted"],
                        "grasp": d["grasp"],
                    }
                )
    errors = [d["pose_error"] for r in reports for d in r["picks_detail"] if d["pose_error"]]
    return {
        "mode": mode,
        "episodes": len(reports),
        "seeds": [r["seed"] for r in reports],
        "picks": picks,
        "successes": successes,
        "success_rate": round(successes / picks, 4) if picks else 0.0,
        "parts_dropped": sum(r["parts_dropped"] for r in reports),
        "parts_in_tote": sum(r["parts_in_tote"] for r in reports),
        "stop_reasons": [r["stop_reason"][:200] for r in reports],
        "pose_errors_of_picked_targets": {
            "n": len(errors),
            "correct_fraction": round(sum(e["correct"] for e in errors) / len(errors), 4) if errors else None,
            "median_translation_mm": _median([e["translation_mm"] for e in errors]),
            "median_rotation_deg": _median([e["rotation_deg"] for e in errors]),
        },
        "failures": failures,
        "median_planning_time_s": _median([d["planning_time_s"] for r in reports for d in r["picks_detail"]]),
        "median_perception_latency_s": _median(
            [d["perception_latency_ms"] / 1000.0 for r in reports for d in r["picks_detail"]]
        ),
        "detections_tracked_fraction": _fraction(
            sum(d.get("detections_tracked", 0) for r in reports for d in r["picks_detail"]),
            sum(d.get("detections", 0) for r in reports for d in r["picks_detail"]),
        ),
    }


def _fraction(part: int, whole: int) -> float | None:
    return round(part / whole, 4) if whole else None


def _median(values: list[float]) -> float | None:
    import numpy as np

    return None if not values else round(float(np.median(values)), 3)


def markdown(summary: dict[str, Any]) -> str:
    lines = [
        f"# UR5 demo pick success — {summary['mode']}",
        "",
        f"{summary['successes']} / {summary['picks']} picks succeeded "
        f"(**{100 * summary['success_rate']:.1f} %**) over {summary['episodes']} episodes"
        f" (seeds {summary['seeds']}).",
        "",
        f"Parts dropped {summary['parts_dropped']}, delivered to the tote {summary['parts_in_tote']}. "
        f"Median planning time {summary['median_planning_time_s']} s, median perception latency "
        f"{summary['median_perception_latency_s']} s, detections tracked "
        f"{summary['detections_tracked_fraction']}.",
        "",
        "| seed | pick | class | fingers on part | lifted | pose error (mm / deg) |",
        "|---|---|---|---|---|---|",
    ]
    for f in summary["failures"]:
        e = f["pose_error"]
        err = "unmatched" if e is None else f"{e['translation_mm']} / {e['rotation_deg']}"
        lines.append(
            f"| {f['seed']} | {f['pick']} | {f['class_name']} | {f['fingers_closed_on_part']}"
            f" | {f['part_lifted']} | {err} |"
        )
    lines += ["", "Why episodes stopped:", ""] + [f"- {s}" for s in summary["stop_reasons"]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--server", help="pose service URL (default: start one with --model)")
    parser.add_argument(
        "--model", type=Path, help="ONNX model for the service started here (default: shipped)"
    )
    parser.add_argument("--robot-stack-only", action="store_true", help="simulation poses, no perception")
    parser.add_argument(
        "--stream", action="store_true", help="one gRPC stream per episode: the service tracks the parts"
    )
    parser.add_argument("--min-picks", type=int, default=30)
    parser.add_argument("--min-seeds", type=int, default=3)
    parser.add_argument("--max-seeds", type=int, default=20)
    parser.add_argument("--picks-per-episode", type=int, default=10)
    parser.add_argument("--parts", default="8-10", help="parts per bin, N or MIN-MAX")
    parser.add_argument("--objects", help="comma-separated classes (default: the model's)")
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

    try:
        changes = json.loads(args.picker)
        picker = PickerConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in changes.items()})
    except (json.JSONDecodeError, TypeError, AttributeError) as exc:
        parser.error(f"--picker: expected a JSON object of PickerConfig fields ({exc})")

    lo, _, hi = args.parts.partition("-")
    n_parts = (int(lo), int(hi or lo))
    objects = None if not args.objects else tuple(o.strip() for o in args.objects.split(","))
    out = args.out
    out.mkdir(parents=True, exist_ok=True)

    def episodes(poses: Any) -> list[dict[str, Any]]:
        reports: list[dict[str, Any]] = []
        for seed in range(args.max_seeds):
            if sum(r["picks"] for r in reports) >= args.min_picks and len(reports) >= args.min_seeds:
                break
            start = time.perf_counter()
            config = DemoConfig(picks=args.picks_per_episode, seed=seed, objects=objects, n_parts=n_parts)
            report = run_episode(poses, out / f"seed_{seed:02d}", config, picker_config=picker)
            reports.append(report)
            print(
                f"seed {seed}: {report['successes']}/{report['picks']} picks ok,"
                f" {time.perf_counter() - start:.0f} s;"
                f" stopped: {report['stop_reason'][:120]}",
                flush=True,
            )
        return reports

    if args.robot_stack_only:
        if not objects:
            parser.error("--robot-stack-only needs --objects (there is no model to name the classes)")
        poses = SimulatedPoses(objects)
        reports = episodes(poses)
        mode = poses.mode
    else:
        from slprnet_client import PoseClient

        if args.server:
            with PoseClient(args.server, timeout=120) as client:
                poses = ServicePoses(client, stream=args.stream)
                reports = episodes(poses)
        else:
            from service.settings import shipped_model_path
            from slprnet.demo.service import local_service

            model = args.model or shipped_model_path()
            if not Path(model).is_file():
                print(f"no trained model at {model}: the perception benchmark waits for it", file=sys.stderr)
                return 2
            with (
                local_service(model, out / "service.log") as service,
                PoseClient(service.grpc_url if args.stream else service.http_url, timeout=120) as client,
            ):
                poses = ServicePoses(client, stream=args.stream)
                reports = episodes(poses)
        mode = poses.mode
    # An earlier run into the same folder may have run more episodes than this one: its extra seed_NN
    # reports would sit beside this run's as if they were part of it.
    ran = {f"seed_{seed:02d}" for seed in range(len(reports))}
    earlier = [p for p in out.glob("seed_[0-9][0-9]") if (p / "report.json").is_file()]
    stale = sorted(p for p in earlier if p.name not in ran)
    for path in stale:
        shutil.rmtree(path)
    if stale:
        print(f"removed {[p.name for p in stale]} of an earlier run from {out}", flush=True)
    summary = summarize(reports, mode)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    (out / "summary.md").write_text(markdown(summary))
    print(markdown(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
