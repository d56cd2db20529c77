"""Rotation conversions: known values, round trips, the Euler convention, shape errors."""

from __future__ import annotations

import re

import numpy as np
import pytest

from slprnet.geometry.rotations import (
    axis_angle_to_matrix,
    euler_to_matrix,
    geodesic_angle,
    matrix_to_axis_angle,
    matrix_to_euler,
    matrix_to_quaternion,
    project_to_rotation,
    quaternion_to_matrix,
    random_rotations,
)


def rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def ry(b: float) -> np.ndarray:
    c, s = np.cos(b), np.sin(b)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rz(c_: float) -> np.ndarray:
    c, s = np.cos(c_), np.sin(c_)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def assert_rotations(R: np.ndarray) -> None:
    eye = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, eye, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_euler_matches_elementary_composition(rng: np.random.Generator) -> None:
    angles = rng.uniform(-np.pi, np.pi, size=(4, 5, 3))
    R = euler_to_matrix(angles)
    assert R.shape == (4, 5, 3, 3)
    for idx in np.ndindex(4, 5):
        a, b, c = angles[idx]
        np.testing.assert_allclose(R[idx], rx(a) @ ry(b) @ rz(c), atol=1e-12)


def test_euler_single_axis_values() -> None:
    np.testing.assert_allclose(euler_to_matrix([0.3, 0.0, 0.0]), rx(0.3), atol=1e-15)
    np.testing.assert_allclose(euler_to_matrix([0.0, 0.3, 0.0]), ry(0.3), atol=1e-15)
    np.testing.assert_allclose(euler_to_matrix([0.0, 0.0, 0.3]), rz(0.3), atol=1e-15)
    # Rz acts first on a point: x axis turned 90° about z then 90° about x lands on z.
    np.testing.assert_allclose(
        euler_to_matrix([np.pi / 2, 0.0, np.pi / 2]) @ [1.0, 0.0, 0.0], [0, 0, 1], atol=1e-12
    )


def test_matrix_to_euler_round_trip_and_ranges(rng: np.random.Generator) -> None:
    R = random_rotations(200, rng)
    angles = matrix_to_euler(R)
    assert angles.shape == (200, 3)
    assert np.all(np.abs(angles[:, [0, 2]]) <= np.pi + 1e-12)
    assert np.all(np.abs(angles[:, 1]) <= np.pi / 2 + 1e-12)
    np.testing.assert_allclose(euler_to_matrix(angles), R, atol=1e-10)
    inside = rng.uniform([-3.0, -1.5, -3.0], [3.0, 1.5, 3.0], size=(50, 3))
    np.testing.assert_allclose(matrix_to_euler(euler_to_matrix(inside)), inside, atol=1e-9)


@pytest.mark.filterwarnings("error")
@pytest.mark.parametrize("b", [np.pi / 2, -np.pi / 2])
def test_matrix_to_euler_gimbal_lock(b: float) -> None:
    R = rx(0.4) @ ry(b) @ rz(-0.7)
    angles = matrix_to_euler(R)
    assert angles[2] == 0.0
    np.testing.assert_allclose(euler_to_matrix(angles), R, atol=1e-9)


def test_quaternion_known_values() -> None:
    s = np.sqrt(0.5)
    np.testing.assert_allclose(quaternion_to_matrix([0.0, 0.0, s, s]), rz(np.pi / 2), atol=1e-15)
    np.testing.assert_allclose(quaternion_to_matrix([1.0, 0.0, 0.0, 0.0]), rx(np.pi), atol=1e-15)
    np.testing.assert_allclose(
        quaternion_to_matrix([0.0, 0.0, 0.0, 2.0]), np.eye(3), atol=1e-15
    )  # normalised
    np.testing.assert_allclose(matrix_to_quaternion(ry(np.pi / 2)), [0.0, s, 0.0, s], atol=1e-15)


def test_quaternion_round_trip_sign_and_batch(rng: np.random.Generator) -> None:
    q = rng.standard_normal((3, 7, 4))
    R = quaternion_to_matrix(q)
    assert R.shape == (3, 7, 3, 3)
    assert_rotations(R)
    np.testing.assert_allclose(quaternion_to_matrix(-q), R, atol=1e-12)
    back = matrix_to_quaternion(R)
    assert back.shape == (3, 7, 4)
    assert np.all(back[..., 3] >= 0)
    np.testing.assert_allclose(np.linalg.norm(back, axis=-1), 1.0, atol=1e-12)
    unit = q / np.linalg.norm(q, axis=-1, keepdims=True)
    np.testing.assert_allclose(np.abs(np.sum(back * unit, axis=-1)), 1.0, atol=1e-12)  # same up to sign
    np.testing.assert_allclose(quaternion_to_matrix(back), R, atol=1e-12)


def test_axis_angle_known_values_and_round_trip(rng: np.random.Generator) -> None:
    np.testing.assert_allclose(axis_angle_to_matrix([np.pi / 2, 0.0, 0.0]), rx(np.pi / 2), atol=1e-15)
    np.testing.assert_allclose(axis_angle_to_matrix([0.0, 0.0, 0.0]), np.eye(3))
    vec = rng.standard_normal((10, 3))
    vec *= rng.uniform(0.0, np.pi - 1e-3, (10, 1)) / np.linalg.norm(vec, axis=-1, keepdims=True)
    np.testing.assert_allclose(matrix_to_axis_angle(axis_angle_to_matrix(vec)), vec, atol=1e-10)
    np.testing.assert_allclose(
        geodesic_angle(np.eye(3), axis_angle_to_matrix(vec)), np.linalg.norm(vec, axis=-1)
    )


def test_geodesic_angle_small_and_broadcast() -> None:
    assert geodesic_angle(np.eye(3), rz(1e-9)) == pytest.approx(1e-9, rel=1e-6)
    R = np.stack([rz(0.1), ry(2.0)])
    np.testing.assert_allclose(geodesic_angle(R, np.eye(3)), [0.1, 2.0], atol=1e-12)


def test_random_rotations(rng: np.random.Generator) -> None:
    R = random_rotations(4000, rng)
    assert R.shape == (4000, 3, 3)
    assert_rotations(R)
    # Haar measure: E[R] = 0; each entry has variance 1/3, so the mean of 4000 is within ~0.03.
    assert np.abs(R.mean(axis=0)).max() < 0.05
    np.testing.assert_array_equal(
        random_rotations(5, np.random.default_rng(7)), random_rotations(5, np.random.default_rng(7))
    )
    assert not np.allclose(
        random_rotations(5, np.random.default_rng(7)), random_rotations(5, np.random.default_rng(8))
    )
    assert random_rotations(0, rng).shape == (0, 3, 3)
    with pytest.raises(ValueError, match="non-negative"):
        random_rotations(-1, rng)
    with pytest.raises(TypeError, match="Generator"):
        random_rotations(3, 42)  # type: ignore[arg-type]


def test_project_to_rotation(rng: np.random.Generator) -> None:
    R = random_rotations(6, rng).reshape(2, 3, 3, 3)
    np.testing.assert_allclose(project_to_rotation(R), R, atol=1e-12)
    noisy = R + 0.05 * rng.standard_normal(R.shape)
    P = project_to_rotation(noisy)
    assert P.shape == (2, 3, 3, 3)
    assert_rotations(P)
    # Optimal: no other rotation is closer to the noisy matrix.
    M = noisy[0, 0]
    best = np.linalg.norm(P[0, 0] - M)
    others = random_rotations(2000, rng)
    assert np.all(np.linalg.norm(others - M, axis=(-2, -1)) >= best - 1e-12)
    # A reflection never comes out, even from a matrix with negative determinant.
    flipped = project_to_rotation(np.diag([1.0, 1.0, -1.0]) @ rz(0.3))
    assert_rotations(flipped)
    # Chordal mean of rotations spread symmetrically around a centre is that centre.
    centre = ry(0.7)
    spread = np.stack([centre @ rz(0.2), centre @ rz(-0.2)])
    np.testing.assert_allclose(project_to_rotation(spread.mean(axis=0)), centre, atol=1e-12)


@pytest.mark.parametrize(
    ("func", "value", "name"),
    [
        (quaternion_to_matrix, np.zeros(3), "q"),
        (quaternion_to_matrix, np.zeros((2, 5)), "q"),
        (matrix_to_quaternion, np.zeros((3, 4)), "R"),
        (euler_to_matrix, np.zeros(2), "angles"),
        (matrix_to_euler, np.zeros((2, 2)), "R"),
        (axis_angle_to_matrix, np.zeros((4, 4)), "axis_angle"),
        (project_to_rotation, np.zeros(9), "M"),
    ],
)
def test_bad_shapes_raise(func, value, name) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=re.escape(f"{name} must have shape")) as info:
        func(value)
    assert f"got {value.shape}" in str(info.value)


def test_bad_values_raise() -> None:
    with pytest.raises(ValueError, match="zero quaternion"):
        quaternion_to_matrix([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="NaN"):
        euler_to_matrix([np.nan, 0.0, 0.0])


def test_super_fibonacci_rotations_cover_so3() -> None:
    from slprnet.geometry.rotations import super_fibonacci_rotations

    H = super_fibonacci_rotations(72)
    assert H.shape == (72, 3, 3)
    np.testing.assert_allclose(H @ np.swapaxes(H, -1, -2), np.broadcast_to(np.eye(3), H.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(H), 1.0, atol=1e-12)
    np.testing.assert_array_equal(H, super_fibonacci_rotations(72))  # deterministic
    Q = random_rotations(2000, np.random.default_rng(3))
    nearest = np.rad2deg(geodesic_angle(Q[:, None], H[None]).min(axis=1))
    assert np.percentile(nearest, 95) < 45.0 and nearest.max() < 60.0
    with pytest.raises(ValueError, match="positive integer"):
        super_fibonacci_rotations(0)


def test_rotation_to_axis() -> None:
    from slprnet.geometry.rotations import rotation_to_axis

    axis = np.array([0.0, 0.0, 1.0])
    dirs = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 0.6, 0.8]])
    R = rotation_to_axis(axis, dirs)
    np.testing.assert_allclose(R @ axis, dirs, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(R[0], np.eye(3), atol=1e-12)  # the smallest rotation: none
    with pytest.raises(ValueError, match=r"axis must have shape"):
        rotation_to_axis(np.ones(4), dirs)
