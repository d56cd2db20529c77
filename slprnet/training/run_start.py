"""Where a training run starts from: its own last checkpoint, or the weights of other runs.

:func:`slprnet.training.loop.train` starts a run afresh, resumes it from ``checkpoints/last.pt`` (the
optimiser, schedule, step and random state continue) or initialises its network from ``init_from`` and,
optionally, its learned sampler from ``init_sampler_from`` (fine-tuning: optimiser, schedule and step start
afresh). This module checks that the checkpoint a start needs fits the run's config and classes, and loads
its weights; :class:`TrainError` is what a start that cannot go ahead as asked raises.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import torch

from slprnet.network.checkpoint import Checkpoint, load_checkpoint
from slprnet.network.heads import remap_class_channels
from slprnet.network.model import SLPRNet
from slprnet.training.config import TrainConfig
from slprnet.training.data import ClassInfo

__all__ = ["TrainError", "init_network", "load_initial", "load_resumable", "restore_resumed", "sampler_donor"]


class TrainError(ValueError):
    """A run that cannot start or continue as asked (config or classes differ from the checkpoint's...)."""


# What --init may change: the sampler in front of the pose network. The sampling ablation (paper
# Table 5) fine-tunes one trained pose network behind samplers of other kinds and sizes.
_SAMPLER_FIELDS = frozenset({"sampler", "num_samples"})


def load_resumable(last_path: Path, config: TrainConfig, classes: ClassInfo) -> Checkpoint:
    """The run's own ``last_path``, checked to continue under ``config`` (only ``train.steps`` may change)
    with ``classes``.

    Raises:
        FileNotFoundError: no ``last_path``.
        CheckpointError: ``last_path`` is not a readable checkpoint.
        TrainError: the config or the classes differ from the checkpoint's.
    """
    resumed = load_checkpoint(last_path)
    if resumed.config_hash != config.hash():
        saved = TrainConfig.from_dict(resumed.config)
        if saved.with_overrides(steps=config.train.steps).hash() != config.hash():
            raise TrainError(
                f"{last_path}: the run was trained with config {resumed.config_hash}, "
                f"not {config.hash()}; resume with the run's own config (only train.steps may change)"
            )
    if list(resumed.class_names) != list(classes.names):
        raise TrainError(
            f"{last_path}: classes {resumed.class_names} differ from the data's {list(classes.names)}"
        )
    return resumed


def load_initial(init_from: str | Path, config: TrainConfig) -> Checkpoint:
    """The checkpoint ``init_from`` names, checked to hold this run's pose network (its sampler may differ).

    Raises:
        TrainError: its model config differs from this run's outside the sampler fields.
    """
    initial = load_checkpoint(init_from)
    mine = {k: v for k, v in config.model.to_dict().items() if k not in _SAMPLER_FIELDS}
    theirs = {k: v for k, v in initial.model_config.to_dict().items() if k not in _SAMPLER_FIELDS}
    if mine != theirs:
        differ = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
        raise TrainError(
            f"{init_from}: its model config differs from this run's in {differ} (init needs the same "
            f"pose network; only {sorted(_SAMPLER_FIELDS)} may change)"
        )
    return initial


def sampler_donor(path: str | Path, initial: Checkpoint | None, config: TrainConfig) -> Checkpoint:
    """The checkpoint ``init_sampler_from`` names, checked to hold a learned sampler this run can load."""
    if initial is None:
        raise TrainError("init_sampler_from needs init_from (the pose network's weights come from there)")
    if config.model.sampler != "learned":
        raise TrainError(
            f"init_sampler_from: this run's sampler is {config.model.sampler!r}; "
            "only a learned sampler has weights"
        )
    donor = load_checkpoint(path)
    if donor.model_config.sampler != "learned":
        raise TrainError(f"{path}: its sampler is {donor.model_config.sampler!r}, not a learned one")
    fields = ("num_points", "sampler_encoder", "sampler_decoder")
    mine, theirs = config.model.to_dict(), donor.model_config.to_dict()
    differ = [f for f in fields if mine[f] != theirs[f]]
    if differ:
        raise TrainError(f"{path}: its sampler differs from this run's in {differ}")
    return donor


def restore_resumed(
    resumed: Checkpoint,
    model: SLPRNet,
    opt: torch.optim.Optimizer,
    sched: torch.optim.lr_scheduler.LRScheduler,
) -> tuple[int, float]:
    """Load ``resumed``'s weights, optimiser, schedule and random state; returns its ``(step, best)``."""
    model.load_state_dict(resumed.model_state)
    if resumed.optimizer_state is not None:
        opt.load_state_dict(resumed.optimizer_state)
    if resumed.scheduler_state is not None:
        sched.load_state_dict(resumed.scheduler_state)
    step, best = resumed.step, resumed.best_metric
    if "torch" in resumed.rng:
        torch.set_rng_state(resumed.rng["torch"].cpu())
    if "python" in resumed.rng:
        random.setstate(_python_state(resumed.rng["python"]))
    return step, best


def _load_matching(model: torch.nn.Module, state: dict[str, torch.Tensor]) -> list[str]:
    """Load every tensor of ``state`` whose name and shape ``model`` shares; return the names kept fresh.

    A learned sampler's output layer decodes ``3 K`` numbers, so a checkpoint at another ``K`` keeps
    its encoder and hidden layers and restarts only that layer (and a sampler of another kind starts
    afresh).
    """
    own = model.state_dict()
    usable = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    model.load_state_dict(usable, strict=False)
    return sorted(k for k in own if k not in usable)


def init_network(
    model: SLPRNet,
    initial: Checkpoint,
    sampler_origin: Checkpoint,
    classes: ClassInfo,
    config: TrainConfig,
    init_from: str | Path | None,
    init_sampler_from: str | Path | None,
) -> str:
    """Load ``initial``'s network, with ``sampler_origin``'s sampler, into ``model``; returns the log line.

    The classes both know keep their trained channels and new ones start as the mean of the old
    (:func:`~slprnet.network.heads.remap_class_channels`); tensors that no longer fit restart, and a
    learned sampler's output layer at another ``K`` is resized.
    """
    state = {k: v for k, v in initial.model_state.items() if not k.startswith("sampler.")}
    state.update({k: v for k, v in sampler_origin.model_state.items() if k.startswith("sampler.")})
    fresh: list[str] = []
    if list(initial.class_names) != list(classes.names):
        # Other parts: the class-dependent channels follow the names, new classes start as "an object".
        state, fresh = remap_class_channels(state, list(initial.class_names), list(classes.names))
    restarted = _load_matching(model, state)
    resized = (
        model.sampler is not None
        and "sampler.out.weight" in restarted
        and sampler_origin.model_config.sampler == "learned"
        and state["sampler.out.weight"].shape[1] == model.sampler.out.in_features
    )
    if resized:
        assert model.sampler is not None
        model.sampler.resize_from(
            state["sampler.out.weight"],
            state["sampler.out.bias"],
            torch.Generator().manual_seed(config.train.seed),
        )
    return (
        f"initialised the network from {init_from} (trained {initial.step} steps there)"
        + (
            f"; its sampler from {init_sampler_from} (trained {sampler_origin.step} steps there)"
            if sampler_origin is not initial
            else ""
        )
        + (f"; restarted {len(restarted)} tensors of another shape or sampler" if restarted else "")
        + (f"; its sampler's output layer resized to K = {config.model.num_samples}" if resized else "")
        + (
            f"; classes {list(initial.class_names)} -> {list(classes.names)}"
            + (f" ({', '.join(fresh)} new)" if fresh else "")
            if list(initial.class_names) != list(classes.names)
            else ""
        )
    )


def _python_state(state: Any) -> tuple:
    # torch.save turns the tuple of random.getstate() into nested tuples/lists; random needs tuples.
    version, internal, gauss = state
    return (version, tuple(internal), gauss)
