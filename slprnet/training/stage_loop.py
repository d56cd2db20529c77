"""The training loop the per-instance stages share (the rotation stage, the segment stage): a run
directory, checkpoints with resume, the learning-rate schedule, metrics and periodic evaluation.

A run directory holds ``config.json``, ``metrics.jsonl`` and ``checkpoints/last.pt`` (model, optimiser,
step, random states, plus the stage's own fields), written every ``checkpoint_every`` steps and at the end:
``resume=True`` continues a run exactly where its last checkpoint left it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np
import torch


class StageConfig(Protocol):
    """The fields of a stage's config the loop reads (a frozen dataclass)."""

    @property
    def lr(self) -> float: ...
    @property
    def weight_decay(self) -> float: ...
    @property
    def steps(self) -> int: ...
    @property
    def warmup_steps(self) -> int: ...
    @property
    def seed(self) -> int: ...
    @property
    def eval_every(self) -> int: ...
    @property
    def checkpoint_every(self) -> int: ...


Config = TypeVar("Config")


def config_from_dict(cls: type[Config], data: Mapping[str, Any], what: str) -> Config:
    """A stage's config dataclass ``cls`` from JSON ``data`` (lists become tuples); ValueError naming
    unknown keys."""
    known = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown {what} config keys {unknown}; known: {sorted(known)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def resumed_config(config: Config, steps: int | None) -> Config:
    """A resumed run's config with a new total of ``steps`` (None: as it was).

    Why: a run on a machine slower than planned can be shortened, or a run that still improves extended,
    without losing the steps it made; the cosine schedule follows the new total from the step it is at.
    """
    if steps is None:
        return config
    if steps < 1:
        raise ValueError(f"a run needs at least one step, got {steps}")
    return dataclasses.replace(config, steps=steps)  # type: ignore[type-var]


def cosine_lr(lr: float, warmup_steps: int, steps: int, step: int) -> float:
    """The learning rate at ``step``: a linear warm-up, then a cosine decay to 2 % of ``lr``."""
    warm = min(1.0, (step + 1) / max(warmup_steps, 1))
    frac = min(step / max(steps, 1), 1.0)
    return lr * warm * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * frac)))


def save_stage_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` to ``path`` atomically (a temporary name, then renamed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_stage_checkpoint(path: str | os.PathLike[str], kind: str) -> dict[str, Any]:
    """A checkpoint of the stage ``kind``; ValueError when the file is another kind."""
    payload = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(payload, dict) or payload.get("kind") != kind:
        raise ValueError(f"{path} is not a {kind.removeprefix('slprnet-').replace('-', ' ')} checkpoint")
    return payload


def train_stage(
    kind: str,
    net: torch.nn.Module,
    config: StageConfig,
    class_names: list[str],
    out: str | os.PathLike[str],
    loss_of_batch: Callable[[np.random.Generator], torch.Tensor],
    evaluate: Callable[[], dict[str, Any]] | None,
    resume: bool = False,
    stop_after_minutes: float | None = None,
    log: Callable[[dict[str, Any]], None] | None = None,
    extra: Mapping[str, Any] | None = None,
    device: str = "cpu",
) -> dict[str, Any]:
    """Train (or resume) one stage's run; returns its summary (steps, wall time, the last evaluation).

    Args:
        kind: the checkpoint kind (a resumed run must be one).
        net: the stage's network, already on ``device`` (a resumed run loads its weights).
        config: the run's config; a resumed run keeps the config it was started with (the caller builds
            ``net`` from it).
        class_names: the classes the run trains on (a resumed run must have the same).
        out: the run directory.
        loss_of_batch: draws one training batch with the given generator and returns its loss.
        evaluate: the validation metrics, or None.
        extra: more fields for every checkpoint (e.g. the classes' symmetries).
        device: where ``net`` lives; checkpoints always load on the CPU.

    Raises:
        FileNotFoundError: ``resume`` without a checkpoint.
        FileExistsError: a new run into a directory that holds one.
        ValueError: a resumed run of other classes or another kind.
    """
    run = Path(out)
    ckpt_path = run / "checkpoints" / "last.pt"
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    step, wall = 0, 0.0
    if resume:
        if not ckpt_path.is_file():
            raise FileNotFoundError(f"nothing to resume: {ckpt_path} does not exist")
        payload = load_stage_checkpoint(ckpt_path, kind)
        if payload["class_names"] != class_names:
            raise ValueError(f"the run's classes {payload['class_names']} are not the data's {class_names}")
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
    config_dict = dataclasses.asdict(config)  # type: ignore[call-overload]
    (run / "config.json").write_text(json.dumps(config_dict, indent=2) + "\n")

    def checkpoint() -> None:
        save_stage_checkpoint(
            ckpt_path,
            {
                "kind": kind,
                "config": config_dict,
                "class_names": class_names,
                **(extra or {}),
                "model": {k: v.detach().cpu() for k, v in net.state_dict().items()},
                "optimizer": opt.state_dict(),
                "step": step,
                "wall_s": wall,
                "numpy_rng": rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(),
            },
        )

    started = time.perf_counter()
    session_start = wall
    last: dict[str, Any] = {}
    net.train()
    with (run / "metrics.jsonl").open("a") as metrics:
        while step < config.steps:
            if stop_after_minutes is not None and (wall - session_start) > 60.0 * stop_after_minutes:
                break
            t0 = time.perf_counter()
            for group in opt.param_groups:
                group["lr"] = cosine_lr(config.lr, config.warmup_steps, config.steps, step)
            loss = loss_of_batch(rng)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            step += 1
            wall += time.perf_counter() - t0
            record: dict[str, Any] = {"step": step, "loss": float(loss.detach()), "wall_s": round(wall, 1)}
            if evaluate is not None and (step % config.eval_every == 0 or step == config.steps):
                was_training = net.training
                net.eval()
                with torch.no_grad():
                    record["val"] = evaluate()
                net.train(was_training)
                last = record["val"]
            if step % 50 == 0 or "val" in record:
                metrics.write(json.dumps(record) + "\n")
                metrics.flush()
                if log is not None:
                    log(record)
            if step % config.checkpoint_every == 0:
                checkpoint()
        checkpoint()
    return {
        "steps": step,
        "wall_s": round(wall, 1),
        "session_s": round(time.perf_counter() - started, 1),
        "val": last,
        "finished": step >= config.steps,
    }
