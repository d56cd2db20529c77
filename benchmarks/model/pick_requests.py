"""What a robot's pick request gets and costs: ``python benchmarks/model/pick_requests.py``.

A bin-picking cell asks for the next few parts to pick, not for every part of the frame. For each of the
first ``--scenes`` bins of ``--data`` (default the mixed hard split) the shipped ONNX model answers, side
by side on the same frame:

- ``full``: every instance searched (the default request); its best ``k`` by score are what a request with
  ``max_instances=k`` gets;
- ``stop_early k``: ``max_instances=k, min_score=--min-score, stop_early=True``
  (:attr:`slprnet.pipeline.types.EstimateOptions.stop_early`), one run per ``k`` of ``--k``.

A returned part counts as correct when its pose is within the Siléane threshold (0.1 diameters of pose
distance, symmetry-aware) of a ground-truth part of its class, however occluded that part is: a correct
pose is one a robot can pick. Prints and writes (``--out``) per setting: the share of the bins whose first
part is correct, the share of all returned parts that are correct, parts returned per bin, and the median
seconds per bin.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from slprnet.evaluation.detectors import default_model_path, load_estimator
from slprnet.evaluation.runner import THRESHOLD_FACTOR, objects_of_dataset
from slprnet.geometry.pose_distance import pose_distance_matrix
from slprnet.pipeline.config import PostprocessConfig
from slprnet.pipeline.types import EstimateOptions, Instance
from slprnet.scenes.shard import Scene, load_dataset


def correct(inst: Instance, scene: Scene, names: list[str], objects: dict[str, Any]) -> bool:
    """Whether the instance's pose is within the Siléane threshold of a ground-truth part of its class."""
    sel = scene.inst_class == names.index(inst.class_name) + 1
    if not np.any(sel):
        return False
    obj = objects[inst.class_name]
    dist = pose_distance_matrix(
        inst.R[None], inst.t[None], scene.inst_R[sel], scene.inst_t[sel], obj.Lambda, obj.symmetry
    )
    return bool(dist.min() < THRESHOLD_FACTOR * obj.diameter_m)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=default_model_path())
    parser.add_argument("--data", type=Path, default=Path("data/test_mixed"))
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--k", type=int, nargs="+", default=[1, 3])
    parser.add_argument("--min-score", type=float, default=0.5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--passes", type=int, default=None, help="network passes per frame (default: the shipped setting)"
    )
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if args.scenes < 1 or any(k < 1 for k in args.k) or not 0.0 <= args.min_score <= 1.0:
        parser.error("--scenes and --k must be >= 1 and --min-score in [0, 1]")
    if args.passes is not None and args.passes < 1:
        parser.error(f"--passes must be >= 1, got {args.passes}")

    dataset = load_dataset(args.data)
    names = dataset.object_names
    objects = objects_of_dataset(dataset)
    config = PostprocessConfig() if args.passes is None else PostprocessConfig(passes=args.passes)
    estimator = load_estimator(args.model, threads=args.threads, config=config)
    settings: dict[str, EstimateOptions] = {"full": EstimateOptions()}
    for k in args.k:
        settings[f"stop_early k={k}"] = EstimateOptions(
            max_instances=k, min_score=args.min_score, stop_early=True
        )
    # Per setting and bin: seconds, and (score, correct) of each returned part, best score first.
    runs: dict[str, list[tuple[float, list[tuple[float, bool]]]]] = {name: [] for name in settings}
    n = min(args.scenes, len(dataset))
    for index in range(n):
        scene = dataset[index]
        for name, options in settings.items():
            start = time.perf_counter()
            result = estimator.estimate_depth(scene.depth, scene.camera, scene.depth_scale, options)
            seconds = time.perf_counter() - start
            parts = [(inst.score, correct(inst, scene, names, objects)) for inst in result.instances]
            runs[name].append((seconds, parts))
        line = ", ".join(f"{name} {runs[name][-1][0]:.1f} s" for name in settings)
        print(f"bin {index + 1}/{n}: {line}", flush=True)

    def summary(name: str, per_bin: list[tuple[float, list[bool]]]) -> dict[str, Any]:
        returned = sum(len(ok) for _, ok in per_bin)
        return {
            "setting": name,
            "first_part_correct": round(sum(bool(ok and ok[0]) for _, ok in per_bin) / len(per_bin), 3),
            "parts_correct": round(sum(sum(ok) for _, ok in per_bin) / max(returned, 1), 3),
            "parts_per_bin": round(returned / len(per_bin), 2),
            "median_seconds": round(statistics.median(s for s, _ in per_bin), 2),
        }

    threshold = args.min_score
    full = runs["full"]
    rows = [summary("full", [(s, [ok for _, ok in parts]) for s, parts in full])]
    for k in args.k:
        # What max_instances=k with the same min_score returns from the full search, at its cost.
        best = [(s, [ok for score, ok in parts if score >= threshold][:k]) for s, parts in full]
        rows.append(summary(f"full, best {k}", best))
        early = [(s, [ok for _, ok in parts]) for s, parts in runs[f"stop_early k={k}"]]
        rows.append(summary(f"stop_early k={k}", early))
    print(f"{n} bins of {args.data}, {config.passes} passes, min_score {threshold} for stop_early:")
    for row in rows:
        print(
            f"  {row['setting']:<18} first part correct {row['first_part_correct']:.3f}  parts correct "
            f"{row['parts_correct']:.3f}  parts/bin {row['parts_per_bin']:5.2f}  "
            f"median {row['median_seconds']:.2f} s/bin"
        )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(
            json.dumps(
                {
                    "data": str(args.data),
                    "scenes": n,
                    "min_score": threshold,
                    "passes": config.passes,
                    "rows": rows,
                },
                indent=2,
            )
            + "\n"
        )


if __name__ == "__main__":
    main()
