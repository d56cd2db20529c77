"""``slprnet data``: generate synthetic bin-picking scenes, inspect datasets, convert to the Siléane layout.

Subcommands:

- ``generate --out DIR --scenes N --objects a,b,...``: physics drop, depth rendering, labels, shards
  (format: :mod:`slprnet.scenes.shard`); ``--preset easy|hard`` for the project's standard splits.
- ``inspect DIR [--json]``: counts, object histogram, occlusion histogram and visibility statistics.
- ``export-sileane DIR --out OUT``: the Siléane folder layout (:mod:`slprnet.scenes.sileane`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from slprnet.cli.errors import CliError


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="data_command", metavar="SUBCOMMAND")

    gen = sub.add_parser(
        "generate",
        help="generate synthetic bin-picking scenes",
        description="Drop parts into a bin (pybullet), render depth from above (Open3D ray casting), label "
        "every point and write a shard dataset. Options left out take the preset's value, or the defaults "
        "shown without a preset.",
    )
    gen.add_argument("--out", required=True, help="output dataset directory (new or empty)")
    gen.add_argument("--scenes", type=int, required=True, help="number of scenes")
    gen.add_argument(
        "--objects", required=True, help="comma-separated catalog object names (class 1, 2, ...)"
    )
    gen.add_argument("--min-objects", type=int, default=None, help="fewest instances per scene (5)")
    gen.add_argument("--max-objects", type=int, default=None, help="most instances per scene (45)")
    gen.add_argument("--seed", type=int, default=0, help="base seed; the split's seed derives from it (0)")
    gen.add_argument("--split", choices=("train", "val", "test"), default="train", help="split (train)")
    gen.add_argument("--workers", type=int, default=1, help="worker processes (1)")
    gen.add_argument(
        "--mode", choices=("single", "mixed"), default=None, help="one class per scene or several"
    )
    gen.add_argument(
        "--noise",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="sensor noise model (off; hard: on)",
    )
    gen.add_argument("--points", type=int, default=None, help="points per scene (16384)")
    gen.add_argument("--bin", default=None, help="inner bin size X,Y,Z in metres (0.6,0.6,0.3)")
    gen.add_argument(
        "--camera-height", type=float, default=None, help="camera height above the floor, m (1.1)"
    )
    gen.add_argument(
        "--intrinsics",
        default=None,
        help="W,H,fx,fy,cx,cy of the depth camera (Kinect v2: 512,424,365,365,255.5,211.5)",
    )
    gen.add_argument("--depth-scale", type=float, default=None, help="metres per depth unit (0.0001)")
    gen.add_argument(
        "--preset",
        choices=("easy", "hard", "cell"),
        default=None,
        help="easy, hard (the standard test) or cell (hard with distractors and a structured-light"
        " sensor's artefacts)",
    )
    gen.add_argument(
        "--distractors",
        default=None,
        metavar="MIN,MAX",
        help="objects that are not classes (catalog parts, procedural clutter) per scene, labelled"
        " background; 0 for none (none; cell: 2,8)",
    )
    gen.add_argument("--overwrite", action="store_true", help="replace a dataset already in --out")
    gen.add_argument("--no-progress", action="store_true", help="no progress bar")
    gen.add_argument("--json", action="store_true", help="print the dataset statistics as JSON")
    gen.set_defaults(handler=_generate)

    ins = sub.add_parser(
        "inspect",
        help="statistics of a scene dataset",
        description="Counts, object histogram, "
        "occlusion histogram (bins of 0.1), mean occlusion, share above 0.5, visibility.",
    )
    ins.add_argument("dir", help="dataset directory")
    ins.add_argument("--verify", action="store_true", help="also check every scene file's sha256")
    ins.add_argument("--json", action="store_true", help="print JSON")
    ins.set_defaults(handler=_inspect)

    exp = sub.add_parser(
        "export-sileane",
        help="write a dataset in the Siléane layout",
        description="One folder per object: camera_params.txt, depth/*.PNG, segmentation/*.PNG, gt/*.json, "
        "mesh.ply, poseutils.json.",
    )
    exp.add_argument("dir", help="dataset directory")
    exp.add_argument("--out", required=True, help="output directory")
    exp.add_argument("--overwrite", action="store_true", help="replace existing object folders")
    exp.add_argument("--no-progress", action="store_true", help="no progress bar")
    exp.add_argument("--json", action="store_true", help="print a JSON summary")
    exp.set_defaults(handler=_export_sileane)

    mrg = sub.add_parser(
        "merge",
        help="merge datasets of the same objects into a new one",
        description="Merge datasets of the same objects (e.g. single-class and mixed bins) into a new one.",
    )
    mrg.add_argument("sources", nargs="+", type=Path, help="dataset directories")
    mrg.add_argument("--out", required=True, type=Path, help="new dataset directory")
    mrg.set_defaults(handler=_merge)

    parser.set_defaults(handler=lambda args: _usage(parser))


def _usage(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise CliError(f"{what} must be {n} comma-separated numbers, got {text!r}") from None
    if len(values) != n:
        raise CliError(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return values


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    from slprnet.geometry.camera import CameraIntrinsics
    from slprnet.scenes.container import BinSpec
    from slprnet.scenes.noise import NoiseConfig

    over: dict[str, Any] = {}
    if args.min_objects is not None:
        over["min_objects"] = args.min_objects
    if args.max_objects is not None:
        over["max_objects"] = args.max_objects
    if args.mode is not None:
        over["mode"] = args.mode
    if args.noise is not None:
        over["noise"] = NoiseConfig() if args.noise else None
    if args.points is not None:
        over["n_points"] = args.points
    if args.bin is not None:
        try:
            over["bin"] = BinSpec.from_string(args.bin)
        except ValueError as exc:
            raise CliError(str(exc)) from None
    if args.camera_height is not None:
        over["camera_height_m"] = args.camera_height
    if args.intrinsics is not None:
        w, h, fx, fy, cx, cy = _floats(args.intrinsics, 6, "--intrinsics")
        if not (w.is_integer() and h.is_integer()):
            raise CliError(f"--intrinsics width and height must be whole pixels, got {w} and {h}")
        try:
            over["intrinsics"] = CameraIntrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=int(w), height=int(h))
        except ValueError as exc:
            raise CliError(f"--intrinsics: {exc}") from None
    if args.depth_scale is not None:
        over["depth_scale"] = args.depth_scale
    if args.distractors is not None:
        over["distractors"] = _distractors(args.distractors)
    return over


def _distractors(text: str) -> Any:
    from slprnet.scenes.distractors import DistractorConfig

    if text.strip() == "0":
        return None
    lo, hi = _floats(text, 2, "--distractors")
    if not (lo.is_integer() and hi.is_integer()):
        raise CliError(f"--distractors must be two whole numbers MIN,MAX, got {text!r}")
    try:
        return DistractorConfig(min_count=int(lo), max_count=int(hi))
    except ValueError as exc:
        raise CliError(f"--distractors: {exc}") from None


def _generate(args: argparse.Namespace) -> int:
    if args.scenes < 1:
        raise CliError(f"--scenes must be at least 1, got {args.scenes}")
    if args.workers < 1:
        raise CliError(f"--workers must be at least 1, got {args.workers}")
    if args.seed < 0:
        raise CliError(f"--seed must be non-negative, got {args.seed}")
    if args.min_objects is not None and args.max_objects is not None and args.min_objects > args.max_objects:
        raise CliError(
            f"--min-objects ({args.min_objects}) is larger than --max-objects ({args.max_objects})"
        )
    names = [n.strip() for n in args.objects.split(",") if n.strip()]
    if not names:
        raise CliError("--objects names no object")

    from tqdm import tqdm

    from slprnet.scenes.generator import GeneratorConfig, generate_dataset
    from slprnet.scenes.physics import PhysicsError, check_objects_fit
    from slprnet.scenes.presets import apply_preset
    from slprnet.scenes.scene_object import load_scene_objects
    from slprnet.scenes.shard import load_dataset
    from slprnet.scenes.stats import dataset_stats, format_stats

    try:
        objects = load_scene_objects(names)
    except KeyError as exc:
        raise CliError(str(exc.args[0])) from None
    except ValueError as exc:
        raise CliError(str(exc)) from None
    over = _overrides(args)
    try:
        config = apply_preset(args.preset, objects, over) if args.preset else GeneratorConfig(**over)
        check_objects_fit(objects, config.bin)
    except ValueError as exc:
        raise CliError(str(exc)) from None

    bar = tqdm(total=args.scenes, unit="scene", desc="generate", disable=args.no_progress, file=sys.stderr)
    start = time.perf_counter()
    try:
        generate_dataset(
            args.out,
            objects,
            config,
            n_scenes=args.scenes,
            base_seed=args.seed,
            split=args.split,
            workers=args.workers,
            overwrite=args.overwrite,
            progress=lambda done: bar.update(done - bar.n),
        )
    except PhysicsError as exc:
        raise CliError(f"{exc}; no dataset was written") from None
    except FileExistsError as exc:
        raise CliError(str(exc)) from None
    except PermissionError as exc:
        raise CliError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"cannot write {args.out}: {exc}") from None
    finally:
        bar.close()
    elapsed = time.perf_counter() - start
    stats = dataset_stats(load_dataset(args.out))
    stats["wall_time_s"] = round(elapsed, 3)
    stats["scenes_per_minute"] = round(60.0 * args.scenes / max(elapsed, 1e-9), 2)
    if args.json:
        print(json.dumps(stats, indent=1))
    else:
        print(
            f"wrote {args.scenes} scenes to {args.out} in {elapsed:.1f} s "
            f"({stats['scenes_per_minute']:.1f}/min)"
        )
        print(format_stats(stats))
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from slprnet.scenes.shard import ShardError, load_dataset
    from slprnet.scenes.stats import dataset_stats, format_stats

    try:
        stats = dataset_stats(load_dataset(args.dir, verify=args.verify))
    except ShardError as exc:
        raise CliError(str(exc)) from None
    if args.json:
        print(json.dumps(stats, indent=1))
    else:
        print(format_stats(stats))
    return 0


def _export_sileane(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from slprnet.scenes.shard import ShardError, load_dataset
    from slprnet.scenes.sileane import export_sileane

    try:
        dataset = load_dataset(args.dir)
    except ShardError as exc:
        raise CliError(str(exc)) from None
    bar = tqdm(total=len(dataset), unit="scene", desc="export", disable=args.no_progress, file=sys.stderr)
    try:
        summary = export_sileane(
            dataset, args.out, overwrite=args.overwrite, progress=lambda done: bar.update(done - bar.n)
        )
    except (FileExistsError, ShardError, ValueError) as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"cannot write {args.out}: {exc}") from None
    finally:
        bar.close()
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        for name, n in summary["objects"].items():
            print(f"{name}: {n} scenes -> {summary['out']}/{name}")
        print(f"depth range clip_start={summary['clip_start']} m clip_end={summary['clip_end']} m")
    return 0


def _merge(args: argparse.Namespace) -> int:
    from slprnet.scenes.merge import merge_datasets
    from slprnet.scenes.shard import ShardError

    try:
        manifest = merge_datasets(args.sources, args.out)
    except ShardError as exc:
        raise CliError(str(exc)) from None
    print(f"merged {len(args.sources)} datasets into {args.out}: {manifest['num_scenes']} scenes")
    return 0
