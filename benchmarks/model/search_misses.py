"""Why the pose search misses parts: ``python benchmarks/model/search_misses.py [--scenes 10]``.

For every visible instance (occlusion <= 0.5) of the first ``--scenes`` bins that the shipped model does not
find (no detection of its class within the Siléane threshold), the depth test (``slprnet.pipeline.
depth_test.depth_support``, the score the search ranks by) of the true pose is compared with that of the
nearest detection of its class within half a diameter:

- ``search did not reach the true pose``: the true pose scores higher — more or better search would find it;
- ``ranking prefers a wrong pose``: the detection scores at least as high — the score is at fault;
- ``no detection nearby``: nothing of its class within half a diameter, split by whether the network's
  own instances (the clusters the search starts from, ``icp`` off) had one there:
  ``network placed it, search lost it`` or ``network missed it``.

Every outcome is also counted per class (``per_class``), and for the wrong poses next to a missed
instance the median centre error and rotation error (symmetry-aware) are reported.

Writes ``--out`` (default ``benchmarks/out/model/search_misses_<split>_<scenes>.json``, ignored by git).
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path

import numpy as np

from slprnet.evaluation.detectors import default_model_path, load_estimator
from slprnet.evaluation.runner import MAX_OCCLUSION, THRESHOLD_FACTOR, objects_of_dataset
from slprnet.geometry.camera import depth_to_points
from slprnet.geometry.pose_distance import pose_distance_matrix
from slprnet.geometry.symmetry import rotation_error_deg
from slprnet.pipeline.depth_test import RayIndex, depth_support
from slprnet.pipeline.estimator import EstimateOptions
from slprnet.pipeline.refine import SceneCloud
from slprnet.scenes.shard import load_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=default_model_path())
    parser.add_argument("--data", type=Path, default=Path("data/test_single"))
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    est = load_estimator(args.model, threads=args.threads)
    icp = est.config.icp
    ds = load_dataset(args.data)
    objs = objects_of_dataset(ds)

    def depth_score(scene: SceneCloud, R: np.ndarray, t: np.ndarray, name: str) -> float:
        d = objs[name].diameter_m
        surface = est.surfaces.get(est.objects[name])
        rays = RayIndex(scene.crop(t, icp.search_crop_factor * d))
        visible = surface.points[surface.visible(R, t, icp.facing_cos)]
        tolerance = max(icp.depth_tolerance_factor * d, icp.min_distance_m)
        support = depth_support(rays, visible @ R.T + t, tolerance)
        return support.score(icp.violation_weight, len(surface.points))

    table: collections.Counter[str] = collections.Counter()
    per_class: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
    wrong: dict[str, list[tuple[float, float]]] = collections.defaultdict(list)

    def count(name: str, outcome: str) -> None:
        table[outcome] += 1
        per_class[name][outcome] += 1

    for i in range(min(args.scenes, len(ds))):
        sc = ds[i]
        found = est.estimate_depth(sc.depth, sc.camera, sc.depth_scale).instances
        placed = est.estimate_depth(
            sc.depth, sc.camera, sc.depth_scale, EstimateOptions(icp=False, min_score=0.0)
        ).instances
        scene = SceneCloud(depth_to_points(sc.depth, sc.camera, sc.depth_scale))
        for j in range(sc.num_instances):
            if sc.inst_occlusion[j] > MAX_OCCLUSION:
                continue
            name = ds.object_names[sc.inst_class[j] - 1]
            o = objs[name]
            mine = [k for k in found if k.class_name == name]
            if mine:
                dist = pose_distance_matrix(
                    np.stack([k.R for k in mine]),
                    np.stack([k.t for k in mine]),
                    sc.inst_R[j : j + 1],
                    sc.inst_t[j : j + 1],
                    o.Lambda,
                    o.symmetry,
                )
                if dist.min() < THRESHOLD_FACTOR * o.diameter_m:
                    count(name, "found")
                    continue
            near = [k for k in mine if np.linalg.norm(k.t - sc.inst_t[j]) < 0.5 * o.diameter_m]
            if not near:
                seeded = any(
                    k.class_name == name and np.linalg.norm(k.t - sc.inst_t[j]) < 0.5 * o.diameter_m
                    for k in placed
                )
                count(name, "network placed it, search lost it" if seeded else "network missed it")
                continue
            k = min(near, key=lambda k: float(np.linalg.norm(k.t - sc.inst_t[j])))
            wrong[name].append(
                (
                    float(np.linalg.norm(k.t - sc.inst_t[j]) / o.diameter_m),
                    rotation_error_deg(k.R, sc.inst_R[j], o.symmetry),
                )
            )
            truth = depth_score(scene, sc.inst_R[j], sc.inst_t[j], name)
            if truth > depth_score(scene, k.R, k.t, name):
                count(name, "search did not reach the true pose")
            else:
                count(name, "ranking prefers a wrong pose")
    report = {
        "command": f"python benchmarks/model/search_misses.py --data {args.data} --scenes {args.scenes}",
        "visible_instances": sum(table.values()),
        "outcomes": dict(table),
        "per_class": {name: dict(c) for name, c in sorted(per_class.items())},
        "wrong_poses_median_centre_error_diameters_rotation_error_deg": {
            name: [round(float(np.median(np.asarray(errs)[:, c])), 3 - 2 * c) for c in (0, 1)]
            for name, errs in sorted(wrong.items())
        },
        "wrong_poses_rotation_error_deg": {
            name: sorted(round(e[1]) for e in errs) for name, errs in sorted(wrong.items())
        },
    }
    out = args.out or Path(f"benchmarks/out/model/search_misses_{args.data.name}_{args.scenes}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
