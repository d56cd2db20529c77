"""``slprnet objects``: list, inspect, build and register catalog objects.

Units on the command line are metres (``--scale`` converts a mesh to metres: 0.001 for millimetres).
User objects go to ``$SLPRNET_OBJECTS_DIR`` (default ``~/.local/share/slprnet/objects``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from slprnet.cli.errors import CliError

# Plausible bin-picking part diameters; outside this a unit mistake is far likelier than a real part.
MIN_DIAMETER_M = 0.005
MAX_DIAMETER_M = 2.0
# Above this 99th-percentile deviation (fraction of the diameter) the declared symmetry is refused.
SYMMETRY_TOLERANCE = 0.01
DEFAULT_MAX_FACES = 20000
_UNIT_HINTS = ((0.001, "millimetres"), (0.01, "centimetres"), (0.0254, "inches"))


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="objects_command", metavar="ACTION", required=True)

    p = sub.add_parser(
        "list", help="list catalog objects (shipped and user)", description="List catalog objects."
    )
    p.add_argument("--json", action="store_true", help="print a JSON list of objects")
    p.set_defaults(handler=_list)

    p = sub.add_parser("show", help="show one object", description="Show one catalog object.")
    p.add_argument("name", help="object name")
    p.add_argument("--json", action="store_true", help="print the object's metadata as JSON")
    p.set_defaults(handler=_show)

    p = sub.add_parser(
        "build",
        help="regenerate the shipped objects",
        description="Regenerate the shipped catalog objects deterministically (procedural parts and "
        "pybullet_data meshes) into the package's data folder or --out.",
    )
    p.add_argument(
        "--out", type=Path, default=None, help="output folder (default: the package's shipped data)"
    )
    p.add_argument("--only", nargs="+", metavar="NAME", help="build only these objects")
    p.add_argument("--json", action="store_true", help="print the built objects as JSON")
    p.set_defaults(handler=_build)

    p = sub.add_parser(
        "add",
        help="register your own mesh (STL, OBJ, PLY)",
        description="Register a mesh as a user object: it is cleaned, re-expressed in its inertial frame "
        "and written to $SLPRNET_OBJECTS_DIR.",
    )
    p.add_argument("mesh", type=Path, help="STL, OBJ or PLY file")
    p.add_argument("--name", required=True, help="catalog name (lower case letters, digits, _ and -)")
    p.add_argument(
        "--symmetry",
        required=True,
        help="none | box | revolution:<ax>[:flip] | cyclic:<ax>:<N> | dihedral:<ax>:<N>, <ax> in x, y, z, "
        "about axes through the mesh's surface centroid",
    )
    p.add_argument("--scale", type=float, default=1.0, help="factor to metres (0.001 for a mesh in mm)")
    p.add_argument(
        "--max-faces",
        type=int,
        default=DEFAULT_MAX_FACES,
        help=f"decimate larger meshes to this many faces (default {DEFAULT_MAX_FACES}; 0 keeps all)",
    )
    p.add_argument("--notes", default="", help="free text stored with the object")
    p.add_argument(
        "--force",
        action="store_true",
        help="accept an implausible size or symmetry and replace an existing user object of that name",
    )
    p.add_argument("--json", action="store_true", help="print the registered object as JSON")
    p.set_defaults(handler=_add)

    p = sub.add_parser("remove", help="remove a user object", description="Remove a user-registered object.")
    p.add_argument("name", help="object name")
    p.set_defaults(handler=_remove)


def _warn(message: str) -> None:
    print(f"slprnet objects: warning: {message}", file=sys.stderr)


@contextmanager
def _warnings_to_stderr() -> Iterator[None]:
    """Catalog warnings (skipped user folders) as one-line messages instead of Python's warning format."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    for w in caught:
        _warn(str(w.message))


def _load() -> Any:
    from slprnet.objects.catalog import load_catalog

    with _warnings_to_stderr():
        return load_catalog()


def _print_json(value: Any) -> None:
    print(json.dumps(value, indent=2))


def _table(rows: list[dict[str, Any]]) -> None:
    header = ("name", "symmetry", "diameter", "faces", "origin", "source")
    lines = [header] + [
        (
            r["name"],
            str(r["symmetry"]),
            f"{1000.0 * r['diameter_m']:.1f} mm",
            str(r.get("faces", "")),
            "shipped" if r["shipped"] else "user",
            r["source"],
        )
        for r in rows
    ]
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    for line in lines:
        print("  ".join(cell.ljust(w) for cell, w in zip(line, widths, strict=True)).rstrip())


def _list(args: argparse.Namespace) -> int:
    rows = _load().to_json()
    if args.json:
        _print_json(rows)
    else:
        _table(rows)
    return 0


def _get(catalog: Any, name: str) -> Any:
    try:
        return catalog.get(name)
    except KeyError as exc:
        raise CliError(exc.args[0]) from None


def _show(args: argparse.Namespace) -> int:
    spec = _get(_load(), args.name)
    data = {**spec.info, "mesh_path": str(spec.mesh_path), "shipped": spec.shipped}
    if args.json:
        _print_json(data)
        return 0
    for key in (
        "name",
        "symmetry",
        "diameter_m",
        "Lambda",
        "extents_m",
        "faces",
        "vertices",
        "watertight",
        "convex_hull_volume_ratio",
        "source",
        "mesh_path",
        "shipped",
        "notes",
    ):
        print(f"{key}: {data.get(key)}")
    print(f"grasps: {len(spec.grasps)} candidates (see --json)")
    return 0


def _build(args: argparse.Namespace) -> int:
    from slprnet.objects.catalog import SHIPPED_DIR
    from slprnet.objects.shipped import build_shipped

    out = args.out if args.out is not None else SHIPPED_DIR
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out} exists and is not a directory")
    try:
        specs = build_shipped(out, names=args.only, progress=sys.stderr.isatty())
    except KeyError as exc:
        raise CliError(exc.args[0]) from None
    except ModuleNotFoundError as exc:
        raise CliError(
            f"building the shipped objects needs {exc.name} (pip install 'slprnet[sim]')"
        ) from None
    rows = [s.to_dict() for s in specs]
    if args.json:
        _print_json(rows)
    else:
        _table(rows)
        print(f"wrote {len(rows)} objects to {out}")
    return 0


def _units_hint(diameter_m: float, scale: float) -> str:
    if diameter_m > MAX_DIAMETER_M:
        for factor, unit in _UNIT_HINTS:
            if MIN_DIAMETER_M <= diameter_m * factor <= MAX_DIAMETER_M:
                return f"the mesh looks like it is in {unit}: pass --scale {factor * scale:g}"
    return "check the mesh units and pass --scale to convert them to metres"


def _check(condition: bool, message: str, force: bool) -> None:
    """Refuse with ``message`` unless ``--force``, in which case it becomes a warning."""
    if condition:
        return
    if not force:
        raise CliError(message + " (or pass --force to accept it)")
    _warn(message + " (accepted: --force)")


def _add(args: argparse.Namespace) -> int:
    from slprnet.geometry.inertia import diameter
    from slprnet.geometry.symmetry import parse_symmetry
    from slprnet.objects.catalog import SHIPPED_DIR, read_object_dir, user_objects_dir
    from slprnet.objects.object_dir import object_metadata, write_object_dir
    from slprnet.objects.prepare import (
        MeshError,
        canonicalize,
        check_name,
        check_source_file,
        decimate,
        load_source_mesh,
        symmetry_residual,
    )

    try:
        name = check_name(args.name)
    except MeshError as exc:
        raise CliError(f"--name: {exc}") from None
    try:
        symmetry = parse_symmetry(args.symmetry)
    except ValueError as exc:
        raise CliError(f"--symmetry: {exc}") from None
    if not (math.isfinite(args.scale) and args.scale > 0):
        raise CliError(f"--scale must be a positive number, got {args.scale}")
    if args.max_faces < 0:
        raise CliError(f"--max-faces must be >= 0, got {args.max_faces}")
    if (SHIPPED_DIR / name).exists():
        raise CliError(f"name {name!r} is taken by a shipped object; choose another --name")
    try:
        check_source_file(args.mesh)
    except MeshError as exc:
        raise CliError(str(exc)) from None
    root = user_objects_dir()
    if (root / name).exists() and not args.force:
        raise CliError(f"a user object {name!r} already exists in {root}; pass --force to replace it")
    try:
        mesh = load_source_mesh(args.mesh)
    except MeshError as exc:
        raise CliError(str(exc)) from None
    mesh.apply_scale(args.scale)
    size = diameter(mesh.vertices)
    _check(
        size <= MAX_DIAMETER_M,
        f"diameter {size:.4g} m is implausibly large for a bin-picking part; {_units_hint(size, args.scale)}",
        args.force,
    )
    _check(
        size >= MIN_DIAMETER_M,
        f"diameter {1000 * size:.3g} mm is implausibly small for a bin-picking part; "
        f"{_units_hint(size, args.scale)}",
        args.force,
    )
    if not mesh.is_watertight:
        _warn(
            f"{args.mesh.name} is not watertight (open edges): it renders and samples fine, but its volume "
            "and the physics engine's convex hull may be off"
        )
    if args.max_faces and len(mesh.faces) > args.max_faces:
        before = len(mesh.faces)
        mesh = decimate(mesh, args.max_faces)
        _warn(f"decimated {before} faces to {len(mesh.faces)} (--max-faces {args.max_faces})")

    canonical = canonicalize(mesh, symmetry)
    residual = symmetry_residual(canonical.mesh, canonical.symmetry)
    _check(
        residual <= SYMMETRY_TOLERANCE,
        f"the mesh is not invariant under {args.symmetry!r}: symmetric copies deviate by "
        f"{1000 * residual * canonical.diameter_m:.2f} mm ({100 * residual:.1f}% of the diameter); the "
        "symmetry axes must pass through the surface centroid along the mesh's coordinate axes",
        args.force,
    )
    metadata = object_metadata(
        canonical,
        name,
        source=f"user:{args.mesh.name}",
        scale=args.scale,
        notes=args.notes,
    )
    try:
        path = write_object_dir(root, metadata, canonical.mesh, replace=args.force)
    except OSError as exc:
        raise CliError(f"could not write {root / name}: {exc}") from None
    spec = read_object_dir(path)
    if args.json:
        _print_json(spec.to_dict())
    else:
        label = spec.info.get("symmetry") or spec.symmetry.kind
        print(
            f"registered {name}: {label}, "
            f"diameter {1000 * spec.diameter_m:.1f} mm, {spec.info['faces']} faces -> {path}"
        )
    return 0


def _remove(args: argparse.Namespace) -> int:
    import shutil

    from slprnet.objects.catalog import SHIPPED_DIR, user_objects_dir
    from slprnet.objects.prepare import MeshError, check_name

    try:
        check_name(args.name)
    except MeshError as exc:
        raise CliError(str(exc)) from None
    if (SHIPPED_DIR / args.name).exists():
        raise CliError(f"{args.name!r} is a shipped object and cannot be removed")
    path = user_objects_dir() / args.name
    if not (path / "object.json").is_file():
        raise CliError(f"no user object {args.name!r} in {user_objects_dir()}")
    shutil.rmtree(path)
    print(f"removed {path}")
    return 0
