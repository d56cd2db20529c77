"""Siléane export of evaluation results: the files round-trip and score like the in-memory evaluation."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from slprnet.evaluation.runner import MAX_OCCLUSION, THRESHOLD_FACTOR, Detection, evaluate
from slprnet.evaluation.sileane_ap import average_precision, match_scene
from slprnet.evaluation.sileane_export import export_results, read_results
from slprnet.geometry.rotations import axis_angle_to_matrix
from slprnet.geometry.symmetry import Symmetry
from slprnet.scenes.container import BinSpec
from slprnet.scenes.generator import GeneratorConfig, generate_dataset
from slprnet.scenes.scene_object import load_scene_objects
from slprnet.scenes.shard import Dataset, Scene, load_dataset
from slprnet.scenes.sileane_import import import_sileane

NAMES = ["bunny", "gear"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    root = tmp_path_factory.mktemp("export") / "ds"
    config = GeneratorConfig(
        mode="mixed",
        min_objects=4,
        max_objects=7,
        n_points=512,
        bin=BinSpec(0.3, 0.3, 0.3),
        camera_height_m=0.8,
    )
    generate_dataset(root, load_scene_objects(NAMES), config, n_scenes=3, base_seed=4)
    return load_dataset(root)


def _detections(dataset: Dataset, seed: int = 0) -> list[list[Detection]]:
    """Per scene: every instance found, some a little off, some badly off, plus a duplicate, random scores."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(len(dataset)):
        s = dataset[i]
        dets = []
        for m in range(s.num_instances):
            name = NAMES[s.inst_class[m] - 1]
            turn = axis_angle_to_matrix(rng.normal(0.0, 0.02 if m % 3 else 0.6, size=3))
            shift = rng.normal(0.0, 0.002, size=3)
            dets.append(Detection(name, s.inst_R[m] @ turn, s.inst_t[m] + shift, float(rng.uniform())))
        dets.append(Detection(dets[0].class_name, dets[0].R, dets[0].t + 0.001, 0.5))
        out.append(dets)
    return out


class Replay:
    """A detector that answers each scene with given detections (the evaluation's input side)."""

    name = "replay"

    def __init__(self, per_scene: list[list[Detection]]) -> None:
        self.per_scene = per_scene

    def detect(self, scene: Scene, class_names: Sequence[str]) -> list[Detection]:
        return self.per_scene[int(scene.name.split("_")[-1])]


def test_results_round_trip(dataset: Dataset, tmp_path: Path) -> None:
    dets = _detections(dataset)
    summary = export_results(tmp_path, dataset, dets)
    back = read_results(tmp_path)
    assert sorted(back) == NAMES
    for name in NAMES:
        folder = tmp_path / "sileane" / name
        assert (folder / "poseutils.json").is_file()
        gt = sorted(p.name for p in (folder / "gt").iterdir())
        assert gt == sorted(p.name for p in (folder / "results").iterdir()) and gt
        assert summary["results"][name] == sum(len(v) for v in back[name].values())
        for stem, got in back[name].items():
            want = sorted((d for d in dets[int(stem)] if d.class_name == name), key=lambda d: -d.score)
            assert len(got) == len(want)
            for g, w in zip(got, want, strict=True):
                assert g.class_name == name and g.score == w.score
                np.testing.assert_allclose(g.R, w.R, atol=1e-12)
                np.testing.assert_allclose(g.t, w.t, atol=1e-12)
        entry = json.loads(next((folder / "results").iterdir()).read_text())
        assert all(set(e) == {"R", "t", "score"} for e in entry)


def test_the_files_alone_give_the_evaluation_s_ap(dataset: Dataset, tmp_path: Path) -> None:
    dets = _detections(dataset, seed=1)
    report = evaluate(Replay(dets), dataset)
    export_results(tmp_path, dataset, dets)
    for name in NAMES:
        folder = tmp_path / "sileane" / name
        info = import_sileane(folder).object_info(name)  # symmetry and Lambda from poseutils.json
        symmetry = Symmetry.from_dict(info["symmetry_dict"])
        matches = []
        for gt_file in sorted((folder / "gt").iterdir()):
            gt = json.loads(gt_file.read_text())
            res = json.loads((folder / "results" / gt_file.name).read_text())
            matches.append(
                match_scene(
                    np.array([r["R"] for r in res]).reshape(-1, 3, 3),
                    np.array([r["t"] for r in res]).reshape(-1, 3),
                    np.array([r["score"] for r in res]),
                    np.array([g["R"] for g in gt]),
                    np.array([g["t"] for g in gt]),
                    np.array([g["occlusion_rate"] for g in gt]),
                    np.asarray(info["Lambda"]),
                    symmetry,
                    THRESHOLD_FACTOR * info["diameter_m"],
                    MAX_OCCLUSION,
                )
            )
        ap = average_precision(matches)
        assert 0.0 < ap.ap < 1.0  # the perturbed and duplicated detections make it imperfect
        assert ap.ap == pytest.approx(report["objects"][name]["ap"], abs=1e-4)
        assert ap.true_positives == report["objects"][name]["true_positives"]


def test_a_limited_evaluation_exports_only_its_scenes(dataset: Dataset, tmp_path: Path) -> None:
    export_results(tmp_path, dataset, _detections(dataset)[:2])
    stems = {p.stem for name in NAMES for p in (tmp_path / "sileane" / name / "results").iterdir()}
    assert stems <= {"000000", "000001"} and stems


def test_bad_detections_are_refused_before_anything_is_written(dataset: Dataset, tmp_path: Path) -> None:
    dets = _detections(dataset)
    dets[1].append(Detection("duck", np.eye(3), np.zeros(3), 1.0))
    with pytest.raises(ValueError, match=r"scene 1: detections of \['duck'\]"):
        export_results(tmp_path, dataset, dets)
    with pytest.raises(ValueError, match="detections for 4 scenes"):
        export_results(tmp_path, dataset, [*_detections(dataset), []])
    assert not (tmp_path / "sileane").exists()
    with pytest.raises(ValueError, match="no Siléane export"):
        read_results(tmp_path)
