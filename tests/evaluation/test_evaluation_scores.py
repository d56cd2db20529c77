"""The evaluation's score report: precision at thresholds, calibration bins, false detections per frame and
on distractors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slprnet.evaluation.scores import ScoredDetections, distractor_fraction
from slprnet.evaluation.sileane_ap import FP, IGNORED, TP
from slprnet.scenes.container import BinSpec
from slprnet.scenes.distractors import DistractorConfig
from slprnet.scenes.generator import GeneratorConfig, generate_dataset
from slprnet.scenes.scene_object import load_scene_objects
from slprnet.scenes.shard import load_dataset


def test_precision_calibration_and_false_detections_per_frame() -> None:
    scored = ScoredDetections.empty()
    scored.frames, scored.frames_with_distractors = 4, 2
    scored.add(
        "brick", [0.95, 0.85, 0.82, 0.6, 0.55], [TP, TP, FP, TP, IGNORED], [False, False, True, False, False]
    )
    scored.add("gear", [0.3, 0.1], [FP, FP], [True, False])
    s = scored.summary()
    assert s["detections"] == 7 and s["false_per_frame"] == pytest.approx(3 / 4)
    assert s["false_on_distractors_per_frame"] == pytest.approx(2 / 4)
    assert s["false_on_distractors_scoring_0.5"] == 1 and s["max_score_on_distractors"] == pytest.approx(0.82)
    # The ignored detection (an instance too occluded to count) is neither right nor wrong.
    assert s["precision_at"]["0.5"] == {"detections": 4, "true_positives": 3, "precision": 0.75}
    assert s["precision_at"]["0.8"] == {"detections": 3, "true_positives": 2, "precision": 0.6667}
    bins = {b["score_from"]: b for b in s["calibration"]}
    assert len(bins) == 10 and bins[0.8]["detections"] == 2 and bins[0.8]["precision"] == 0.5
    assert bins[0.9]["precision"] == 1.0 and bins[0.4]["precision"] is None
    with pytest.raises(ValueError, match="2 scores, 1 outcomes"):
        scored.add("gear", [0.1, 0.2], [FP], [False, False])


def test_a_detection_on_a_distractor_is_told_from_one_on_a_part(tmp_path: Path) -> None:
    config = GeneratorConfig(
        mode="mixed",
        min_objects=4,
        max_objects=6,
        n_points=8192,
        bin=BinSpec(0.3, 0.3, 0.3),
        camera_height_m=0.8,
        distractors=DistractorConfig(min_count=3, max_count=3, procedural_fraction=1.0),
    )
    generate_dataset(tmp_path, load_scene_objects(["brick", "gear"]), config, n_scenes=1, base_seed=11)
    scene = load_dataset(tmp_path)[0]
    label = scene.instance_image.reshape(-1)[scene.pixel_index]
    seen = [j for j in range(3) if np.sum(label == -2 - j) >= 50]
    assert seen, "no distractor in view"
    on = scene.points[label == -2 - seen[0]].mean(axis=0)
    part = int(np.argmax(np.bincount(label[label >= 0])))
    off = scene.points[label == part].mean(axis=0)
    share = distractor_fraction(scene, [on, off, [0.0, 0.0, 5.0]], [0.01, 0.01, 0.01])
    assert share[0] > 0.5 and share[1] < 0.5 and share[2] == 0.0
