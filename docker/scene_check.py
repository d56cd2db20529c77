"""Send a synthetic bin to a running pose service and check the answer (``docker/container_test.sh``).

Conventions: metres; camera frame OpenCV optical; a pose is ``T_camera_object`` of the catalog mesh frame;
quaternions ``(x, y, z, w)``; matrices 4x4 row-major (as in the API).

What it does:

1. reads the served classes (``GET /v1/models``);
2. generates one bin of those classes with exact ground truth (:mod:`slprnet.scenes`, the ``hard`` preset:
   physics drop, ray-cast depth);
3. asks for poses twice with the SDK (``slprnet_client.PoseClient``): the point cloud over HTTP, the depth
   image over gRPC;
4. checks every detection against the API contract (a known class, scores in [0, 1], a unit quaternion
   whose matrix is the rotation of ``matrix``, ``position`` equal to its translation, a rigid ``matrix``);
5. with ``--min-recall`` / ``--min-precision``: matches the detections scoring at least ``--min-score``
   (0.3: the demo's picking threshold) to the ground truth with the Siléane
   criterion (pose distance below 0.1 x diameter; instances more than half occluded need not be found) and
   requires the given recall and precision from each transport.

It prints one JSON summary and exits 0 when every check passed, 1 when one failed, 2 on bad usage or an
unreachable service. It runs on the host with the development environment (it needs the scene generator),
not in the image.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

# A detection's quaternion and matrix come from one rotation: they agree to float rounding.
_ROT_TOL = 1e-4
_POS_TOL = 1e-6


@dataclass(frozen=True)
class Pose:
    """One detection in transport-neutral form.

    Attributes:
        class_name: the detected class. score, visibility: in [0, 1].
        position: (3,) metres. quaternion: (4,) x, y, z, w. matrix: (4, 4) ``T_camera_object``.
    """

    class_name: str
    score: float
    visibility: float
    position: npt.NDArray[np.float64]
    quaternion: npt.NDArray[np.float64]
    matrix: npt.NDArray[np.float64]


def pose_from_sdk(d: Any) -> Pose:
    """A :class:`Pose` from one SDK ``slprnet_client.Detection`` (HTTP and gRPC results alike)."""
    return Pose(
        class_name=str(d.class_name),
        score=float(d.score),
        visibility=float(d.visibility),
        position=np.array(d.position, dtype=np.float64),
        quaternion=np.array(d.quaternion, dtype=np.float64),
        matrix=np.array(d.matrix, dtype=np.float64).reshape(4, 4),
    )


def contract_problems(poses: Sequence[Pose], class_names: Sequence[str]) -> list[str]:
    """Every way in which ``poses`` break the API contract, as messages naming the detection (empty: none)."""
    from slprnet.geometry.rotations import quaternion_to_matrix

    problems: list[str] = []
    known = set(class_names)
    for i, pose in enumerate(poses):
        where = f"detection {i} ({pose.class_name})"
        if pose.class_name not in known:
            problems.append(f"{where}: class not served (served: {sorted(known)})")
        for name, value in (("score", pose.score), ("visibility", pose.visibility)):
            if not 0.0 <= value <= 1.0:
                problems.append(f"{where}: {name} {value} outside [0, 1]")
        if pose.matrix.shape != (4, 4) or not np.all(np.isfinite(pose.matrix)):
            problems.append(f"{where}: matrix is not 16 finite numbers")
            continue
        R, t = pose.matrix[:3, :3], pose.matrix[:3, 3]
        if not np.allclose(pose.matrix[3], [0.0, 0.0, 0.0, 1.0]):
            problems.append(f"{where}: matrix bottom row {pose.matrix[3].tolist()} is not 0 0 0 1")
        if not np.allclose(R @ R.T, np.eye(3), atol=_ROT_TOL) or abs(np.linalg.det(R) - 1.0) > _ROT_TOL:
            problems.append(f"{where}: matrix rotation is not a rotation")
        if not np.allclose(t, pose.position, atol=_POS_TOL):
            problems.append(f"{where}: position {pose.position.tolist()} != matrix translation {t.tolist()}")
        norm = float(np.linalg.norm(pose.quaternion))
        if abs(norm - 1.0) > _ROT_TOL:
            problems.append(f"{where}: quaternion norm {norm:.6f} != 1")
        elif not np.allclose(quaternion_to_matrix(pose.quaternion / norm), R, atol=10 * _ROT_TOL):
            problems.append(f"{where}: quaternion (x, y, z, w) does not match the matrix rotation")
    return problems


@dataclass(frozen=True)
class Accuracy:
    """Siléane matching summed over classes: true / false positives and the instances to find."""

    true_positives: int
    false_positives: int
    to_find: int

    @property
    def recall(self) -> float:
        return self.true_positives / self.to_find if self.to_find else float("nan")

    @property
    def precision(self) -> float:
        counted = self.true_positives + self.false_positives
        return self.true_positives / counted if counted else float("nan")


def accuracy(
    poses: Sequence[Pose],
    gt_class: npt.NDArray[np.integer],
    gt_R: npt.NDArray[np.float64],
    gt_t: npt.NDArray[np.float64],
    gt_occlusion: npt.NDArray[np.floating],
    class_names: Sequence[str],
    objects: dict[str, Any],
) -> Accuracy:
    """Match ``poses`` to the ground truth per class with the Siléane criterion.

    Args:
        poses: the detections (any order; ranked by score inside).
        gt_class: (M,) class index 1..C of each instance, ``class_names[k - 1]`` for index ``k``.
        gt_R: (M, 3, 3); gt_t: (M, 3); gt_occlusion: (M,) in [0, 1].
        class_names: the C served class names.
        objects: catalog entries by name (``ObjectSpec``: ``Lambda``, ``symmetry``, ``diameter_m``).

    Raises:
        ValueError: the ground-truth arrays disagree in length.
    """
    from slprnet.evaluation.sileane_ap import match_scene

    gt_class = np.asarray(gt_class).reshape(-1)
    m = gt_class.shape[0]
    if np.shape(gt_R) != (m, 3, 3) or np.shape(gt_t) != (m, 3) or np.shape(gt_occlusion) != (m,):
        raise ValueError(
            f"ground truth shapes {np.shape(gt_R)}, {np.shape(gt_t)}, {np.shape(gt_occlusion)} "
            f"do not match {m} classes"
        )
    tp = fp = to_find = 0
    for k, name in enumerate(class_names, start=1):
        spec = objects[name]
        mine = [p for p in poses if p.class_name == name]
        sel = gt_class == k
        match = match_scene(
            np.array([p.matrix[:3, :3] for p in mine]).reshape(-1, 3, 3),
            np.array([p.matrix[:3, 3] for p in mine]).reshape(-1, 3),
            np.array([p.score for p in mine], dtype=np.float64),
            np.asarray(gt_R)[sel],
            np.asarray(gt_t)[sel],
            np.asarray(gt_occlusion)[sel],
            spec.Lambda,
            spec.symmetry,
            threshold=0.1 * spec.diameter_m,
        )
        tp += match.true_positives
        fp += match.false_positives
        to_find += match.n_to_find
    return Accuracy(true_positives=tp, false_positives=fp, to_find=to_find)


def make_scene(class_names: Sequence[str], n_objects: int, seed: int) -> dict[str, Any]:
    """A ``hard``-preset bin (a noisy pile, as in the shipped model's test split) of ``n_objects`` parts of
    one of ``class_names``: the shard arrays. (The ``easy`` preset spreads a few parts flat over a wide
    floor, which the shipped model never saw in training.)"""
    from slprnet.objects.catalog import load_catalog
    from slprnet.scenes.generator import SceneGenerator
    from slprnet.scenes.presets import apply_preset
    from slprnet.scenes.scene_object import SceneObject

    catalog = load_catalog()
    objects = [SceneObject.from_spec(catalog.get(name)) for name in class_names]
    config = apply_preset(
        "hard", objects, {"min_objects": n_objects, "max_objects": n_objects, "mode": "single"}
    )
    generator = SceneGenerator(objects, config, nthreads=1)
    try:
        return generator.generate(0, seed)
    finally:
        generator.close()


def run_checks(args: argparse.Namespace) -> dict[str, Any]:
    """Run the checks; the summary's ``problems`` list is empty when every one passed."""
    from slprnet_client import PoseClient

    from slprnet.objects.catalog import load_catalog

    http = PoseClient(args.http, api_key=args.api_key, timeout=args.timeout)
    grpc = PoseClient(f"grpc://{args.grpc}", api_key=args.api_key, timeout=args.timeout)
    try:
        info = http.model_info()
        class_names = list(info.class_names)
        start = time.perf_counter()
        scene = make_scene(class_names, args.objects, args.seed)
        scene_s = time.perf_counter() - start
        catalog = load_catalog()
        objects = {name: catalog.get(name) for name in class_names}
        summary: dict[str, Any] = {
            "model": {"name": info.name, "version": info.version, "classes": class_names},
            "scene": {
                "instances": len(scene["inst_class"]),
                "to_find": int(np.sum(scene["inst_occlusion"] <= 0.5)),
                "seconds": round(scene_s, 2),
            },
            "problems": [],
        }
        intrinsics = dict(zip(("fx", "fy", "cx", "cy"), (float(v) for v in scene["intrinsics"]), strict=True))
        requests = {
            "http_cloud": lambda: http.estimate(
                scene["points"], frame_id="check-http", min_score=args.min_score
            ),
            "grpc_depth": lambda: grpc.estimate_depth(
                scene["depth"],
                intrinsics,
                float(scene["depth_scale"]),
                frame_id="check-grpc",
                min_score=args.min_score,
            ),
        }
        for label, send in requests.items():
            start = time.perf_counter()
            answer = send()
            ms = (time.perf_counter() - start) * 1000.0
            poses = [pose_from_sdk(d) for d in answer.detections]
            problems = [f"{label}: {p}" for p in contract_problems(poses, class_names)]
            if answer.units != "m":
                problems.append(f"{label}: units {answer.units!r}, expected 'm'")
            if answer.frame_id != f"check-{label.split('_')[0]}":
                problems.append(f"{label}: frame_id {answer.frame_id!r} not echoed")
            if len(poses) < args.min_detections:
                problems.append(f"{label}: {len(poses)} detections, expected at least {args.min_detections}")
            result: dict[str, Any] = {
                "detections": len(poses),
                "client_ms": round(ms, 1),
                "server_ms": round(float(answer.timing_ms.get("total", float("nan"))), 1),
            }
            if args.min_recall > 0 or args.min_precision > 0:
                acc = accuracy(
                    poses,
                    scene["inst_class"],
                    scene["inst_R"],
                    scene["inst_t"],
                    scene["inst_occlusion"],
                    class_names,
                    objects,
                )
                result.update(
                    true_positives=acc.true_positives,
                    false_positives=acc.false_positives,
                    recall=round(acc.recall, 3),
                    precision=round(acc.precision, 3),
                )
                if not acc.recall >= args.min_recall:  # also catches nan (nothing to find)
                    problems.append(f"{label}: recall {acc.recall:.3f} < {args.min_recall}")
                if not acc.precision >= args.min_precision:
                    problems.append(f"{label}: precision {acc.precision:.3f} < {args.min_precision}")
            summary[label] = result
            summary["problems"].extend(problems)
        return summary
    finally:
        http.close()
        grpc.close()


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--http", default="http://127.0.0.1:8000", help="HTTP base URL")
    parser.add_argument("--grpc", default="127.0.0.1:50051", help="gRPC target host:port")
    parser.add_argument("--api-key", default=None, help="the service's API key, when it requires one")
    parser.add_argument("--objects", type=int, default=20, help="parts in the bin (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default %(default)s)")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds per request")
    parser.add_argument("--min-detections", type=int, default=0, help="fail below this many detections")
    parser.add_argument(
        "--min-score",
        type=float,
        default=0.3,
        help="ask only for detections scoring at least this (a robot's operating point; default %(default)s)",
    )
    parser.add_argument("--min-recall", type=float, default=0.0, help="fail below this recall (0: no check)")
    parser.add_argument("--min-precision", type=float, default=0.0, help="fail below this precision")
    args = parser.parse_args(argv)
    if args.objects < 1:
        parser.error("--objects must be at least 1")
    try:
        summary = run_checks(args)
    except Exception as exc:  # the service is unreachable or answered an error: say which, exit 2
        print(f"scene_check: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    for problem in summary["problems"]:
        print(f"scene_check: FAIL: {problem}", file=sys.stderr)
    return 1 if summary["problems"] else 0


if __name__ == "__main__":
    sys.exit(main())
