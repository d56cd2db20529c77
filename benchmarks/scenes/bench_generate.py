"""Scene generation throughput (scenes per minute) with 1 and 2 worker processes.

Usage::

    .venv/bin/python benchmarks/scenes/bench_generate.py      # 5-45 parts, 60 cm bin, 16384 points
    .venv/bin/python benchmarks/scenes/bench_generate.py --preset hard --scenes 30
    .venv/bin/python benchmarks/scenes/bench_generate.py --json > result.json

Every run generates into a fresh temporary directory (removed afterwards) with the same seed, so the
worker counts do the same work; the wall time includes process start-up and writing the shards, i.e.
what ``slprnet data generate`` costs. A profile of one worker's hot spots is printed with ``--profile``.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import platform
import pstats
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

from slprnet.objects.catalog import load_catalog
from slprnet.scenes.generator import GeneratorConfig, generate_dataset
from slprnet.scenes.presets import apply_preset
from slprnet.scenes.scene_object import load_scene_objects
from slprnet.scenes.shard import load_dataset
from slprnet.scenes.stats import dataset_stats


def _run(objects: list[Any], config: GeneratorConfig, scenes: int, workers: int, seed: int) -> dict[str, Any]:
    root = Path(tempfile.mkdtemp(prefix="bench_scenes_"))
    try:
        start = time.perf_counter()
        generate_dataset(root / "ds", objects, config, n_scenes=scenes, base_seed=seed, workers=workers)
        wall = time.perf_counter() - start
        stats = dataset_stats(load_dataset(root / "ds"))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return {
        "workers": workers,
        "scenes": scenes,
        "wall_s": round(wall, 2),
        "scenes_per_min": round(60.0 * scenes / wall, 1),
        "instances_per_scene": round(stats["instances_per_scene"]["mean"], 1),
        "mean_occlusion": round(stats["occlusion"]["mean"], 3),
        "share_occlusion_above_0.5": round(stats["occlusion"]["share_above_0.5"], 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenes", type=int, default=60, help="scenes per run (60)")
    parser.add_argument("--workers", default="1,2", help="worker counts to time (1,2)")
    parser.add_argument("--objects", default=None, help="object names (default: every shipped object)")
    parser.add_argument("--mode", choices=("single", "mixed"), default="single")
    parser.add_argument("--preset", choices=("none", "easy", "hard"), default="none")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile", action="store_true", help="profile 10 scenes in this process first")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    args = parser.parse_args()

    names = args.objects.split(",") if args.objects else [s.name for s in load_catalog() if s.shipped]
    objects = load_scene_objects(names)
    over = {"mode": args.mode}
    config = GeneratorConfig(**over) if args.preset == "none" else apply_preset(args.preset, objects, over)

    if args.profile:
        prof = cProfile.Profile()
        prof.enable()
        _run(objects, config, 10, 1, args.seed + 1)
        prof.disable()
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(12)
        print(buf.getvalue())

    runs = [_run(objects, config, args.scenes, int(w), args.seed) for w in args.workers.split(",")]
    result = {
        "command": "benchmarks/scenes/bench_generate.py "
        + " ".join(
            f"--{k.replace('_', '-')}" + ("" if v is True else f" {v}")
            for k, v in vars(args).items()
            if v not in (None, False)
        ),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "objects": names,
        "config": {
            "mode": config.mode,
            "objects_per_scene": [config.min_objects, config.max_objects],
            "bin": config.bin.to_dict(),
            "n_points": config.n_points,
            "noise": config.noise is not None,
            "preset": config.preset,
        },
        "runs": runs,
    }
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(
            f"{result['machine']}; objects: {', '.join(names)}; {config.mode}, "
            f"{config.min_objects}-{config.max_objects} parts, bin {config.bin.inner_x} x"
            f" {config.bin.inner_y} x {config.bin.inner_z} m, {config.n_points} points,"
            f" noise {'on' if config.noise else 'off'}"
        )
        for r in runs:
            print(
                f"  workers={r['workers']}: {r['scenes']} scenes in {r['wall_s']} s = {r['scenes_per_min']}"
                f" scenes/min (mean {r['instances_per_scene']} parts/scene, occlusion {r['mean_occlusion']})"
            )


if __name__ == "__main__":
    main()
