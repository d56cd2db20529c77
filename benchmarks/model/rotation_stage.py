"""Rotation error per class of the rotation stage on the first stage's own segments, beside the first
stage's per-instance rotation (the per-point head's, averaged over the instance's votes).

    python benchmarks/model/rotation_stage.py [--model model_export/artifacts/slprnet.onnx]
        [--data data/test_single --data data/test_mixed] [--limit N] [--max-occlusion 0.5]
        [--no-segment-stage] [--grow-segments] [--segment-margin M] [--segment-passes N] [--true-segments]
        [--out benchmarks/out/rotation_stage/report.json]

The served path exactly: each bin goes through the model's :class:`~slprnet.pipeline.estimator.PoseEstimator`
(network, clustering and the segment stage when the model has one, no ICP), each detected instance's
segment through the rotation stage
(:meth:`slprnet.pipeline.search.PoseSearch.hypotheses`). A detection counts when the ground-truth instance
most of its segment's points belong to has the detected class, covers at least half of the segment and is
visible (occlusion at most ``--max-occlusion``). Errors are symmetry-aware
(``slprnet.geometry.symmetry.rotation_error_deg``: the smallest angle over the class's group, the axis angle
for revolution objects). Reported per class: median
and share within 30 degrees of the top-1 hypothesis, share with any hypothesis within 30 degrees, the
same for the first stage's rotation, the median share of the part's stored points its segment holds, the
top-1's share within 30 degrees per band of that share (below 0.7, 0.7-0.9, above 0.9: what a short segment
costs), and how far the first stage's centre lies from the true one (median and 75th percentile, in
diameters: what the segment stage's ball must reach past the part). ``--segment-margin`` cuts the segment
stage's balls with another margin than the one it was exported with (an experiment: the network never saw
such balls); ``--segment-passes`` sets how many times it cuts them (``PostprocessConfig.segment_passes``).
Also reported: the median share of a segment's points that belong to its part (purity). With
``--true-segments`` the stage's top-1 is taken on each matched part's ground-truth points instead (what a
perfect segment would give; the other columns still describe the pipeline's segments).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from slprnet.evaluation.detectors import default_model_path, load_estimator
from slprnet.geometry.symmetry import rotation_error_deg
from slprnet.pipeline.config import PostprocessConfig
from slprnet.pipeline.types import EstimateOptions
from slprnet.scenes.container import dataset_bin_roi
from slprnet.scenes.shard import load_dataset
from slprnet.training.rotation_crops import match_segment


def _summary(errors: list[float]) -> dict[str, float]:
    e = np.asarray(errors, dtype=np.float64)
    if len(e) == 0:
        return {}
    return {"median_deg": float(np.median(e)), "within_30": float(np.mean(e < 30.0))}


_COVERAGE_BANDS = (("below_0.7", 0.0, 0.7), ("0.7_to_0.9", 0.7, 0.9), ("above_0.9", 0.9, np.inf))


def _by_coverage(top1: list[float], coverage: list[float]) -> dict[str, dict[str, float]]:
    """Instances and the top-1's share within 30 degrees per band of segment coverage."""
    err, cov = np.asarray(top1, dtype=np.float64), np.asarray(coverage, dtype=np.float64)
    out = {}
    for name, lo, hi in _COVERAGE_BANDS:
        m = (cov >= lo) & (cov < hi)
        if m.any():
            out[name] = {"instances": int(m.sum()), "within_30": float(np.mean(err[m] < 30.0))}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=default_model_path())
    parser.add_argument("--data", type=Path, action="append", default=None)
    parser.add_argument("--limit", type=int, default=None, help="first N bins of each dataset")
    parser.add_argument("--max-occlusion", type=float, default=0.5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--grow-segments",
        action="store_true",
        help="clusters' segments grown (PostprocessConfig.grow_segments) where there is no segment stage",
    )
    parser.add_argument(
        "--no-segment-stage", action="store_true", help="the clusters' segments, not the segment stage's"
    )
    parser.add_argument(
        "--segment-margin", type=float, default=None, help="the segment stage's ball margin (x diameter)"
    )
    parser.add_argument(
        "--segment-passes",
        type=int,
        default=PostprocessConfig.segment_passes,
        help="balls cut per instance, each around the centre the last mask implies",
    )
    parser.add_argument(
        "--true-segments", action="store_true", help="top-1 on the matched parts' ground-truth points"
    )
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out/rotation_stage/report.json"))
    args = parser.parse_args()
    datasets = args.data or [Path("data/test_single"), Path("data/test_mixed")]
    config = PostprocessConfig(grow_segments=args.grow_segments, segment_passes=args.segment_passes)
    estimator = load_estimator(
        args.model, threads=args.threads, config=config, segment_stage=not args.no_segment_stage
    )
    if estimator.rotation_stage is None:
        raise SystemExit(f"{args.model} has no rotation stage beside it")
    if args.segment_margin is not None:
        stage = estimator.segment_stage
        if stage is None:
            raise SystemExit("--segment-margin needs a model with a segment stage")
        stage.info = dataclasses.replace(stage.info, margin_factor=args.segment_margin)
    names = list(estimator.model_info.class_names)
    rows: dict[str, dict[str, list[float]]] = {
        n: {"top1": [], "any": [], "first": [], "coverage": [], "centre": [], "purity": []} for n in names
    }
    detections = matched = 0
    stage_ms: list[float] = []
    for root in datasets:
        ds = load_dataset(root)
        scene_names = list(ds.object_names)
        roi = dataset_bin_roi(ds.manifest)
        n = len(ds) if args.limit is None else min(args.limit, len(ds))
        for s in range(n):
            a = ds.read_arrays(
                s, ("points", "instance_id", "inst_R", "inst_t", "inst_class", "inst_occlusion")
            )
            pts = a["points"].astype(np.float64)
            result = estimator.estimate(pts.astype(np.float32), EstimateOptions(icp=False, roi=roi))
            start = time.perf_counter()
            hyps = estimator.search.hypotheses(result.instances, None)
            stage_ms.append((time.perf_counter() - start) * 1000.0)
            tree = cKDTree(pts)
            for inst, per_class in zip(result.instances, hyps, strict=True):
                detections += 1
                if per_class is None or inst.segment is None:
                    continue
                j, purity = match_segment(inst.segment, tree, a["instance_id"])
                if j < 0 or purity < 0.5 or a["inst_occlusion"][j] > args.max_occlusion:
                    continue
                if scene_names[int(a["inst_class"][j]) - 1] != inst.class_name:
                    continue
                matched += 1
                symmetry = estimator.classes[inst.class_index - 1].symmetry
                truth = a["inst_R"][j]
                errs = [rotation_error_deg(R, truth, symmetry) for R in per_class[inst.class_index]]
                row = rows[inst.class_name]
                row["purity"].append(purity)
                if args.true_segments:
                    own_points = pts[a["instance_id"] == j]
                    (true_hyps,) = estimator.search.hypotheses([inst.replace(segment=own_points)], None)
                    assert true_hyps is not None
                    errs = [rotation_error_deg(R, truth, symmetry) for R in true_hyps[inst.class_index]]
                row["top1"].append(errs[0])
                row["any"].append(min(errs))
                row["first"].append(rotation_error_deg(inst.R, truth, symmetry))
                # The share of the part's stored points the segment holds.
                _, nearest = tree.query(inst.segment)
                own = np.unique(nearest[a["instance_id"][nearest] == j])
                row["coverage"].append(len(own) / max(int(np.sum(a["instance_id"] == j)), 1))
                diameter = estimator.classes[inst.class_index - 1].diameter_m
                row["centre"].append(float(np.linalg.norm(inst.t - a["inst_t"][j])) / diameter)
    report = {
        "model": str(args.model),
        "datasets": [str(d) for d in datasets],
        "limit": args.limit,
        "max_occlusion": args.max_occlusion,
        "hypotheses": estimator.config.hypotheses,
        "grow_segments": estimator.config.grow_segments,
        "segment_stage": estimator.segment_stage is not None,
        "segment_passes": estimator.config.segment_passes,
        "true_segments": args.true_segments,
        "segment_margin": None
        if estimator.segment_stage is None
        else estimator.segment_stage.info.margin_factor,
        "detections": detections,
        "matched_visible": matched,
        "stage_ms_per_bin_median": float(np.median(stage_ms)) if stage_ms else None,
        "classes": {
            name: {
                "instances": len(r["top1"]),
                "stage_top1": _summary(r["top1"]),
                "stage_any_within_30": float(np.mean(np.asarray(r["any"]) < 30.0)) if r["any"] else None,
                "first_stage": _summary(r["first"]),
                "segment_coverage_median": float(np.median(r["coverage"])) if r["coverage"] else None,
                "segment_purity_median": float(np.median(r["purity"])) if r["purity"] else None,
                "stage_top1_by_coverage": _by_coverage(r["top1"], r["coverage"]),
                "centre_error_diameters": {
                    "median": float(np.median(r["centre"])),
                    "p75": float(np.percentile(r["centre"], 75)),
                }
                if r["centre"]
                else None,
            }
            for name, r in rows.items()
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
