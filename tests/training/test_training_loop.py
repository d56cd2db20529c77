"""The training loop on hand-built scenes: checkpoints, metrics log, resume, errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from slprnet.cli.main import main
from slprnet.network.checkpoint import load_checkpoint
from slprnet.training.config import TrainConfig
from slprnet.training.data import ClassInfo, ListSource
from slprnet.training.loop import lr_factor, train
from slprnet.training.run_start import TrainError

torch.set_num_threads(1)

CLASSES = ClassInfo(
    names=("cyl", "box"),
    symmetries=("revolution:z", "none"),
    Lambda=((3e-4, 3e-4, 3e-4), (8e-4, 1.3e-4, 1.1e-4)),
    diameters=(0.085, 0.11),
)


def _scene(rng: np.random.Generator, n: int = 600, m: int = 3) -> dict[str, np.ndarray]:
    """A floor at z = 1 m and ``m`` objects (cylinder sides / box tops) with their poses."""
    pts, cls, inst, Rs, ts = [], [], [], [], []
    floor = np.column_stack([rng.uniform(-0.3, 0.3, (n // 2, 2)), np.ones(n // 2)])
    pts.append(floor)
    cls.append(np.zeros(n // 2, int))
    inst.append(np.full(n // 2, -1))
    for i in range(m):
        a = rng.uniform(-np.pi, np.pi)
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
        t = np.array([*rng.uniform(-0.2, 0.2, 2), 0.95])
        k = (n // 2) // m
        if i % 2 == 0:
            phi = rng.uniform(0, 2 * np.pi, k)
            local = np.column_stack([0.03 * np.cos(phi), 0.03 * np.sin(phi), rng.uniform(-0.03, 0.03, k)])
        else:
            local = np.column_stack(
                [rng.uniform(-0.05, 0.05, k), rng.uniform(-0.02, 0.02, k), -np.full(k, 0.02)]
            )
        pts.append(local @ R.T + t)
        cls.append(np.full(k, 1 + i % 2))
        inst.append(np.full(k, i))
        Rs.append(R)
        ts.append(t)
    inst_all = np.concatenate(inst)
    counts = np.bincount(inst_all[inst_all >= 0], minlength=m)
    vis = np.where(inst_all >= 0, counts[np.maximum(inst_all, 0)] / counts.max(), 0.0)
    return {
        "points": np.concatenate(pts).astype(np.float32),
        "class_id": np.concatenate(cls).astype(np.int16),
        "instance_id": inst_all.astype(np.int32),
        "visibility": vis.astype(np.float32),
        "inst_R": np.stack(Rs),
        "inst_t": np.stack(ts),
    }


def _config(steps: int) -> TrainConfig:
    return TrainConfig.from_dict(
        {
            "name": "tiny",
            "model": {
                "num_points": 256,
                "num_samples": 64,
                "sampler_encoder": [16, 32],
                "sampler_decoder": [32],
                "pointnet2": {
                    "sa": [
                        {"npoint": 32, "radius": 0.08, "nsample": 8, "mlp": [16]},
                        {"npoint": 8, "radius": 0.2, "nsample": 8, "mlp": [32]},
                    ],
                    "fp": [[32], [32]],
                },
                "head_hidden": [16],
            },
            "optim": {"lr": 0.003, "warmup_steps": 2},
            "train": {"batch_size": 2, "steps": steps, "log_every": 1, "val_every_epochs": 1},
        }
    )


@pytest.fixture(scope="module")
def scenes() -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(0)
    return [_scene(rng) for _ in range(5)]


def test_lr_schedule() -> None:
    optim = _config(10).optim
    assert lr_factor(0, optim, 10) == pytest.approx(0.5)
    assert lr_factor(1, optim, 10) == pytest.approx(1.0)
    assert lr_factor(10, optim, 10) == pytest.approx(optim.min_lr_ratio)
    assert 0.05 < lr_factor(6, optim, 10) < 1.0


def test_train_writes_run_and_resume_is_exact(tmp_path: Path, scenes: list) -> None:
    train_src, val_src = ListSource(scenes[:4]), ListSource(scenes[4:])
    straight = train(_config(6), train_src, CLASSES, tmp_path / "a", val_source=val_src, progress=False)
    assert straight.steps == 6 and straight.epochs == 3
    run = tmp_path / "a"
    assert (run / "checkpoints" / "last.pt").is_file() and (run / "checkpoints" / "best.pt").is_file()
    saved = json.loads((run / "config.json").read_text())
    assert saved["config_hash"] == _config(6).hash() and saved["classes"]["names"] == ["cyl", "box"]
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    train_recs = [r for r in records if r["kind"] == "train"]
    val_recs = [r for r in records if r["kind"] == "val"]
    assert [r["step"] for r in train_recs] == [1, 2, 3, 4, 5, 6]
    assert len(val_recs) == 3
    for key in (
        "loss",
        "L_se",
        "L_tr",
        "L_v",
        "L_sl",
        "seg_acc",
        "center_err_median_m",
        "rot_err_median_deg",
    ):
        assert np.isfinite(val_recs[-1][key]), key

    # Stop after 3 steps (mid-epoch), then resume to 6: the same weights as 6 steps in one go.
    part = train(
        _config(6), train_src, CLASSES, tmp_path / "b", val_source=val_src, progress=False, stop_after=3
    )
    assert part.steps == 3 and load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt").step == 3
    resumed = train(
        _config(6), train_src, CLASSES, tmp_path / "b", val_source=val_src, resume=True, progress=False
    )
    assert resumed.steps == 6
    a = load_checkpoint(run / "checkpoints" / "last.pt")
    b = load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")
    assert a.step == b.step == 6
    for key, value in a.model_state.items():
        assert torch.allclose(value.float(), b.model_state[key].float(), atol=1e-6), key
    assert a.optimizer_state is not None and b.optimizer_state is not None


def test_train_refuses_to_clobber_or_mix_configs(tmp_path: Path, scenes: list) -> None:
    src = ListSource(scenes[:2])
    train(_config(1), src, CLASSES, tmp_path / "r", progress=False)
    with pytest.raises(FileExistsError, match="already holds a training run"):
        train(_config(1), src, CLASSES, tmp_path / "r", progress=False)
    other = _config(2).with_overrides(seed=5)
    with pytest.raises(TrainError, match="trained with config"):
        train(other, src, CLASSES, tmp_path / "r", resume=True, progress=False)
    renamed = ClassInfo(("a", "b"), CLASSES.symmetries, CLASSES.Lambda, CLASSES.diameters)
    with pytest.raises(TrainError, match="classes"):
        train(_config(2), src, renamed, tmp_path / "r", resume=True, progress=False)
    with pytest.raises(FileNotFoundError):
        train(_config(2), src, CLASSES, tmp_path / "none", resume=True, progress=False)


def test_init_from_starts_with_the_checkpoints_weights(tmp_path: Path, scenes: list) -> None:
    src = ListSource(scenes[:2])
    train(_config(2), src, CLASSES, tmp_path / "base", progress=False)
    base = load_checkpoint(tmp_path / "base" / "checkpoints" / "last.pt")
    # Zero steps of fine-tuning would leave the weights as they were; one step moves them from there,
    # with a fresh schedule (step count from 0) and the provenance recorded in the run's config.
    tuned = train(_config(1), src, CLASSES, tmp_path / "tuned", progress=False, init_from=base.path)
    assert tuned.steps == 1
    after = load_checkpoint(tmp_path / "tuned" / "checkpoints" / "last.pt")
    fresh = load_checkpoint(
        train(_config(1), src, CLASSES, tmp_path / "fresh", progress=False).last_checkpoint
    )
    key = next(k for k, v in base.model_state.items() if v.dtype.is_floating_point and v.numel() > 8)
    from_base = (after.model_state[key] - base.model_state[key]).abs().max()
    from_fresh = (after.model_state[key] - fresh.model_state[key]).abs().max()
    assert from_base < from_fresh
    assert json.loads((tmp_path / "tuned" / "config.json").read_text())["init_from"] == str(base.path)
    wider = TrainConfig.from_dict(
        {**_config(1).to_dict(), "model": {**_config(1).model.to_dict(), "head_hidden": [8]}}
    )
    with pytest.raises(TrainError, match="model config differs"):
        train(wider, src, CLASSES, tmp_path / "wider", progress=False, init_from=base.path)
    # Other parts (the data's classes are box and a new one): fine-tuned from the same weights, the
    # classes both know keep their channels and the new one starts as "an object".
    other = ClassInfo(("box", "new"), CLASSES.symmetries[::-1], CLASSES.Lambda[::-1], CLASSES.diameters[::-1])
    lines: list[str] = []
    grown = train(
        _config(1), src, other, tmp_path / "grown", progress=False, init_from=base.path, log=lines.append
    )
    assert grown.steps == 1 and any("classes ['cyl', 'box'] -> ['box', 'new'] (new new)" in x for x in lines)


def test_a_trained_head_is_remapped_to_another_class_list() -> None:
    from slprnet.network.heads import remap_class_channels
    from slprnet.network.model import SLPRNet

    net = SLPRNet(_config(1).model, 3)  # classes a, b, c: 4 segmentation outputs
    state = {k: v.clone() for k, v in net.state_dict().items()}
    out, fresh = remap_class_channels(state, ["a", "b", "c"], ["c", "a", "d", "e"])
    assert fresh == ["d", "e"]
    seg = next(
        k for k in state if k.startswith("heads.seg.") and k.endswith("weight") and state[k].shape[0] == 4
    )
    old, new = state[seg], out[seg]
    assert new.shape[0] == 5
    torch.testing.assert_close(new[0], old[0])  # background
    torch.testing.assert_close(new[1], old[3])  # c
    torch.testing.assert_close(new[2], old[1])  # a
    torch.testing.assert_close(new[3], old[1:].mean(dim=0))  # d: a generic object
    torch.testing.assert_close(new[4], new[3])
    first = out["heads.center.0.weight"]
    features = state["heads.center.0.weight"].shape[1] - 4
    assert first.shape[1] == features + 5
    torch.testing.assert_close(first[:, :features], state["heads.center.0.weight"][:, :features])
    torch.testing.assert_close(first[:, features + 1], state["heads.center.0.weight"][:, features + 3])
    # The remapped state loads into a network of the new class list.
    SLPRNet(_config(1).model, 4).load_state_dict(out)
    with pytest.raises(ValueError, match="does not have 3 outputs"):
        remap_class_channels(state, ["a", "b"], ["a"])


def test_init_from_another_sampler_size_keeps_the_pose_network(tmp_path: Path, scenes: list) -> None:
    # The sampling ablation fine-tunes one pose network behind a learned sampler of another K: every
    # tensor but the sampler's K x 3 output layer loads as it is, that layer is resized from the trained
    # one (LearnedSampler.resize_from).
    src = ListSource(scenes[:2])
    base_cfg = _config(1)
    train(base_cfg, src, CLASSES, tmp_path / "base", progress=False)
    base = load_checkpoint(tmp_path / "base" / "checkpoints" / "last.pt")
    k = base_cfg.model.num_samples // 2
    smaller = TrainConfig.from_dict(
        {**base_cfg.to_dict(), "model": {**base_cfg.model.to_dict(), "num_samples": k}}
    )
    lines: list[str] = []
    train(smaller, src, CLASSES, tmp_path / "small", progress=False, init_from=base.path, log=lines.append)
    assert any("restarted 2 tensors" in line and f"resized to K = {k}" in line for line in lines), lines
    # One step from the checkpoint stays nearer to its pose weights than a fresh start does.
    after = load_checkpoint(tmp_path / "small" / "checkpoints" / "last.pt")
    assert after.model_state["sampler.out.bias"].shape == (3 * k,)
    pose_keys = [name for name in base.model_state if not name.startswith("sampler.")]
    assert pose_keys and all(after.model_state[n].shape == base.model_state[n].shape for n in pose_keys)
    name = next(
        n
        for n in pose_keys
        if base.model_state[n].dtype.is_floating_point and base.model_state[n].numel() > 8
    )
    fresh = load_checkpoint(train(smaller, src, CLASSES, tmp_path / "fresh", progress=False).last_checkpoint)
    assert (after.model_state[name] - base.model_state[name]).abs().max() < (
        after.model_state[name] - fresh.model_state[name]
    ).abs().max()
    deeper = {**base_cfg.model.to_dict(), "head_hidden": [8], "num_samples": k}
    with pytest.raises(TrainError, match=r"differs from this run's in \['head_hidden'\]"):
        train(
            TrainConfig.from_dict({**base_cfg.to_dict(), "model": deeper}),
            src, CLASSES, tmp_path / "deeper", progress=False, init_from=base.path,
        )  # fmt: skip


def test_init_sampler_joins_one_runs_pose_network_to_anothers_sampler(tmp_path: Path, scenes: list) -> None:
    # The v0.3 recipe: a long pose-network run behind random sampling (no sampler weights), then the
    # learned sampler of an earlier run in front of it. Every pose tensor comes from the first run,
    # every sampler tensor from the second; nothing starts afresh.
    src = ListSource(scenes[:2])
    learned_cfg = _config(1)
    train(learned_cfg, src, CLASSES, tmp_path / "learned", progress=False)
    learned = load_checkpoint(tmp_path / "learned" / "checkpoints" / "last.pt")
    random_cfg = TrainConfig.from_dict(
        {**learned_cfg.to_dict(), "model": {**learned_cfg.model.to_dict(), "sampler": "random"}}
    )
    train(random_cfg, src, CLASSES, tmp_path / "pose", progress=False, init_from=learned.path)
    pose = load_checkpoint(tmp_path / "pose" / "checkpoints" / "last.pt")
    assert not any(k.startswith("sampler.") for k in pose.model_state)
    lines: list[str] = []
    tiny_lr = TrainConfig.from_dict(
        {
            **learned_cfg.to_dict(),
            "optim": {**learned_cfg.to_dict()["optim"], "lr": 1e-12, "weight_decay": 0.0},
        }
    )
    train(
        tiny_lr, src, CLASSES, tmp_path / "joined", progress=False,
        init_from=pose.path, init_sampler_from=learned.path, log=lines.append,
    )  # fmt: skip
    assert any(f"its sampler from {learned.path}" in line and "restarted" not in line for line in lines), (
        lines
    )
    joined = load_checkpoint(tmp_path / "joined" / "checkpoints" / "last.pt")
    for name, value in joined.model_state.items():
        if not value.dtype.is_floating_point or "running_" in name:
            continue  # batch-norm statistics move in a training-mode forward whatever the rate
        origin = learned if name.startswith("sampler.") else pose
        torch.testing.assert_close(value, origin.model_state[name], msg=name)
    record = json.loads((tmp_path / "joined" / "config.json").read_text())
    assert record["init_from"] == str(pose.path) and record["init_sampler_from"] == str(learned.path)
    with pytest.raises(TrainError, match="needs init_from"):
        train(learned_cfg, src, CLASSES, tmp_path / "a", progress=False, init_sampler_from=learned.path)
    refused = [
        (learned_cfg, pose.path, "not a learned one"),
        (random_cfg, learned.path, "only a learned sampler has weights"),
    ]
    for i, (cfg, donor, message) in enumerate(refused):
        with pytest.raises(TrainError, match=message):
            train(
                cfg,
                src,
                CLASSES,
                tmp_path / f"r{i}",
                progress=False,
                init_from=pose.path,
                init_sampler_from=donor,
            )
    narrow = {**learned_cfg.model.to_dict(), "sampler_decoder": [16]}
    train(
        TrainConfig.from_dict({**learned_cfg.to_dict(), "model": narrow}),
        src,
        CLASSES,
        tmp_path / "narrow",
        progress=False,
    )
    with pytest.raises(TrainError, match=r"sampler differs from this run's in \['sampler_decoder'\]"):
        train(
            learned_cfg, src, CLASSES, tmp_path / "d", progress=False,
            init_from=pose.path, init_sampler_from=tmp_path / "narrow" / "checkpoints" / "last.pt",
        )  # fmt: skip


def test_cli_reports_user_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "run")]) == 2
    assert "no such dataset directory" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--config", "nosuch"]) == 2
    assert "neither a file nor a shipped config" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--max-steps", "0"]) == 2
    assert "--max-steps" in capsys.readouterr().err


def test_freeze_sampler_trains_the_pose_network_behind_a_fixed_sampler(tmp_path: Path, scenes: list) -> None:
    src = ListSource(scenes[:2])
    learned_cfg = _config(2)
    train(learned_cfg, src, CLASSES, tmp_path / "learned", progress=False)
    learned = load_checkpoint(tmp_path / "learned" / "checkpoints" / "last.pt")
    frozen_cfg = TrainConfig.from_dict(
        {**learned_cfg.to_dict(), "train": {**learned_cfg.to_dict()["train"], "freeze_sampler": True}}
    )
    assert frozen_cfg.hash() != learned_cfg.hash()
    assert "freeze_sampler" not in learned_cfg.to_dict()["train"]  # older configs keep their hash
    train(frozen_cfg, src, CLASSES, tmp_path / "frozen", progress=False, init_from=learned.path)
    frozen = load_checkpoint(tmp_path / "frozen" / "checkpoints" / "last.pt")
    moved = []
    for name, value in frozen.model_state.items():
        if not value.dtype.is_floating_point:
            continue
        if name.startswith("sampler."):
            # Weights and batch-norm statistics alike: the sampler ran in eval mode without gradients.
            torch.testing.assert_close(value, learned.model_state[name], rtol=0, atol=0, msg=name)
        elif not torch.equal(value, learned.model_state[name]):
            moved.append(name)
    assert any(n.startswith("heads.") for n in moved) and any(n.startswith("backbone.") for n in moved)
    random_cfg = TrainConfig.from_dict(
        {**frozen_cfg.to_dict(), "model": {**frozen_cfg.model.to_dict(), "sampler": "random"}}
    )
    with pytest.raises(TrainError, match=r"freeze_sampler: freeze_sampler needs the learned sampler"):
        train(random_cfg, src, CLASSES, tmp_path / "r", progress=False)
