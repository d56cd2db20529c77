"""The evidence a pose is scored on: a pose fitted to a face of something larger shows that face running on
around it; a part lying on the floor ends at its outline, though the depth confirms both alike."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import render

from slprnet.geometry.rotations import axis_angle_to_matrix
from slprnet.pipeline.calibration import CALIBRATION_FILENAME, ScoreCalibration
from slprnet.pipeline.model_surface import ModelSurface, SurfaceCache
from slprnet.pipeline.refine import SceneCloud
from slprnet.pipeline.score_features import score_features
from slprnet.pipeline.types import Instance

FLOOR = 0.6
ARTIFACTS = Path(__file__).resolve().parents[2] / "model_export" / "artifacts"


class Box:
    """A distractor: a 25 x 25 x 8 cm box, no catalog part."""

    name = "box"

    def load_mesh(self) -> trimesh.Trimesh:
        return trimesh.creation.box(extents=(0.25, 0.25, 0.08))


@pytest.fixture(scope="module")
def brick_scene(catalog):
    """A brick lying flat on the floor and a box beside it; the brick's true pose and a pose of it sunk
    into the box's top face (its upper face flush with the box's, which the depth confirms everywhere)."""
    brick = catalog.get("brick")
    extents = brick.load_mesh().extents
    flat = {0: np.array([0.0, np.pi / 2, 0.0]), 1: np.array([np.pi / 2, 0.0, 0.0]), 2: np.zeros(3)}
    R = axis_angle_to_matrix(flat[int(np.argmin(extents))])
    z = (np.asarray(brick.load_mesh().vertices) @ R.T)[:, 2]
    on_floor = np.array([-0.15, 0.0, FLOOR - z.max()])
    box_top = FLOOR - 0.08
    in_face = np.array([0.1, 0.0, box_top - z.min()])
    frame = render([(brick, R, on_floor), (Box(), np.eye(3), np.array([0.1, 0.0, FLOOR - 0.04]))], FLOOR)
    return brick, R, on_floor, in_face, SceneCloud(frame.points)


def _instance(R: np.ndarray, t: np.ndarray, scene: SceneCloud) -> Instance:
    return Instance("brick", 1, R, t, 0.95, 1.0, 10, segment=scene.crop(t, 0.03))


def test_a_pose_on_a_face_of_something_larger_shows_the_face_running_on(brick_scene) -> None:
    brick, R, on_floor, in_face, scene = brick_scene
    surface = SurfaceCache(2000).get(brick)
    real = score_features(_instance(R, on_floor, scene), surface, scene, brick.diameter_m)
    fake = score_features(_instance(R, in_face, scene), surface, scene, brick.diameter_m)
    assert real.fit == fake.fit == 0.95 and real.rmse == fake.rmse == 0.0
    # The box's face runs on around the sunk pose by more than its own visible area; the floor meets
    # the real brick at its foot only.
    assert real.continuation < 0.2 and fake.continuation > 0.6
    assert 0.3 < real.explained <= 1.0
    with pytest.raises(ValueError, match="diameter_m must be positive"):
        score_features(_instance(R, on_floor, scene), surface, scene, 0.0)


def test_the_shipped_calibration_scores_a_pose_on_a_face_of_something_else_low(brick_scene) -> None:
    """The issue's requirement of a score a robot thresholds: the sunk brick's depth fits as well as the
    real one's, and the shipped model's calibration gives it no chance."""
    brick, R, on_floor, in_face, scene = brick_scene
    calibration = ScoreCalibration.load(ARTIFACTS / CALIBRATION_FILENAME)
    surface = SurfaceCache(2000).get(brick)
    real = score_features(_instance(R, on_floor, scene), surface, scene, brick.diameter_m)
    fake = score_features(_instance(R, in_face, scene), surface, scene, brick.diameter_m)
    assert calibration.score("brick", fake) < 0.1 < 0.8 < calibration.score("brick", real)


def test_in_silhouette_is_the_outline_in_the_image(brick_scene) -> None:
    brick, R, on_floor, _, scene = brick_scene
    surface = SurfaceCache(2000).get(brick)
    near = scene.crop(on_floor, 0.08)
    inside = surface.in_silhouette(R, on_floor, near)
    # Inside the outline: the brick's own points (and none of the floor's far from it); a point behind the
    # brick on one of its rays is inside as well, whatever its depth.
    on_brick = np.abs(near[:, 2] - FLOOR) > 1e-3
    assert (
        inside[on_brick].all() and not inside[np.linalg.norm(near[:, :2] - on_floor[:2], axis=1) > 0.05].any()
    )
    behind = on_floor * (FLOOR + 0.1) / on_floor[2]
    assert surface.in_silhouette(R, on_floor, behind[None])[0]
    no_mesh = ModelSurface(surface.points, surface.normals)
    assert no_mesh.in_silhouette(R, on_floor, near).all()
    with pytest.raises(ValueError, match=r"points must have shape \(P, 3\), got \(4,\)"):
        surface.in_silhouette(R, on_floor, np.zeros(4))
