"""Four speed facts the pipeline's design rests on, measured side by side in one run:
``python benchmarks/model/pipeline_speed.py``.

1. Mean shift of network votes: scikit-learn's ``MeanShift`` (one Python loop per seed) against the
   vectorised :func:`slprnet.pipeline.postprocess.cluster_centres`, on synthetic votes the size of a
   three-pass hard frame (~3000 votes around 25 parts plus stray votes); labels compared by adjusted Rand.
2. Open3D point-to-point ICP, 4 batches of 100 small registrations, serially and on 2 threads of
   :class:`slprnet.pipeline.parallel.WorkerPool` (Open3D releases the GIL, so threads scale).
3. Open3D generalized ICP the size of a refinement stage (~1000 model samples against ~900 scene points,
   30 iterations), serially and on 2 threads, with the process's CPU time beside the wall time: a CPU
   time above the wall time means each call already runs on several cores (Open3D's own thread pool,
   which ``OMP_NUM_THREADS`` does not limit), so side-by-side calls, threads or requests, have little
   left to use. Run it again under ``taskset -c 0`` to see what one core takes.
4. Judging one round of the pose search (what the camera sees of each of 79 poses of a bracket, with the
   model's self-occlusion, and the depth test of each against a rendered view): one call per pose
   (:meth:`~slprnet.pipeline.model_surface.ModelSurface.visible`,
   :func:`~slprnet.pipeline.depth_test.depth_support`) against one call for all (``visible_many``,
   ``depth_supports``, what the search uses); the counts are checked equal.

Prints medians over ``--repeats`` runs.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import open3d as o3d
from sklearn.cluster import MeanShift
from sklearn.metrics import adjusted_rand_score

from slprnet.geometry.rotations import super_fibonacci_rotations
from slprnet.objects.catalog import load_catalog
from slprnet.pipeline.depth_test import RayIndex, depth_support, depth_supports
from slprnet.pipeline.model_surface import SurfaceCache
from slprnet.pipeline.parallel import WorkerPool
from slprnet.pipeline.postprocess import cluster_centres

REG = o3d.pipelines.registration


def votes(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    modes = rng.random((25, 3)) * 0.5
    parts = [m + rng.normal(0, 0.008, (int(rng.integers(10, 200)), 3)) for m in modes]
    return np.concatenate([*parts, rng.random((100, 3)) * 0.5])


def icp_batch(_: int) -> None:
    rng = np.random.default_rng(0)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.random((3000, 3))))
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.random((300, 3))))
    criteria = REG.ICPConvergenceCriteria(max_iteration=10)
    for _ in range(100):
        REG.registration_icp(
            source, target, 0.05, np.eye(4), REG.TransformationEstimationPointToPoint(), criteria
        )


def gicp_batch(_: int) -> None:
    rng = np.random.default_rng(1)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.random((900, 3)) * 0.1))
    target.estimate_normals()
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.random((1000, 3)) * 0.1))
    criteria = REG.ICPConvergenceCriteria(max_iteration=30)
    for _ in range(10):
        REG.registration_generalized_icp(
            source, target, 0.01, np.eye(4), REG.TransformationEstimationForGeneralizedICP(), criteria
        )


def search_round_judging(repeats: int) -> tuple[float, float]:
    """Median seconds to judge 79 poses one call per pose and in one batch (fact 4)."""
    surface = SurfaceCache(2000).get(load_catalog().get("bracket"))
    rng = np.random.default_rng(2)
    rotations = super_fibonacci_rotations(79)
    centres = np.array([0.0, 0.0, 0.6]) + rng.normal(0.0, 0.01, (79, 3))
    step = 5  # the search's 400 of 2000 samples
    samples = surface.points[::step]
    scene = samples[surface.visible(rotations[0], centres[0], step=step)] @ rotations[0].T + centres[0]
    rays = RayIndex(scene + rng.normal(0.0, 5e-4, scene.shape))

    def one_by_one() -> list:
        return [
            depth_support(rays, samples[surface.visible(R, t, 0.1, step=step)] @ R.T + t, 0.002)
            for R, t in zip(rotations, centres, strict=True)
        ]

    def batched() -> list:
        masks = surface.visible_many(rotations, centres, 0.1, step=step)
        views = [samples[m] @ R.T + t for m, R, t in zip(masks, rotations, centres, strict=True)]
        return depth_supports(rays, views, 0.002)

    if one_by_one() != batched():
        raise SystemExit("the batched judging differs from one pose at a time")
    return (
        statistics.median(timed(one_by_one) for _ in range(repeats)),
        statistics.median(timed(batched) for _ in range(repeats)),
    )


def cpu_and_wall(fn) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    cpu, wall = time.process_time(), time.perf_counter()
    fn()
    return time.process_time() - cpu, time.perf_counter() - wall


def timed(fn) -> float:  # type: ignore[no-untyped-def]
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    sk, ours, ari = [], [], []
    for seed in range(args.repeats):
        x = votes(seed)
        ms = MeanShift(bandwidth=0.025, bin_seeding=True, min_bin_freq=1, cluster_all=False)
        ref: list[np.ndarray] = []
        sk.append(timed(lambda: ref.append(ms.fit(x).labels_)))  # noqa: B023
        got: list[np.ndarray] = []
        ours.append(timed(lambda: got.append(cluster_centres(x, 0.025))))  # noqa: B023
        ari.append(adjusted_rand_score(ref[0], got[0]))
    a, b = statistics.median(sk), statistics.median(ours)
    print(
        f"mean shift, ~3000 votes: scikit-learn {a * 1e3:.0f} ms, vectorised {b * 1e3:.0f} ms "
        f"(x{a / b:.0f}), "
        f"adjusted Rand min {min(ari):.3f}"
    )
    pool = WorkerPool(2)
    serial = [timed(lambda: [icp_batch(i) for i in range(4)]) for _ in range(args.repeats)]
    threaded = [timed(lambda: pool.map(icp_batch, range(4))) for _ in range(args.repeats)]
    a, b = statistics.median(serial), statistics.median(threaded)
    print(f"Open3D ICP, 4 x 100: serial {a:.2f} s, 2 threads {b:.2f} s (x{a / b:.2f})")
    runs = [cpu_and_wall(lambda: [gicp_batch(i) for i in range(8)]) for _ in range(args.repeats)]
    cpu, wall = statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs)
    threaded = [timed(lambda: pool.map(gicp_batch, range(8))) for _ in range(args.repeats)]
    pool.close()
    print(
        f"Open3D generalized ICP, 8 x 10: serial {wall:.2f} s wall, {cpu:.2f} s CPU ({cpu / wall:.1f} cores "
        f"busy); 2 threads {statistics.median(threaded):.2f} s (x{wall / statistics.median(threaded):.2f})"
    )
    a, b = search_round_judging(max(args.repeats, 20))
    print(
        f"judging a search round, 79 poses: one call per pose {a * 1e3:.1f} ms, batched {b * 1e3:.1f} ms "
        f"(x{a / b:.1f}), the same counts"
    )


if __name__ == "__main__":
    main()
