"""Pose-search settings side by side on the same bins: ``python benchmarks/model/sweep_search.py VARIANTS``.

``VARIANTS`` is a JSON object ``{"name": {field: value, ...}, ...}`` of ``IcpConfig`` and
``PostprocessConfig`` fields (and ``"rotation_stage": false`` to ignore the model's rotation stage,
``"segment_stage": false`` its segment stage);
``passes`` defaults to 1 here (the cheap setting tuning runs use). Each variant runs the shipped ONNX
model through ``slprnet.evaluation.runner.evaluate`` on the first
``--scenes`` bins of ``--data`` and prints one line (mean AP, AP per object, seconds per bin);
``--out FILE`` also writes them as JSON. At 10 bins, differences below ~0.03 are noise (Open3D's ICP is
not bit-reproducible across runs).

Example (the search_iterations measurement in ``docs/tuning.md``)::

    python benchmarks/model/sweep_search.py '{"it15": {"search_iterations": 15}, "it100": {}}'
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from slprnet.evaluation.detectors import SlprnetDetector, default_model_path, load_estimator
from slprnet.evaluation.runner import evaluate
from slprnet.pipeline.config import IcpConfig, PostprocessConfig
from slprnet.scenes.shard import load_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("variants", help='JSON: {"name": {"search_starts": 144, ...}, ...}')
    parser.add_argument("--model", type=Path, default=default_model_path())
    parser.add_argument("--data", type=Path, default=Path("data/test_single"))
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    try:
        variants = json.loads(args.variants)
    except json.JSONDecodeError as exc:
        sys.exit(f"VARIANTS is not valid JSON: {exc}")
    dataset = load_dataset(args.data)
    rows = []
    for name, fields in variants.items():
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
        stage = bool(values.pop("rotation_stage", True))
        segments = bool(values.pop("segment_stage", True))
        post = {k: values.pop(k) for k in list(values) if k in PostprocessConfig.__dataclass_fields__}
        post.setdefault("passes", 1)
        try:
            config = PostprocessConfig(**post, icp=IcpConfig(**values))
        except (TypeError, ValueError) as exc:
            sys.exit(f"variant {name!r}: {exc}")
        estimator = load_estimator(
            args.model, threads=args.threads, config=config, rotation_stage=stage, segment_stage=segments
        )
        start = time.perf_counter()
        report = evaluate(SlprnetDetector(estimator), dataset, limit=args.scenes)
        row = {
            "variant": name,
            "settings": {**fields, "passes": post["passes"]},
            "mean_ap": round(report["mean_ap"], 4),
            "ap": {k: round(v["ap"], 3) for k, v in report["objects"].items()},
            "seconds_per_scene": round((time.perf_counter() - start) / report["scenes"], 2),
            "median_seconds_per_scene": round(report["seconds_per_scene"], 2),
        }
        rows.append(row)
        print(
            f"{name:14s} AP {row['mean_ap']:.3f}  {row['ap']}  {row['seconds_per_scene']} s/bin "
            f"(median {row['median_seconds_per_scene']})",
            flush=True,
        )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"command": " ".join(sys.argv), "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
