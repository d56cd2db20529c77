"""Training of the rotation stage on crops (:mod:`slprnet.training.rotation_crops`).

The loss is the cross-entropy against soft, symmetry-aware targets over the rotation grid: the target of
grid rotation ``g`` is ``exp(-angle(g, R)^2 / 2 sigma^2)`` normalised, where the angle is the smallest over
the class's symmetry group (the angle between axes for a revolution object), as the evaluation measures
it. So every rotation a symmetric part cannot be told apart from is a correct answer, and a view that
allows several rotations is learnt as several modes rather than their average.

Augmentation: a random turn of the crop about the camera's optical axis (points, centroid and label; the
view direction turns with them), a fresh draw of the crop's points and sensor-like jitter.

A run directory holds ``config.json``, ``metrics.jsonl`` and ``checkpoints/last.pt`` (model, optimiser,
step, random states), written every ``checkpoint_every`` steps and at the end: ``resume=True`` continues a
run exactly where its last checkpoint left it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from slprnet.geometry.symmetry import parse_symmetry
from slprnet.network.rotation_net import CropRotationNet
from slprnet.network.symmetry import SymmetryTable, rotation_error
from slprnet.pipeline.rotation_stage import rotation_grid
from slprnet.training.rotation_crops import CropSet

CHECKPOINT_KIND = "slprnet-rotation-stage"


@dataclass(frozen=True)
class RotationTrainConfig:
    """Hyper-parameters of a rotation-stage run (all recorded in the run's ``config.json``)."""

    grid_size: int = 4096
    crop_points: int = 128
    sigma_deg: float = 10.0
    batch_size: int = 128
    lr: float = 2e-3
    weight_decay: float = 1e-4
    steps: int = 20000
    warmup_steps: int = 200
    jitter: float = 0.01  # of the diameter
    local: tuple[int, ...] = (64, 128)
    shape: tuple[int, ...] = (128, 256)
    hidden: tuple[int, ...] = (512, 512)
    seed: int = 0
    eval_every: int = 1000
    checkpoint_every: int = 250

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RotationTrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown rotation-stage config keys {unknown}; known: {sorted(known)}")
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**values)


def build_network(config: RotationTrainConfig, num_classes: int) -> CropRotationNet:
    return CropRotationNet(num_classes, config.grid_size, config.local, config.shape, config.hidden)


def symmetry_table(symmetries: list[str]) -> SymmetryTable:
    """The class table of ``symmetries`` (only the symmetry fields are used here)."""
    c = len(symmetries)
    return SymmetryTable.from_symmetries([parse_symmetry(s) for s in symmetries], np.ones((c, 3)), [1.0] * c)


def _rotations_z(angles: np.ndarray) -> np.ndarray:
    c, s = np.cos(angles), np.sin(angles)
    out = np.zeros((len(angles), 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1], out[:, 2, 2] = c, -s, s, c, 1.0
    return out


def make_batch(
    crops: CropSet,
    index: np.ndarray,
    crop_points: int,
    rng: np.random.Generator,
    augment: bool,
    jitter: float,
) -> dict[str, torch.Tensor]:
    """Network inputs and targets for crops ``index``, made as
    :func:`~slprnet.pipeline.rotation_stage.crop_input` makes them at inference."""
    a = crops.arrays
    stored = a["points"][index].astype(np.float64)  # (B, S, 3)
    centre = a["centre"][index].astype(np.float64)
    R = a["R"][index].astype(np.float64)
    diameter = a["diameter"][index].astype(np.float64)
    b, s = stored.shape[:2]
    pick = np.argsort(rng.random((b, s)), axis=1)[:, :crop_points] if s >= crop_points else None
    if pick is None:
        pick = rng.integers(0, s, (b, crop_points))
    pts = np.take_along_axis(stored, pick[..., None], axis=1)
    if augment:
        turn = _rotations_z(rng.uniform(-np.pi, np.pi, b))
        pts = pts @ turn.transpose(0, 2, 1)
        centre = np.einsum("bij,bj->bi", turn, centre)
        R = turn @ R
    local = (pts - centre[:, None]) / diameter[:, None, None]
    if augment and jitter > 0:
        local = local + rng.normal(0.0, jitter, local.shape)
    view = centre / np.linalg.norm(centre, axis=1, keepdims=True)
    return {
        "points": torch.as_tensor(local, dtype=torch.float32),
        "view": torch.as_tensor(view, dtype=torch.float32),
        "classes": torch.as_tensor(a["class_index"][index], dtype=torch.int64),
        "R": torch.as_tensor(R, dtype=torch.float32),
    }


def grid_angles(
    R: torch.Tensor, classes: torch.Tensor, grid: torch.Tensor, table: SymmetryTable
) -> torch.Tensor:
    """``[B, G]`` symmetry-aware angle between every grid rotation and each ``R [B, 3, 3]``."""
    equivalents = R[:, None] @ table.group[classes]  # [B, S, 3, 3]
    b = len(R)
    cos = (equivalents.reshape(b, -1, 9) @ grid.reshape(len(grid), 9).T - 1.0) * 0.5  # [B, S, G]
    finite = torch.acos(cos.amax(dim=1).clamp(-1.0, 1.0))
    axis = table.axis[classes]
    e_true = (R @ axis[..., None])[..., 0]
    e_grid = torch.einsum("gij,bj->bgi", grid, axis)
    c2 = (e_grid * e_true[:, None]).sum(-1).clamp(-1.0, 1.0)
    c2 = torch.where(table.flip[classes][:, None], c2.abs(), c2)
    return torch.where(table.revolution[classes][:, None], torch.acos(c2), finite)


def soft_targets(angles: torch.Tensor, sigma_rad: float) -> torch.Tensor:
    """``[B, G]`` normalised Gaussian of the angles."""
    return torch.softmax(-(angles**2) / (2.0 * sigma_rad**2), dim=1)


def evaluate(
    net: CropRotationNet, crops: CropSet, config: RotationTrainConfig, table: SymmetryTable
) -> dict[str, dict[str, float]]:
    """Per class: crops, median top-1 error (degrees), shares within 30 degrees of the top-1 and of any
    of the top-5 grid rotations; on the crops as stored (no augmentation, a fixed draw)."""
    device = next(net.parameters()).device
    grid = torch.tensor(rotation_grid(config.grid_size), dtype=torch.float32, device=device)
    rng = np.random.default_rng(12345)
    errs, errs5 = [], []
    was_training = net.training
    net.eval()
    with torch.no_grad():
        for start in range(0, len(crops), 512):
            idx = np.arange(start, min(start + 512, len(crops)))
            batch = {
                k: v.to(device)
                for k, v in make_batch(crops, idx, config.crop_points, rng, False, 0.0).items()
            }
            logits = net(batch["points"], batch["view"], batch["classes"])
            top = logits.topk(5, dim=1).indices
            cls = batch["classes"]
            errs.append(rotation_error(grid[top[:, 0]], batch["R"], cls, table))
            e5 = rotation_error(
                grid[top].reshape(-1, 3, 3),
                batch["R"].repeat_interleave(5, 0),
                cls.repeat_interleave(5),
                table,
            ).reshape(-1, 5)
            errs5.append(e5.amin(dim=1))
    net.train(was_training)
    e = np.degrees(torch.cat(errs).cpu().numpy())
    e5 = np.degrees(torch.cat(errs5).cpu().numpy())
    out = {}
    for c, name in enumerate(crops.class_names, start=1):
        m = crops.arrays["class_index"] == c
        if m.any():
            out[name] = {
                "crops": int(m.sum()),
                "median_deg": float(np.median(e[m])),
                "within_30": float(np.mean(e[m] < 30.0)),
                "top5_within_30": float(np.mean(e5[m] < 30.0)),
            }
    return out


def _lr(config: RotationTrainConfig, step: int) -> float:
    warm = min(1.0, (step + 1) / max(config.warmup_steps, 1))
    frac = min(step / max(config.steps, 1), 1.0)
    return config.lr * warm * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * frac)))


def save_stage_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_stage_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A rotation-stage checkpoint; ValueError when the file is another kind."""
    payload = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(payload, dict) or payload.get("kind") != CHECKPOINT_KIND:
        raise ValueError(f"{path} is not a rotation-stage checkpoint")
    return payload


def network_from_checkpoint(payload: dict[str, Any]) -> CropRotationNet:
    config = RotationTrainConfig.from_dict(payload["config"])
    net = build_network(config, len(payload["class_names"]))
    net.load_state_dict(payload["model"])
    net.eval()
    return net


def train_rotation_stage(
    train: CropSet,
    val: CropSet | None,
    out: str | os.PathLike[str],
    config: RotationTrainConfig,
    resume: bool = False,
    stop_after_minutes: float | None = None,
    log: Callable[[dict[str, Any]], None] | None = None,
    device: str = "cpu",
) -> dict[str, Any]:
    """Train (or resume) a run; returns its summary (steps, wall time, the last evaluation).

    ``device`` is a torch device (``cpu``, ``cuda``); batches are made on the CPU and moved there, and
    checkpoints always load on the CPU.
    """
    run = Path(out)
    ckpt_path = run / "checkpoints" / "last.pt"
    table = symmetry_table(train.symmetries).to(device)
    net = build_network(config, len(train.class_names)).to(device)
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    step, wall = 0, 0.0
    if resume:
        if not ckpt_path.is_file():
            raise FileNotFoundError(f"nothing to resume: {ckpt_path} does not exist")
        payload = load_stage_checkpoint(ckpt_path)
        if payload["class_names"] != train.class_names:
            raise ValueError(
                f"the run's classes {payload['class_names']} are not the crops' {train.class_names}"
            )
        config = RotationTrainConfig.from_dict(payload["config"])
        net.load_state_dict(payload["model"])
        opt.load_state_dict(payload["optimizer"])
        for state in opt.state.values():
            for key, value in state.items():
                if isinstance(value, torch.Tensor):
                    state[key] = value.to(device)
        step, wall = int(payload["step"]), float(payload["wall_s"])
        rng.bit_generator.state = payload["numpy_rng"]
        torch.set_rng_state(payload["torch_rng"])
    else:
        if ckpt_path.exists():
            raise FileExistsError(f"{run} already holds a run; pass resume to continue it")
        run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(dataclasses.asdict(config), indent=2) + "\n")
    grid = torch.tensor(rotation_grid(config.grid_size), dtype=torch.float32, device=device)
    sigma = math.radians(config.sigma_deg)

    def checkpoint() -> None:
        save_stage_checkpoint(
            ckpt_path,
            {
                "kind": CHECKPOINT_KIND,
                "config": dataclasses.asdict(config),
                "class_names": train.class_names,
                "symmetries": train.symmetries,
                "model": {k: v.detach().cpu() for k, v in net.state_dict().items()},
                "optimizer": opt.state_dict(),
                "step": step,
                "wall_s": wall,
                "numpy_rng": rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(),
            },
        )

    metrics = (run / "metrics.jsonl").open("a")
    started = time.perf_counter()
    session_start = wall
    last: dict[str, Any] = {}
    net.train()
    while step < config.steps:
        if stop_after_minutes is not None and (wall - session_start) > 60.0 * stop_after_minutes:
            break
        t0 = time.perf_counter()
        for group in opt.param_groups:
            group["lr"] = _lr(config, step)
        idx = rng.integers(0, len(train), config.batch_size)
        batch = {
            k: v.to(device)
            for k, v in make_batch(train, idx, config.crop_points, rng, True, config.jitter).items()
        }
        logits = net(batch["points"], batch["view"], batch["classes"])
        with torch.no_grad():
            target = soft_targets(grid_angles(batch["R"], batch["classes"], grid, table), sigma)
        loss = -(target * torch.log_softmax(logits, dim=1)).sum(dim=1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        step += 1
        wall += time.perf_counter() - t0
        record: dict[str, Any] = {"step": step, "loss": float(loss.detach()), "wall_s": round(wall, 1)}
        if val is not None and (step % config.eval_every == 0 or step == config.steps):
            record["val"] = evaluate(net, val, config, table)
            last = record["val"]
        if step % 50 == 0 or "val" in record:
            metrics.write(json.dumps(record) + "\n")
            metrics.flush()
            if log is not None:
                log(record)
        if step % config.checkpoint_every == 0:
            checkpoint()
    checkpoint()
    metrics.close()
    return {
        "steps": step,
        "wall_s": round(wall, 1),
        "session_s": round(time.perf_counter() - started, 1),
        "train_crops": len(train),
        "val": last,
        "finished": step >= config.steps,
    }
