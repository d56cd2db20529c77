"""OpenCV's point-pair-feature detector (Drost et al. 2010) + the pipeline's ICP: the PPF baseline.

Conventions: metres in and out; camera frame OpenCV optical, camera at the origin; poses ``T_camera_object``
of the catalog mesh frame (``p_camera = R @ p_object + t``). Inside, OpenCV works in **millimetres**: its
hash tables quantise distances, and in metres its poses on easy bins are much worse. Lengths below are
factors of the object diameter ``d``.

Per scene: back-project the depth image, remove the bin (as for FPFH,
:func:`slprnet.evaluation.baselines.bin_removal.remove_bin`), then per requested class:

1. the model: the catalog mesh sampled densely (20 000 points with outward normals), thinned to a
   ``sampling_factor`` grid (0.05 d) and trained with ``PPF3DDetector(relativeSamplingStep=0.05,
   relativeDistanceStep=0.05, numAngles=30)`` — once per object and parameters, kept in memory for the
   process (:func:`trained_detector`);
2. the scene: the bin-free points thinned to the same grid, normals oriented to the camera (radius 0.1 d),
   matched with ``relativeSceneSampleStep = 1/5`` (every fifth point is a reference point). OpenCV's own
   scene sampling (``relativeSceneDistance``) is relative to the scene's bounding box per axis, not to the
   model, so it is set to half our voxel over the scene's extent and leaves our sampling as it is;
3. OpenCV's pose clustering is fixed (``setSearchParams`` is not exposed) and averages quaternions plainly,
   so its output holds many near-copies of each instance. The hypotheses are taken by decreasing votes; one
   within ``raw_duplicate_factor`` (0.15 d, pose distance) of an accepted detection is skipped without ICP;
   the others are refined with the pipeline's ICP (:func:`slprnet.pipeline.refine.refine_pose`, default
   :class:`~slprnet.pipeline.config.IcpConfig`, on the whole full-resolution cloud — exactly as SLPRNet's
   instances), at most ``max_refined`` per class and scene;
4. score = ICP fitness (the fraction of the camera-facing model points with a scene point within the final
   ICP distance; without ICP, votes over the class's best votes); kept at ``min_fitness`` (0.3) or more;
   of two within the protocol's 0.1 d only the better stays; last, as for FPFH, detections that mostly
   explain the points of a better one are dropped (near-copies ICP left apart, another class on the
   same part).

OpenCV's own ICP is not used: with its 6 pyramid levels it drags good poses onto neighbours.
Matching is single-threaded and costs seconds per class on a thinned bin; each scene is capped at
``time_budget_s`` (checked between OpenCV calls and ICP runs; the detector's ``stats`` count capped scenes).
Measured on two hard test scenes with all five classes searched: 25-42 s per scene on one core (the first
scene includes training the five models, 1.5-2 s each at these settings).
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from slprnet.evaluation.baselines.bin_removal import BinRemovalConfig
from slprnet.evaluation.baselines.clouds import oriented_normals, point_cloud
from slprnet.evaluation.baselines.common import (
    BaselineDetector,
    Candidate,
    Deadline,
    add_or_replace,
    duplicate_index,
)
from slprnet.objects.catalog import Catalog, ObjectSpec
from slprnet.pipeline.config import IcpConfig
from slprnet.pipeline.refine import SceneCloud

__all__ = ["PpfConfig", "PpfDetector", "trained_detector"]

MM_PER_M = 1000.0


@dataclass(frozen=True)
class PpfConfig:
    """Parameters of the PPF baseline (lengths are x the object diameter ``d``).

    Attributes:
        sampling_factor: model and scene grid (0.05 d), and OpenCV's ``relativeSamplingStep``.
        distance_step: OpenCV's ``relativeDistanceStep`` (point-pair distance quantisation, x model size).
        num_angles: OpenCV's ``numAngles`` (angle quantisation of the features and of the voting).
        model_samples: dense surface samples of the model before thinning.
        scene_sample_step: OpenCV's ``relativeSceneSampleStep``: the share of scene points used as
            reference points (1/5).
        normal_radius_factor, normal_max_nn: scene normal estimation neighbourhood.
        max_refined: hypotheses refined by ICP per class and scene at most (by decreasing votes).
        raw_duplicate_factor: a raw hypothesis within this x d (pose distance) of an accepted detection is
            skipped without ICP (OpenCV's clustering leaves near-copies; ICP brings them together).
        min_fitness: detections scoring below this are dropped.
        duplicate_factor: of two detections of a class within this x d, only the better is kept.
        time_budget_s: per-scene cap (None: none).
    """

    sampling_factor: float = 0.05
    distance_step: float = 0.05
    num_angles: int = 30
    model_samples: int = 20000
    scene_sample_step: float = 0.2
    normal_radius_factor: float = 0.1
    normal_max_nn: int = 30
    max_refined: int = 60
    raw_duplicate_factor: float = 0.15
    min_fitness: float = 0.3
    duplicate_factor: float = 0.1
    time_budget_s: float | None = 180.0

    def __post_init__(self) -> None:
        for name in ("sampling_factor", "distance_step", "scene_sample_step", "normal_radius_factor"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in (0, 1], got {getattr(self, name)}")
        if self.num_angles < 4 or self.max_refined < 1:
            raise ValueError(
                f"num_angles must be >= 4 and max_refined >= 1, got {self.num_angles}, {self.max_refined}"
            )

    def training_key(self) -> tuple[float, float, int, int]:
        return (self.sampling_factor, self.distance_step, self.num_angles, self.model_samples)


# Training costs seconds (a finer grid: tens of seconds) per object and does not depend on the scene.
_TRAINED: dict[tuple[Any, ...], Any] = {}
_TRAINED_LOCK = threading.Lock()


def _oriented_array(points_m: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """OpenCV's (N, 6) float32 ``x y z nx ny nz`` in millimetres."""
    return np.ascontiguousarray(np.hstack([points_m * MM_PER_M, normals]), dtype=np.float32)


def _nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation nearest to a (3, 3) matrix (OpenCV's averaged quaternions leave it slightly off)."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    return U @ D @ Vt


def trained_detector(spec: ObjectSpec, config: PpfConfig) -> Any:
    """A ``cv2.ppf_match_3d.PPF3DDetector`` trained on ``spec`` (cached per object file and parameters)."""
    import cv2

    stat = spec.mesh_path.stat()
    key = (spec.name, str(spec.mesh_path), stat.st_mtime_ns, stat.st_size, *config.training_key())
    with _TRAINED_LOCK:
        detector = _TRAINED.get(key)
        if detector is None:
            points, normals = spec.sample_surface_with_normals(config.model_samples, seed=0)
            cloud = point_cloud(points, normals).voxel_down_sample(config.sampling_factor * spec.diameter_m)
            cloud.normalize_normals()
            detector = cv2.ppf_match_3d.PPF3DDetector(
                config.sampling_factor, config.distance_step, config.num_angles
            )
            detector.trainModel(_oriented_array(np.asarray(cloud.points), np.asarray(cloud.normals)))
            _TRAINED[key] = detector
        return detector


class PpfDetector(BaselineDetector):
    """The PPF + ICP baseline, a :class:`~slprnet.evaluation.runner.Detector`.

    Args:
        config: parameters (:class:`PpfConfig`).
        icp: refine with the pipeline's ICP (``False``: OpenCV's poses, scored by relative votes).
        icp_config, bin_removal, catalog: see :class:`~slprnet.evaluation.baselines.common.BaselineDetector`.
    """

    def __init__(
        self,
        config: PpfConfig | None = None,
        icp: bool = True,
        icp_config: IcpConfig | None = None,
        bin_removal: BinRemovalConfig | None = None,
        catalog: Catalog | None = None,
    ) -> None:
        self.config = config or PpfConfig()
        super().__init__(icp, icp_config, bin_removal, catalog, self.config.time_budget_s)
        self.name = "ppf" if icp else "ppf (no ICP)"

    def parameters(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self.config), "units": "mm inside OpenCV"}

    def search(
        self, spec: ObjectSpec, objects: np.ndarray, full: SceneCloud, deadline: Deadline
    ) -> list[Candidate]:
        """Instances of ``spec`` among the (P, 3) bin-free points: match once, refine by votes."""
        cfg = self.config
        d = spec.diameter_m
        voxel = cfg.sampling_factor * d
        scene = np.asarray(point_cloud(objects).voxel_down_sample(voxel).points)
        if len(scene) < 10 or deadline.expired():
            return []
        normals = oriented_normals(scene, cfg.normal_radius_factor * d, cfg.normal_max_nn)
        detector = trained_detector(spec, cfg)
        if deadline.expired():
            return []
        extent = float(np.max(np.ptp(scene, axis=0)))
        results = detector.match(_oriented_array(scene, normals), cfg.scene_sample_step, 0.5 * voxel / extent)
        self.stats["hypotheses"] += len(results)
        if not results:
            return []
        votes = np.array([float(r.numVotes) for r in results])
        found: list[Candidate] = []
        refined = 0
        for i in np.argsort(-votes, kind="stable"):
            if refined >= cfg.max_refined or deadline.expired():
                break
            T = np.asarray(results[i].pose, dtype=np.float64)
            if not np.all(np.isfinite(T)):
                continue
            R, t = _nearest_rotation(T[:3, :3]), T[:3, 3] / MM_PER_M
            if duplicate_index(R, t, found, spec, cfg.raw_duplicate_factor) is not None:
                continue
            refined += 1
            R, t, score = self.refine(full, spec, R, t, votes[i] / votes.max())
            if score < cfg.min_fitness:
                continue
            add_or_replace(found, self.candidate(spec, R, t, score), spec, cfg.duplicate_factor)
        return found
