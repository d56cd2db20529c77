"""Transport decoding: request bodies (bytes) to numpy arrays, and nothing more.

Clouds come out as ``(N, 3)`` floating arrays (camera frame, metres), depth images as ``(H, W)`` arrays in
depth units; validating their content (finite values, enough points, shapes the pipeline accepts, ROI,
intrinsics) is the pipeline's job (:mod:`slprnet.pipeline.preprocess`), not repeated here. This module only
rejects bytes that are not what they claim to be (:class:`~service.core.errors.BadRequest`, 400), formats
it does not read (:class:`~service.core.errors.UnsupportedMediaType`, 415) and inputs over the configured
size (:class:`~service.core.errors.PayloadTooLarge`, 413) *before* allocating them.

Formats:

- raw: packed little-endian float32 ``x, y, z`` triples, 12 bytes per point;
- ``.npy``: NumPy's format, loaded with ``allow_pickle=False`` after its header was checked against the
  byte count (a header may declare any shape);
- PLY (ascii, binary little/big endian): the ``x``, ``y``, ``z`` properties of the ``vertex`` element;
- PCD (ascii, binary): the ``x``, ``y``, ``z`` fields;
- depth: single-channel 16-bit PNG (Pillow mode ``I;16``), ``.npy``, or raw little-endian uint16.

PLY and PCD files are read by :mod:`service.core.point_files`.
"""

from __future__ import annotations

import io

import numpy as np

from service.core.errors import BadRequest, InvalidInput, UnsupportedMediaType
from service.core.point_files import check_count, check_not_empty, decode_pcd, decode_ply

# Media types accepted for clouds and depth images (lower case, without parameters).
RAW_TYPES = frozenset({"application/octet-stream"})
NPY_TYPES = frozenset({"application/x-npy", "application/npy"})
PLY_TYPES = frozenset({"application/ply", "application/x-ply", "model/ply", "text/plain+ply"})
PCD_TYPES = frozenset({"application/pcd", "application/x-pcd", "model/pcd"})
JSON_TYPES = frozenset({"application/json"})
PNG_TYPES = frozenset({"image/png"})

CLOUD_FORMATS = ("raw", "npy", "ply", "pcd", "json")
DEPTH_FORMATS = ("png", "npy", "raw16")


def media_type(content_type: str | None) -> str:
    """``"Application/JSON; charset=utf-8"`` -> ``"application/json"`` (empty string for None)."""
    if not content_type:
        return ""
    return content_type.split(";", 1)[0].strip().lower()


def cloud_format(content_type: str) -> str | None:
    """Cloud format (one of :data:`CLOUD_FORMATS`) of a media type, or None when it is not one."""
    mt = media_type(content_type)
    for fmt, types in (
        ("raw", RAW_TYPES),
        ("npy", NPY_TYPES),
        ("ply", PLY_TYPES),
        ("pcd", PCD_TYPES),
        ("json", JSON_TYPES),
    ):
        if mt in types:
            return fmt
    return None


def depth_format(content_type: str) -> str | None:
    """Depth format (``"png"`` or ``"npy"``) of a media type, or None."""
    mt = media_type(content_type)
    if mt in PNG_TYPES:
        return "png"
    if mt in NPY_TYPES:
        return "npy"
    return None


def sniff_cloud_format(data: bytes, filename: str | None = None) -> str | None:
    """Cloud format of an uploaded file from its extension, else its magic bytes; None if unknown."""
    if filename:
        ext = filename.rsplit(".", 1)[-1].lower() if "." in filename else ""
        if ext in ("ply", "pcd", "npy", "json"):
            return ext
        if ext in ("bin", "raw", "xyz32"):
            return "raw"
    head = data[:16]
    if head.startswith(b"ply") and head[3:4] in (b"\n", b"\r"):
        return "ply"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if head.startswith(b"# .PCD") or head.startswith(b"VERSION"):
        return "pcd"
    if head.lstrip()[:1] == b"{":
        return "json"
    return None


# -- raw float32 ------------------------------------------------------------------------------------


def decode_raw_cloud(data: bytes, max_points: int, point_count: int | None = None) -> np.ndarray:
    """Packed little-endian float32 ``x, y, z`` triples -> ``(N, 3)`` float32.

    Args:
        data: 12 * N bytes.
        max_points: largest N accepted.
        point_count: when given (gRPC), N must equal it.

    Raises:
        BadRequest: empty, not a multiple of 12 bytes, or not ``12 * point_count`` bytes.
        PayloadTooLarge: more than ``max_points`` points.
    """
    check_not_empty(data, "point cloud")
    if point_count is not None and len(data) != 12 * point_count:
        raise BadRequest(
            f"cloud data has {len(data)} bytes but point_count={point_count} needs {12 * point_count} "
            "(12 bytes per point: float32 x, y, z)"
        )
    if len(data) % 12:
        raise BadRequest(
            f"raw cloud of {len(data)} bytes is not a whole number of points: expected little-endian "
            f"float32 x, y, z triples (12 bytes each); {len(data) % 12} bytes left over"
        )
    n = len(data) // 12
    check_count(n, max_points, "points")
    return np.frombuffer(data, dtype="<f4").reshape(n, 3)


# -- npy --------------------------------------------------------------------------------------------


def decode_npy(data: bytes, max_elements: int, what: str = "array") -> np.ndarray:
    """A ``.npy`` file -> its array, without pickle; the header is checked before anything is allocated.

    Args:
        data: the file's bytes.
        max_elements: largest number of rows (2-D and more: ``shape[0]``, or ``H * W`` for images) — here
            simply the product of all dimensions but the last when the last is 3, else of all dimensions.
        what: "point cloud" or "depth image", for messages.

    Raises:
        BadRequest: not a ``.npy`` file, a malformed header, an object dtype, or fewer bytes than the header
            declares.
        PayloadTooLarge: too many elements.
    """
    check_not_empty(data, what)
    buf = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(buf)
        if version == (1, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_1_0(buf)
        else:
            shape, _fortran, dtype = np.lib.format.read_array_header_2_0(buf)
    except Exception as exc:  # numpy raises ValueError / SyntaxError / TypeError for bad headers
        raise BadRequest(f"{what} is not a valid .npy file: {exc}") from None
    if dtype.hasobject:
        raise BadRequest(f".npy {what} has dtype {dtype}, which needs pickle; send a numeric array")
    count = int(np.prod(shape, dtype=np.int64)) if len(shape) else 1
    rows = count // shape[-1] if len(shape) >= 2 and shape[-1] == 3 else count
    check_count(rows, max_elements, "points" if what == "point cloud" else "elements")
    expected = count * dtype.itemsize
    available = len(data) - buf.tell()
    if available < expected:
        raise BadRequest(
            f".npy {what} is truncated: its header declares shape {shape} of {dtype} ({expected} bytes) "
            f"but only {available} bytes follow the header"
        )
    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except ValueError as exc:
        raise BadRequest(f"cannot read .npy {what}: {exc}") from None


def decode_cloud(data: bytes, fmt: str, max_points: int) -> np.ndarray:
    """Decode a cloud body of format ``fmt`` (``raw``, ``npy``, ``ply``, ``pcd``) to an (N, 3)-ish array.

    ``npy`` returns the stored array as is (shape and dtype are checked by the pipeline).
    """
    if fmt == "raw":
        return decode_raw_cloud(data, max_points)
    if fmt == "npy":
        return decode_npy(data, max_points, "point cloud")
    if fmt == "ply":
        return decode_ply(data, max_points)
    if fmt == "pcd":
        return decode_pcd(data, max_points)
    raise UnsupportedMediaType(f"unknown cloud format {fmt!r}; expected one of {CLOUD_FORMATS}")


# -- depth images -----------------------------------------------------------------------------------


def decode_png16(data: bytes, max_pixels: int) -> np.ndarray:
    """A single-channel 16-bit PNG -> ``(H, W)`` uint16 depth units.

    Raises:
        BadRequest: not a PNG, truncated, or not 16-bit single-channel (the message names its mode).
        PayloadTooLarge: more than ``max_pixels`` pixels (checked from the header, before decoding).
    """
    from PIL import Image, UnidentifiedImageError

    check_not_empty(data, "depth image")
    try:
        image = Image.open(io.BytesIO(data), formats=["PNG"])
    except UnidentifiedImageError:
        raise BadRequest("depth image is not a PNG file") from None
    except Exception as exc:  # Pillow raises several types for damaged headers
        raise BadRequest(f"depth image PNG cannot be read: {exc}") from None
    with image:
        width, height = image.size
        check_count(width * height, max_pixels, "pixels")
        if image.mode != "I;16":
            described = {
                "1": "1-bit",
                "L": "8-bit grayscale",
                "LA": "grayscale with alpha",
                "P": "8-bit palette",
                "RGB": "colour RGB",
                "RGBA": "colour RGBA",
                "I": "32-bit integer",
            }.get(image.mode, "not 16-bit grayscale")
            raise BadRequest(
                f"depth PNG has mode {image.mode!r} ({described}); a depth image must be a single-channel "
                "16-bit PNG (Pillow mode 'I;16') in depth units"
            )
        try:
            image.load()
        except Exception as exc:
            raise BadRequest(f"depth PNG is damaged or truncated: {exc}") from None
        return np.array(image, dtype=np.uint16)


def decode_raw16(data: bytes, width: int, height: int, max_pixels: int) -> np.ndarray:
    """``height * width`` little-endian uint16, row-major -> ``(H, W)`` uint16.

    Raises:
        InvalidInput: width or height missing (0).
        BadRequest: the byte count does not match.
        PayloadTooLarge: more than ``max_pixels`` pixels.
    """
    check_not_empty(data, "depth image")
    if width <= 0 or height <= 0:
        raise InvalidInput(f"raw16 depth needs intrinsics width and height, got {width} x {height}")
    check_count(width * height, max_pixels, "pixels")
    if len(data) != 2 * width * height:
        raise BadRequest(
            f"raw16 depth has {len(data)} bytes but {width} x {height} pixels need {2 * width * height}"
        )
    return np.frombuffer(data, dtype="<u2").reshape(height, width)


def decode_depth(data: bytes, fmt: str, max_pixels: int, width: int = 0, height: int = 0) -> np.ndarray:
    """Decode a depth image of format ``png``, ``npy`` or ``raw16``; see :func:`check_image_size`."""
    if fmt == "png":
        depth = decode_png16(data, max_pixels)
    elif fmt == "npy":
        depth = decode_npy(data, max_pixels, "depth image")
    elif fmt == "raw16":
        depth = decode_raw16(data, width, height, max_pixels)
    else:
        raise UnsupportedMediaType(f"unknown depth encoding {fmt!r}; expected one of {DEPTH_FORMATS}")
    check_image_size(depth, width, height)
    return depth


def check_image_size(depth: np.ndarray, width: int = 0, height: int = 0) -> None:
    """When the client states the image size (non-zero), the decoded image must have it.

    Raises:
        InvalidInput: the sizes differ (the intrinsics were then calibrated for another image).
    """
    if depth.ndim != 2 or (width <= 0 and height <= 0):
        return  # shape problems are reported by the pipeline
    h, w = depth.shape
    if (width > 0 and w != width) or (height > 0 and h != height):
        raise InvalidInput(
            f"depth image is {w} x {h} pixels but the request states width={width}, height={height}"
        )
