"""Where a whole bin's time goes in the served pipeline: ``python benchmarks/model/time_split.py``.

    python benchmarks/model/time_split.py [--model model_export/artifacts/slprnet.onnx]
        [--data data/test_single] [--limit 6] [--config '{"fallback_score": 0.0}']
        [--out benchmarks/out/time_split/report.json]

Each bin goes through :class:`~slprnet.pipeline.estimator.PoseEstimator` as ``slprnet eval`` runs it (two
pose workers); the steps of the pose search are timed where they are called
(:mod:`slprnet.pipeline.search`): the rotation stage's network, the searches from its hypotheses, the
fallback searches from uniform starts, and the coarse-to-fine refinement of the search's candidates. Step
times are summed over the worker threads, so they are shares of the work, not of the wall time. Also
counted per bin: instances the network found, instances searched per class (alternatives included) and
those that fell back.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

import slprnet.pipeline.search as search_module
from slprnet.evaluation.detectors import default_model_path, load_estimator
from slprnet.pipeline.config import IcpConfig, PostprocessConfig
from slprnet.pipeline.types import EstimateOptions
from slprnet.scenes.container import dataset_bin_roi
from slprnet.scenes.shard import load_dataset


class Clock:
    """Seconds and calls per named step, summed over threads."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.lock = threading.Lock()

    def add(self, name: str, seconds: float) -> None:
        with self.lock:
            self.seconds[name] += seconds
            self.calls[name] += 1

    def timed(
        self, name: str, fn: Callable[..., Any], kind: Callable[..., str] | None = None
    ) -> Callable[..., Any]:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.add(kind(*args, **kwargs) if kind else name, time.perf_counter() - start)

        return wrapper


@contextmanager
def instrumented(clock: Clock) -> Iterator[None]:
    """The search module's steps timed into ``clock`` while the block runs."""
    originals = {
        name: getattr(search_module, name) for name in ("search_instance", "refine_search", "track_pose")
    }

    def search_kind(*args: Any, **kwargs: Any) -> str:
        rotations = args[7] if len(args) > 7 else kwargs.get("rotations")
        return "search_uniform" if rotations is None else "search_hypotheses"

    search_module.search_instance = clock.timed("search", originals["search_instance"], search_kind)  # type: ignore[attr-defined]
    search_module.refine_search = clock.timed("refine", originals["refine_search"])  # type: ignore[attr-defined]
    search_module.track_pose = clock.timed("track", originals["track_pose"])  # type: ignore[attr-defined]
    try:
        yield
    finally:
        for name, fn in originals.items():
            setattr(search_module, name, fn)


def _config(overrides: dict[str, Any]) -> PostprocessConfig:
    icp_fields = {f for f in IcpConfig.__dataclass_fields__}
    icp = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items() if k in icp_fields}
    top = {k: v for k, v in overrides.items() if k not in icp_fields}
    base = PostprocessConfig()
    return replace(base, icp=replace(base.icp, **icp), **top)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=default_model_path())
    parser.add_argument("--data", type=Path, default=Path("data/test_single"))
    parser.add_argument("--limit", type=int, default=6, help="first N bins")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--config", default="{}", help="PostprocessConfig / IcpConfig fields as JSON")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out/time_split/report.json"))
    args = parser.parse_args()
    config = _config(json.loads(args.config))
    estimator = load_estimator(args.model, threads=args.threads, config=config)
    ds = load_dataset(args.data)
    roi = dataset_bin_roi(ds.manifest)
    clock = Clock()
    bins = []
    with instrumented(clock):
        for s in range(min(args.limit, len(ds))):
            points = ds.read_arrays(s, ("points",))["points"].astype(np.float32)
            before = dict(clock.calls)
            start = time.perf_counter()
            result = estimator.estimate(points, EstimateOptions(roi=roi))
            wall = time.perf_counter() - start
            calls = {k: v - before.get(k, 0) for k, v in clock.calls.items()}
            bins.append(
                {"wall_s": wall, "timing_ms": result.timing_ms, "instances": len(result.instances), **calls}
            )
    total = sum(b["wall_s"] for b in bins)
    report = {
        "model": str(args.model),
        "data": str(args.data),
        "bins": len(bins),
        "config": json.loads(args.config),
        "wall_s_median": float(np.median([b["wall_s"] for b in bins])),
        "timing_ms_median": {
            k: float(np.median([b["timing_ms"][k] for b in bins])) for k in bins[0]["timing_ms"]
        },
        "step_seconds_per_bin": {k: v / len(bins) for k, v in sorted(clock.seconds.items())},
        "step_calls_per_bin": {k: v / len(bins) for k, v in sorted(clock.calls.items())},
        "wall_s_total": total,
        "per_bin": bins,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps({k: v for k, v in report.items() if k != "per_bin"}, indent=2))


if __name__ == "__main__":
    main()
