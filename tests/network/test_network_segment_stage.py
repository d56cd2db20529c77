"""The segment stage's torch side, end to end: balls of generated bins (around the first stage's detections
and the true centres), training with resume, export with its parity check, and the served pipeline giving
the rotation stage its masks."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from stage_testlib import CLASSES, generate_bins, run_cli

from slprnet.cli.main import main
from slprnet.evaluation.detectors import load_estimator
from slprnet.pipeline.rotation_stage import STAGE_FILENAME
from slprnet.pipeline.segment_stage import SEGMENT_FILENAME
from slprnet.pipeline.types import EstimateOptions
from slprnet.scenes.container import dataset_bin_roi
from slprnet.scenes.shard import load_dataset
from slprnet.training.segment_balls import STORED_POINTS, BallSet

ARTIFACTS = Path(__file__).resolve().parents[2] / "model_export" / "artifacts"
TINY = {"steps": 12, "batch_size": 8, "ball_points": 64, "eval_every": 12, "checkpoint_every": 4}
TINY |= {"local": [16], "context": [16], "head": [16], "edge_k": 4, "warmup_steps": 2}


@pytest.fixture(scope="module")
def bins(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_bins(tmp_path_factory)


@pytest.fixture(scope="module")
def balls(bins: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("balls") / "balls.npz"
    model = ARTIFACTS / "slprnet.onnx"
    rc, out = run_cli(["segment", "balls", "--data", str(bins), "--model", str(model), "--out", str(path)])
    assert rc == 0
    summary = json.loads(out)
    assert summary["detected"] > 0 and summary["balls"] > summary["detected"], summary
    return path


def test_balls_label_the_points_of_their_part(balls: Path, bins: Path) -> None:
    data = BallSet.load(balls)
    a = data.arrays
    assert a["points"].shape[1:] == (STORED_POINTS, 3) and a["mask"].shape[1:] == (STORED_POINTS,)
    assert data.class_names == CLASSES.split(",")
    ds = load_dataset(bins)
    for i in range(0, len(data), max(1, len(data) // 6)):
        scene = ds.read_arrays(int(a["scene"][i]), ("points", "instance_id"))
        # Every marked point is a stored point of one instance, every unmarked one of another or none.
        lookup = {
            tuple(p): j for p, j in zip(scene["points"].tolist(), scene["instance_id"].tolist(), strict=True)
        }
        owners = np.array([lookup[tuple(p)] for p in a["points"][i].tolist()])
        marked = owners[a["mask"][i]]
        assert len(set(marked.tolist())) <= 1
        if len(marked):
            assert (owners[~a["mask"][i]] != marked[0]).all()
        # The ball is the part's neighbourhood: within its reach of the centre.
        assert np.linalg.norm(a["points"][i] - a["centre"][i], axis=1).max() < a["diameter"][i]


def test_training_refuses_balls_cut_with_another_margin(
    balls: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The stage is exported with its config's margin: balls cut with another would teach another reach."""
    assert BallSet.load(balls).margin_factor == 0.1
    config = tmp_path / "wide.json"
    config.write_text(json.dumps(TINY | {"margin_factor": 0.3}))
    args = ["segment", "train", "--train", str(balls), "--out", str(tmp_path / "run"), "--quiet"]
    assert main([*args, "--config", str(config)]) == 2
    assert "cut with margin 0.1, the config says 0.3" in capsys.readouterr().err
    assert not (tmp_path / "run" / "checkpoints" / "last.pt").exists()


def test_train_resume_export_and_serve(balls: Path, bins: Path, tmp_path: Path) -> None:
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY))
    run = tmp_path / "run"
    base = ["segment", "train", "--train", str(balls), "--val", str(balls), "--out", str(run), "--quiet"]
    rc, out = run_cli([*base, "--config", str(config), "--minutes", "0"])
    assert rc == 0 and json.loads(out)["steps"] >= 1 and not json.loads(out)["finished"]
    rc, out = run_cli([*base, "--resume"])
    summary = json.loads(out)
    assert rc == 0 and summary["finished"] and summary["steps"] == TINY["steps"]
    assert 0.0 <= summary["val"]["all"]["median_iou"] <= 1.0
    # A resumed run takes a new total of steps (and records it); a fresh run cannot be given one.
    rc, out = run_cli([*base, "--resume", "--steps", str(TINY["steps"] + 4)])
    assert rc == 0 and json.loads(out)["steps"] == TINY["steps"] + 4 and json.loads(out)["finished"]
    assert json.loads((run / "config.json").read_text())["steps"] == TINY["steps"] + 4
    fresh = ["segment", "train", "--train", str(balls), "--out", str(tmp_path / "fresh"), "--quiet"]
    assert main([*fresh, "--config", str(config), "--steps", "5"]) == 2
    assert not (tmp_path / "fresh").exists()
    assert main([*base, "--config", str(config)]) == 2  # a second run into the same folder is refused

    model = tmp_path / "model" / "slprnet.onnx"
    model.parent.mkdir()
    shutil.copy(ARTIFACTS / "slprnet.onnx", model)
    shutil.copy(ARTIFACTS / STAGE_FILENAME, model.parent / STAGE_FILENAME)
    export = ["segment", "export", "--checkpoint", str(run / "checkpoints" / "last.pt")]
    export += ["--model", str(model), "--check-balls", str(balls)]
    rc, out = run_cli(export)
    record = json.loads(out)
    assert rc == 0 and record["parity"]["mask_agreement"] >= 0.999
    assert (model.parent / SEGMENT_FILENAME).is_file()
    assert main(export) == 2  # an existing stage is not replaced without --overwrite

    estimator = load_estimator(model, threads=1)
    assert estimator.segment_stage is not None and estimator.rotation_stage is not None
    ds = load_dataset(bins)
    points = ds.read_arrays(0, ("points",))["points"]
    roi = dataset_bin_roi(ds.manifest)
    detected = estimator.estimate(points, EstimateOptions(icp=False, roi=roi)).instances
    assert detected and all(inst.segment is not None and len(inst.segment) for inst in detected)
    result = estimator.estimate(points, EstimateOptions(max_instances=3, roi=roi))
    assert result.instances and all(0.0 <= inst.score <= 1.0 for inst in result.instances)
    # Without the rotation stage the segment stage has nothing to feed and is not loaded; asked not to,
    # the rotation stage sees the clusters' segments.
    assert load_estimator(model, threads=1, rotation_stage=False).segment_stage is None
    clusters = load_estimator(model, threads=1, segment_stage=False)
    assert clusters.segment_stage is None and clusters.rotation_stage is not None


def test_a_corrupt_segment_stage_refuses_to_load(tmp_path: Path) -> None:
    model = tmp_path / "slprnet.onnx"
    shutil.copy(ARTIFACTS / "slprnet.onnx", model)
    shutil.copy(ARTIFACTS / STAGE_FILENAME, tmp_path / STAGE_FILENAME)
    (tmp_path / SEGMENT_FILENAME).write_bytes(b"not an onnx graph")
    with pytest.raises(ValueError, match="segment stage"):
        load_estimator(model, threads=1)
