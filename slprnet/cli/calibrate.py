"""``slprnet calibrate``: fit a model's score calibration on held-out bins.

See :mod:`slprnet.pipeline.calibration` for what the calibration is.

The model runs with its calibration off over the given datasets; each detection is matched to the ground
truth by the Siléane protocol (the evaluation's own matching) and each class gets the logistic model from
its score features (:class:`~slprnet.pipeline.types.ScoreFeatures`: the search's fit and the evidence
around the pose) to the share of correct poses. The file is written where ``--out`` says (to ship it with
a model, ``MODEL_DIR/slprnet_calibration.json``); nothing is written when the fit fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
from pathlib import Path
from typing import Any

from slprnet.cli.errors import CliError


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model", type=Path, default=None, help="ONNX model or .pt checkpoint (default: shipped)"
    )
    parser.add_argument(
        "--data",
        type=Path,
        action="append",
        required=True,
        help="held-out scene dataset (repeat for several: e.g. clean and cluttered bins)",
    )
    parser.add_argument("--out", type=Path, required=True, help="calibration file to write (JSON)")
    parser.add_argument("--limit", type=int, default=None, help="the first N scenes of each dataset")
    parser.add_argument("--threads", type=int, default=2, help="inference threads")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    parser.add_argument(
        "--card",
        type=Path,
        default=None,
        help="the model card to record the calibration in (its score_calibration section)",
    )
    parser.add_argument(
        "--features",
        default=None,
        help="comma-separated score features the models take (default: all; 'fit' for a curve of the fit)",
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(handler=run)


def _precision(scores: list[float], correct: list[bool], threshold: float) -> dict[str, Any]:
    kept = [c for s, c in zip(scores, correct, strict=True) if s >= threshold]
    return {"detections": len(kept), "precision": round(sum(kept) / len(kept), 4) if kept else None}


def _progress(bar: Any) -> Any:
    def update(done: int, _total: int) -> None:
        bar.update(done - bar.n)

    return update


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from slprnet.evaluation.detectors import SlprnetDetector, default_model_path, load_estimator
    from slprnet.evaluation.runner import evaluate
    from slprnet.evaluation.scores import THRESHOLDS
    from slprnet.evaluation.sileane_ap import IGNORED, TP
    from slprnet.pipeline.calibration import fit_calibration
    from slprnet.pipeline.types import ScoreFeatures
    from slprnet.scenes.shard import ShardError, load_dataset

    if args.limit is not None and args.limit < 1:
        raise CliError(f"--limit must be at least 1, got {args.limit}")
    use = None if args.features is None else tuple(n.strip() for n in args.features.split(",") if n.strip())
    unknown = [n for n in use or () if n not in ScoreFeatures.names()]
    if unknown or use == ():
        raise CliError(f"--features: unknown {unknown}; the score features are {list(ScoreFeatures.names())}")
    if args.out.exists() and not args.overwrite:
        raise CliError(f"{args.out} exists; pass --overwrite to replace it")
    if not args.out.parent.is_dir():
        raise CliError(f"{args.out.parent} is not a directory")
    try:
        datasets = [load_dataset(path) for path in args.data]
    except (FileNotFoundError, ShardError) as exc:
        raise CliError(str(exc)) from None
    model = args.model or default_model_path()
    try:
        estimator = load_estimator(model, threads=args.threads, calibration=False)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    names = list(estimator.model_info.class_names)
    for path, dataset in zip(args.data, datasets, strict=True):
        if dataset.object_names != names:
            raise CliError(f"{path} holds {dataset.object_names}, the model's classes are {names}")

    detector = SlprnetDetector(estimator)
    classes: list[str] = []
    features: list[ScoreFeatures] = []
    correct: list[bool] = []
    for path, dataset in zip(args.data, datasets, strict=True):
        total = len(dataset) if args.limit is None else min(args.limit, len(dataset))
        with tqdm(total=total, desc=f"calibrate {path.name}", unit="scene", file=sys.stderr) as bar:
            report = evaluate(detector, dataset, limit=args.limit, progress=_progress(bar))
        scored = report["_scored"]
        for name, feats, outcome in zip(scored.classes, scored.features, scored.outcomes, strict=True):
            # A pose of an instance too occluded to count is neither right nor wrong; one the search did
            # not judge has no features (it is never calibrated either).
            if outcome != IGNORED and feats is not None:
                classes.append(name)
                features.append(feats)
                correct.append(outcome == TP)
    try:
        calibration = fit_calibration(
            names,
            classes,
            features,
            correct,
            use=use,
            fitted_on={
                "data": [str(p) for p in args.data],
                "scenes": [len(d) if args.limit is None else min(args.limit, len(d)) for d in datasets],
                "model": str(model),
                "command": "slprnet " + " ".join(shlex.quote(a) for a in sys.argv[1:]),
            },
        )
    except ValueError as exc:
        raise CliError(f"cannot fit a calibration: {exc}") from None
    fits = [f.fit for f in features]
    calibrated = [calibration.score(c, f) for c, f in zip(classes, features, strict=True)]
    at_fit = {f"{t:g}": _precision(fits, correct, t) for t in THRESHOLDS}
    at_calibrated = {f"{t:g}": _precision(calibrated, correct, t) for t in THRESHOLDS}
    summary = {
        "out": str(args.out),
        "detections": len(fits),
        "classes": {
            name: {
                "features": list(c.features),
                "weights": [round(w, 4) for w in c.weights],
                "intercept": round(c.intercept, 4),
                "detections": c.detections,
            }
            for name, c in calibration.classes.items()
        },
        "precision_at_fit": at_fit,
        "precision_at_calibrated": at_calibrated,
    }
    if args.card is not None and not args.card.is_file():
        raise CliError(f"no model card at {args.card}")
    calibration = dataclasses.replace(
        calibration,
        fitted_on={
            **calibration.fitted_on,
            "detections": len(fits),
            "precision_at_fit": at_fit,
            "precision_at_calibrated": at_calibrated,
        },
    )
    calibration.save(args.out)
    if args.card is not None:
        from slprnet.pipeline.calibration import record_in_card

        record_in_card(args.card, args.out)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"calibration of {len(fits)} detections -> {args.out}")
        for t in THRESHOLDS:
            raw, cal = at_fit[f"{t:g}"], at_calibrated[f"{t:g}"]
            print(
                f"  score >= {t:g}: fit {raw['precision']} of {raw['detections']},"
                f" calibrated {cal['precision']} of {cal['detections']}"
            )
    return 0
