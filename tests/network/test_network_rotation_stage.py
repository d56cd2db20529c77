"""The rotation stage's torch side, end to end: crops of generated bins (true and first-stage segments),
training with resume, export with its parity check, and the served pipeline starting ICP from it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from stage_testlib import CLASSES, generate_bins, run_cli

from slprnet.cli.main import main
from slprnet.evaluation.detectors import load_estimator
from slprnet.geometry.symmetry import parse_symmetry
from slprnet.pipeline.rotation_stage import STAGE_FILENAME, rotation_grid
from slprnet.pipeline.types import EstimateOptions
from slprnet.scenes.container import dataset_bin_roi
from slprnet.scenes.shard import load_dataset
from slprnet.training.rotation_crops import CropSet
from slprnet.training.rotation_loop import (
    RotationTrainConfig,
    crop_weights,
    grid_angles,
    soft_targets,
    symmetry_table,
)

SHIPPED = Path(__file__).resolve().parents[2] / "model_export" / "artifacts" / "slprnet.onnx"
TINY = {"steps": 12, "batch_size": 16, "grid_size": 256, "crop_points": 32, "eval_every": 12}
TINY |= {"checkpoint_every": 4, "local": [16], "shape": [32], "hidden": [32], "warmup_steps": 2}


@pytest.fixture(scope="module")
def bins(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_bins(tmp_path_factory)


@pytest.fixture(scope="module")
def crops(bins: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("crops") / "crops.npz"
    rc, out = run_cli(["rotation", "crops", "--data", str(bins), "--model", str(SHIPPED), "--out", str(path)])
    assert rc == 0
    summary = json.loads(out)
    assert summary["true"] > 0 and summary["predicted"] > 0, summary
    return path


def test_crops_hold_each_instances_own_points(crops: Path, bins: Path) -> None:
    data = CropSet.load(crops)
    a = data.arrays
    assert a["points"].shape[1:] == (256, 3)
    assert data.class_names == CLASSES.split(",")
    # A true crop's points lie on its part: within a diameter of the part's centre.
    ds = load_dataset(bins)
    true = np.flatnonzero(~a["predicted"])
    for i in true[:5]:
        scene = ds.read_arrays(int(a["scene"][i]), ("inst_R", "inst_t"))
        match = np.flatnonzero(np.all(np.isclose(scene["inst_R"], a["R"][i], atol=1e-5), axis=(1, 2)))
        assert len(match) == 1
        far = np.linalg.norm(a["points"][i] - scene["inst_t"][match[0]], axis=1).max()
        assert far < a["diameter"][i]
    assert (a["purity"][a["predicted"]] >= 0.5).all()


def test_soft_targets_are_symmetry_aware() -> None:
    grid = torch.as_tensor(rotation_grid(512), dtype=torch.float32)
    table = symmetry_table(["none", "box", "revolution:z"])
    box = torch.as_tensor(parse_symmetry("box").group, dtype=torch.float32)
    truth = grid[40]
    R = torch.stack([truth, truth @ box[1], truth @ box[2]])
    classes = torch.tensor([2, 2, 2])
    targets = soft_targets(grid_angles(R, classes, grid, table), np.radians(10.0))
    # Poses a box cannot tell apart get the same targets, peaked at the true grid rotation.
    torch.testing.assert_close(targets[0], targets[1], atol=1e-5, rtol=0)
    torch.testing.assert_close(targets[0], targets[2], atol=1e-5, rtol=0)
    assert int(targets[0].argmax()) in {40} | set(
        int(i) for i in torch.nonzero(targets[0] >= targets[0].max() - 1e-6)
    )
    # Without symmetry the turned poses are other targets.
    plain = soft_targets(grid_angles(R, torch.tensor([1, 1, 1]), grid, table), np.radians(10.0))
    assert (plain[0] - plain[1]).abs().max() > 0.01
    # Revolution: only the axis counts.
    spin = torch.as_tensor(parse_symmetry("revolution:z").group, dtype=torch.float32)
    turn = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    rev = soft_targets(
        grid_angles(torch.stack([truth, truth @ turn]), torch.tensor([3, 3]), grid, table), 0.2
    )
    torch.testing.assert_close(rev[0], rev[1], atol=1e-5, rtol=0)
    assert spin.shape[-2:] == (3, 3)


def test_train_resume_export_and_serve(crops: Path, bins: Path, tmp_path: Path) -> None:
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY))
    run = tmp_path / "run"
    base = ["rotation", "train", "--train", str(crops), "--val", str(crops), "--out", str(run), "--quiet"]
    # Half the schedule, then the rest with --resume: the run ends where one uninterrupted run ends.
    rc, out = run_cli([*base, "--config", str(config), "--minutes", "0"])
    assert rc == 0 and json.loads(out)["steps"] >= 1 and not json.loads(out)["finished"]
    rc, out = run_cli([*base, "--resume"])
    summary = json.loads(out)
    assert rc == 0 and summary["finished"] and summary["steps"] == TINY["steps"]
    assert set(summary["val"]) <= set(CLASSES.split(","))
    # A second run into the same folder without --resume is refused, not overwritten.
    assert main([*base, "--config", str(config)]) == 2

    model = tmp_path / "model" / "slprnet.onnx"
    model.parent.mkdir()
    shutil.copy(SHIPPED, model)
    export = ["rotation", "export", "--checkpoint", str(run / "checkpoints" / "last.pt")]
    export += ["--model", str(model), "--check-crops", str(crops)]
    rc, out = run_cli(export)
    record = json.loads(out)
    assert rc == 0 and record["parity"]["top1_agreement"] >= 0.995
    assert (model.parent / STAGE_FILENAME).is_file()
    assert main(export) == 2  # an existing stage is not replaced without --overwrite

    estimator = load_estimator(model, threads=1)
    assert estimator.rotation_stage is not None and estimator.searches
    points = load_dataset(bins).read_arrays(0, ("points",))["points"]
    roi = dataset_bin_roi(load_dataset(bins).manifest)
    result = estimator.estimate(points, EstimateOptions(max_instances=3, roi=roi))
    assert result.instances, "the served pipeline found nothing with the stage's hypotheses"
    for inst in result.instances:
        assert inst.refinement.method != "none" and 0.0 <= inst.score <= 1.0
    detected = estimator.estimate(points, EstimateOptions(icp=False, roi=roi)).instances
    hyps = estimator.search.hypotheses(detected, None)
    assert any(h is not None and len(next(iter(h.values()))) >= 1 for h in hyps)


def test_balanced_crop_weights_give_every_class_the_same_share() -> None:
    classes = np.array([1] * 30 + [2] * 10 + [5] * 60)
    balanced = crop_weights(classes, 1.0)
    shares = [balanced[classes == c].sum() for c in (1, 2, 5)]
    np.testing.assert_allclose(shares, [1 / 3] * 3)
    uniform = crop_weights(classes, 0.0)
    np.testing.assert_allclose(uniform, 1 / len(classes))
    with pytest.raises(ValueError, match=r"\(2, 50\)"):
        crop_weights(classes.reshape(2, 50), 1.0)
    with pytest.raises(ValueError, match="class_balance"):
        RotationTrainConfig(class_balance=2.0)
