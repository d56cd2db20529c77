"""Run a detector over a scene dataset and score it with the Siléane protocol and ADD/ADD-S.

Every method (SLPRNet, the PPF and FPFH baselines) implements :class:`Detector`, so all of them run on the
same scenes, through the same scoring code, and are timed the same way (wall time of ``detect`` per scene).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from scipy.spatial import cKDTree

from slprnet.evaluation.add import add_distance, adds_distance
from slprnet.evaluation.scores import ScoredDetections, distractor_fraction, outcomes_in_input_order
from slprnet.evaluation.sileane_ap import FP, SceneMatch, average_precision, match_scene
from slprnet.geometry.pose_distance import pose_distance_matrix
from slprnet.geometry.symmetry import Symmetry, parse_symmetry
from slprnet.pipeline.types import ScoreFeatures
from slprnet.scenes.shard import Dataset, Scene

MAX_OCCLUSION = 0.5
THRESHOLD_FACTOR = 0.1  # of the diameter, for AP, ADD and ADD-S alike
ADD_MODEL_POINTS = 1000


@dataclass(frozen=True)
class Detection:
    """One detected instance: class name, pose ``T_camera_object`` (R (3,3), t (3,)), score, and what the
    score was computed from (a method that says, e.g. SLPRNet's :class:`ScoreFeatures`; else None)."""

    class_name: str
    R: np.ndarray
    t: np.ndarray
    score: float
    features: ScoreFeatures | None = None


class Detector(Protocol):
    """A pose-estimation method under evaluation."""

    name: str

    def detect(self, scene: Scene, class_names: Sequence[str]) -> list[Detection]:
        """Detections of the given classes in one scene."""
        ...


@dataclass
class ObjectEval:
    """What the scorer needs of one object: symmetry, inertia, diameter and model points (P,3)."""

    name: str
    symmetry: Symmetry
    Lambda: np.ndarray
    diameter_m: float
    model_points: np.ndarray


def objects_of_dataset(dataset: Dataset, seed: int = 0) -> dict[str, ObjectEval]:
    """The scoring description of each object, from the exact meshes stored with the dataset."""
    import trimesh

    out: dict[str, ObjectEval] = {}
    for name in dataset.object_names:
        info = dataset.object_info(name)
        vertices, faces = dataset.object_mesh(name)
        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
        pts, _ = trimesh.sample.sample_surface_even(mesh, ADD_MODEL_POINTS, seed=seed)
        if len(pts) < ADD_MODEL_POINTS // 2:
            pts, _ = trimesh.sample.sample_surface(mesh, ADD_MODEL_POINTS, seed=seed)
        out[name] = ObjectEval(
            name=name,
            symmetry=parse_symmetry(str(info["symmetry"])),
            Lambda=np.asarray(info["Lambda"], dtype=np.float64),
            diameter_m=float(info["diameter_m"]),
            model_points=np.asarray(pts, dtype=np.float64),
        )
    return out


@dataclass
class _ObjectTally:
    matches: list[SceneMatch] = field(default_factory=list)
    add_ok: int = 0
    adds_ok: int = 0
    scored: int = 0
    scenes: int = 0


def _add_metrics(
    obj: ObjectEval, dets: list[Detection], gt_R: np.ndarray, gt_t: np.ndarray, to_find: np.ndarray
) -> tuple[int, int, int]:
    """ADD / ADD-S successes over the instances to find; each takes its nearest detection (pose distance)."""
    n = int(np.sum(to_find))
    if n == 0:
        return 0, 0, 0
    if not dets:
        return 0, 0, n
    det_R = np.stack([d.R for d in dets])
    det_t = np.stack([d.t for d in dets])
    dist = pose_distance_matrix(det_R, det_t, gt_R, gt_t, obj.Lambda, obj.symmetry)
    thr = THRESHOLD_FACTOR * obj.diameter_m
    add_ok = adds_ok = 0
    for j in np.flatnonzero(to_find):
        i = int(np.argmin(dist[:, j]))
        add_ok += add_distance(det_R[i], det_t[i], gt_R[j], gt_t[j], obj.model_points) < thr
        adds_ok += adds_distance(det_R[i], det_t[i], gt_R[j], gt_t[j], obj.model_points) < thr
    return add_ok, adds_ok, n


def evaluate(
    detector: Detector,
    dataset: Dataset,
    limit: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Score ``detector`` on ``dataset``; returns the report dictionary (see :func:`write_report`)."""
    objects = objects_of_dataset(dataset)
    names = dataset.object_names
    tallies = {name: _ObjectTally() for name in names}
    seconds: list[float] = []
    occlusions: list[float] = []
    n = len(dataset) if limit is None else min(limit, len(dataset))
    per_scene: list[list[Detection]] = []
    scored = ScoredDetections.empty()
    for index in range(n):
        scene = dataset[index]
        start = time.perf_counter()
        detections = detector.detect(scene, names)
        seconds.append(time.perf_counter() - start)
        per_scene.append(detections)
        occlusions.extend(float(o) for o in scene.inst_occlusion)
        has_distractors = bool(np.any(scene.instance_image <= -2))
        # One index of the scene's cloud for every class's false detections on distractors.
        cloud_tree = cKDTree(scene.points) if has_distractors else None
        scored.frames += 1
        scored.frames_with_distractors += int(has_distractors)
        for class_index, name in enumerate(names, start=1):
            sel = scene.inst_class == class_index
            dets = [d for d in detections if d.class_name == name]
            if not np.any(sel) and not dets:
                continue
            obj = objects[name]
            tally = tallies[name]
            tally.scenes += int(np.any(sel))
            gt_R, gt_t, gt_occ = scene.inst_R[sel], scene.inst_t[sel], scene.inst_occlusion[sel]
            match = match_scene(
                np.stack([d.R for d in dets]) if dets else np.zeros((0, 3, 3)),
                np.stack([d.t for d in dets]) if dets else np.zeros((0, 3)),
                np.array([d.score for d in dets], dtype=np.float64),
                gt_R,
                gt_t,
                gt_occ,
                obj.Lambda,
                obj.symmetry,
                THRESHOLD_FACTOR * obj.diameter_m,
                MAX_OCCLUSION,
            )
            tally.matches.append(match)
            outcome = outcomes_in_input_order(match)
            false = outcome == FP
            on_distractor = np.zeros(len(dets), dtype=bool)
            if false.any() and has_distractors:
                share = distractor_fraction(
                    scene,
                    np.stack([d.t for d in dets])[false],
                    np.full(int(false.sum()), obj.diameter_m / 2),
                    cloud_tree,
                )
                on_distractor[false] = share > 0.5
            scored.add(
                name,
                [d.score for d in dets],
                outcome.tolist(),
                on_distractor.tolist(),
                [d.features for d in dets],
            )
            a, s, k = _add_metrics(obj, dets, gt_R, gt_t, gt_occ <= MAX_OCCLUSION)
            tally.add_ok += a
            tally.adds_ok += s
            tally.scored += k
        if progress is not None:
            progress(index + 1, n)

    per_object: dict[str, Any] = {}
    curves: dict[str, Any] = {}
    for name in names:
        tally = tallies[name]
        if tally.scenes == 0:
            continue
        ap = average_precision(tally.matches)
        symmetric = objects[name].symmetry.kind != "none"
        per_object[name] = {
            "ap": round(ap.ap, 4),
            "add": None if symmetric or tally.scored == 0 else round(tally.add_ok / tally.scored, 4),
            "adds": None if tally.scored == 0 else round(tally.adds_ok / tally.scored, 4),
            "scenes": tally.scenes,
            "instances": ap.instances,
            "true_positives": ap.true_positives,
            "false_positives": ap.false_positives,
            "symmetry": objects[name].symmetry.to_spec(),
            "diameter_m": objects[name].diameter_m,
        }
        curves[name] = {"recall": ap.recall, "precision": ap.precision}
    occ = np.asarray(occlusions, dtype=np.float64)
    hist, edges = np.histogram(occ, bins=10, range=(0.0, 1.0))
    return {
        "method": detector.name,
        "mean_ap": round(float(np.mean([o["ap"] for o in per_object.values()])), 4) if per_object else 0.0,
        "objects": per_object,
        "seconds_per_scene": round(float(np.median(seconds)), 4) if seconds else None,
        "seconds_per_scene_mean": round(float(np.mean(seconds)), 4) if seconds else None,
        "scenes": n,
        "protocol": {
            "name": "siléane-ap (Brégier et al. 2017)",
            "distance_threshold": f"{THRESHOLD_FACTOR} x diameter",
            "max_occlusion": MAX_OCCLUSION,
            "add_threshold": f"{THRESHOLD_FACTOR} x diameter",
        },
        "occlusion": {
            "mean": round(float(occ.mean()), 4) if occ.size else None,
            "share_above_0.5": round(float(np.mean(occ > 0.5)), 4) if occ.size else None,
            "histogram": {"edges": [round(e, 2) for e in edges.tolist()], "counts": hist.tolist()},
            "instances": int(occ.size),
        },
        "scores": scored.summary(),
        "_curves": curves,
        "_scored": scored,
        "_detections": per_scene,
    }
