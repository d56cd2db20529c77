"""The torch runner of the pipeline: a checkpoint as ``callable(points) -> dict of numpy outputs``.

The runner contract of docs/ARCHITECTURE.md: input ``points [B, N, 3]`` float32 (camera frame,
metres); output ``sample_index [B, K] int64``, ``class_logits [B, K, C+1]``, ``center [B, K, 3]``,
``rotation [B, K, 3, 3]``, ``visibility [B, K]`` (float32). The ONNX runner of ``slprnet.pipeline``
has the same contract, so the pipeline runs on either.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch

from slprnet.network.checkpoint import Checkpoint, CheckpointError, load_checkpoint

__all__ = ["CheckpointError", "TorchRunner", "load_checkpoint"]

OUTPUT_NAMES = ("sample_index", "class_logits", "center", "rotation", "visibility")


class TorchRunner:
    """Inference with a trained SLPRNet checkpoint.

    Args:
        checkpoint: a checkpoint path (or run directory), or a loaded :class:`Checkpoint`.
        device: ``'cpu'`` or ``'cuda'``.
        threads: torch intra-op threads (default: leave torch's setting).
        sampler, num_samples: feed the pose network from another sampler or ``K`` (see
            :meth:`Checkpoint.build_model`).
    """

    def __init__(
        self,
        checkpoint: str | os.PathLike[str] | Checkpoint,
        device: str = "cpu",
        threads: int | None = None,
        sampler: str | None = None,
        num_samples: int | None = None,
    ) -> None:
        self.checkpoint = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
        if threads is not None:
            torch.set_num_threads(int(threads))
        self.device = torch.device(device)
        self.model = self.checkpoint.build_model(self.device, sampler, num_samples)

    @property
    def class_names(self) -> list[str]:
        """Object class names; class ``i + 1`` is ``class_names[i]``."""
        return list(self.checkpoint.class_names)

    @property
    def num_points(self) -> int:
        """``N`` the model was trained for (the pipeline resamples clouds to it)."""
        return self.checkpoint.model_config.num_points

    @property
    def sampler(self) -> str:
        """The sampler feeding the pose network (``learned``, ``fps``, ``random`` or ``gs``)."""
        return self.model.config.sampler

    @property
    def num_samples(self) -> int:
        """``K``, the per-point outputs per cloud."""
        return self.model.config.num_samples

    @property
    def info(self) -> dict[str, Any]:
        """Classes, symmetries, Lambda, diameters, N, K, the config hash and the training crop."""
        c = self.checkpoint
        return {
            "class_names": self.class_names,
            "symmetries": list(c.symmetries),
            "Lambda": [list(x) for x in c.Lambda],
            "diameters": list(c.diameters),
            "num_points": self.num_points,
            "num_samples": self.num_samples,
            "config_hash": c.config_hash,
            "input_roi": c.input_roi,
        }

    def __call__(self, points: np.ndarray) -> dict[str, np.ndarray]:
        """Run the network.

        Args:
            points: ``[B, N, 3]`` float32, ``N >= K``, finite.

        Returns:
            The model outputs as numpy arrays.
        """
        arr = np.asarray(points)
        if arr.ndim != 3 or arr.shape[-1] != 3 or arr.shape[0] < 1:
            raise ValueError(f"TorchRunner expects points [B,N,3], got shape {arr.shape}")
        if arr.dtype != np.float32:
            raise ValueError(f"TorchRunner expects float32 points, got {arr.dtype}")
        if arr.shape[1] < self.num_samples:
            raise ValueError(f"TorchRunner needs N >= K={self.num_samples} points, got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("TorchRunner: points contain NaN or infinity")
        with torch.inference_mode():
            out = self.model(torch.from_numpy(np.ascontiguousarray(arr)).to(self.device))
        return {k: out[k].detach().cpu().numpy() for k in OUTPUT_NAMES}
