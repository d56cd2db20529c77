"""Training of the rotation stage on crops (:mod:`slprnet.training.rotation_crops`).

The loss is the cross-entropy against soft, symmetry-aware targets over the rotation grid: the target of
grid rotation ``g`` is ``exp(-angle(g, R)^2 / 2 sigma^2)`` normalised, where the angle is the smallest over
the class's symmetry group (the angle between axes for a revolution object), as the evaluation measures
it. So every rotation a symmetric part cannot be told apart from is a correct answer, and a view that
allows several rotations is learnt as several modes rather than their average.

Augmentation: a random turn of the crop about the camera's optical axis (points, centroid and label; the
view direction turns with them), a fresh draw of the crop's points and sensor-like jitter.

The run directory, checkpoints and resume are :mod:`slprnet.training.stage_loop`'s.
"""

from __future__ import annotations

import math
import os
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
from slprnet.training.stage_loop import config_from_dict, load_stage_checkpoint, resumed_config, train_stage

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
    # Crops are drawn with weight (their class's crop count) ** -class_balance: 0 draws every crop alike,
    # 1 every class alike. A class whose predicted segments are often impure (the bracket) has fewer crops.
    class_balance: float = 0.0
    local: tuple[int, ...] = (64, 128)
    shape: tuple[int, ...] = (128, 256)
    hidden: tuple[int, ...] = (512, 512)
    seed: int = 0
    eval_every: int = 1000
    checkpoint_every: int = 250

    def __post_init__(self) -> None:
        if not 0.0 <= self.class_balance <= 1.0:
            raise ValueError(f"class_balance must lie in [0, 1], got {self.class_balance}")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RotationTrainConfig:
        return config_from_dict(cls, data, "rotation-stage")


def crop_weights(class_index: np.ndarray, class_balance: float) -> np.ndarray:
    """``(M,)`` drawing probabilities of crops of classes ``class_index (M,)``: each crop weighs its
    class's count to the power ``-class_balance``, normalised."""
    if class_index.ndim != 1 or len(class_index) == 0:
        raise ValueError(f"class_index must be a non-empty (M,) array, got shape {class_index.shape}")
    _, inverse, counts = np.unique(class_index, return_inverse=True, return_counts=True)
    weights = counts[inverse].astype(np.float64) ** -class_balance
    return weights / weights.sum()


def build_network(config: RotationTrainConfig, num_classes: int) -> CropRotationNet:
    return CropRotationNet(num_classes, config.grid_size, config.local, config.shape, config.hidden)


def symmetry_table(symmetries: list[str]) -> SymmetryTable:
    """The class table of ``symmetries`` (only the symmetry fields are used here)."""
    c = len(symmetries)
    return SymmetryTable.from_symmetries([parse_symmetry(s) for s in symmetries], np.ones((c, 3)), [1.0] * c)


def rotations_about_z(angles: np.ndarray) -> np.ndarray:
    """``(B, 3, 3)`` turns about the camera's optical axis by ``angles (B,)`` radians."""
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
        turn = rotations_about_z(rng.uniform(-np.pi, np.pi, b))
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


def load_rotation_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A rotation-stage checkpoint; ValueError when the file is another kind."""
    return load_stage_checkpoint(path, CHECKPOINT_KIND)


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
    steps: int | None = None,
) -> dict[str, Any]:
    """Train (or resume) a run (:func:`~slprnet.training.stage_loop.train_stage`); returns its summary.

    A resumed run keeps its config; ``steps`` gives it a new total (:func:`resumed_config`).

    ``device`` is a torch device (``cpu``, ``cuda``); batches are made on the CPU and moved there, and
    checkpoints always load on the CPU.
    """
    ckpt_path = Path(out) / "checkpoints" / "last.pt"
    if resume and ckpt_path.is_file():
        config = resumed_config(
            RotationTrainConfig.from_dict(load_rotation_checkpoint(ckpt_path)["config"]), steps
        )
    table = symmetry_table(train.symmetries).to(device)
    net = build_network(config, len(train.class_names)).to(device)
    grid = torch.tensor(rotation_grid(config.grid_size), dtype=torch.float32, device=device)
    sigma = math.radians(config.sigma_deg)

    weights = crop_weights(train.arrays["class_index"], config.class_balance)

    def loss_of_batch(rng: np.random.Generator) -> torch.Tensor:
        if config.class_balance == 0:
            idx = rng.integers(0, len(train), config.batch_size)  # the draws of runs before the option
        else:
            idx = rng.choice(len(train), config.batch_size, p=weights)
        batch = {
            k: v.to(device)
            for k, v in make_batch(train, idx, config.crop_points, rng, True, config.jitter).items()
        }
        logits = net(batch["points"], batch["view"], batch["classes"])
        with torch.no_grad():
            target = soft_targets(grid_angles(batch["R"], batch["classes"], grid, table), sigma)
        return -(target * torch.log_softmax(logits, dim=1)).sum(dim=1).mean()

    summary = train_stage(
        CHECKPOINT_KIND,
        net,
        config,
        train.class_names,
        out,
        loss_of_batch,
        None if val is None else lambda: evaluate(net, val, config, table),
        resume=resume,
        stop_after_minutes=stop_after_minutes,
        log=log,
        extra={"symmetries": train.symmetries},
        device=device,
    )
    return {**summary, "train_crops": len(train)}
