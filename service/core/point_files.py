"""PLY and PCD point-cloud files to ``(N, 3)`` arrays: the vertex coordinates, exactly, or a clear refusal.

PLY (ascii, binary little/big endian): the ``x``, ``y``, ``z`` properties of the ``vertex`` element; PCD
(ascii, binary): the ``x``, ``y``, ``z`` fields. Bytes that are not what they claim are a
:class:`~service.core.errors.BadRequest` (400), more points than allowed a
:class:`~service.core.errors.PayloadTooLarge` (413), checked before anything is allocated.

Parsed here rather than by Open3D's readers: given a truncated binary PLY, Open3D logs a warning and
returns a cloud of the declared size padded with zeros (measured with open3d 0.20), and for a malformed
file it returns an empty cloud, so a client could not be told what is wrong; it also needs a temporary
file per request. Only the vertex coordinates are needed, which a header parse plus one
``numpy.frombuffer`` / ``numpy.loadtxt`` call reads exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from service.core.errors import BadRequest, PayloadTooLarge, UnsupportedMediaType

__all__ = ["check_count", "check_not_empty", "decode_pcd", "decode_ply"]

_MAX_HEADER_BYTES = 64 * 1024  # PLY / PCD headers are a few hundred bytes; bound the search


def check_not_empty(data: bytes, what: str) -> None:
    if len(data) == 0:
        raise BadRequest(f"empty {what}: the request carries no data")


def check_count(count: int, max_count: int, unit: str) -> None:
    if count > max_count:
        raise PayloadTooLarge(f"{count} {unit} exceed the limit of {max_count} (SLPRNET_MAX_POINTS)")


# -- PLY --------------------------------------------------------------------------------------------

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


@dataclass
class _PlyElement:
    name: str
    count: int
    properties: list[tuple[str, str]]  # (name, numpy type code); list properties have type "list"


def _split_header(data: bytes, end_marker: bytes, what: str) -> tuple[list[str], bytes]:
    """Header lines (decoded, stripped) up to and including ``end_marker``'s line, and the rest."""
    window = data[:_MAX_HEADER_BYTES]
    lines: list[str] = []
    pos = 0
    while True:
        nl = window.find(b"\n", pos)
        if nl < 0:
            raise BadRequest(f"{what} header is incomplete: no line starting with {end_marker.decode()!r}")
        raw = window[pos:nl]
        pos = nl + 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise BadRequest(f"{what} header line {len(lines) + 1} is not ASCII text") from None
        lines.append(line)
        if line.split(" ", 1)[0] == end_marker.decode():
            return lines, data[pos:]


def _parse_ply_header(lines: list[str]) -> tuple[str, list[_PlyElement]]:
    if lines[0] != "ply":
        raise BadRequest("not a PLY file: the first line must be 'ply'")
    fmt = None
    elements: list[_PlyElement] = []
    for number, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info", "end_header"):
            continue
        if words[0] == "format":
            if len(words) != 3 or words[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise BadRequest(f"PLY header line {number}: unknown format {line!r}")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise BadRequest(f"PLY header line {number}: expected 'element <name> <count>', got {line!r}")
            elements.append(_PlyElement(words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise BadRequest(f"PLY header line {number}: property before any element")
            if len(words) == 5 and words[1] == "list":
                elements[-1].properties.append((words[4], "list"))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1].properties.append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise BadRequest(f"PLY header line {number}: cannot read property {line!r}")
        else:
            raise BadRequest(f"PLY header line {number}: unknown keyword {words[0]!r}")
    if fmt is None:
        raise BadRequest("PLY header has no 'format' line")
    return fmt, elements


def decode_ply(data: bytes, max_points: int) -> np.ndarray:
    """A PLY file -> ``(N, 3)`` float64 vertex coordinates.

    Raises:
        BadRequest: malformed header, no ``vertex`` element with ``x, y, z``, or truncated data.
        UnsupportedMediaType: a layout this reader does not handle (list properties before / in the
            vertex element).
        PayloadTooLarge: more than ``max_points`` vertices.
    """
    check_not_empty(data, "PLY file")
    lines, body = _split_header(data, b"end_header", "PLY")
    fmt, elements = _parse_ply_header(lines)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise BadRequest(f"PLY file has no 'vertex' element (elements: {names})")
    vertex_at = names.index("vertex")
    vertex = elements[vertex_at]
    props = [p for p, _ in vertex.properties]
    missing = [axis for axis in "xyz" if axis not in props]
    if missing:
        raise BadRequest(f"PLY vertex element lacks properties {missing} (has {props})")
    check_count(vertex.count, max_points, "points")
    before = elements[:vertex_at]
    if any(t == "list" for e in [*before, vertex] for _, t in e.properties):
        raise UnsupportedMediaType(
            "PLY files with list properties in or before the vertex element are not supported; "
            "put the vertex element first (as every common writer does)"
        )
    if vertex.count == 0:
        return np.zeros((0, 3))
    if fmt == "ascii":
        skip = sum(e.count for e in before)
        lines_needed = skip + vertex.count
        text = body.split(b"\n", lines_needed)
        rows = [r for r in text[:lines_needed] if r.strip()]
        if len(rows) < lines_needed:
            raise BadRequest(
                f"PLY file is truncated: the header declares {vertex.count} vertices "
                f"but only {max(0, len(rows) - skip)} vertex lines follow"
            )
        try:
            table = np.loadtxt(rows[skip:], dtype=np.float64, ndmin=2)
        except ValueError as exc:
            raise BadRequest(f"PLY ascii vertex data cannot be read: {exc}") from None
        if table.shape != (vertex.count, len(props)):
            raise BadRequest(
                f"PLY ascii vertex data has shape {table.shape}, expected ({vertex.count}, {len(props)}) "
                f"for properties {props}"
            )
        return table[:, [props.index(a) for a in "xyz"]]
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = sum(e.count * np.dtype([(p, order + t) for p, t in e.properties]).itemsize for e in before)
    dtype = np.dtype([(p, order + t) for p, t in vertex.properties])
    need = vertex.count * dtype.itemsize
    if len(body) - offset < need:
        raise BadRequest(
            f"PLY file is truncated: the header declares {vertex.count} vertices of {dtype.itemsize} bytes "
            f"({need} bytes) but only {max(0, len(body) - offset)} bytes follow"
        )
    records: Any = np.frombuffer(body, dtype=dtype, count=vertex.count, offset=offset)
    return np.stack([records[a].astype(np.float64) for a in "xyz"], axis=1)


# -- PCD --------------------------------------------------------------------------------------------

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8"} | {
    (kind, size): f"{code}{size}" for kind, code in (("I", "i"), ("U", "u")) for size in (1, 2, 4, 8)
}


def decode_pcd(data: bytes, max_points: int) -> np.ndarray:
    """A PCD file (v0.7, ``DATA ascii`` or ``binary``) -> ``(N, 3)`` float64 ``x, y, z``.

    Raises:
        BadRequest: malformed header, no ``x y z`` fields or truncated data.
        UnsupportedMediaType: ``DATA binary_compressed``.
        PayloadTooLarge: more than ``max_points`` points.
    """
    check_not_empty(data, "PCD file")
    lines, body = _split_header(data, b"DATA", "PCD")
    header: dict[str, list[str]] = {}
    for line in lines:
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if key not in header:
            raise BadRequest(f"PCD header lacks {key}")
    fields = header["FIELDS"]
    n_fields = len(fields)
    counts_raw = header.get("COUNT", ["1"] * n_fields)
    if not (len(header["SIZE"]) == len(header["TYPE"]) == len(counts_raw) == n_fields):
        raise BadRequest(
            f"PCD header is inconsistent: {n_fields} FIELDS, {len(header['SIZE'])} SIZE, "
            f"{len(header['TYPE'])} TYPE, {len(counts_raw)} COUNT entries"
        )
    missing = [a for a in "xyz" if a not in fields]
    if missing:
        raise BadRequest(f"PCD file lacks fields {missing} (has {fields})")
    try:
        sizes = [int(s) for s in header["SIZE"]]
        counts = [int(c) for c in counts_raw]
        if "POINTS" in header:
            n = int(header["POINTS"][0])
        else:
            n = int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
    except (ValueError, IndexError, KeyError):
        raise BadRequest("PCD header has a non-integer SIZE, COUNT, WIDTH, HEIGHT or POINTS") from None
    codes = []
    for name, kind, size in zip(fields, header["TYPE"], sizes, strict=True):
        code = _PCD_TYPES.get((kind.upper(), size))
        if code is None:
            raise BadRequest(f"PCD field {name!r} has an unknown TYPE/SIZE {kind}/{size}")
        codes.append(code)
    if n < 0:
        raise BadRequest(f"PCD header declares {n} points")
    check_count(n, max_points, "points")
    mode = header["DATA"][0].lower() if header["DATA"] else ""
    # Column of each field's first value in a row of scalars (COUNT > 1 fields span several).
    starts = np.cumsum([0, *counts[:-1]])
    if mode == "ascii":
        rows = [r for r in body.split(b"\n", n)[:n] if r.strip()]
        if len(rows) < n:
            raise BadRequest(
                f"PCD file is truncated: the header declares {n} points but {len(rows)} rows follow"
            )
        try:
            table = np.loadtxt(rows, dtype=np.float64, ndmin=2) if n else np.zeros((0, sum(counts)))
        except ValueError as exc:
            raise BadRequest(f"PCD ascii data cannot be read: {exc}") from None
        if table.shape != (n, sum(counts)):
            raise BadRequest(f"PCD ascii data has shape {table.shape}, expected ({n}, {sum(counts)})")
        return table[:, [int(starts[fields.index(a)]) for a in "xyz"]]
    if mode == "binary":
        dtype = np.dtype(
            [
                (f"f{i}", "<" + code) if count == 1 else (f"f{i}", "<" + code, (count,))
                for i, (code, count) in enumerate(zip(codes, counts, strict=True))
            ]
        )
        need = n * dtype.itemsize
        if len(body) < need:
            raise BadRequest(
                f"PCD file is truncated: the header declares {n} points of {dtype.itemsize} bytes "
                f"({need} bytes) but {len(body)} bytes follow"
            )
        records: Any = np.frombuffer(body, dtype=dtype, count=n)
        return np.stack([records[f"f{fields.index(a)}"].astype(np.float64) for a in "xyz"], axis=1)
    if mode == "binary_compressed":
        raise UnsupportedMediaType(
            "PCD DATA binary_compressed (LZF) is not supported; save the cloud with DATA binary or ascii"
        )
    raise BadRequest(f"PCD DATA must be ascii or binary, got {' '.join(header['DATA'])!r}")
