"""Writer of shard format v1 (:mod:`slprnet.scenes.shard`): dataset directories, scene files, manifests.

Kept apart from the format and its loader because only the generator and the tools that make or rewrite
datasets write; everything that trains or evaluates only reads.

Files are written to a temporary name and renamed, so a crash never leaves a half-written file under a
final name; the zip entries carry a fixed timestamp, so the same seed gives byte-identical files.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from slprnet.scenes.shard import FORMAT, VERSION, ShardError, scene_file_name, validate_scene_arrays

__all__ = ["SceneWriter", "write_json_atomic", "write_npz_atomic", "write_scene_file"]


@contextlib.contextmanager
def _atomic_file(target: Path) -> Iterator[int]:
    """A descriptor of a temporary file beside ``target``, renamed over it when the block succeeds and
    removed when it fails."""
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        yield fd
        os.chmod(tmp, 0o644)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_npz_atomic(path: str | os.PathLike[str], arrays: Mapping[str, Any]) -> tuple[int, str]:
    """Write arrays as a compressed ``.npz`` (readable by ``numpy.load``), atomically and reproducibly.

    ``numpy.savez_compressed`` stamps every zip entry with the current time; this writer uses a fixed
    timestamp and sorted keys so that equal arrays give equal bytes.

    Returns:
        ``(size in bytes, sha256 hex digest)`` of the written file.
    """
    target = Path(path)
    with _atomic_file(target) as fd:
        with os.fdopen(fd, "wb") as raw:
            with zipfile.ZipFile(raw, mode="w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as zf:
                for key in sorted(arrays):
                    value = np.asarray(arrays[key])
                    if value.dtype.hasobject:
                        raise ValueError(f"array {key!r} has dtype object, which a shard cannot hold")
                    info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                    info.compress_type = zipfile.ZIP_DEFLATED
                    info.external_attr = 0o644 << 16
                    with zf.open(info, "w", force_zip64=True) as f:
                        # (np.ascontiguousarray would turn 0-d arrays into 1-d ones.)
                        contiguous = value if value.flags.c_contiguous else value.copy(order="C")
                        np.lib.format.write_array(f, contiguous, allow_pickle=False)
            raw.flush()
            os.fsync(raw.fileno())
    data = target.read_bytes()
    return len(data), hashlib.sha256(data).hexdigest()


def write_json_atomic(path: str | os.PathLike[str], data: Any) -> None:
    """Write JSON (sorted keys, indented) to a temporary file and rename it over ``path``."""
    with _atomic_file(Path(path)) as fd, os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=1, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())


class SceneWriter:
    """Creates a dataset directory, writes its scenes and, last, its manifest.

    The directory must be new or empty unless ``overwrite`` is set; with ``overwrite`` the old manifest is
    removed first, so the old dataset stops being loadable before any of its files is replaced.
    """

    def __init__(self, root: str | os.PathLike[str], overwrite: bool = False) -> None:
        self.root = Path(root)
        self.overwrite = overwrite
        self.entries: dict[int, dict[str, Any]] = {}

    def prepare(self) -> None:
        """Create ``DIR/scenes`` and ``DIR/objects``.

        Raises:
            FileExistsError: the directory holds files and ``overwrite`` is not set.
            OSError: it cannot be created or written.
        """
        root = self.root
        if root.exists() and not root.is_dir():
            raise FileExistsError(f"{root} exists and is not a directory")
        if root.is_dir() and any(root.iterdir()):
            if not self.overwrite:
                raise FileExistsError(f"{root} is not empty (pass --overwrite to replace a dataset there)")
            manifest = root / "manifest.json"
            if manifest.exists():
                manifest.unlink()
            for sub in ("scenes", "objects"):
                d = root / sub
                if d.is_dir():
                    for f in d.iterdir():
                        if f.is_file() and (f.suffix == ".npz" or f.name.endswith(".tmp")):
                            f.unlink()
        (root / "scenes").mkdir(parents=True, exist_ok=True)
        (root / "objects").mkdir(parents=True, exist_ok=True)
        probe = root / ".write_probe"
        probe.write_bytes(b"")
        probe.unlink()

    def write_object(self, name: str, vertices: npt.ArrayLike, faces: npt.ArrayLike) -> tuple[str, str]:
        """Store an object's mesh; returns ``(relative file, sha256)``."""
        rel = f"objects/{name}.npz"
        _, digest = write_npz_atomic(
            self.root / rel,
            {"vertices": np.asarray(vertices, dtype=np.float64), "faces": np.asarray(faces, dtype=np.int32)},
        )
        return rel, digest

    def write_scene(self, index: int, arrays: Mapping[str, npt.ArrayLike]) -> dict[str, Any]:
        """Validate and write one scene; returns its manifest entry."""
        entry = write_scene_file(self.root, index, arrays)
        self.entries[index] = entry
        return entry

    def add_entry(self, entry: dict[str, Any]) -> None:
        """Record a scene written elsewhere (by a worker process) with :func:`write_scene_file`."""
        self.entries[int(entry["index"])] = entry

    def finish(self, manifest: dict[str, Any]) -> dict[str, Any]:
        """Write ``manifest.json`` (format, version and scene list are filled in here)."""
        indices = sorted(self.entries)
        if indices != list(range(len(indices))):
            raise ShardError(f"scenes must be numbered 0..N-1, got {indices[:5]}...")
        full = dict(manifest)
        full.update(
            format=FORMAT,
            version=VERSION,
            num_scenes=len(indices),
            scenes=[self.entries[i] for i in indices],
        )
        write_json_atomic(self.root / "manifest.json", full)
        return full

    def abort(self) -> None:
        """Remove the scene files of this run, so no stray partial shard lingers (no manifest is written)."""
        scenes = self.root / "scenes"
        if scenes.is_dir():
            for f in scenes.iterdir():
                if f.is_file() and (f.name.startswith("scene_") or f.name.endswith(".tmp")):
                    with contextlib.suppress(OSError):
                        f.unlink()


def write_scene_file(
    root: str | os.PathLike[str], index: int, arrays: Mapping[str, npt.ArrayLike]
) -> dict[str, Any]:
    """Validate a scene's arrays against the format and write ``scenes/scene_XXXXXX.npz`` under ``root``."""
    checked = validate_scene_arrays(arrays)
    rel = scene_file_name(index)
    size, digest = write_npz_atomic(Path(root) / rel, checked)
    return {
        "index": int(index),
        "file": rel,
        "bytes": size,
        "sha256": digest,
        "num_instances": len(checked["inst_class"]),
    }
