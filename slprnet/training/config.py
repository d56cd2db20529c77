"""Training configuration: every hyper-parameter in one JSON file, with a stable hash.

A config file is a JSON object with the sections ``model`` (:class:`SLPRNetConfig`), ``loss``
(:class:`LossConfig`), ``optim``, ``data`` and ``train`` (below) and a ``name``. Missing keys take the
defaults of the dataclasses; unknown keys are an error, so a typo cannot silently train something else.
The shipped recipes are ``slprnet/configs/<name>.json`` (``smoke``, ``default``), loadable by name.

The hash is the SHA-256 of the canonical JSON of the *complete* config (defaults filled in, sorted
keys; ``name`` and the free-text ``notes`` left out), so the same training setup gives the same hash
whether or not the file spelled out defaults.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from slprnet.network.losses import LossConfig
from slprnet.network.model import SLPRNetConfig

SCHEDULES = ("cosine", "constant")


def _check_keys(cls: type, d: dict, where: str) -> None:
    if not isinstance(d, dict):
        raise ValueError(f"config section {where!r} must be a JSON object, got {type(d).__name__}")
    unknown = set(d) - {f.name for f in fields(cls)}
    if unknown:
        raise ValueError(f"config section {where!r}: unknown keys {sorted(unknown)}")


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with linear warm-up and cosine (or constant) decay, and gradient-norm clipping.

    Attributes:
        lr: peak learning rate.
        weight_decay: AdamW decoupled weight decay.
        betas: Adam betas.
        grad_clip: max gradient norm, of the sampler and of the pose network separately (0: no clipping).
        warmup_steps: linear warm-up from 0 to ``lr``.
        schedule: ``'cosine'`` (down to ``min_lr_ratio * lr`` at the last step) or ``'constant'``.
        min_lr_ratio: final learning rate as a fraction of ``lr`` (cosine).
    """

    lr: float = 1e-3
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float = 1.0
    warmup_steps: int = 100
    schedule: str = "cosine"
    min_lr_ratio: float = 0.05

    def __post_init__(self) -> None:
        if self.schedule not in SCHEDULES:
            raise ValueError(f"optim.schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if self.lr <= 0 or self.weight_decay < 0 or self.grad_clip < 0 or self.warmup_steps < 0:
            raise ValueError("optim: lr must be > 0 and weight_decay, grad_clip, warmup_steps >= 0")
        if len(self.betas) != 2 or not 0 <= self.min_lr_ratio <= 1:
            raise ValueError("optim: betas must be two numbers and min_lr_ratio in [0, 1]")


@dataclass(frozen=True)
class DataConfig:
    """How scenes become training samples.

    Attributes:
        val_fraction: held out from the training data for validation when no ``--val-data`` is given
            (the last scenes; at least one when there are two or more scenes; 0 disables).
        jitter_std: Gaussian noise added to the points (m), 0 = off.
        rotate_optical_axis: rotate each sample (points and poses) by a random angle about the camera's
            optical axis, a symmetry of the pinhole projection.
        cache_scenes: keep the decoded scenes in memory (for small datasets).
        roi: crop every scene to a box in the camera frame before subsampling: ``None`` (no crop),
            ``"bin"`` (the bin's inner cavity, from the dataset manifest: ``slprnet train`` replaces it
            by the box, so a run records the box it trained on), or ``[xmin, ymin, zmin, xmax, ymax,
            zmax]``. The box is what the pipeline should crop to at inference.
    """

    val_fraction: float = 0.1
    jitter_std: float = 0.0
    rotate_optical_axis: bool = False
    cache_scenes: bool = False
    roi: str | tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.val_fraction < 1 or self.jitter_std < 0:
            raise ValueError("data: val_fraction must be in [0, 1) and jitter_std >= 0")
        if isinstance(self.roi, str):
            if self.roi != "bin":
                raise ValueError(f"data.roi must be null, 'bin' or six numbers, got {self.roi!r}")
        elif self.roi is not None:
            from slprnet.pipeline.preprocess import roi_tuple

            object.__setattr__(self, "roi", roi_tuple(self.roi, "data.roi"))

    def roi_box(self) -> np.ndarray | None:
        """The crop as a ``(2, 3)`` box, or None; ``"bin"`` must have been resolved (ValueError)."""
        if self.roi is None:
            return None
        if isinstance(self.roi, str):
            raise ValueError("data.roi 'bin' must be resolved against a dataset's bin first")
        return np.asarray(self.roi, dtype=np.float64).reshape(2, 3)


@dataclass(frozen=True)
class LoopConfig:
    """The training loop.

    Attributes:
        batch_size: scenes per step (>= 2: batch-norm needs it).
        steps: total optimisation steps (the schedule's length).
        seed: seeds model initialisation, sample order and augmentation.
        val_every_epochs: validate every this many epochs (and at the end).
        log_every: write a train record to metrics.jsonl every this many steps.
        checkpoint_every_steps: also save ``last.pt`` every this many steps (0 = only at epoch ends).
        freeze_sampler: train the pose network behind a fixed learned sampler
            (:meth:`slprnet.network.model.SLPRNet.freeze_sampler`; start from one with ``--init``).
    """

    batch_size: int = 8
    steps: int = 3000
    seed: int = 0
    val_every_epochs: int = 1
    log_every: int = 10
    checkpoint_every_steps: int = 0
    freeze_sampler: bool = False

    def __post_init__(self) -> None:
        if self.batch_size < 2:
            raise ValueError(f"train.batch_size must be >= 2 (batch-norm), got {self.batch_size}")
        if (
            self.steps < 1
            or self.val_every_epochs < 1
            or self.log_every < 1
            or self.checkpoint_every_steps < 0
        ):
            raise ValueError("train: steps, val_every_epochs and log_every must be >= 1")


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run."""

    name: str = "custom"
    notes: str = ""
    model: SLPRNetConfig = field(default_factory=SLPRNetConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: LoopConfig = field(default_factory=LoopConfig)

    def to_dict(self) -> dict[str, Any]:
        """Complete JSON-able dict (defaults filled in)."""
        optim = asdict(self.optim)
        optim["betas"] = list(optim["betas"])
        return {
            "name": self.name,
            "notes": self.notes,
            "model": self.model.to_dict(),
            "loss": self.loss.to_dict(),
            "optim": optim,
            # Without a crop the key is left out, so configs from before it existed keep their hash.
            "data": {k: v for k, v in asdict(self.data).items() if k != "roi" or v is not None},
            "train": {k: v for k, v in asdict(self.train).items() if k != "freeze_sampler" or v},
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """Parse a config dict; raises ``ValueError`` naming the offending section or key."""
        _check_keys(cls, d, "top level")
        try:
            optim = dict(d.get("optim", {}))
            _check_keys(OptimConfig, optim, "optim")
            if "betas" in optim:
                optim["betas"] = tuple(float(b) for b in optim["betas"])
            data = dict(d.get("data", {}))
            if isinstance(data.get("roi"), list):
                data["roi"] = tuple(data["roi"])
            for section in ("data", "train"):
                _check_keys({"data": DataConfig, "train": LoopConfig}[section], d.get(section, {}), section)
            return cls(
                name=str(d.get("name", "custom")),
                notes=str(d.get("notes", "")),
                model=SLPRNetConfig.from_dict(d.get("model", {})),
                loss=LossConfig.from_dict(d.get("loss", {})),
                optim=OptimConfig(**optim),
                data=DataConfig(**data),
                train=LoopConfig(**d.get("train", {})),
            )
        except TypeError as exc:  # a wrongly typed value reaching a dataclass
            raise ValueError(f"invalid config: {exc}") from None

    def hash(self) -> str:
        """Stable 16-hex-digit hash of the complete config, ``name`` and ``notes`` excluded (they do not
        change what is trained)."""
        d = {k: v for k, v in self.to_dict().items() if k not in ("name", "notes")}
        canonical = json.dumps(d, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canonical.encode("utf-8")).hexdigest()[:16]

    def with_overrides(self, steps: int | None = None, seed: int | None = None) -> TrainConfig:
        """A copy with the loop's ``steps`` and/or ``seed`` replaced."""
        loop = self.train
        if steps is not None:
            loop = replace(loop, steps=int(steps))
        if seed is not None:
            loop = replace(loop, seed=int(seed))
        return replace(self, train=loop)


def shipped_config_names() -> list[str]:
    """Names of the configs shipped in ``slprnet/configs``."""
    root = resources.files("slprnet") / "configs"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".json"))


def load_config(source: str | os.PathLike[str]) -> TrainConfig:
    """Load a config from a JSON file path or a shipped config name (``'smoke'``, ``'default'``).

    Raises:
        FileNotFoundError: neither a file nor a shipped name.
        ValueError: not valid JSON or not a valid config.
    """
    path = Path(source)
    if path.is_file():
        text = path.read_text(encoding="utf-8")
        where = str(path)
    else:
        name = str(source)
        shipped = resources.files("slprnet") / "configs" / f"{name}.json"
        if path.suffix or not shipped.is_file():
            raise FileNotFoundError(
                f"config {str(source)!r} is neither a file nor a shipped config "
                f"({', '.join(shipped_config_names())})"
            )
        text = shipped.read_text(encoding="utf-8")
        where = f"shipped config {name!r}"
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where}: not valid JSON ({exc})") from None
    try:
        return TrainConfig.from_dict(data)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
