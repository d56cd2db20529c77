"""``slprnet eval``: score a model or a baseline on a scene dataset with the Siléane protocol."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from slprnet.cli.errors import CliError

if TYPE_CHECKING:
    from slprnet.evaluation.runner import Detector


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model", type=Path, default=None, help="ONNX model or .pt checkpoint (default: shipped)"
    )
    parser.add_argument("--data", type=Path, required=True, help="scene dataset directory")
    parser.add_argument("--out", type=Path, required=True, help="report directory")
    parser.add_argument("--method", choices=["slprnet", "ppf", "fpfh"], default="slprnet")
    parser.add_argument("--no-icp", action="store_true", help="report the network's poses without ICP")
    parser.add_argument(
        "--search-starts",
        type=int,
        default=None,
        help="start rotations of the pose search per instance (0: refine the network's pose only; "
        "default: the pipeline's)",
    )
    parser.add_argument(
        "--no-rotation-stage",
        action="store_true",
        help="ignore the model's rotation stage: search every part from the uniform starts",
    )
    parser.add_argument(
        "--no-segment-stage",
        action="store_true",
        help="ignore the model's segment stage: the rotation stage sees the first stage's clusters",
    )
    parser.add_argument(
        "--no-calibration",
        action="store_true",
        help="ignore the model's score calibration: scores are the pose search's fits",
    )
    parser.add_argument(
        "--fallback-score",
        type=float,
        default=None,
        help="with the rotation stage, search a part from the uniform starts too when its best pose "
        "from the hypotheses scores below this (0: never; default: the pipeline's)",
    )
    parser.add_argument(
        "--passes",
        type=int,
        default=None,
        help="resamplings of each cloud the network votes on (default: the pipeline's)",
    )
    parser.add_argument(
        "--sampler",
        choices=["learned", "fps", "rs", "gs"],
        default=None,
        help="feed a checkpoint's pose network from this sampler (rs: random; default: the model's own)",
    )
    parser.add_argument(
        "--points", type=int, default=None, help="K, the points the sampler keeps (default: the model's)"
    )
    parser.add_argument(
        "--known-classes",
        action="store_true",
        help="pass each scene's part classes (its ground-truth instances' classes, as a bin manifest "
        "lists them) as the class filter; in single-class bins, the Siléane one-object setting",
    )
    parser.add_argument("--limit", type=int, default=None, help="evaluate only the first N scenes")
    parser.add_argument("--threads", type=int, default=2, help="inference threads")
    parser.add_argument(
        "--export-sileane",
        action="store_true",
        help="also write REPORT/sileane/ (gt + results, Siléane layout)",
    )
    parser.add_argument("--no-plots", action="store_true", help="skip the precision-recall PNG")
    parser.add_argument(
        "--overlays",
        type=int,
        default=3,
        help="pictures of the first N bins' answers (REPORT/overlays/, each detection over the depth; 3)",
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.set_defaults(handler=run)


def _detector(args: argparse.Namespace) -> tuple[Detector, str | None]:
    if args.method == "slprnet":
        from slprnet.evaluation.detectors import SlprnetDetector, default_model_path, load_estimator
        from slprnet.pipeline.config import IcpConfig, PostprocessConfig

        model = args.model or default_model_path()
        config = None
        if args.search_starts is not None or args.passes is not None or args.fallback_score is not None:
            if args.search_starts is not None and args.search_starts < 0:
                raise CliError(f"--search-starts must be >= 0, got {args.search_starts}")
            if args.passes is not None and args.passes < 1:
                raise CliError(f"--passes must be >= 1, got {args.passes}")
            if args.fallback_score is not None and not 0.0 <= args.fallback_score <= 1.0:
                raise CliError(f"--fallback-score must lie in [0, 1], got {args.fallback_score}")
            defaults = PostprocessConfig()
            config = PostprocessConfig(
                passes=defaults.passes if args.passes is None else args.passes,
                fallback_score=defaults.fallback_score
                if args.fallback_score is None
                else args.fallback_score,
                icp=IcpConfig(
                    search_starts=defaults.icp.search_starts
                    if args.search_starts is None
                    else args.search_starts
                ),
            )
        if args.points is not None and args.points < 1:
            raise CliError(f"--points must be >= 1, got {args.points}")
        sampler = {"rs": "random"}.get(args.sampler, args.sampler)
        try:
            estimator = load_estimator(
                model,
                threads=args.threads,
                config=config,
                sampler=sampler,
                num_samples=args.points,
                rotation_stage=not args.no_rotation_stage,
                calibration=not args.no_calibration,
                segment_stage=not args.no_segment_stage,
            )
        except (FileNotFoundError, ValueError) as exc:
            raise CliError(str(exc)) from None
        return SlprnetDetector(estimator, icp=not args.no_icp, known_classes=args.known_classes), str(model)
    if args.known_classes:
        raise CliError(f"--known-classes applies to --method slprnet, not {args.method}")
    from slprnet.evaluation import baselines

    return baselines.make_detector(args.method, icp=not args.no_icp), None


def _write_overlays(dataset: Any, per_scene: list[Any], out: Path) -> None:
    """Each of the first bins' detections drawn over its depth (:mod:`slprnet.visualize.overlay`)."""
    from slprnet.visualize.overlay import OverlayItem, render_overlay

    names = dataset.object_names
    meshes = {name: dataset.object_mesh(name) for name in names}
    diameters = {name: float(dataset.object_info(name)["diameter_m"]) for name in names}
    out.mkdir(parents=True, exist_ok=True)
    for index, detections in enumerate(per_scene):
        scene = dataset[index]
        items = [
            OverlayItem(d.class_name, names.index(d.class_name) + 1, d.R, d.t, d.score) for d in detections
        ]
        image = render_overlay(
            scene.depth_m(),
            scene.camera,
            items,
            meshes,
            diameters,
            title=f"{scene.name or index}: {len(items)}",
        )
        image.save(out / f"scene_{index:06d}.png")  # type: ignore[attr-defined]


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from slprnet.evaluation.report import write_report
    from slprnet.evaluation.runner import evaluate
    from slprnet.scenes.shard import ShardError, load_dataset

    if args.limit is not None and args.limit < 1:
        raise CliError(f"--limit must be at least 1, got {args.limit}")
    if args.overlays < 0:
        raise CliError(f"--overlays must be >= 0, got {args.overlays}")
    try:
        dataset = load_dataset(args.data)
    except (FileNotFoundError, ShardError) as exc:
        raise CliError(str(exc)) from None
    detector, model = _detector(args)
    total = len(dataset) if args.limit is None else min(args.limit, len(dataset))
    bar = tqdm(total=total, desc=f"eval {detector.name}", unit="scene", file=sys.stderr)

    def progress(done: int, _total: int) -> None:
        bar.update(done - bar.n)

    report = evaluate(detector, dataset, limit=args.limit, progress=progress)
    bar.close()
    describe = getattr(detector, "describe", None)
    if callable(describe):
        report["method_params"] = describe()
    if args.export_sileane:
        from slprnet.evaluation.sileane_export import export_results

        export_results(args.out, dataset, report["_detections"])
    report["dataset"] = str(args.data)
    report["model"] = model
    report["command"] = "slprnet " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    path = write_report(report, args.out, plots=not args.no_plots)
    if args.overlays > 0:
        _write_overlays(dataset, report["_detections"][: args.overlays], args.out / "overlays")
    public = {k: v for k, v in report.items() if not k.startswith("_")}
    if args.json:
        print(json.dumps(public, indent=2))
    else:
        print(f"mean AP {report['mean_ap']:.3f} over {report['scenes']} scenes -> {path}")
        for name, o in report["objects"].items():
            print(f"  {name:12s} AP {o['ap']:.3f}  instances {o['instances']}")
    return 0
