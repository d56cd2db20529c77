"""The rotation stage's torch-free side: segments, crops, modes, hypotheses, loading."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import PeakedRotationNetwork

from slprnet.geometry.rotations import random_rotations
from slprnet.geometry.symmetry import parse_symmetry, rotation_error_deg, symmetric_angles
from slprnet.pipeline.loading import load_model
from slprnet.pipeline.rotation_stage import (
    STAGE_FILENAME,
    RotationStage,
    RotationStageInfo,
    crop_input,
    instance_segments,
    rotation_grid,
    rotation_modes,
    segment_labels,
)

SHIPPED = Path(__file__).resolve().parents[2] / "model_export" / "artifacts" / "slprnet.onnx"


@pytest.mark.parametrize("spec", ["none", "revolution:z", "revolution:z:flip", "dihedral:z:12", "box"])
def test_symmetric_angles_are_the_evaluations_rotation_error(spec: str) -> None:
    symmetry = parse_symmetry(spec)
    rng = np.random.default_rng(0)
    candidates = random_rotations(20, rng)
    truth = random_rotations(1, rng)[0]
    got = np.degrees(symmetric_angles(candidates, truth, symmetry))
    want = [rotation_error_deg(c, truth, symmetry) for c in candidates]
    np.testing.assert_allclose(got, want, atol=1e-6)
    # An equivalent pose under the group is at angle zero.
    g = symmetry.group[-1]
    assert np.degrees(symmetric_angles((truth @ g)[None], truth, symmetry))[0] < 1e-4


def test_symmetric_angles_name_a_bad_shape() -> None:
    with pytest.raises(ValueError, match=r"\(4, 3\)"):
        symmetric_angles(np.eye(3)[None], np.zeros((4, 3)), parse_symmetry("none"))


def test_modes_are_separated_and_most_probable_first() -> None:
    grid = rotation_grid(512)
    symmetry = parse_symmetry("none")
    probs = np.full(len(grid), 1e-6)
    probs[10], probs[11] = 0.5, 0.4  # two neighbours of one basin, or not: the separation decides
    probs[200] = 0.3
    probs /= probs.sum()
    modes = rotation_modes(probs, grid, symmetry, 3, np.radians(20.0))
    assert modes[0] == 10
    angles = [rotation_error_deg(grid[a], grid[b], symmetry) for i, a in enumerate(modes) for b in modes[:i]]
    assert min(angles) > 20.0
    assert len(rotation_modes(probs, grid, symmetry, 1, 0.0)) == 1
    with pytest.raises(ValueError, match="count"):
        rotation_modes(probs, grid, symmetry, 0, 0.1)


def test_modes_much_less_probable_than_the_first_are_not_taken() -> None:
    grid = rotation_grid(512)
    symmetry = parse_symmetry("none")
    probs = np.full(len(grid), 1e-6)
    probs[10], probs[200], probs[300] = 0.6, 0.2, 0.01
    far = [rotation_error_deg(grid[a], grid[b], symmetry) for a, b in ((10, 200), (10, 300), (200, 300))]
    assert min(far) > 20.0  # three separate modes
    separation = np.radians(20.0)
    assert list(rotation_modes(probs, grid, symmetry, 3, separation, min_ratio=0.1)) == [10, 200]
    assert list(rotation_modes(probs, grid, symmetry, 3, separation, min_ratio=1.0)) == [10]
    assert len(rotation_modes(probs, grid, symmetry, 3, separation)) == 3
    with pytest.raises(ValueError, match="min_ratio"):
        rotation_modes(probs, grid, symmetry, 3, separation, min_ratio=1.5)


def test_every_scene_point_takes_its_nearest_samples_instance() -> None:
    rng = np.random.default_rng(1)
    a = rng.normal([0.0, 0.0, 1.0], 0.01, (200, 3))
    b = rng.normal([0.1, 0.0, 1.0], 0.01, (300, 3))
    scene = np.concatenate([a, b])
    samples = np.concatenate([a[:20], b[:30]])
    owner = np.array([0] * 20 + [1] * 30)
    labels = segment_labels(scene, samples, owner)
    assert (labels[:200] == 0).all() and (labels[200:] == 1).all()
    segments = instance_segments(scene, samples, [np.arange(20), np.arange(20, 50)])
    assert [len(s) for s in segments] == [200, 300]
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        segment_labels(scene[:, :2], samples, owner)


def test_a_crop_is_centred_scaled_and_looks_along_its_ray() -> None:
    rng = np.random.default_rng(2)
    segment = rng.normal([0.05, -0.02, 0.8], 0.02, (500, 3))
    points, view = crop_input(segment, 0.1, 128, np.random.default_rng(0))
    assert points.shape == (128, 3) and points.dtype == np.float32
    np.testing.assert_allclose(view, segment.mean(0) / np.linalg.norm(segment.mean(0)), atol=1e-6)
    assert np.abs(points.mean(0)).max() < 0.1  # centred on the segment's centroid, in diameters
    assert 0.1 < np.abs(points).max() < 2.0
    small, _ = crop_input(segment[:5], 0.1, 128, np.random.default_rng(0))  # resampled with replacement
    assert small.shape == (128, 3)
    with pytest.raises(ValueError, match="M >= 1"):
        crop_input(np.zeros((0, 3)), 0.1, 128, np.random.default_rng(0))


def test_hypotheses_map_classes_and_read_the_grid() -> None:
    info = RotationStageInfo(("gear", "bunny"), grid_size=256, crop_points=64)
    network = PeakedRotationNetwork(rotation_grid(256), {1: 7, 2: 99})
    # The first stage lists the classes in another order: the stage maps them by name.
    stage = RotationStage(network, info, ["bunny", "gear"])
    segment = np.random.default_rng(3).normal([0, 0, 1], 0.01, (50, 3))
    out = stage.hypotheses(
        [segment, segment], [1, 2], [0.1, 0.06], [parse_symmetry("none")] * 2, 2, np.radians(20)
    )
    assert network.calls == 1  # one network call for every instance of a frame
    np.testing.assert_allclose(out[0].rotations[0], rotation_grid(256)[99])  # bunny is the stage's class 2
    np.testing.assert_allclose(out[1].rotations[0], rotation_grid(256)[7])
    assert out[0].probabilities[0] > 0.99
    with pytest.raises(ValueError, match="not on"):
        RotationStage(network, info, ["bunny", "duck"])


def test_stage_metadata_errors_name_the_key() -> None:
    with pytest.raises(ValueError, match="grid_size"):
        RotationStageInfo.from_metadata({"class_names": json.dumps(["a"]), "crop_points": "64"})


def test_a_corrupt_stage_beside_a_model_refuses_to_load(tmp_path: Path) -> None:
    model = tmp_path / "slprnet.onnx"
    model.write_bytes(SHIPPED.read_bytes())
    (tmp_path / STAGE_FILENAME).write_bytes(b"not an onnx graph")
    with pytest.raises(ValueError, match="rotation stage"):
        load_model(model)
    loaded = load_model(model, rotation_stage=False)
    assert loaded.rotation_stage is None
