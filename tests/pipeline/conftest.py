"""Shared fixtures of the pipeline tests: catalog objects, a tiny ray-cast depth camera, a stand-in
rotation-stage network, and the ray-cast bin scene with its ground-truth runner that the PoseEstimator
tests (test_pipeline_estimator.py, test_pipeline_search.py, test_pipeline_tracking.py) share."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from slprnet.geometry.rotations import axis_angle_to_matrix, geodesic_angle
from slprnet.objects.catalog import ObjectSpec, load_catalog
from slprnet.pipeline.estimator import ModelInfo, PoseEstimator, PostprocessConfig

# A small camera keeps ray casting at a few milliseconds: 320 x 240, ~63° horizontal field of view.
WIDTH, HEIGHT = 320, 240
FX = FY = 260.0
CX, CY = 159.5, 119.5


@dataclass
class Frame:
    depth: np.ndarray  # (H, W) float32 metres, 0 = no hit
    labels: np.ndarray  # (H, W) int32: instance index, -1 floor, -2 nothing
    points: np.ndarray  # (M, 3) float64 valid pixels, row-major
    point_labels: np.ndarray  # (M,)


def render(
    objects: Sequence[tuple[ObjectSpec, np.ndarray, np.ndarray]], floor_z: float | None = None
) -> Frame:
    """Ray-cast objects at poses (R, t) (camera frame), optionally in front of a floor at depth floor_z."""
    scene = o3d.t.geometry.RaycastingScene()
    ids = {}
    for i, (obj, R, t) in enumerate(objects):
        mesh = obj.load_mesh()
        verts = np.asarray(mesh.vertices) @ R.T + t
        gid = scene.add_triangles(
            o3d.core.Tensor(verts.astype(np.float32)),
            o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
        )
        ids[gid] = i
    if floor_z is not None:
        s = 2.0
        verts = np.array([[-s, -s, floor_z], [s, -s, floor_z], [s, s, floor_z], [-s, s, floor_z]], np.float32)
        gid = scene.add_triangles(
            o3d.core.Tensor(verts), o3d.core.Tensor(np.array([[0, 1, 2], [0, 2, 3]], np.uint32))
        )
        ids[gid] = -1
    u, v = np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT))
    dirs = np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u, dtype=float)], axis=-1).reshape(-1, 3)
    rays = np.concatenate([np.zeros_like(dirs), dirs], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)
    t_hit = hit["t_hit"].numpy()
    gids = hit["geometry_ids"].numpy().astype(np.int64)
    valid = np.isfinite(t_hit)
    labels = np.full(len(t_hit), -2, dtype=np.int32)
    labels[valid] = [ids[g] for g in gids[valid]]
    depth = np.where(valid, t_hit, 0.0).astype(np.float32)
    points = dirs[valid] * t_hit[valid, None]
    return Frame(depth.reshape(HEIGHT, WIDTH), labels.reshape(HEIGHT, WIDTH), points, labels[valid])


@pytest.fixture(scope="session")
def catalog():
    return load_catalog(include_user=False)


@pytest.fixture(scope="session")
def bunny(catalog) -> ObjectSpec:
    return catalog.get("bunny")


class PeakedRotationNetwork:
    """A stand-in rotation-stage network (the stage's injected dependency) whose logits peak at one grid
    rotation per class index: ``peaks[class] = grid row``."""

    def __init__(self, grid: np.ndarray, peaks: dict[int, int], crop_points: int = 64) -> None:
        self.grid, self.peaks, self.crop_points, self.calls = grid, peaks, crop_points, 0

    def __call__(self, points: np.ndarray, view: np.ndarray, classes: np.ndarray) -> np.ndarray:
        self.calls += 1
        assert points.shape[1:] == (self.crop_points, 3) and view.shape == (len(points), 3)
        logits = np.zeros((len(points), len(self.grid)))
        for i, c in enumerate(classes):
            logits[i, self.peaks[int(c)]] = 20.0
        return logits


# PoseEstimator end to end on a ray-cast bin scene, with a runner that answers from the ground truth.
#
# The runner stands in for a trained network (it is the estimator's injected dependency, not our code):
# each sampled point gets its true instance's class, a centre with 2 mm noise, a rotation 3° off and the
# paper's visibility. Everything after the network — resampling, clustering, aggregation, ICP — is real.

N_POINTS, K = 4096, 2048


class OracleRunner:
    """Ground-truth predictions for the points it is given (looked up in the labelled render); with
    ``rotation_off_deg`` every rotation is turned that far about the camera's x axis, like a network that
    places parts well but has not learned their rotations."""

    def __init__(
        self, points, labels, truth, num_classes, seed=0, rotation_off_deg=0.0, mislabel=None, hesitate=None
    ):
        self.mislabel = mislabel  # (true class, class it is mostly called), like a confused network
        self.hesitate = hesitate  # (true class, runner-up class): right, but not sure
        self.turn = axis_angle_to_matrix(np.array([np.deg2rad(rotation_off_deg), 0.0, 0.0]))
        self.tree = cKDTree(points)
        self.labels = labels
        self.truth = truth  # per instance: (class_index, R, t)
        self.num_classes = num_classes
        self.rng = np.random.default_rng(seed)
        self.batch_sizes = []

    def __call__(self, batch):
        self.batch_sizes.append(batch.shape[0])
        assert batch.dtype == np.float32 and batch.shape[1:] == (N_POINTS, 3)
        out = {k: [] for k in ("sample_index", "class_logits", "center", "rotation", "visibility")}
        for cloud in batch:
            idx = np.sort(self.rng.choice(N_POINTS, K, replace=False))
            _, nearest = self.tree.query(cloud[idx])
            inst = self.labels[nearest]
            counts = np.bincount(inst[inst >= 0], minlength=len(self.truth))
            logits = np.zeros((K, self.num_classes + 1), np.float32)
            center = np.zeros((K, 3), np.float32)
            rotation = np.tile(np.eye(3, dtype=np.float32), (K, 1, 1))
            vis = np.zeros(K, np.float32)
            for i, (cls, R, t) in enumerate(self.truth):
                m = inst == i
                logits[m, cls] = 5.0
                if self.mislabel is not None and cls == self.mislabel[0]:
                    logits[m, cls], logits[m, self.mislabel[1]] = 4.0, 5.0
                if self.hesitate is not None and cls == self.hesitate[0]:
                    logits[m, self.hesitate[1]] = 4.0
                center[m] = t + self.rng.normal(0, 0.002, (m.sum(), 3))
                axes = self.rng.normal(size=(m.sum(), 3))
                axes *= np.deg2rad(3.0) / np.linalg.norm(axes, axis=1, keepdims=True)
                rotation[m] = self.turn @ R @ axis_angle_to_matrix(axes)
                vis[m] = counts[i] / counts.max()
            logits[inst < 0, 0] = 5.0
            for key, value in zip(out, (idx, logits, center, rotation, vis), strict=True):
                out[key].append(value)
        return {k: np.stack(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def scene(catalog):
    bunny, duck = catalog.get("bunny"), catalog.get("duck")
    truth_objects = [
        (bunny, 1, axis_angle_to_matrix(np.array([0.4, -0.9, 0.3])), np.array([-0.1, 0.0, 0.6])),
        (duck, 2, axis_angle_to_matrix(np.array([-1.2, 0.2, 0.5])), np.array([0.0, 0.02, 0.6])),
        (bunny, 1, axis_angle_to_matrix(np.array([2.0, 0.3, -0.4])), np.array([0.1, -0.02, 0.6])),
    ]
    far = max((np.asarray(o.load_mesh().vertices) @ R.T + t)[:, 2].max() for o, _, R, t in truth_objects)
    frame = render([(o, R, t) for o, _, R, t in truth_objects], floor_z=far + 0.001)
    truth = [(cls, R, t) for _, cls, R, t in truth_objects]
    info = ModelInfo(
        name="oracle",
        version="0",
        class_names=("bunny", "duck"),
        symmetries=("none", "none"),
        n_points=N_POINTS,
        k=K,
    )
    return frame, truth, info, {"bunny": bunny, "duck": duck}


def make(
    scene,
    rotation_off_deg=0.0,
    mislabel=None,
    hesitate=None,
    workers=0,
    rotation_stage=None,
    calibration=None,
    segment_stage=None,
    **config,
):
    frame, truth, info, objects = scene
    runner = OracleRunner(
        frame.points,
        frame.point_labels,
        truth,
        info.num_classes,
        rotation_off_deg=rotation_off_deg,
        mislabel=mislabel,
        hesitate=hesitate,
    )
    estimator = PoseEstimator(
        runner,
        info,
        objects,
        PostprocessConfig(**config),
        workers=workers,
        rotation_stage=rotation_stage,
        calibration=calibration,
        segment_stage=segment_stage,
    )
    return estimator, runner


@pytest.fixture
def searched(monkeypatch: pytest.MonkeyPatch) -> list[np.ndarray]:
    """The centres the pose search is run from, as the estimator calls it (the real search runs; each call
    is only recorded)."""
    from slprnet.pipeline import search as search_module

    calls: list[np.ndarray] = []
    search = search_module.search_instance

    def counted(scene_cloud, R, t, *args, **kwargs):  # type: ignore[no-untyped-def]
        calls.append(np.array(t))
        return search(scene_cloud, R, t, *args, **kwargs)

    monkeypatch.setattr(search_module, "search_instance", counted)
    return calls


def match(instances, truth):
    """For each true instance, the found instance nearest to it and its translation / rotation errors."""
    out = []
    for cls, R, t in truth:
        inst = min(instances, key=lambda i: np.linalg.norm(i.t - t))
        out.append((inst, np.linalg.norm(inst.t - t), np.rad2deg(geodesic_angle(inst.R, R)), cls))
    return out
