"""Siléane layout: export writes the documented files, and import reads them back losslessly."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from slprnet.geometry.pose_distance import revolution_lambda
from slprnet.objects.catalog import load_catalog
from slprnet.scenes.container import BinSpec
from slprnet.scenes.generator import GeneratorConfig, generate_dataset
from slprnet.scenes.noise import NoiseConfig
from slprnet.scenes.scene_object import load_scene_objects
from slprnet.scenes.shard import Dataset, load_dataset
from slprnet.scenes.sileane import export_sileane, read_camera_params
from slprnet.scenes.sileane_import import import_sileane

NAMES = ["gear", "pin"]


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Dataset, Path, dict]:
    root = tmp_path_factory.mktemp("sileane")
    config = GeneratorConfig(
        mode="mixed",
        min_objects=5,
        max_objects=9,
        n_points=1024,
        bin=BinSpec(0.3, 0.3, 0.3),
        camera_height_m=0.8,
        noise=NoiseConfig(),
    )
    generate_dataset(root / "ds", load_scene_objects(NAMES), config, n_scenes=3, base_seed=2)
    ds = load_dataset(root / "ds")
    summary = export_sileane(ds, root / "out")
    return ds, root / "out", summary


def test_export_writes_one_folder_per_object(exported: tuple[Dataset, Path, dict]) -> None:
    _, out, summary = exported
    assert sorted(p.name for p in out.iterdir()) == NAMES
    for name in NAMES:
        folder = out / name
        for f in ("camera_params.txt", "mesh.ply", "poseutils.json"):
            assert (folder / f).is_file()
        mesh = trimesh.load(folder / "mesh.ply", force="mesh", process=False)
        assert isinstance(mesh, trimesh.Trimesh)
        np.testing.assert_allclose(mesh.vertices, load_catalog().get(name).load_mesh().vertices, atol=1e-6)
        scenes = sorted(p.stem for p in (folder / "gt").iterdir())
        assert scenes == sorted(p.stem for p in (folder / "depth").iterdir())
        assert len(scenes) == summary["objects"][name] >= 1
        text = (folder / "camera_params.txt").read_text()
        keys = [line.split("\t")[0] for line in text.splitlines()]
        assert keys == [
            "width",
            "height",
            "fu",
            "fv",
            "cu",
            "cv",
            "clip_start",
            "clip_end",
            "location",
            "rotation",
        ]


def test_poseutils_follow_the_siléane_types(exported: tuple[Dataset, Path, dict]) -> None:
    _, out, _ = exported
    catalog = load_catalog()
    gear = json.loads((out / "gear" / "poseutils.json").read_text())
    spec = catalog.get("gear")
    assert gear["type"] == "AffinePoseUtils"
    np.testing.assert_allclose(gear["Lambda"], np.diag(np.sqrt(spec.Lambda)))
    assert len(gear["G"]) == 24  # dihedral:z:12
    np.testing.assert_allclose(gear["G"][0], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(gear["Rref2i"], np.eye(3))
    assert gear["tref2i"] == [0.0, 0.0, 0.0]
    assert gear["distance_threshold"] == pytest.approx(0.1 * spec.diameter_m)
    pin = json.loads((out / "pin" / "poseutils.json").read_text())
    spec = catalog.get("pin")
    assert pin["type"] == "RevolutionPoseUtils" and pin["rotoreflection_symmetry"] is True
    assert pin["lambda"] == pytest.approx(revolution_lambda(spec.Lambda, [0.0, 0.0, 1.0]))
    assert pin["distance_threshold"] == pytest.approx(0.1 * spec.diameter_m)


def test_round_trip_keeps_poses_depth_occlusion_and_labels(exported: tuple[Dataset, Path, dict]) -> None:
    ds, out, summary = exported
    compared = 0
    for c, name in enumerate(NAMES, start=1):
        imported = import_sileane(out / name)
        cam = imported.sileane_camera
        assert imported.camera == cam.intrinsics == ds.camera
        np.testing.assert_allclose(cam.T_world_camera, ds.manifest["camera"]["T_world_camera"], atol=1e-12)
        step = (cam.clip_end - cam.clip_start) / 65535
        for scene in imported:
            src = ds[int(scene.name)]
            mine = np.flatnonzero(src.inst_class == c)
            assert scene.num_instances == len(mine)
            np.testing.assert_allclose(scene.inst_R, src.inst_R[mine], atol=1e-6)
            np.testing.assert_allclose(scene.inst_t, src.inst_t[mine], atol=1e-6)
            np.testing.assert_allclose(scene.inst_occlusion, src.inst_occlusion[mine], atol=1e-6)
            a, b = scene.depth_m(), src.depth_m()
            np.testing.assert_array_equal(a > 0, b > 0)
            assert np.abs(a - b).max() <= step / 2 + 1e-6
            # Segmentation brings the labels back: same pixels, and the visible pixel counts.
            expect = np.full(src.instance_image.shape, -1)
            for k, m in enumerate(mine):
                expect[src.instance_image == m] = k
            np.testing.assert_array_equal(scene.instance_image, expect)
            np.testing.assert_array_equal(scene.inst_visible_pixels, src.inst_visible_pixels[mine])
            # Points are the back-projection of the depth; labelled ones carry class 1.
            assert len(scene.points) == np.count_nonzero(a)
            assert np.all(scene.class_id[scene.instance_id >= 0] == 1)
            compared += 1
    assert compared == sum(summary["objects"].values())


def test_imported_objects_describe_themselves_like_a_dataset(exported: tuple[Dataset, Path, dict]) -> None:
    ds, out, _ = exported
    for name in NAMES:
        imported = import_sileane(out / name)
        assert imported.object_names == [name]
        info, src = imported.object_info(name), ds.object_info(name)
        assert info["symmetry"] == src["symmetry"]
        assert info["diameter_m"] == pytest.approx(src["diameter_m"])
        np.testing.assert_allclose(info["Lambda"], src["Lambda"], rtol=1e-3)
        np.testing.assert_allclose(imported.object_mesh(name)[0], ds.object_mesh(name)[0], atol=1e-6)


def test_import_resamples_and_scales_units(exported: tuple[Dataset, Path, dict]) -> None:
    _, out, _ = exported
    full = import_sileane(out / "gear")[0]
    small = import_sileane(out / "gear", n_points=500, seed=1)[0]
    assert len(small.points) == 500
    assert set(small.pixel_index.tolist()) <= set(full.pixel_index.tolist())
    assert np.array_equal(import_sileane(out / "gear", n_points=500, seed=1)[0].points, small.points)
    mm = import_sileane(out / "gear", unit_scale=2.0)[0]
    np.testing.assert_allclose(mm.inst_t, 2.0 * full.inst_t, atol=1e-6)


def test_camera_params_parse_and_errors(exported: tuple[Dataset, Path, dict], tmp_path: Path) -> None:
    _, out, _ = exported
    cam = read_camera_params(out / "gear" / "camera_params.txt")
    assert cam.clip_start < cam.clip_end and cam.intrinsics.width == 512
    bad = tmp_path / "camera_params.txt"
    bad.write_text("width\t512\nheight\t424\n")
    with pytest.raises(ValueError, match="'fu'"):
        read_camera_params(bad)
    with pytest.raises(ValueError, match="not a Siléane object folder"):
        import_sileane(tmp_path / "nothing")
    with pytest.raises(FileExistsError, match="not empty"):
        export_sileane(load_dataset(out.parent / "ds"), out)
