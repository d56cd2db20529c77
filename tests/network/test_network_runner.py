"""Checkpoint files and the TorchRunner of the pipeline contract."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from slprnet.network.checkpoint import Checkpoint, CheckpointError, save_checkpoint
from slprnet.network.model import SLPRNet, SLPRNetConfig
from slprnet.network.pointnet2 import PointNet2Config
from slprnet.network.runner import TorchRunner, load_checkpoint

torch.set_num_threads(1)

TINY = SLPRNetConfig(
    num_points=128,
    num_samples=32,
    sampler_encoder=(8, 16),
    sampler_decoder=(16,),
    pointnet2=PointNet2Config.from_dict(
        {"sa": [{"npoint": 16, "radius": 0.3, "nsample": 8, "mlp": [16]}], "fp": [[16]]}
    ),
    head_hidden=(8,),
)


def _checkpoint(model: SLPRNet) -> Checkpoint:
    return Checkpoint(
        path=None,
        model_config=model.config,
        config={"name": "test"},
        config_hash="0123456789abcdef",
        class_names=["pin", "gear"],
        symmetries=["revolution:z:flip", "dihedral:z:12"],
        Lambda=[[1e-5, 1e-5, 1e-3], [2e-4, 2e-4, 3e-5]],
        diameters=[0.12, 0.06],
        model_state=model.state_dict(),
        step=7,
        epoch=2,
        best_metric=1.5,
        rng={"torch": torch.get_rng_state()},
    )


def test_save_load_round_trip_and_runner(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = SLPRNet(TINY, 2).eval()
    path = tmp_path / "run" / "checkpoints" / "best.pt"
    original = _checkpoint(model)
    save_checkpoint(original, path)
    assert not list(path.parent.glob("*.tmp"))
    ck = load_checkpoint(path)
    assert ck.class_names == ["pin", "gear"] and ck.step == 7 and ck.epoch == 2
    assert ck.model_config == TINY and ck.config_hash == "0123456789abcdef"
    assert torch.equal(ck.rng["torch"], original.rng["torch"])
    for key, value in original.model_state.items():
        assert torch.equal(ck.model_state[key], value), key
    # A run directory is accepted too.
    assert load_checkpoint(tmp_path / "run").path == path

    runner = TorchRunner(path)
    assert runner.class_names == ["pin", "gear"]
    assert (runner.num_points, runner.num_samples) == (128, 32)
    pts = np.random.default_rng(0).uniform(0, 0.4, (2, 128, 3)).astype(np.float32)
    out = runner(pts)
    with torch.no_grad():
        ref = model(torch.from_numpy(pts))
    assert set(out) == {"sample_index", "class_logits", "center", "rotation", "visibility"}
    assert out["sample_index"].dtype == np.int64 and out["center"].dtype == np.float32
    for key, value in out.items():
        np.testing.assert_allclose(value, ref[key].numpy(), atol=1e-6)


def test_runner_rejects_bad_input(tmp_path: Path) -> None:
    path = tmp_path / "m.pt"
    save_checkpoint(_checkpoint(SLPRNet(TINY, 2)), path)
    runner = TorchRunner(path)
    with pytest.raises(ValueError, match=r"\[B,N,3\]"):
        runner(np.zeros((128, 3), np.float32))
    with pytest.raises(ValueError, match="float32"):
        runner(np.zeros((1, 128, 3), np.float64))
    with pytest.raises(ValueError, match="N >= K=32"):
        runner(np.zeros((1, 16, 3), np.float32))
    bad = np.zeros((1, 128, 3), np.float32)
    bad[0, 3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        runner(bad)


def test_load_checkpoint_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(FileNotFoundError, match="without checkpoints"):
        load_checkpoint(tmp_path)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="not a readable SLPRNet checkpoint"):
        load_checkpoint(junk)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, foreign)
    with pytest.raises(CheckpointError, match="not an SLPRNet checkpoint"):
        load_checkpoint(foreign)
    future = tmp_path / "future.pt"
    d = _checkpoint(SLPRNet(TINY, 2)).to_dict()
    torch.save({**d, "version": 99}, future)
    with pytest.raises(CheckpointError, match="version 99"):
        load_checkpoint(future)
    broken = tmp_path / "broken.pt"
    torch.save({k: v for k, v in d.items() if k != "classes"}, broken)
    with pytest.raises(CheckpointError, match="malformed"):
        load_checkpoint(broken)


def test_checkpoint_of_other_architecture_fails_to_build(tmp_path: Path) -> None:
    ck = _checkpoint(SLPRNet(TINY, 2))
    ck.model_config = dataclasses.replace(TINY, head_hidden=(12,))
    save_checkpoint(ck, tmp_path / "x.pt")
    with pytest.raises(RuntimeError, match="size mismatch"):
        load_checkpoint(tmp_path / "x.pt").build_model()


def test_runner_feeds_the_pose_network_from_another_sampler(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = SLPRNet(TINY, 2).eval()
    path = tmp_path / "best.pt"
    save_checkpoint(_checkpoint(model), path)
    pts = np.random.default_rng(0).uniform(-0.1, 0.1, (1, TINY.num_points, 3)).astype(np.float32)
    for sampler, k in (("fps", 48), ("random", 16), ("gs", 32)):
        runner = TorchRunner(path, sampler=sampler, num_samples=k)
        assert runner.sampler == sampler and runner.num_samples == k and runner.model.sampler is None
        out = runner(pts)
        assert out["sample_index"].shape == (1, k) and len(set(out["sample_index"][0].tolist())) == k
        # The pose network's weights are the checkpoint's, whatever feeds it.
        for key, value in runner.model.state_dict().items():
            assert torch.equal(value, model.state_dict()[key]), key
    with pytest.raises(ValueError, match="decodes K = 32"):
        TorchRunner(path, sampler="learned", num_samples=64)
    with pytest.raises(ValueError, match="num_samples <= num_points"):
        TorchRunner(path, sampler="fps", num_samples=TINY.num_points + 1)
