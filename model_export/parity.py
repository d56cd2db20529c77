"""Parity of an exported ONNX model with the torch checkpoint it came from.

Every cloud is first resampled to the model's ``N`` exactly as
:class:`slprnet.pipeline.estimator.PoseEstimator` does, so both runtimes see what the service would feed
them. Then:

1. ``sample_index [B, K]`` (sampler + matching): the fraction of entries equal in torch eager and
   onnxruntime must be at least ``index_agreement`` (default 0.99).
2. continuous outputs (``class_logits``, ``center``, ``rotation``, ``visibility``):
   ``max |torch - onnx| / scale <= rel`` (default 1e-4) at every sampled point, where ``scale`` is the
   largest ``|torch value|`` of that output over all clouds (centres in metres, logits in their own
   range, unit-bounded rotations and visibilities, each against its own size).
3. instance lists after post-processing (``PoseEstimator``, ICP off, default thresholds): per cloud the
   same number of instances with the same classes and, paired by class and nearest centre, rotation
   matrices and translations (m) within ``pose_atol`` (default 1e-4).

Why checks 2 and 3 are *teacher-forced*. The sampler's outputs go through discrete choices (``TopK`` of
distances, the matching's claim contests), and the two runtimes' float rounding (different GEMM
kernels, batch-norm folded into convolutions by onnxruntime) decides the odd near-tie differently:
measured here, 0-2 % of the indices of a random-weight default-config model. One different point among
the ``K`` changes the farthest point sampling inside PointNet++, and from there every output: with 0.3 %
of the indices different, free-running outputs differed by up to 100 % and instance lists by a few
instances, although the graph is right. Check 1 bounds those flips; checks 2 and 3 then compare the
graph's pose network with torch's on the *same* points: torch's ``backbone`` and ``heads`` are run on
the input points the ONNX graph chose (the eval path of ``SLPRNet.forward`` after the sampler). That
path is itself checked: with torch's own indices it must reproduce torch eager exactly. Where a cloud's
indices all agree, teacher-forced and free-running torch are the same computation. The free-running
instance lists are compared too and reported (``free_running``), without failing the check.

Clouds with fewer points than ``N`` are resampled with replacement, and their exact duplicates tie for
real in the distance ``TopK``: torch's ``topk`` and onnxruntime's ``TopK`` (lowest index first, as the
ONNX spec says) order such ties differently, so these clouds disagree on many indices (see
:func:`synthetic_clouds`).

The ONNX model's metadata must also describe the checkpoint (classes, symmetries, ``N``, ``K``, config
hash).
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from slprnet.geometry.symmetry import parse_symmetry
from slprnet.pipeline.model_info import ModelInfo

if TYPE_CHECKING:
    from slprnet.network.checkpoint import Checkpoint
    from slprnet.objects.catalog import ObjectSpec
    from slprnet.pipeline.types import Instance

OUTPUT_NAMES = ("sample_index", "class_logits", "center", "rotation", "visibility")
CONTINUOUS = ("class_logits", "center", "rotation", "visibility")


@dataclass(frozen=True)
class ParityTolerance:
    """Pass thresholds (see the module docstring).

    Attributes:
        rel: largest allowed ``max |torch - onnx| / scale`` of each continuous output.
        index_agreement: smallest allowed fraction of equal ``sample_index`` entries.
        pose_atol: largest allowed absolute difference of instance rotation entries and translations (m).
    """

    rel: float = 1e-4
    index_agreement: float = 0.99
    pose_atol: float = 1e-4

    def __post_init__(self) -> None:
        for name in ("rel", "pose_atol"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"tolerance {name} must be a finite number >= 0, got {value!r}")
        if not 0.0 <= self.index_agreement <= 1.0:
            raise ValueError(f"index_agreement must be in [0, 1], got {self.index_agreement!r}")


@dataclass
class OutputDiff:
    """One continuous output: ``max_abs`` difference, ``scale`` and their ratio ``rel``."""

    max_abs: float
    scale: float
    rel: float
    compared: int


@dataclass
class FreeRunning:
    """Torch eager end to end vs onnxruntime, per cloud (reported, not a pass condition)."""

    index_agreement: list[float] = field(default_factory=list)
    instances_torch: list[int] = field(default_factory=list)
    identical: list[bool] = field(default_factory=list)
    max_rotation_diff: float = 0.0
    max_translation_diff_m: float = 0.0


@dataclass
class ParityReport:
    """Result of :func:`check_parity`; ``passed`` when ``failures`` is empty.

    ``outputs``, ``instances_*`` and the pose differences are the teacher-forced comparisons (see the
    module docstring); ``free_running`` the end-to-end one.
    """

    clouds: int
    tolerance: ParityTolerance
    index_agreement: float = 0.0
    outputs: dict[str, OutputDiff] = field(default_factory=dict)
    instances_torch: list[int] = field(default_factory=list)
    instances_onnx: list[int] = field(default_factory=list)
    max_rotation_diff: float = 0.0
    max_translation_diff_m: float = 0.0
    free_running: FreeRunning = field(default_factory=FreeRunning)
    failures: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def passed(self) -> bool:
        return not self.failures

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (with ``passed``)."""
        out = asdict(self)
        out["passed"] = self.passed
        return out

    def summary(self) -> str:
        """One line for a terminal."""
        worst = max(self.outputs.items(), key=lambda kv: kv[1].rel, default=("-", OutputDiff(0, 0, 0, 0)))
        head = "parity passed" if self.passed else "parity FAILED"
        same = sum(self.free_running.identical)
        text = (
            f"{head} on {self.clouds} clouds: sample_index agreement {self.index_agreement:.4f}, "
            f"worst relative difference {worst[1].rel:.2e} ({worst[0]}), instances "
            f"{sum(self.instances_torch)} torch / {sum(self.instances_onnx)} onnx, pose difference "
            f"R {self.max_rotation_diff:.2e} t {self.max_translation_diff_m:.2e} m; free-running "
            f"instance lists identical on {same}/{len(self.free_running.identical)} clouds"
        )
        if self.failures:
            text += "; " + "; ".join(self.failures)
        if self.notes:
            text += " (note: " + "; ".join(self.notes) + ")"
        return text


def synthetic_clouds(count: int, n_points: int, seed: int = 0) -> list[np.ndarray]:
    """Deterministic test clouds in the camera frame (metres), bin-picking-like, without repeated points.

    Cloud 0 is uniform noise in a 0.5 m box around ``z = 1 m``; the others are a bin floor at
    ``z ~ 1 m`` with 3-8 ellipsoidal bumps (the camera-facing halves of parts, 3-6 cm radii) and a few
    stray points. Every third cloud has ``1.5 n_points`` points, so the pipeline subsamples it.

    Clouds with fewer than ``N`` points are not made on purpose: the pipeline resamples them with
    replacement, and exact duplicates tie in the distance ``TopK`` of the matching, which torch and
    onnxruntime break differently (onnxruntime: lowest index first, as the ONNX spec says; torch: its
    own order), so both results are right but differ.

    Args:
        count: number of clouds.
        n_points: points per cloud (``1.5 n_points`` for every third).
        seed: randomness.

    Returns:
        ``count`` float32 arrays of shape (n_points, 3) or (3 * n_points // 2, 3).
    """
    if count < 1 or n_points < 8:
        raise ValueError(f"synthetic_clouds needs count >= 1 and n_points >= 8, got {count}, {n_points}")
    rng = np.random.default_rng(seed)
    clouds = []
    for i in range(count):
        n = 3 * n_points // 2 if i % 3 == 2 else n_points
        if i == 0:
            cloud = rng.uniform([-0.25, -0.25, 0.75], [0.25, 0.25, 1.25], size=(n, 3))
        else:
            n_floor, n_stray = n * 2 // 5, max(1, n // 50)
            n_parts = n - n_floor - n_stray
            floor = np.column_stack(
                [rng.uniform(-0.25, 0.25, (n_floor, 2)), 1.0 + rng.normal(0.0, 0.001, n_floor)]
            )
            m = int(rng.integers(3, 9))
            centres = np.column_stack([rng.uniform(-0.18, 0.18, (m, 2)), rng.uniform(0.93, 0.97, m)])
            radii = rng.uniform(0.03, 0.06, (m, 3))
            owner = rng.integers(0, m, n_parts)
            direction = rng.normal(size=(n_parts, 3))
            direction /= np.linalg.norm(direction, axis=1, keepdims=True)
            direction[:, 2] = -np.abs(direction[:, 2])  # the half facing the camera (smaller z)
            parts = centres[owner] + direction * radii[owner]
            stray = rng.uniform([-0.25, -0.25, 0.8], [0.25, 0.25, 1.0], size=(n_stray, 3))
            cloud = np.concatenate([floor, parts, stray])
        clouds.append(rng.permutation(cloud).astype(np.float32))
    return clouds


def check_parity(
    checkpoint: str | os.PathLike[str] | Checkpoint,
    onnx_path: str | os.PathLike[str],
    clouds: Sequence[np.ndarray],
    tolerance: ParityTolerance | None = None,
    batch_size: int = 2,
    threads: int = 1,
) -> ParityReport:
    """Compare an ONNX model with its torch checkpoint (see the module docstring).

    Args:
        checkpoint: the checkpoint path (or run directory), or a loaded ``Checkpoint``.
        onnx_path: the ``.onnx`` file.
        clouds: camera-frame clouds, each (M, 3) with any M of at least a few dozen points.
        tolerance: pass thresholds (default :class:`ParityTolerance`).
        batch_size: clouds per network call (calls with ``B > 1`` also exercise the dynamic batch).
        threads: onnxruntime intra-op threads (torch keeps its own setting).

    Returns:
        :class:`ParityReport` (a failed comparison does not raise: ``report.failures`` says what).

    Raises:
        ValueError: no clouds, or a cloud the pipeline rejects.
        FileNotFoundError, ModelLoadError, CheckpointError: unreadable inputs.
    """
    from slprnet.network.checkpoint import Checkpoint, load_checkpoint
    from slprnet.network.runner import TorchRunner
    from slprnet.pipeline.estimator import EstimateOptions, PoseEstimator, PostprocessConfig
    from slprnet.pipeline.onnx_runner import OnnxRunner
    from slprnet.pipeline.preprocess import preprocess_points

    if len(clouds) == 0:
        raise ValueError("check_parity needs at least one cloud")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    tol = tolerance or ParityTolerance()
    start = time.perf_counter()
    ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
    torch_runner = TorchRunner(ckpt)
    onnx_runner = OnnxRunner(Path(onnx_path), intra_op_threads=threads, inter_op_threads=1)
    forced_runner = _TeacherForced(torch_runner, onnx_runner)
    report = ParityReport(clouds=len(clouds), tolerance=tol)
    info = onnx_runner.model_info()
    report.failures += _metadata_failures(info, ckpt)
    if report.failures:
        report.seconds = time.perf_counter() - start
        return report

    # One pass: the check is of the graph; extra resamplings (PostprocessConfig.passes) only repeat it.
    config = PostprocessConfig(passes=1)
    seed, min_points = config.resample_seed, config.min_points
    for i, cloud in enumerate(clouds):
        if len(cloud) < info.n_points:
            report.notes.append(
                f"cloud {i} has {len(cloud)} < N = {info.n_points} points: it is resampled with "
                "replacement, and its repeated points tie in the distance TopK, which torch and "
                "onnxruntime order differently"
            )
    # Cropped as the pipeline crops them (the model's training crop), so the graph is checked on what
    # it will be fed.
    sampled = np.stack(
        [
            preprocess_points(c, info.n_points, roi=info.input_roi, seed=seed, min_points=min_points).sampled
            for c in clouds
        ]
    )
    parts: dict[str, list[np.ndarray]] = {"index_torch": [], "index_onnx": []}
    for k in CONTINUOUS:
        parts[f"{k}_forced"], parts[f"{k}_onnx"] = [], []
    for lo in range(0, len(sampled), batch_size):
        batch = sampled[lo : lo + batch_size]
        eager, onnx_out = torch_runner(batch), onnx_runner(batch)
        contract = _contract_failures(onnx_out, batch.shape[0], info)
        if contract:
            report.failures += contract
            report.seconds = time.perf_counter() - start
            return report
        own = forced_runner.forced(batch, np.asarray(eager["sample_index"]))
        if any(not np.array_equal(own[k], eager[k]) for k in CONTINUOUS):
            report.failures.append(
                "the teacher-forced torch path (backbone + heads on the sampled points) no longer "
                "reproduces SLPRNet.forward; model_export.parity must follow the network"
            )
            report.seconds = time.perf_counter() - start
            return report
        forced = forced_runner.forced(batch, np.asarray(onnx_out["sample_index"]))
        parts["index_torch"].append(np.asarray(eager["sample_index"]))
        parts["index_onnx"].append(np.asarray(onnx_out["sample_index"]))
        for k in CONTINUOUS:
            parts[f"{k}_forced"].append(forced[k])
            parts[f"{k}_onnx"].append(np.asarray(onnx_out[k]))
    joined = {k: np.concatenate(v) for k, v in parts.items()}

    same = joined["index_torch"] == joined["index_onnx"]  # (S, K)
    report.index_agreement = float(same.mean())
    report.free_running.index_agreement = [round(float(v), 6) for v in same.mean(axis=1)]
    if report.index_agreement < tol.index_agreement:
        report.failures.append(
            f"sample_index agrees on {report.index_agreement:.4f} of entries (< {tol.index_agreement})"
        )
    for k in CONTINUOUS:
        ref, got = joined[f"{k}_forced"].astype(np.float64), joined[f"{k}_onnx"].astype(np.float64)
        max_abs = float(np.abs(ref - got).max())
        scale = max(float(np.abs(ref).max()), 1e-12)
        rel = max_abs / scale if np.isfinite(got).all() else float("inf")
        report.outputs[k] = OutputDiff(max_abs=max_abs, scale=scale, rel=rel, compared=int(ref.size))
        if not rel <= tol.rel:
            report.failures.append(f"{k}: max |torch - onnx| / scale = {rel:.3e} > {tol.rel:g}")

    objects = _class_objects(ckpt, info)
    estimators = {
        name: PoseEstimator(runner, info, objects, config)
        for name, runner in (("onnx", onnx_runner), ("forced", forced_runner), ("eager", torch_runner))
    }
    options = EstimateOptions(icp=False)
    free = report.free_running
    for i, cloud in enumerate(clouds):
        found = {name: est.estimate(cloud, options).instances for name, est in estimators.items()}
        report.instances_onnx.append(len(found["onnx"]))
        report.instances_torch.append(len(found["forced"]))
        problem, d_rot, d_t = _compare_instances(found["forced"], found["onnx"])
        report.max_rotation_diff = max(report.max_rotation_diff, d_rot)
        report.max_translation_diff_m = max(report.max_translation_diff_m, d_t)
        if problem:
            report.failures.append(f"cloud {i}: {problem}")
        elif d_rot > tol.pose_atol or d_t > tol.pose_atol:
            report.failures.append(
                f"cloud {i}: instance poses differ by R {d_rot:.2e}, t {d_t:.2e} m (> {tol.pose_atol:g})"
            )
        problem, d_rot, d_t = _compare_instances(found["eager"], found["onnx"])
        free.instances_torch.append(len(found["eager"]))
        free.identical.append(problem is None and max(d_rot, d_t) <= tol.pose_atol)
        if problem is None:
            free.max_rotation_diff = max(free.max_rotation_diff, d_rot)
            free.max_translation_diff_m = max(free.max_translation_diff_m, d_t)
    report.seconds = time.perf_counter() - start
    return report


class _TeacherForced:
    """A pipeline runner: onnxruntime's ``sample_index``, torch's pose network on those input points."""

    def __init__(self, torch_runner: Any, onnx_runner: Any) -> None:
        self.model = torch_runner.model
        self.onnx_runner = onnx_runner

    def forced(self, points: np.ndarray, index: np.ndarray) -> dict[str, np.ndarray]:
        """Torch outputs for ``points [B, N, 3]`` when the sampler picked ``index [B, K]``."""
        import torch

        from slprnet.network.ops import gather_points

        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32))
            idx = torch.from_numpy(np.ascontiguousarray(index, dtype=np.int64))
            pose_points = gather_points(x, idx)  # SLPRNet.forward in eval mode, after the sampler
            heads = self.model.heads(self.model.backbone(pose_points), pose_points)
        out = {k: heads[k].detach().cpu().numpy() for k in CONTINUOUS}
        out["sample_index"] = np.asarray(index)
        return out

    def __call__(self, points: np.ndarray) -> dict[str, np.ndarray]:
        return self.forced(points, np.asarray(self.onnx_runner(points)["sample_index"]))


def _metadata_failures(info: ModelInfo, ckpt: Checkpoint) -> list[str]:
    from model_export.metadata import symmetry_specs

    expected = {
        "class_names": tuple(ckpt.class_names),
        "symmetries": tuple(symmetry_specs(ckpt.symmetries)),
        "n_points": ckpt.model_config.num_points,
        "k": ckpt.model_config.num_samples,
        "config_hash": ckpt.config_hash,
        "input_roi": ckpt.input_roi,
    }
    found = info.to_dict()
    return [
        f"ONNX metadata {key} is {found[key]!r}, the checkpoint's is {value!r}"
        for key, value in expected.items()
        if found[key] != (list(value) if isinstance(value, tuple) else value)
    ]


def _contract_failures(out: dict[str, np.ndarray], b: int, info: ModelInfo) -> list[str]:
    k, c = info.k, info.num_classes
    shapes = {
        "sample_index": ((b, k), np.int64),
        "class_logits": ((b, k, c + 1), np.float32),
        "center": ((b, k, 3), np.float32),
        "rotation": ((b, k, 3, 3), np.float32),
        "visibility": ((b, k), np.float32),
    }
    failures = []
    for name, (shape, dtype) in shapes.items():
        if name not in out:
            failures.append(f"the ONNX model has no output {name!r} (outputs: {sorted(out)})")
            continue
        arr = np.asarray(out[name])
        if arr.shape != shape or arr.dtype != dtype:
            failures.append(
                f"ONNX output {name} is {arr.dtype} {arr.shape}, expected {np.dtype(dtype)} {shape}"
            )
    idx = np.asarray(out.get("sample_index", np.zeros((b, 0), np.int64)))
    if idx.ndim == 2 and idx.shape[1] and any(len(np.unique(row)) != idx.shape[1] for row in idx):
        failures.append("ONNX sample_index repeats an input point within a cloud (indices must be distinct)")
    return failures


def _class_objects(ckpt: Checkpoint, info: ModelInfo) -> list[ObjectSpec]:
    """The classes as catalog objects built from the checkpoint's own records (no mesh: ICP is off)."""
    from slprnet.objects.catalog import ObjectSpec

    return [
        ObjectSpec(
            name=name,
            mesh_path=Path(f"<{name}: no mesh, the parity check runs without ICP>"),
            symmetry=parse_symmetry(info.symmetries[i]),
            diameter_m=float(ckpt.diameters[i]),
            Lambda=np.asarray(ckpt.Lambda[i], dtype=np.float64),
            source="checkpoint",
        )
        for i, name in enumerate(info.class_names)
    ]


def _compare_instances(a: list[Instance], b: list[Instance]) -> tuple[str | None, float, float]:
    """Pair two instance lists (same class, nearest centre); ``(problem, max |dR|, max |dt|)``."""
    from scipy.optimize import linear_sum_assignment

    if len(a) != len(b):
        return f"{len(a)} instances with torch, {len(b)} with onnx", 0.0, 0.0
    if not a:
        return None, 0.0, 0.0
    ta = np.array([x.t for x in a])
    tb = np.array([x.t for x in b])
    cost = np.linalg.norm(ta[:, None] - tb[None], axis=-1)
    classes_differ = np.array([[x.class_index != y.class_index for y in b] for x in a])
    cost = cost + classes_differ * 1e6  # a pair across classes is never chosen when another exists
    rows, cols = linear_sum_assignment(cost)
    if classes_differ[rows, cols].any():
        names_a = sorted(x.class_name for x in a)
        names_b = sorted(x.class_name for x in b)
        return f"instance classes differ: torch {names_a}, onnx {names_b}", 0.0, 0.0
    d_rot = max(float(np.abs(a[i].R - b[j].R).max()) for i, j in zip(rows, cols, strict=True))
    d_t = max(float(np.abs(a[i].t - b[j].t).max()) for i, j in zip(rows, cols, strict=True))
    return None, d_rot, d_t
