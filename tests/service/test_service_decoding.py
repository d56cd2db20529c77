"""Transport decoding: every body format round-trips, and broken bytes fail with a precise error."""

from __future__ import annotations

import io

import numpy as np
import open3d as o3d
import pytest
from service_testlib import npy_bytes, pcd_bytes, ply_bytes, png16_bytes

from service.core import decoding, point_files
from service.core.errors import BadRequest, InvalidInput, PayloadTooLarge, UnsupportedMediaType

RNG = np.random.default_rng(0)
POINTS = RNG.uniform(-1, 1, (100, 3)).astype(np.float32)


def test_raw_roundtrip_and_errors() -> None:
    out = decoding.decode_raw_cloud(POINTS.astype("<f4").tobytes(), 1000)
    assert out.dtype == np.float32 and np.array_equal(out, POINTS)
    with pytest.raises(BadRequest, match="empty point cloud"):
        decoding.decode_raw_cloud(b"", 1000)
    with pytest.raises(BadRequest, match="8 bytes left over"):
        decoding.decode_raw_cloud(b"\0" * 20, 1000)
    with pytest.raises(BadRequest, match="point_count=5 needs 60"):
        decoding.decode_raw_cloud(b"\0" * 48, 1000, point_count=5)
    with pytest.raises(PayloadTooLarge, match="100 points exceed the limit of 99"):
        decoding.decode_raw_cloud(POINTS.tobytes(), 99)


@pytest.mark.parametrize("binary", [True, False])
def test_ply_and_pcd_match_what_open3d_writes(tmp_path, binary: bool) -> None:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(POINTS.astype(np.float64)))
    for ext in ("ply", "pcd"):
        path = tmp_path / f"c.{ext}"
        o3d.io.write_point_cloud(str(path), cloud, write_ascii=not binary)
        out = decoding.decode_cloud(path.read_bytes(), ext, 1000)
        assert out.shape == (100, 3)
        np.testing.assert_allclose(out, POINTS, atol=1e-6)


@pytest.mark.parametrize("binary", [True, False])
def test_own_ply_pcd_writers_roundtrip_exactly(binary: bool) -> None:
    for fmt, data in (("ply", ply_bytes(POINTS, binary)), ("pcd", pcd_bytes(POINTS, binary))):
        out = decoding.decode_cloud(data, fmt, 1000)
        assert np.array_equal(out.astype(np.float32), POINTS), fmt


def test_ply_big_endian_with_extra_properties_and_faces() -> None:
    dtype = np.dtype([("x", ">f8"), ("nx", ">f4"), ("y", ">f8"), ("z", ">f8"), ("red", "u1")])
    table = np.zeros(3, dtype)
    for i, axis in enumerate("xyz"):
        table[axis] = POINTS[:3, i]
    header = (
        b"ply\nformat binary_big_endian 1.0\nelement vertex 3\nproperty double x\nproperty float nx\n"
        b"property double y\nproperty double z\nproperty uchar red\nelement face 1\n"
        b"property list uchar int vertex_indices\nend_header\n"
    )
    data = header + table.tobytes() + b"\x03" + np.array([0, 1, 2], ">i4").tobytes()
    out = point_files.decode_ply(data, 10)
    np.testing.assert_allclose(out, POINTS[:3], rtol=1e-7)


@pytest.mark.parametrize(
    ("data", "error", "message"),
    [
        (b"plx\nformat ascii 1.0\nend_header\n", BadRequest, "first line must be 'ply'"),
        (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n", BadRequest, "header is incomplete"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n",
            BadRequest,
            "lacks properties ['z']",
        ),
        (
            b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\nproperty float y\n"
            b"property float z\nend_header\n" + b"\0" * 60,
            BadRequest,
            "declares 10 vertices of 12 bytes (120 bytes) but only 60",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            b"end_header\n1 2 3\n4 5 6\n",
            BadRequest,
            "declares 3 vertices but only 2 vertex lines",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
            b"end_header\n1 two 3\n",
            BadRequest,
            "cannot be read",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 100000\nproperty float x\nproperty float y\n"
            b"property float z\n"
            b"end_header\n",
            PayloadTooLarge,
            "100000 points exceed",
        ),
        (
            b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\n"
            b"element vertex 1\n"
            b"property float x\nproperty float y\nproperty float z\nend_header\n3 0 1 2\n1 2 3\n",
            UnsupportedMediaType,
            "list properties",
        ),
    ],
)
def test_ply_errors(data: bytes, error: type, message: str) -> None:
    with pytest.raises(error) as info:
        point_files.decode_ply(data, 1000)
    assert message in info.value.detail


@pytest.mark.parametrize(
    ("data", "error", "message"),
    [
        (
            b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nPOINTS 1\nDATA ascii\n1 2\n",
            BadRequest,
            "lacks fields ['z']",
        ),
        (
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n",
            BadRequest,
            "inconsistent",
        ),
        (
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 5\nDATA binary\n" + b"\0" * 30,
            BadRequest,
            "declares 5 points of 12 bytes (60 bytes) but 30",
        ),
        (
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA binary_compressed\n",
            UnsupportedMediaType,
            "binary_compressed",
        ),
        (
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\n",
            BadRequest,
            "header is incomplete",
        ),
        (
            b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n",
            BadRequest,
            "TYPE/SIZE F/3",
        ),
    ],
)
def test_pcd_errors(data: bytes, error: type, message: str) -> None:
    with pytest.raises(error) as info:
        point_files.decode_pcd(data, 1000)
    assert message in info.value.detail


def test_pcd_with_rgb_and_count_fields() -> None:
    header = (
        b"VERSION 0.7\nFIELDS normal x y z rgb\nSIZE 4 4 4 4 4\nTYPE F F F F U\nCOUNT 3 1 1 1 1\n"
        b"WIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary\n"
    )
    rows = np.zeros(
        2, np.dtype([("n", "<f4", (3,)), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
    )
    for i, axis in enumerate("xyz"):
        rows[axis] = POINTS[:2, i]
    out = point_files.decode_pcd(header + rows.tobytes(), 10)
    assert np.array_equal(out.astype(np.float32), POINTS[:2])
    text = header.replace(b"binary", b"ascii") + b"0 0 0 1 2 3 7\n0 0 0 4 5 6 7\n"
    assert point_files.decode_pcd(text, 10).tolist() == [[1, 2, 3], [4, 5, 6]]


def test_npy_checks_header_before_loading() -> None:
    assert np.array_equal(decoding.decode_npy(npy_bytes(POINTS), 1000, "point cloud"), POINTS)
    data = npy_bytes(POINTS)
    with pytest.raises(BadRequest, match="truncated: its header declares shape"):
        decoding.decode_npy(data[:-100], 1000, "point cloud")
    with pytest.raises(PayloadTooLarge, match="100 points exceed the limit of 50"):
        decoding.decode_npy(data, 50, "point cloud")
    with pytest.raises(BadRequest, match=r"not a valid \.npy"):
        decoding.decode_npy(b"not numpy at all", 1000, "point cloud")
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(BadRequest, match="needs pickle"):
        decoding.decode_npy(buf.getvalue(), 1000, "point cloud")
    # A header that claims an absurd shape is refused from the header alone.
    huge = npy_bytes(np.zeros((1, 3), np.float32)).replace(b"(1, 3)", b"(10000000000, 3)")
    with pytest.raises(PayloadTooLarge):
        decoding.decode_npy(huge, 1000, "point cloud")


def test_png16_and_raw16() -> None:
    depth = (RNG.uniform(0, 60000, (12, 16))).astype(np.uint16)
    out = decoding.decode_depth(png16_bytes(depth), "png", 1000, 16, 12)
    assert out.dtype == np.uint16 and np.array_equal(out, depth)
    out = decoding.decode_depth(depth.astype("<u2").tobytes(), "raw16", 1000, 16, 12)
    assert np.array_equal(out, depth)
    with pytest.raises(InvalidInput, match="16 x 12 pixels but the request states width=20, height=12"):
        decoding.decode_depth(png16_bytes(depth), "png", 1000, 20, 12)
    with pytest.raises(PayloadTooLarge, match="192 pixels exceed the limit of 100"):
        decoding.decode_depth(png16_bytes(depth), "png", 100)
    with pytest.raises(BadRequest, match="but 16 x 12 pixels need 384"):
        decoding.decode_depth(b"\0" * 100, "raw16", 1000, 16, 12)
    with pytest.raises(InvalidInput, match="needs intrinsics width and height"):
        decoding.decode_depth(b"\0" * 100, "raw16", 1000)


def test_png_wrong_modes_name_the_mode() -> None:
    from PIL import Image

    for array, mode in (
        (np.zeros((4, 4), np.uint8), "'L' (8-bit grayscale)"),
        (np.zeros((4, 4, 3), np.uint8), "'RGB'"),
    ):
        buf = io.BytesIO()
        Image.fromarray(array).save(buf, format="PNG")
        with pytest.raises(BadRequest) as info:
            decoding.decode_png16(buf.getvalue(), 1000)
        assert mode in info.value.detail and "16-bit" in info.value.detail
    good = png16_bytes(np.full((40, 40), 1000, np.uint16))
    with pytest.raises(BadRequest, match="damaged or truncated"):
        decoding.decode_png16(good[: len(good) // 2], 10_000)
    with pytest.raises(BadRequest, match="not a PNG"):
        decoding.decode_png16(b"GIF89a" + b"\0" * 50, 10_000)


def test_media_types_and_sniffing() -> None:
    assert decoding.media_type("Application/JSON; charset=utf-8") == "application/json"
    assert decoding.cloud_format("application/x-ply") == "ply"
    assert decoding.cloud_format("text/csv") is None
    assert decoding.depth_format("image/png") == "png"
    assert decoding.sniff_cloud_format(b"whatever", "scan.PCD") == "pcd"
    assert decoding.sniff_cloud_format(ply_bytes(POINTS)) == "ply"
    assert decoding.sniff_cloud_format(npy_bytes(POINTS)) == "npy"
    assert decoding.sniff_cloud_format(pcd_bytes(POINTS)) == "pcd"
    assert decoding.sniff_cloud_format(b"\x01\x02") is None
