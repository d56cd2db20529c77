"""Cloud validation, cleaning, resampling, and depth back-projection against hand-computed pixels."""

from __future__ import annotations

import numpy as np
import pytest

from slprnet.pipeline.preprocess import depth_to_points, preprocess_points, resample_indices


def cloud(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform([-0.3, -0.3, 0.5], [0.3, 0.3, 1.2], (n, 3)).astype(np.float32)


def test_resampling_is_deterministic_and_without_replacement() -> None:
    pts = cloud(5000)
    a = preprocess_points(pts, 1024, seed=3)
    b = preprocess_points(pts, 1024, seed=3)
    c = preprocess_points(pts, 1024, seed=4)
    assert a.sampled.shape == (1024, 3) and a.sampled.dtype == np.float32
    np.testing.assert_array_equal(a.sampled, b.sampled)
    assert not np.array_equal(a.sampled, c.sampled)
    assert len(np.unique(a.sampled, axis=0)) == 1024  # no point drawn twice
    assert a.full.shape == (5000, 3) and a.full.dtype == np.float64
    # Every sampled point is a point of the input.
    assert set(map(tuple, a.sampled.tolist())) <= set(map(tuple, pts.tolist()))


def test_fewer_points_than_n_keeps_all_and_repeats() -> None:
    idx = resample_indices(100, 256, seed=0)
    assert idx.shape == (256,)
    assert set(idx.tolist()) == set(range(100))  # nothing measured is lost
    out = preprocess_points(cloud(100), 256)
    assert out.sampled.shape == (256, 3)


def test_nan_roi_and_max_depth() -> None:
    pts = cloud(2000).astype(np.float64)
    pts[:100] = np.nan
    pts[100:150, 1] = np.inf
    roi = [[-0.1, -0.2, 0.0], [0.2, 0.2, 10.0]]
    out = preprocess_points(pts, 512, roi=roi, max_depth=1.0)
    assert out.n_input == 2000 and out.n_finite == 1850
    finite = pts[150:]
    expected = finite[
        (finite[:, 0] >= -0.1) & (finite[:, 0] <= 0.2) & (np.abs(finite[:, 1]) <= 0.2) & (finite[:, 2] <= 1.0)
    ]
    np.testing.assert_array_equal(np.sort(out.full, axis=0), np.sort(expected, axis=0))
    # (6,) form of the ROI is the same box.
    out6 = preprocess_points(pts, 512, roi=np.ravel(roi), max_depth=1.0)
    np.testing.assert_array_equal(out6.sampled, out.sampled)


@pytest.mark.parametrize(
    ("points", "match"),
    [
        (np.zeros((10, 2), np.float32), r"shape \(N, 3\), got \(10, 2\)"),
        (np.zeros((3,), np.float32), r"shape \(N, 3\), got \(3,\)"),
        (np.zeros((100, 3), np.int32), r"floating-point.*int32"),
        ([[0.0, 0.0, 1.0]] * 100, r"numpy array, got list"),
        (np.full((100, 3), np.nan, np.float32), r"too few points: 0 finite of 100 received"),
        (cloud(10), r"too few points: 10 finite of 10 received, at least 32"),
    ],
)
def test_bad_clouds(points, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        preprocess_points(points, 256)


def test_bad_options() -> None:
    pts = cloud(1000)
    with pytest.raises(ValueError, match=r"left after the roi crop"):
        preprocess_points(pts, 256, roi=[[5, 5, 5], [6, 6, 6]])
    with pytest.raises(ValueError, match=r"minimum exceeds maximum on axis y"):
        preprocess_points(pts, 256, roi=[[0, 1, 0], [1, 0, 1]])
    with pytest.raises(ValueError, match=r"roi must have shape"):
        preprocess_points(pts, 256, roi=[0, 0, 1, 1])
    with pytest.raises(ValueError, match=r"max_depth must be a positive"):
        preprocess_points(pts, 256, max_depth=-1.0)
    with pytest.raises(ValueError, match=r"left after the max_depth crop"):
        preprocess_points(pts, 256, max_depth=0.4)


def test_depth_to_points_hand_computed() -> None:
    depth = np.zeros((4, 6), dtype=np.uint16)
    depth[0, 0] = 1000  # (u, v) = (0, 0)
    depth[2, 5] = 500  # (u, v) = (5, 2)
    depth[3, 1] = 2000  # (u, v) = (1, 3)
    fx, fy, cx, cy = 100.0, 200.0, 2.5, 1.5
    pts = depth_to_points(depth, fx, fy, cx, cy, encoding=0.001)
    # Row-major order: v = 0, then 2, then 3.  x = (u - cx) z / fx, y = (v - cy) z / fy.
    expected = np.array(
        [
            [(0 - 2.5) * 1.0 / 100, (0 - 1.5) * 1.0 / 200, 1.0],
            [(5 - 2.5) * 0.5 / 100, (2 - 1.5) * 0.5 / 200, 0.5],
            [(1 - 2.5) * 2.0 / 100, (3 - 1.5) * 2.0 / 200, 2.0],
        ]
    )
    np.testing.assert_allclose(pts, expected, rtol=0, atol=1e-12)
    # A float image in metres gives the same points; NaN and negative pixels are holes.
    metres = depth.astype(np.float32) * 0.001
    metres[1, 1] = np.nan
    metres[1, 2] = -1.0
    np.testing.assert_allclose(depth_to_points(metres, fx, fy, cx, cy, 1.0), expected, atol=1e-7)
    # stride 2 keeps rows 0, 2 and columns 0, 2, 4: only pixel (0, 0) is valid there.
    np.testing.assert_allclose(depth_to_points(depth, fx, fy, cx, cy, 0.001, stride=2), expected[:1])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"fx": 0.0}, r"fx must be a positive finite number, got 0.0"),
        ({"fy": -5.0}, r"fy must be a positive"),
        ({"fx": np.inf}, r"fx must be a positive"),
        ({"cx": 6.5}, r"cx=6.5 lies outside the image \(width 6: expected 0..5\)"),
        ({"cy": -0.1}, r"cy=-0.1 lies outside the image \(height 4"),
        ({"encoding": 0.0}, r"depth_scale must be a positive"),
        ({"stride": 0}, r"stride must be an integer >= 1"),
        ({"stride": 1.5}, r"stride must be an integer >= 1"),
    ],
)
def test_depth_intrinsics_errors(kwargs: dict, match: str) -> None:
    args = {"fx": 100.0, "fy": 100.0, "cx": 2.5, "cy": 1.5, "encoding": 0.001, "stride": 1} | kwargs
    with pytest.raises(ValueError, match=match):
        depth_to_points(np.ones((4, 6), np.uint16), **args)


def test_depth_image_errors() -> None:
    with pytest.raises(ValueError, match=r"shape \(H, W\), got \(4, 6, 1\)"):
        depth_to_points(np.ones((4, 6, 1), np.uint16), 1.0, 1.0, 1.0, 1.0, 0.001)
    with pytest.raises(ValueError, match=r"unsigned-integer.*int16"):
        depth_to_points(np.ones((4, 6), np.int16), 1.0, 1.0, 1.0, 1.0, 0.001)
    with pytest.raises(ValueError, match=r"empty"):
        depth_to_points(np.ones((0, 6), np.uint16), 1.0, 1.0, 1.0, 1.0, 0.001)
