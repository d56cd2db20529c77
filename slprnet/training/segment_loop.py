"""Training of the segment stage on balls (:mod:`slprnet.training.segment_balls`).

The loss is the per-point binary cross-entropy of the mask. Augmentation: a random turn of the ball about
the camera's optical axis (points and centre; the view turns with them), a fresh draw of the ball's
points and sensor-like jitter.

The run directory, checkpoints and resume are :mod:`slprnet.training.stage_loop`'s.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from slprnet.network.segment_net import BallSegmentNet
from slprnet.training.rotation_loop import rotations_about_z
from slprnet.training.segment_balls import BallSet
from slprnet.training.stage_loop import config_from_dict, load_stage_checkpoint, resumed_config, train_stage

CHECKPOINT_KIND = "slprnet-segment-stage"


@dataclass(frozen=True)
class SegmentTrainConfig:
    """Hyper-parameters of a segment-stage run (all recorded in the run's ``config.json``)."""

    ball_points: int = 512
    margin_factor: float = 0.1
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    steps: int = 4000
    warmup_steps: int = 100
    jitter: float = 0.005  # of the diameter
    local: tuple[int, ...] = (64, 128)
    context: tuple[int, ...] = (256,)
    head: tuple[int, ...] = (256, 128)
    edge_k: int = 0
    seed: int = 0
    eval_every: int = 500
    checkpoint_every: int = 250

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SegmentTrainConfig:
        return config_from_dict(cls, data, "segment-stage")


def build_network(config: SegmentTrainConfig, num_classes: int) -> BallSegmentNet:
    return BallSegmentNet(num_classes, config.local, config.context, config.head, config.edge_k)


def make_batch(
    balls: BallSet,
    index: np.ndarray,
    ball_points: int,
    rng: np.random.Generator,
    augment: bool,
    jitter: float,
) -> dict[str, torch.Tensor]:
    """Network inputs and targets for balls ``index``, made as
    :func:`~slprnet.pipeline.segment_stage.ball_input` makes them at inference."""
    a = balls.arrays
    stored = a["points"][index].astype(np.float64)  # (B, S, 3)
    mask = a["mask"][index]
    centre = a["centre"][index].astype(np.float64)
    diameter = a["diameter"][index].astype(np.float64)
    b, s = stored.shape[:2]
    if s >= ball_points:
        pick = np.argsort(rng.random((b, s)), axis=1)[:, :ball_points]
    else:
        pick = rng.integers(0, s, (b, ball_points))
    pts = np.take_along_axis(stored, pick[..., None], axis=1)
    target = np.take_along_axis(mask, pick, axis=1)
    if augment:
        turn = rotations_about_z(rng.uniform(-np.pi, np.pi, b))
        pts = pts @ turn.transpose(0, 2, 1)
        centre = np.einsum("bij,bj->bi", turn, centre)
    local = (pts - centre[:, None]) / diameter[:, None, None]
    if augment and jitter > 0:
        local = local + rng.normal(0.0, jitter, local.shape)
    view = centre / np.linalg.norm(centre, axis=1, keepdims=True)
    return {
        "points": torch.as_tensor(local, dtype=torch.float32),
        "view": torch.as_tensor(view, dtype=torch.float32),
        "classes": torch.as_tensor(a["class_index"][index], dtype=torch.int64),
        "mask": torch.as_tensor(target, dtype=torch.float32),
    }


def evaluate(net: BallSegmentNet, balls: BallSet, config: SegmentTrainConfig) -> dict[str, dict[str, float]]:
    """Per class: balls and the median IoU of the predicted mask with the true one (balls as stored, a
    fixed draw, no augmentation); ``all`` over every ball, ``detected`` over the first stage's balls."""
    rng = np.random.default_rng(12345)
    ious = []
    was_training = net.training
    net.eval()
    with torch.no_grad():
        for start in range(0, len(balls), 256):
            idx = np.arange(start, min(start + 256, len(balls)))
            batch = make_batch(balls, idx, config.ball_points, rng, False, 0.0)
            pred = net(batch["points"], batch["view"], batch["classes"]) > 0
            truth = batch["mask"] > 0.5
            inter = (pred & truth).sum(1).float()
            union = (pred | truth).sum(1).float().clamp_min(1.0)
            ious.append((inter / union).numpy())
    net.train(was_training)
    iou = np.concatenate(ious)
    out: dict[str, dict[str, float]] = {}
    groups = {"all": np.ones(len(balls), dtype=bool), "detected": balls.arrays["detected"]}
    for c, name in enumerate(balls.class_names, start=1):
        groups[name] = balls.arrays["class_index"] == c
    for name, m in groups.items():
        if m.any():
            out[name] = {"balls": int(m.sum()), "median_iou": float(np.median(iou[m]))}
    return out


def load_segment_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A segment-stage checkpoint; ValueError when the file is another kind."""
    return load_stage_checkpoint(path, CHECKPOINT_KIND)


def network_from_checkpoint(payload: dict[str, Any]) -> BallSegmentNet:
    config = SegmentTrainConfig.from_dict(payload["config"])
    net = build_network(config, len(payload["class_names"]))
    net.load_state_dict(payload["model"])
    net.eval()
    return net


def train_segment_stage(
    train: BallSet,
    val: BallSet | None,
    out: str | os.PathLike[str],
    config: SegmentTrainConfig,
    resume: bool = False,
    stop_after_minutes: float | None = None,
    log: Callable[[dict[str, Any]], None] | None = None,
    steps: int | None = None,
) -> dict[str, Any]:
    """Train (or resume) a run (:func:`~slprnet.training.stage_loop.train_stage`); returns its summary.

    A resumed run keeps its config; ``steps`` gives it a new total (:func:`resumed_config`)."""
    ckpt_path = Path(out) / "checkpoints" / "last.pt"
    if resume and ckpt_path.is_file():
        config = resumed_config(
            SegmentTrainConfig.from_dict(load_segment_checkpoint(ckpt_path)["config"]), steps
        )
    # The stage is exported with the config's margin: balls cut with another teach another reach.
    for name, balls in (("training", train), ("validation", val)):
        if balls is not None and balls.margin_factor != config.margin_factor:
            raise ValueError(
                f"the {name} balls were cut with margin {balls.margin_factor}, the config says "
                f"{config.margin_factor}"
            )
    net = build_network(config, len(train.class_names))

    def loss_of_batch(rng: np.random.Generator) -> torch.Tensor:
        idx = rng.integers(0, len(train), config.batch_size)
        batch = make_batch(train, idx, config.ball_points, rng, True, config.jitter)
        logits = net(batch["points"], batch["view"], batch["classes"])
        return torch.nn.functional.binary_cross_entropy_with_logits(logits, batch["mask"])

    summary = train_stage(
        CHECKPOINT_KIND,
        net,
        config,
        train.class_names,
        out,
        loss_of_batch,
        None if val is None else lambda: evaluate(net, val, config),
        resume=resume,
        stop_after_minutes=stop_after_minutes,
        log=log,
    )
    return {**summary, "train_balls": len(train)}
