"""The one camera module: intrinsics checks, depth scaling, back-projection and projection.

The two back-projections it replaced (``slprnet.scenes.camera.backproject`` and
``slprnet.pipeline.preprocess.depth_to_points`` before version 0.7) are kept here verbatim as references:
the new module must give the same points for the same depth image.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from slprnet.geometry.camera import (
    CameraIntrinsics,
    DepthEncoding,
    backproject,
    check_depth_image,
    depth_to_metres,
    depth_to_points,
    pixel_directions,
    project,
)
from slprnet.scenes.camera import KINECT_V2_DEPTH, look_down_pose
from slprnet.scenes.container import BinSpec
from slprnet.scenes.labels import label_cloud
from slprnet.scenes.render import DepthRenderer

SMALL = CameraIntrinsics(fx=50.0, fy=52.0, cx=31.5, cy=23.5, width=64, height=48)
DEPTH_SCALE = 1e-4  # the scene generator's 0.1 mm units


def _old_scenes_backproject(depth_m: np.ndarray, k: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """``slprnet.scenes.camera.backproject`` as it was."""
    flat = np.asarray(depth_m, dtype=np.float64).reshape(-1)
    with np.errstate(invalid="ignore"):
        pixel_index = np.flatnonzero(np.isfinite(flat) & (flat > 0))
    z = flat[pixel_index]
    v, u = np.divmod(pixel_index, k.width)
    points = np.stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z], axis=1)
    return points, pixel_index


def _old_depth_to_points(depth, fx, fy, cx, cy, depth_scale, stride=1) -> np.ndarray:  # type: ignore[no-untyped-def]
    """``slprnet.pipeline.preprocess.depth_to_points`` as it was (its arithmetic; checks left out)."""
    height, width = depth.shape
    v, u = np.mgrid[0:height:stride, 0:width:stride]
    z = depth[::stride, ::stride].astype(np.float64) * depth_scale
    valid = np.isfinite(z) & (z > 0)
    z, u, v = z[valid], u[valid], v[valid]
    return np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=1)


@pytest.fixture(scope="module")
def rendered() -> tuple[np.ndarray, np.ndarray]:
    """A ray-cast bin with two boxes, quantised as the generator stores it: ``(depth_u16, instance)``."""
    renderer = DepthRenderer(KINECT_V2_DEPTH, look_down_pose(1.1), BinSpec(0.6, 0.6, 0.3), 0.2)
    boxes = [trimesh.creation.box((0.1, 0.08, 0.05)), trimesh.creation.box((0.06, 0.06, 0.12))]
    T_co = np.tile(np.eye(4), (2, 1, 1))
    T_co[0, :3, 3] = [0.05, -0.02, 1.0]
    T_co[1, :3, :3] = trimesh.transformations.rotation_matrix(0.6, [1, 1, 0])[:3, :3]
    T_co[1, :3, 3] = [-0.12, 0.07, 1.02]
    frame = renderer.render([(b.vertices, b.faces) for b in boxes], T_co)
    units = np.rint(frame.depth.astype(np.float64) / DEPTH_SCALE)
    depth_u16 = np.where((units > 0) & (units <= 65535), units, 0).astype(np.uint16)
    return depth_u16, frame.instance


def test_new_and_old_back_projections_agree_on_a_rendered_scene(rendered) -> None:
    depth_u16, instance = rendered
    k = KINECT_V2_DEPTH
    metres = depth_to_metres(depth_u16, DEPTH_SCALE)
    # The pipeline's path: bit for bit, with and without a stride.
    for stride in (1, 3):
        old = _old_depth_to_points(depth_u16, k.fx, k.fy, k.cx, k.cy, DEPTH_SCALE, stride)
        new = depth_to_points(depth_u16, k, DEPTH_SCALE, stride=stride)
        assert len(new) > 10_000 // stride**2
        np.testing.assert_array_equal(new, old)
    # The scenes' path: the same pixels, points equal to float64 rounding and exactly equal in the float32
    # the shards store.
    old_points, old_pixel = _old_scenes_backproject(metres, k)
    points, pixel = backproject(metres, k)
    np.testing.assert_array_equal(pixel, old_pixel)
    np.testing.assert_allclose(points, old_points, rtol=1e-15, atol=1e-15)
    np.testing.assert_array_equal(points.astype(np.float32), old_points.astype(np.float32))
    # A stored scene's points are the back-projection of its stored depth at its pixels.
    cloud = label_cloud(metres, instance, np.array([1, 2]), k, 4096, np.random.default_rng(0))
    np.testing.assert_array_equal(
        cloud.points, old_points[np.searchsorted(old_pixel, cloud.pixel_index)].astype(np.float32)
    )


def test_back_projection_hand_computed_and_holes() -> None:
    k = CameraIntrinsics(fx=100.0, fy=200.0, cx=2.5, cy=1.5, width=6, height=4)
    depth = np.zeros((4, 6), dtype=np.uint16)
    depth[0, 0], depth[2, 5], depth[3, 1] = 1000, 500, 2000
    expected = np.array(
        [
            [(0 - 2.5) * 1.0 / 100, (0 - 1.5) * 1.0 / 200, 1.0],
            [(5 - 2.5) * 0.5 / 100, (2 - 1.5) * 0.5 / 200, 0.5],
            [(1 - 2.5) * 2.0 / 100, (3 - 1.5) * 2.0 / 200, 2.0],
        ]
    )
    np.testing.assert_allclose(depth_to_points(depth, k, 0.001), expected, rtol=0, atol=1e-12)
    metres = depth.astype(np.float32) * 0.001
    metres[1, 1], metres[1, 2], metres[1, 3] = np.nan, -1.0, np.inf
    points, pixel = backproject(metres, k)
    np.testing.assert_array_equal(pixel, [0, 17, 19])
    np.testing.assert_allclose(points, expected, atol=1e-7)
    # Scaling keeps valid depths and writes no-data pixels as 0.
    z = depth_to_metres(metres, 1.0)
    assert z.dtype == np.float64 and z[1, 1] == z[1, 2] == z[1, 3] == 0.0
    assert z[2, 5] == pytest.approx(0.5)
    # Stride 2 keeps rows 0, 2 and columns 0, 2, 4: only pixel (0, 0) is valid there.
    points, pixel = backproject(metres, k, stride=2)
    np.testing.assert_array_equal(pixel, [0])
    np.testing.assert_allclose(points, expected[:1], atol=1e-7)


def test_a_range_encoding_with_an_offset_and_an_invalid_value() -> None:
    # depth = clip_start + (clip_end - clip_start) v / 65535, 65535 = no data (a renderer's encoding).
    near, far = 0.3, 1.5
    enc = DepthEncoding(scale=(far - near) / 65535, offset=near, invalid=(65535.0,))
    raw = np.array([[0, 32768, 65535], [65534, 1, 0]], dtype=np.uint16)
    z = depth_to_metres(raw, enc)
    assert z[0, 0] == pytest.approx(near) and z[1, 1] == pytest.approx(near + enc.scale)
    assert z[0, 2] == 0.0 and z[1, 0] == pytest.approx(far - enc.scale)
    # 0 is a measurement here (the near clip), because invalid names 65535 only.
    assert z[1, 2] == pytest.approx(near)
    # Scale only: 0 is no data, 65535 is 6.5535 m of garbage.
    plain = depth_to_metres(raw, 1e-4)
    assert plain[0, 0] == 0.0 and plain[0, 2] == pytest.approx(6.5535)
    assert DepthEncoding.of(1e-3) == DepthEncoding(1e-3) and DepthEncoding.of(enc) is enc
    k = CameraIntrinsics(fx=10.0, fy=10.0, cx=1.0, cy=0.5, width=3, height=2)
    assert len(depth_to_points(raw, k, enc)) == 5 and len(depth_to_points(raw, k, 1e-4)) == 4
    # A float image with NaN holes and an offset: NaN stays no data.
    f = np.array([[np.nan, 0.2]], dtype=np.float32)
    assert depth_to_metres(f, DepthEncoding(1.0, offset=0.1)).tolist() == [[0.0, pytest.approx(0.3)]]
    for bad, message in (
        ({"scale": 0.0}, "depth_scale must be a positive finite number"),
        ({"scale": 1e-3, "offset": float("inf")}, "depth_offset must be a finite number"),
        ({"scale": 1e-3, "invalid": (float("nan"),)}, "depth_invalid values must be finite"),
    ):
        with pytest.raises(ValueError, match=message):
            DepthEncoding(**bad)


def test_backproject_inverts_projection_and_directions_have_unit_z() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 1.5, size=SMALL.shape)
    points, pixel = backproject(depth, SMALL)
    v, u = np.divmod(pixel, SMALL.width)
    np.testing.assert_allclose(project(points, SMALL), np.stack([u, v], axis=1), atol=1e-9)
    d = pixel_directions(SMALL)
    assert d.shape == (SMALL.width * SMALL.height, 3) and d.dtype == np.float32
    np.testing.assert_allclose(d * depth.reshape(-1, 1), points, rtol=1e-6)


def test_intrinsics_round_trips_and_checks() -> None:
    assert CameraIntrinsics.from_dict(SMALL.to_dict()) == SMALL
    assert list(SMALL.to_dict()) == ["width", "height", "fx", "fy", "cx", "cy"]
    assert CameraIntrinsics.from_arrays(SMALL.vector, SMALL.image_size) == SMALL
    assert CameraIntrinsics.for_image(np.zeros((48, 64), np.uint16), 50.0, 52.0, 31.5, 23.5) == SMALL
    good = {"fx": 100.0, "fy": 100.0, "cx": 2.5, "cy": 1.5, "width": 6, "height": 4}
    for change, match in [
        ({"fx": 0.0}, r"fx must be a positive finite number, got 0.0"),
        ({"fy": -5.0}, r"fy must be a positive"),
        ({"fx": np.inf}, r"fx must be a positive"),
        ({"cx": 6.5}, r"cx=6.5 lies outside the image \(width 6: expected 0..5\)"),
        ({"cy": -0.1}, r"cy=-0.1 lies outside the image \(height 4"),
        ({"width": 0}, r"image size must be positive, got 0x4"),
    ]:
        with pytest.raises(ValueError, match=match):
            CameraIntrinsics(**(good | change))
    with pytest.raises(ValueError, match=r"expected intrinsics \(4,\) and image_size \(2,\), got \(3,\)"):
        CameraIntrinsics.from_arrays([1.0, 1.0, 1.0], [6, 4])


def test_bad_depth_images_and_arguments() -> None:
    for depth, match in [
        ([[1, 2]], r"numpy array, got list"),
        (np.ones((4, 6, 1), np.uint16), r"shape \(H, W\), got \(4, 6, 1\)"),
        (np.ones((4, 6), np.int16), r"unsigned-integer.*int16"),
        (np.ones((0, 6), np.uint16), r"empty: shape \(0, 6\)"),
    ]:
        with pytest.raises(ValueError, match=match):
            check_depth_image(depth)
    with pytest.raises(ValueError, match=r"depth has shape \(4, 6\), camera is 48x64"):
        depth_to_points(np.ones((4, 6), np.uint16), SMALL, 0.001)
    with pytest.raises(ValueError, match=r"depth_scale must be a positive finite number, got 0.0"):
        depth_to_metres(np.ones((4, 6), np.uint16), 0.0)
    with pytest.raises(ValueError, match=r"stride must be an integer >= 1, got 1.5"):
        backproject(np.ones(SMALL.shape), SMALL, stride=1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\), got \(4, 2\)"):
        project(np.ones((4, 2)), SMALL)
