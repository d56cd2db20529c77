"""Checkpoint files of SLPRNet training runs (``RUN/checkpoints/last.pt`` and ``best.pt``).

A checkpoint is a ``torch.save`` dict holding only tensors and plain Python values (so it loads with
``torch.load(weights_only=True)``, which never executes pickled code):

==================  ==========================================================================
key                 value
==================  ==========================================================================
format, version     ``"slprnet-checkpoint"``, 1
config              the complete training config dict; ``config_hash`` its hash
model_config        ``SLPRNetConfig.to_dict()``
classes             names, symmetries (``Symmetry.to_dict()`` or spec strings), Lambda, diameters
model_state         ``state_dict`` of the model
optimizer_state     ``state_dict`` of AdamW; ``scheduler_state`` of the LR schedule
step, epoch         optimisation steps done; epochs started
best_metric         the value ``best.pt`` was chosen by (lower is better)
rng                 torch / python RNG states
slprnet_version     the package version that wrote it
==================  ==========================================================================

Files are written to a temporary name and renamed, so a crash never leaves a half-written checkpoint.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from slprnet import __version__
from slprnet.network.model import SLPRNet, SLPRNetConfig

FORMAT = "slprnet-checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    """A file that is not a readable SLPRNet checkpoint of a known version."""


@dataclass
class Checkpoint:
    """A loaded checkpoint (see the module docstring for the fields)."""

    path: Path | None
    model_config: SLPRNetConfig
    config: dict[str, Any]
    config_hash: str
    class_names: list[str]
    symmetries: list[Any]
    Lambda: list[list[float]]
    diameters: list[float]
    model_state: dict[str, torch.Tensor]
    optimizer_state: dict[str, Any] | None = None
    scheduler_state: dict[str, Any] | None = None
    step: int = 0
    epoch: int = 0
    best_metric: float = float("inf")
    rng: dict[str, Any] = field(default_factory=dict)
    slprnet_version: str = __version__

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    @property
    def input_roi(self) -> tuple[float, ...] | None:
        """The box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` (camera frame) the training clouds were
        cropped to (``data.roi`` of the run's config), or None."""
        roi = self.config.get("data", {}).get("roi")
        return None if roi is None or isinstance(roi, str) else tuple(float(v) for v in roi)

    def build_model(
        self,
        device: torch.device | str = "cpu",
        sampler: str | None = None,
        num_samples: int | None = None,
    ) -> SLPRNet:
        """The model with these weights, in eval mode, on ``device``.

        ``sampler`` and ``num_samples`` feed the trained pose network from another sampler or with another
        ``K`` (the inference side of the sampling ablation): a classical sampler replaces the learned one,
        whose weights are then left out. A learned sampler decodes exactly the ``K`` it was trained for.

        Raises:
            ValueError: a learned sampler asked for where the checkpoint has none, or at another ``K``.
        """
        config = self.model_config
        overrides: dict[str, Any] = {}
        if sampler is not None:
            overrides["sampler"] = sampler
        if num_samples is not None:
            overrides["num_samples"] = int(num_samples)
        if overrides:
            config = dataclasses.replace(config, **overrides)
        if config.sampler == "learned" and (
            self.model_config.sampler != "learned" or config.num_samples != self.model_config.num_samples
        ):
            raise ValueError(
                f"the learned sampler of this checkpoint decodes K = {self.model_config.num_samples} points "
                f"(sampler {self.model_config.sampler!r}); asked for K = {config.num_samples}: train a "
                "sampler of that size, or use fps, random or gs"
            )
        state = self.model_state
        if config.sampler != "learned":
            state = {k: v for k, v in state.items() if not k.startswith("sampler.")}
        model = SLPRNet(config, self.num_classes)
        model.load_state_dict(state)
        return model.to(device).eval()

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "config": self.config,
            "config_hash": self.config_hash,
            "model_config": self.model_config.to_dict(),
            "classes": {
                "names": list(self.class_names),
                "symmetries": list(self.symmetries),
                "Lambda": [list(map(float, x)) for x in self.Lambda],
                "diameters": [float(x) for x in self.diameters],
            },
            "model_state": self.model_state,
            "optimizer_state": self.optimizer_state,
            "scheduler_state": self.scheduler_state,
            "step": int(self.step),
            "epoch": int(self.epoch),
            "best_metric": float(self.best_metric),
            "rng": self.rng,
            "slprnet_version": self.slprnet_version,
        }


def save_checkpoint(checkpoint: Checkpoint, path: str | os.PathLike[str]) -> None:
    """Write ``checkpoint`` to ``path`` atomically (temporary file, then rename)."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(checkpoint.to_dict(), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def weights_only(checkpoint: Checkpoint) -> Checkpoint:
    """``checkpoint`` without its optimiser, schedule and RNG state: what ``--init`` and export read.

    The shipped weights travel in this form (v0.5: 6.7 MB, its frozen stage's training checkpoint 9.6 MB);
    a run cannot ``--resume`` from it, only start from it.
    """
    return dataclasses.replace(checkpoint, path=None, optimizer_state=None, scheduler_state=None, rng={})


def load_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: the ``.pt`` file (a run directory is accepted too: its ``checkpoints/best.pt``, else
            ``checkpoints/last.pt``).
        map_location: where to put the tensors.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a torch file, not an SLPRNet checkpoint, an unknown version or missing keys.
    """
    p = Path(path)
    if p.is_dir():
        for name in ("best.pt", "last.pt"):
            if (p / "checkpoints" / name).is_file():
                p = p / "checkpoints" / name
                break
        else:
            raise FileNotFoundError(f"{path}: a directory without checkpoints/best.pt or checkpoints/last.pt")
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such checkpoint file")
    try:
        raw = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types here (zip, unpickler, weights-only rejections)
        raise CheckpointError(
            f"{p}: not a readable SLPRNet checkpoint (not a torch file, or it holds objects other than "
            f"tensors and plain values; {type(exc).__name__})"
        ) from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError(f"{p}: not an SLPRNet checkpoint (format is not {FORMAT!r})")
    if raw.get("version") != VERSION:
        raise CheckpointError(
            f"{p}: checkpoint version {raw.get('version')!r}; this slprnet reads version {VERSION}"
        )
    try:
        classes = raw["classes"]
        return Checkpoint(
            path=p,
            model_config=SLPRNetConfig.from_dict(raw["model_config"]),
            config=raw["config"],
            config_hash=str(raw["config_hash"]),
            class_names=list(classes["names"]),
            symmetries=list(classes["symmetries"]),
            Lambda=[list(x) for x in classes["Lambda"]],
            diameters=list(classes["diameters"]),
            model_state=raw["model_state"],
            optimizer_state=raw.get("optimizer_state"),
            scheduler_state=raw.get("scheduler_state"),
            step=int(raw.get("step", 0)),
            epoch=int(raw.get("epoch", 0)),
            best_metric=float(raw.get("best_metric", float("inf"))),
            rng=raw.get("rng") or {},
            slprnet_version=str(raw.get("slprnet_version", "")),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{p}: malformed SLPRNet checkpoint ({type(exc).__name__}: {exc})") from None
