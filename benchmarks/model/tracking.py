"""What tracking a static camera's frames gains and costs: ``python benchmarks/model/tracking.py``.

A camera stream (``StreamPoses``, ``SLPRNET_STREAM_TRACKING``) hands each frame the priors the pose search
left for the previous one (:attr:`slprnet.pipeline.types.EstimateOptions.priors`): parts detected where
they were are refined from their earlier pose and kept while the depth test confirms them, instead of
searched again. For each of the first ``--scenes`` bins of ``--data`` the shipped ONNX model answers,
one after the other on the same depth frame (a camera that has not moved, a bin that has not changed):

- ``searched``: the first frame, every part searched (the default request);
- ``tracked``: the next frame with the first frame's priors; ``tracked again``: the one after, with the
  tracked frame's priors (what the third and later frames of a stream cost);
- ``other bin's priors``: the priors of the next bin of the split, as if the camera had moved or the bin
  been swapped: what a stream pays when tracking fails everywhere (every part is then searched);
- ``pick searched`` / ``pick tracked``: a robot's pick request (``max_instances=1, min_score=0.5,
  stop_early``) on the first frame, and on the next one with its priors.

``--track-passes N`` asks every frame that starts from priors (``tracked``, ``tracked again``, ``other
bin's priors``, ``pick tracked``) for N network passes (:attr:`EstimateOptions.passes`), the searched
frames keeping the default.

Prints and writes (``--out``) per setting the Siléane AP over the bins (:func:`slprnet.evaluation.runner.
evaluate`'s protocol), the share of detections tracked, and the median seconds per bin; the pick rows
also the share of bins whose part is in a correct pose (``pick_requests.py``'s test).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pick_requests import correct

from slprnet.evaluation.detectors import default_model_path, load_estimator
from slprnet.evaluation.runner import Detection, evaluate, objects_of_dataset
from slprnet.pipeline.config import IcpConfig, PostprocessConfig
from slprnet.pipeline.types import EstimateOptions, EstimateResult, PosePrior
from slprnet.scenes.shard import Scene, load_dataset

PICK = {"max_instances": 1, "min_score": 0.5, "stop_early": True}


class Replay:
    """The detections a setting made of each bin, for the evaluation runner (which times nothing here:
    the seconds are measured around the estimator calls)."""

    def __init__(self, name: str, per_scene: list[list[Detection]]) -> None:
        self.name = name
        self.per_scene = per_scene
        self._next = 0

    def detect(self, scene: Scene, class_names: Sequence[str]) -> list[Detection]:
        detections = self.per_scene[self._next]
        self._next += 1
        return [d for d in detections if d.class_name in class_names]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=default_model_path())
    parser.add_argument("--data", type=Path, default=Path("data/test_mixed"))
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument(
        "--track-distance-factors",
        default=",".join(str(f) for f in IcpConfig().track_distance_factors),
        help="ICP stages that refine a prior, x diameter, comma-separated (IcpConfig.track_distance_factors; "
        "'0.2,0.1,0.05' are a search candidate's)",
    )
    parser.add_argument(
        "--track-verify-ratio",
        type=float,
        default=PostprocessConfig().track_verify_ratio,
        help="keep a prior unmoved, without ICP, when it scores this fraction of its searched score "
        "(PostprocessConfig.track_verify_ratio; 0: refine every prior)",
    )
    parser.add_argument(
        "--track-passes",
        type=int,
        default=None,
        help="network passes of the frames given priors (EstimateOptions.passes; default: the estimator's)",
    )
    args = parser.parse_args()
    try:
        EstimateOptions(passes=args.track_passes)
    except ValueError as error:
        parser.error(f"--track-passes: {error}")
    try:
        stages = tuple(float(f) for f in args.track_distance_factors.split(","))
        config = PostprocessConfig(
            track_verify_ratio=args.track_verify_ratio, icp=IcpConfig(track_distance_factors=stages)
        )
    except ValueError as error:
        parser.error(f"--track-distance-factors / --track-verify-ratio: {error}")
    dataset = load_dataset(args.data)
    n = min(args.scenes, len(dataset))
    if n < 2:
        parser.error("--scenes must be >= 2 (a bin's priors are tried on the next one)")
    names = dataset.object_names
    objects = objects_of_dataset(dataset)
    estimator = load_estimator(args.model, threads=args.threads, config=config)

    def estimate(
        scene: Scene, priors: list[PosePrior] | None, **options: Any
    ) -> tuple[EstimateResult, float]:
        passes = None if priors is None else args.track_passes
        start = time.perf_counter()
        result = estimator.estimate_depth(
            scene.depth,
            scene.camera,
            scene.depth_scale,
            EstimateOptions(priors=priors, passes=passes, **options),
        )
        return result, time.perf_counter() - start

    settings = ["searched", "tracked", "tracked again", "other bin's priors", "pick searched", "pick tracked"]
    # Per setting and bin: the result and its seconds.
    runs: dict[str, list[tuple[EstimateResult, float]]] = {name: [] for name in settings}
    first = [estimate(dataset[0], None)]
    for index in range(n):
        scene = dataset[index]
        searched = first[index]
        tracked = estimate(scene, searched[0].priors)
        again = estimate(scene, tracked[0].priors)
        following = estimate(dataset[(index + 1) % n], None) if index + 1 < n else first[0]
        first.append(following)
        moved = estimate(scene, following[0].priors)
        pick = estimate(scene, None, **PICK)
        pick_tracked = estimate(scene, pick[0].priors, **PICK)
        for name, run in zip(settings, (searched, tracked, again, moved, pick, pick_tracked), strict=True):
            runs[name].append(run)
        line = ", ".join(f"{name} {runs[name][-1][1]:.1f} s" for name in settings)
        print(f"bin {index + 1}/{n}: {line}", flush=True)

    rows = []
    for name in settings:
        per_bin = runs[name]
        detections = [
            [Detection(i.class_name, i.R, i.t, float(i.score)) for i in result.instances]
            for result, _ in per_bin
        ]
        report = evaluate(Replay(name, detections), dataset, limit=n)
        returned = sum(len(result.instances) for result, _ in per_bin)
        row: dict[str, Any] = {
            "setting": name,
            "mean_ap": report["mean_ap"],
            "ap": {obj: v["ap"] for obj, v in report["objects"].items()},
            "tracked_fraction": round(
                sum(i.tracked for result, _ in per_bin for i in result.instances) / max(returned, 1), 3
            ),
            "median_seconds": round(statistics.median(s for _, s in per_bin), 2),
        }
        if name.startswith("pick"):
            ok = [
                bool(result.instances) and correct(result.instances[0], dataset[b], names, objects)
                for b, (result, _) in enumerate(per_bin)
            ]
            row["part_correct"] = round(sum(ok) / n, 3)
        rows.append(row)
    print(f"{n} bins of {args.data}:")
    for row in rows:
        pick = f"  part correct {row['part_correct']:.3f}" if "part_correct" in row else ""
        print(
            f"  {row['setting']:<20} AP {row['mean_ap']:.3f}  tracked {row['tracked_fraction']:.3f}  "
            f"median {row['median_seconds']:.2f} s/bin{pick}"
        )
    if args.out is not None:
        summary = {
            "data": str(args.data),
            "scenes": n,
            "track_distance_factors": list(stages),
            "track_passes": args.track_passes,
            "track_verify_ratio": args.track_verify_ratio,
            "rows": rows,
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
