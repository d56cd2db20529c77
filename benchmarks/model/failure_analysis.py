"""Where the shipped model's poses fail: ``python benchmarks/model/failure_analysis.py [--scenes 10]``.

For every visible ground-truth instance (occlusion <= 0.5) of the first ``--scenes`` bins of a dataset:
how far the nearest network detection of its class is (before the pose search; < 0.15, < 0.3, >= 0.3
diameters) and whether the final pipeline found it (pose within 0.1 diameter, the Siléane criterion).
Also the final scores of correct and wrong detections (10th / 50th / 90th percentiles), which request score
thresholds act on.
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path

import numpy as np

from slprnet.evaluation.detectors import default_model_path, load_estimator
from slprnet.evaluation.runner import MAX_OCCLUSION, THRESHOLD_FACTOR, objects_of_dataset
from slprnet.geometry.pose_distance import pose_distance_matrix
from slprnet.pipeline.types import EstimateOptions
from slprnet.scenes.shard import load_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=default_model_path())
    parser.add_argument("--data", type=Path, default=Path("data/test_single"))
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    est = load_estimator(args.model, threads=args.threads)
    ds = load_dataset(args.data)
    objs = objects_of_dataset(ds)
    table: collections.Counter[str] = collections.Counter()
    scores: dict[str, list[float]] = {"correct": [], "wrong": []}
    for i in range(min(args.scenes, len(ds))):
        sc = ds[i]
        net = est.estimate_depth(sc.depth, sc.camera, sc.depth_scale, EstimateOptions(icp=False)).instances
        final = est.estimate_depth(sc.depth, sc.camera, sc.depth_scale).instances
        for j in range(sc.num_instances):
            if sc.inst_occlusion[j] > MAX_OCCLUSION:
                continue
            name = ds.object_names[sc.inst_class[j] - 1]
            o = objs[name]
            near = [np.linalg.norm(k.t - sc.inst_t[j]) / o.diameter_m for k in net if k.class_name == name]
            mine = [k for k in final if k.class_name == name]
            found = bool(mine) and bool(
                pose_distance_matrix(
                    np.stack([k.R for k in mine]),
                    np.stack([k.t for k in mine]),
                    sc.inst_R[j : j + 1],
                    sc.inst_t[j : j + 1],
                    o.Lambda,
                    o.symmetry,
                ).min()
                < THRESHOLD_FACTOR * o.diameter_m
            )
            d = min(near, default=np.inf)
            band = "network < 0.15 d" if d < 0.15 else "network < 0.3 d" if d < 0.3 else "network >= 0.3 d"
            table[f"{band} | {'found' if found else 'missed'}"] += 1
        for k in final:
            o = objs[k.class_name]
            sel = [
                j for j in range(sc.num_instances) if ds.object_names[sc.inst_class[j] - 1] == k.class_name
            ]
            ok = bool(sel) and bool(
                pose_distance_matrix(
                    k.R[None], k.t[None], sc.inst_R[sel], sc.inst_t[sel], o.Lambda, o.symmetry
                ).min()
                < THRESHOLD_FACTOR * o.diameter_m
            )
            scores["correct" if ok else "wrong"].append(k.score)
    out = {
        "instances": dict(sorted(table.items())),
        "scores_p10_p50_p90": {
            k: [round(float(x), 3) for x in np.percentile(v, [10, 50, 90])] if v else None
            for k, v in scores.items()
        },
        "detections": {k: len(v) for k, v in scores.items()},
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
