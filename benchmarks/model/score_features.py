"""Which score features make a score a robot can threshold: per-detection features and outcomes of the
model (calibration off) on the fitting splits and the test splits, and for each set of features the
calibration fitted on the first, measured on the second.

    python benchmarks/model/score_features.py [--model model_export/artifacts/slprnet.onnx]
        [--fit-data data/val_mixed --fit-data data/cell_val_mixed]
        [--test-data data/cell_test_mixed --test-data data/test_mixed] [--limit N]
        [--out benchmarks/out/score_features]

The detections come from the evaluation itself (``slprnet.evaluation.runner.evaluate`` with the served
pipeline, Siléane matching; ignored outcomes left out) and are kept in ``OUT/detections.json`` (reused when
it exists and was made from the same arguments). Each variant is :func:`~slprnet.pipeline.calibration.
fit_calibration` with its ``use`` (``log_continuation``: the continuation through ``log(1 + c / 0.05)``
before the fit, a saturating form). Reported per test split: precision and detections at calibrated score
>= 0.5 and >= 0.8, and the mean over classes of the area under the ROC curve of the calibrated score (how
well it ranks each class's right poses above its wrong ones; the AP's ranking within a class).

``--time N``: what judging the poses costs, on the first N bins of the first test split: the median time of
one :func:`~slprnet.pipeline.score_features.score_features` call (on the frame's own cloud, after the
estimate) and the share of the estimate's time the frame's calls would take.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.metrics import roc_auc_score

from slprnet.evaluation.detectors import SlprnetDetector, default_model_path, load_estimator
from slprnet.evaluation.runner import evaluate
from slprnet.evaluation.sileane_ap import IGNORED, TP
from slprnet.pipeline.calibration import fit_calibration
from slprnet.pipeline.types import ScoreFeatures
from slprnet.scenes.shard import load_dataset

VARIANTS: dict[str, tuple[str, ...]] = {
    "fit": ("fit",),
    "fit+continuation": ("fit", "continuation"),
    "fit+explained": ("fit", "explained"),
    "fit+rmse": ("fit", "rmse"),
    "all": ScoreFeatures.names(),
    "all, log_continuation": ScoreFeatures.names(),
}


def _collect(model: Path, paths: list[Path], limit: int | None, threads: int) -> list[dict[str, Any]]:
    estimator = load_estimator(model, threads=threads, calibration=False)
    detector = SlprnetDetector(estimator)
    rows: list[dict[str, Any]] = []
    for path in paths:
        report = evaluate(detector, load_dataset(path), limit=limit)
        scored = report["_scored"]
        for name, feats, outcome, on_distractor in zip(
            scored.classes, scored.features, scored.outcomes, scored.on_distractor, strict=True
        ):
            if outcome != IGNORED and feats is not None:
                rows.append(
                    {
                        "split": str(path),
                        "class": name,
                        "correct": outcome == TP,
                        "on_distractor": on_distractor,
                        **dataclasses.asdict(feats),
                    }
                )
        print(f"{path}: {sum(r['split'] == str(path) for r in rows)} detections", flush=True)
    return rows


def _timing(model: Path, path: Path, scenes: int, threads: int) -> dict[str, float]:
    from slprnet.geometry.camera import depth_to_points
    from slprnet.pipeline.refine import SceneCloud
    from slprnet.pipeline.score_features import score_features

    estimator = load_estimator(model, threads=threads)
    dataset = load_dataset(path)
    calls: list[float] = []
    shares: list[float] = []
    for index in range(min(scenes, len(dataset))):
        scene = dataset[index]
        result = estimator.estimate_depth(scene.depth, scene.camera, scene.depth_scale)
        cloud = SceneCloud(depth_to_points(scene.depth, scene.camera, scene.depth_scale))
        _ = cloud.tree  # built once per frame in the search too, not part of the judging
        frame = 0.0
        for inst in result.instances:
            spec = estimator.classes[inst.class_index - 1]
            surface = estimator.surfaces.get(estimator.objects[inst.class_name])
            fit = inst.replace(score=inst.features.fit if inst.features is not None else inst.score)
            start = time.perf_counter()
            score_features(fit, surface, cloud, spec.diameter_m, estimator.config.icp.facing_cos)
            calls.append(time.perf_counter() - start)
            frame += calls[-1]
        shares.append(frame * 1000.0 / result.timing_ms["total"])
    return {
        "median_ms_per_call": round(1000.0 * float(np.median(calls)), 2),
        "calls": len(calls),
        "median_share_of_estimate": round(float(np.median(shares)), 4),
    }


def _features(row: dict[str, Any], log_continuation: bool) -> ScoreFeatures:
    values = {name: float(row[name]) for name in ScoreFeatures.names()}
    if log_continuation:
        values["continuation"] = math.log1p(values["continuation"] / 0.05)
    return ScoreFeatures(**values)


def _measure(rows: list[dict[str, Any]], fit_splits: list[str], test_splits: list[str]) -> dict[str, Any]:
    names = sorted({r["class"] for r in rows})
    fitting = [r for r in rows if r["split"] in fit_splits]
    out: dict[str, Any] = {}
    for variant, use in VARIANTS.items():
        log = "log_continuation" in variant
        cal = fit_calibration(
            names,
            [r["class"] for r in fitting],
            [_features(r, log) for r in fitting],
            [r["correct"] for r in fitting],
            use=use,
        )
        out[variant] = {}
        for split in test_splits:
            test = [r for r in rows if r["split"] == split]
            scores = np.array([cal.score(r["class"], _features(r, log)) for r in test])
            correct = np.array([r["correct"] for r in test])
            classes = np.array([r["class"] for r in test])
            aucs = [
                roc_auc_score(correct[classes == n], scores[classes == n])
                for n in names
                if len(set(correct[classes == n])) == 2
            ]
            entry: dict[str, Any] = {"mean_class_auc": round(float(np.mean(aucs)), 4)}
            for threshold in (0.5, 0.8):
                kept = scores >= threshold
                entry[f"precision_at_{threshold:g}"] = (
                    round(float(correct[kept].mean()), 4) if kept.any() else None
                )
                entry[f"detections_at_{threshold:g}"] = int(kept.sum())
            out[variant][split] = entry
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=default_model_path())
    parser.add_argument("--fit-data", type=Path, action="append", default=None)
    parser.add_argument("--test-data", type=Path, action="append", default=None)
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--time", type=int, default=0, metavar="N", help="time the features on N bins")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out/score_features"))
    args = parser.parse_args()
    fit_data = args.fit_data or [Path("data/val_mixed"), Path("data/cell_val_mixed")]
    test_data = args.test_data or [Path("data/cell_test_mixed"), Path("data/test_mixed")]
    args.out.mkdir(parents=True, exist_ok=True)
    source = {"model": str(args.model), "data": [str(p) for p in fit_data + test_data], "limit": args.limit}
    table = args.out / "detections.json"
    cached = json.loads(table.read_text()) if table.is_file() else None
    if cached is not None and cached.get("source") == source:
        rows = cached["rows"]
    else:
        rows = _collect(args.model, fit_data + test_data, args.limit, args.threads)
        tmp = table.with_suffix(".tmp")
        tmp.write_text(json.dumps({"source": source, "rows": rows}))
        tmp.replace(table)
    report: dict[str, Any] = _measure(rows, [str(p) for p in fit_data], [str(p) for p in test_data])
    timing = _timing(args.model, test_data[0], args.time, args.threads) if args.time > 0 else None
    (args.out / "report.json").write_text(json.dumps({**report, "timing": timing}, indent=2) + "\n")
    for variant, splits in report.items():
        cells = [
            f"{Path(s).name}: p@0.5 {e['precision_at_0.5']} ({e['detections_at_0.5']}),"
            f" p@0.8 {e['precision_at_0.8']} ({e['detections_at_0.8']}), AUC {e['mean_class_auc']}"
            for s, e in splits.items()
        ]
        print(f"{variant:24s} " + " | ".join(cells))
    if timing is not None:
        print(f"score_features: {timing}")


if __name__ == "__main__":
    main()
