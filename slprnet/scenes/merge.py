"""Merge scene datasets of the same objects into one (e.g. single-class and mixed bins for training).

Scene files are hard-linked where the filesystem allows (copied otherwise), renumbered in source order,
and the merged manifest is written last, so an interrupted merge leaves no loadable dataset. Objects must
agree exactly (names, class indices, mesh hashes): the class ids stored in the scenes mean the same thing
only then.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from slprnet.scenes.shard import ShardError, load_dataset, scene_file_name
from slprnet.scenes.shard_writer import write_json_atomic


def _object_key(manifest: dict[str, Any]) -> list[tuple[str, int, str]]:
    return sorted((o["name"], int(o["class_index"]), str(o["mesh_sha256"])) for o in manifest["objects"])


def merge_datasets(sources: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str]) -> dict[str, Any]:
    """Merge ``sources`` into a new dataset directory ``out``; returns the merged manifest.

    Raises:
        ShardError: fewer than two sources, an unreadable source, objects that differ, or ``out`` exists.
    """
    if len(sources) < 2:
        raise ShardError(f"merge needs at least two datasets, got {len(sources)}")
    datasets = [load_dataset(s) for s in sources]
    first = datasets[0].manifest
    for src, ds in zip(sources[1:], datasets[1:], strict=True):
        if _object_key(ds.manifest) != _object_key(first):
            raise ShardError(f"{src}: its objects differ from {sources[0]}'s, so class ids would not agree")
        if ds.manifest["n_points"] != first["n_points"]:
            raise ShardError(
                f"{src}: {ds.manifest['n_points']} points per scene, {sources[0]} has {first['n_points']}"
            )
    target = Path(out)
    if target.exists():
        raise ShardError(f"{target}: already exists; choose a new directory")
    try:
        return _write_merged(sources, datasets, target)
    except BaseException:
        # Nothing half-merged may stay behind under the requested name.
        shutil.rmtree(target, ignore_errors=True)
        raise


def _write_merged(sources: Sequence[str | os.PathLike[str]], datasets: list, target: Path) -> dict[str, Any]:
    first = datasets[0].manifest
    (target / "scenes").mkdir(parents=True)
    (target / "objects").mkdir()
    for obj in first["objects"]:
        shutil.copy2(datasets[0].root / obj["mesh_file"], target / obj["mesh_file"])
    entries: list[dict[str, Any]] = []
    for ds in datasets:
        for entry in ds.manifest["scenes"]:
            file_name = scene_file_name(len(entries))
            new: dict[str, Any] = {**entry, "index": len(entries), "file": file_name}
            src_file, dst_file = ds.root / entry["file"], target / file_name
            try:
                os.link(src_file, dst_file)
            except OSError:
                shutil.copy2(src_file, dst_file)
            entries.append(new)
    splits = {ds.manifest["split"] for ds in datasets}
    manifest = dict(first)
    manifest.update(
        scenes=entries,
        num_scenes=len(entries),
        split=splits.pop() if len(splits) == 1 else "mixed",
        merged_from=[
            {
                "path": str(s),
                "split": d.manifest["split"],
                "seed": d.manifest["seed"],
                "num_scenes": len(d),
                "generator": d.manifest["generator"],
            }
            for s, d in zip(sources, datasets, strict=True)
        ],
    )
    write_json_atomic(target / "manifest.json", manifest)
    return manifest
