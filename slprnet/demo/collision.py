"""A part's collision shape for the work cell: its mesh split into convex pieces (pybullet's V-HACD).

Conventions: metres, the object frame of the mesh. The scene generator's drop collides parts by their
convex hulls (fast, and enough for a pile at rest); the cell the robot works in needs the concave
shape, or a hull bridges an L-bracket's inside that a suction cup or a finger reaches. The
decomposition takes seconds to a quarter of a minute per part type, so it is kept in a cache keyed by
the mesh's bytes: ``$SLPRNET_CACHE_DIR`` or ``$XDG_CACHE_HOME/slprnet`` (``~/.cache/slprnet``).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import numpy.typing as npt

__all__ = ["cache_dir", "convex_pieces"]


def cache_dir() -> Path:
    """Where decompositions are kept: ``$SLPRNET_CACHE_DIR`` or the XDG cache directory."""
    env = os.environ.get("SLPRNET_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    cache_home = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache_home).expanduser() / "slprnet"


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    # V-HACD prints its progress from C onto fd 1, which would corrupt a CLI's --json output.
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            try:
                yield
            finally:
                with contextlib.suppress(Exception):
                    ctypes.CDLL(None).fflush(None)
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def convex_pieces(vertices: npt.ArrayLike, faces: npt.ArrayLike, p: object) -> Path:
    """An OBJ file of the mesh ``(V, 3)``, ``(F, 3)`` split into convex pieces, for
    ``createCollisionShape(GEOM_MESH, fileName=...)`` (pybullet makes one compound of them).

    Args:
        vertices, faces: the mesh (object frame, metres).
        p: the pybullet module (its ``vhacd``).
    """
    import trimesh

    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected vertices (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    key = hashlib.sha256(v.tobytes() + f.tobytes()).hexdigest()[:24]
    folder = cache_dir() / "collision"
    out = folder / f"{key}.obj"
    if out.is_file():
        return out
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        source, result = Path(tmp) / "mesh.obj", Path(tmp) / "pieces.obj"
        trimesh.Trimesh(v, f, process=False).export(source)
        with _quiet_stdout():
            p.vhacd(  # type: ignore[attr-defined]
                str(source), str(result), str(Path(tmp) / "vhacd.log"), resolution=200_000
            )
        if not result.is_file() or result.stat().st_size == 0:
            raise RuntimeError(f"the convex decomposition of a mesh with {len(f)} faces failed")
        # Renamed into place: a reader never sees half a file, and two processes may race harmlessly.
        os.replace(result, out)
    return out
