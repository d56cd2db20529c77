"""The shard loader accepts only complete datasets of its own format and version; writes are atomic."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from slprnet.scenes.container import BinSpec
from slprnet.scenes.generator import GeneratorConfig, generate_dataset
from slprnet.scenes.physics import PhysicsConfig, PhysicsError
from slprnet.scenes.scene_object import load_scene_objects
from slprnet.scenes.shard import (
    FORMAT,
    VERSION,
    ShardError,
    load_dataset,
    read_npz,
    validate_scene_arrays,
)
from slprnet.scenes.shard_writer import SceneWriter, write_npz_atomic

CONFIG = GeneratorConfig(
    min_objects=3, max_objects=5, n_points=512, bin=BinSpec(0.3, 0.3, 0.3), camera_height_m=0.8
)


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("src") / "ds"
    generate_dataset(out, load_scene_objects(["brick"]), CONFIG, n_scenes=2, base_seed=1)
    return out


@pytest.fixture
def copy(source: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "ds"
    shutil.copytree(source, dst)
    return dst


def _manifest(root: Path) -> dict:
    return json.loads((root / "manifest.json").read_text())


def test_a_complete_dataset_loads(copy: Path) -> None:
    ds = load_dataset(copy, verify=True)
    assert len(ds) == 2 and ds.manifest["format"] == FORMAT and ds.manifest["version"] == VERSION
    scene = ds[1]
    assert (
        scene.name == "scene_000001" and scene.points.dtype == np.float32 and scene.depth.dtype == np.uint16
    )
    assert scene.depth_scale == 1e-4
    assert [s.name for s in ds] == ["scene_000000", "scene_000001"]
    with pytest.raises(IndexError):
        ds[2]
    assert not list(copy.rglob("*.tmp")), "temporary files left behind"


def test_unfinished_generation_is_refused(copy: Path) -> None:
    (copy / "manifest.json").unlink()
    with pytest.raises(ShardError, match=r"no manifest\.json"):
        load_dataset(copy)


def test_foreign_and_future_formats_are_refused(copy: Path) -> None:
    m = _manifest(copy)
    (copy / "manifest.json").write_text(json.dumps({**m, "format": "bop"}))
    with pytest.raises(ShardError, match="foreign"):
        load_dataset(copy)
    (copy / "manifest.json").write_text(json.dumps({**m, "version": 2}))
    with pytest.raises(ShardError, match="version 2"):
        load_dataset(copy)
    (copy / "manifest.json").write_text("{ not json")
    with pytest.raises(ShardError, match="not JSON"):
        load_dataset(copy)
    with pytest.raises(ShardError, match="no such dataset"):
        load_dataset(copy / "nope")


def test_missing_truncated_or_corrupt_scene_files_are_refused(copy: Path) -> None:
    scene = copy / "scenes" / "scene_000001.npz"
    data = scene.read_bytes()
    scene.write_bytes(data[: len(data) // 2])
    with pytest.raises(ShardError, match="truncated"):
        load_dataset(copy)
    scene.write_bytes(bytes(len(data)))  # same size, garbage
    ds = load_dataset(copy)  # sizes match: only reading or verifying can tell
    with pytest.raises(ShardError, match=r"not a readable \.npz"):
        ds[1]
    with pytest.raises(ShardError, match="does not match the manifest"):
        load_dataset(copy, verify=True)
    scene.unlink()
    with pytest.raises(ShardError, match="missing"):
        load_dataset(copy)


def test_scene_arrays_are_validated(copy: Path) -> None:
    arrays = read_npz(copy / "scenes" / "scene_000000.npz")
    validate_scene_arrays(arrays)
    bad = dict(arrays, class_id=arrays["class_id"].astype(np.int64))
    with pytest.raises(ShardError, match="'class_id' must have dtype int16"):
        validate_scene_arrays(bad)
    bad = dict(arrays, visibility=arrays["visibility"][:-1])
    with pytest.raises(ShardError, match=r"visibility.*N="):
        validate_scene_arrays(bad)
    bad = {k: v for k, v in arrays.items() if k != "inst_R"}
    with pytest.raises(ShardError, match="'inst_R' is missing"):
        validate_scene_arrays(bad)
    write_npz_atomic(copy / "scenes" / "scene_000000.npz", bad)  # replaced behind the manifest's back
    with pytest.raises(ShardError):
        load_dataset(copy)[0]


def test_writer_refuses_a_non_empty_directory_and_overwrite_unlists_the_old_dataset(copy: Path) -> None:
    with pytest.raises(FileExistsError, match="not empty"):
        SceneWriter(copy).prepare()
    writer = SceneWriter(copy, overwrite=True)
    writer.prepare()
    assert not (copy / "manifest.json").exists()
    assert not list((copy / "scenes").iterdir())
    with pytest.raises(ShardError):
        load_dataset(copy)


def test_npz_writes_are_reproducible_and_numpy_readable(tmp_path: Path) -> None:
    arrays = {"a": np.arange(5, dtype=np.int16), "s": np.str_("{}"), "x": np.float64(0.5)}
    size1, sha1 = write_npz_atomic(tmp_path / "one.npz", arrays)
    size2, sha2 = write_npz_atomic(tmp_path / "two.npz", arrays)
    assert (size1, sha1) == (size2, sha2)
    with np.load(tmp_path / "one.npz", allow_pickle=False) as z:
        assert z["a"].tolist() == [0, 1, 2, 3, 4] and z["s"].shape == () and float(z["x"]) == 0.5
    with pytest.raises(ValueError, match="dtype object"):
        write_npz_atomic(tmp_path / "bad.npz", {"o": np.array([None], dtype=object)})
    assert not (tmp_path / "bad.npz").exists() and not list(tmp_path.glob("*.tmp"))


def test_exploding_physics_leaves_no_dataset(tmp_path: Path) -> None:
    # A 20 Hz step lets falling parts tunnel through the floor: every instance leaves the bin, which
    # must end the run with an error rather than a dataset of empty or wrong scenes.
    config = GeneratorConfig(
        min_objects=6,
        max_objects=6,
        n_points=512,
        bin=BinSpec(0.3, 0.3, 0.3),
        camera_height_m=0.8,
        physics=PhysicsConfig(time_step=0.05, solver_iterations=1, max_settle_s=0.5, redrop_settle_s=0.3),
    )
    out = tmp_path / "boom"
    with pytest.raises(PhysicsError, match="left the bin"):
        generate_dataset(out, load_scene_objects(["brick"]), config, n_scenes=2, base_seed=0)
    assert not (out / "manifest.json").exists()
    assert not list((out / "scenes").iterdir())
    with pytest.raises(ShardError):
        load_dataset(out)
