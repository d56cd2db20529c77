"""PointNet++ (Qi et al., NeurIPS 2017) segmentation backbone in pure torch.

Set abstraction (SA): farthest point sampling of ``npoint`` centroids, ball query (the ``nsample``
nearest points by ``topk``, those outside ``radius`` replaced by the nearest one, which is the centroid
itself), local coordinates divided by the radius concatenated with the input features, a shared MLP
(1x1 ``Conv2d``, batch-norm, ReLU) and a max over the neighbourhood.

Feature propagation (FP): each point of the denser level interpolates the sparser level's features
from its 3 nearest neighbours (``topk``) with inverse-distance weights, concatenates its skip
features and applies a shared MLP (1x1 ``Conv1d``, batch-norm, ReLU).

The network returns one feature of ``feature_dim`` (``N_e``, paper: 128) per input point, channels
first ``[B, N_e, N]``. The input feature of every point is its coordinate relative to the cloud's mean
(so absolute height in the bin is visible to the heads). Hand-written because the reference
implementations rely on CUDA kernels that neither run on a CPU-only machine nor export to ONNX.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import nn

from slprnet.network.ops import farthest_point_sample, gather_features, gather_points, knn, shared_mlp_layers


@dataclass(frozen=True)
class SetAbstractionSpec:
    """One SA level: ``npoint`` centroids, ball ``radius`` (m), ``nsample`` neighbours, MLP widths."""

    npoint: int
    radius: float
    nsample: int
    mlp: tuple[int, ...]

    def __post_init__(self) -> None:
        if self.npoint < 3 or self.nsample < 1 or self.radius <= 0 or not self.mlp:
            raise ValueError(
                f"SetAbstractionSpec needs npoint >= 3, nsample >= 1, radius > 0 and MLP widths, got {self}"
            )


def _default_sa() -> tuple[SetAbstractionSpec, ...]:
    return (
        SetAbstractionSpec(256, 0.04, 16, (32, 32, 64)),
        SetAbstractionSpec(64, 0.08, 16, (64, 64, 128)),
        SetAbstractionSpec(16, 0.16, 16, (128, 128, 256)),
    )


@dataclass(frozen=True)
class PointNet2Config:
    """Widths and neighbourhoods of the backbone.

    ``fp`` lists one MLP per SA level, applied from the coarsest level back to the input points; the
    last FP MLP's last width is the per-point feature size ``N_e``.
    """

    sa: tuple[SetAbstractionSpec, ...] = field(default_factory=_default_sa)
    fp: tuple[tuple[int, ...], ...] = ((256, 128), (128, 128), (128, 128))

    def __post_init__(self) -> None:
        if len(self.fp) != len(self.sa) or not self.sa or any(not m for m in self.fp):
            raise ValueError(f"PointNet2Config: need one non-empty FP MLP per SA level, got {self.fp}")
        counts = [s.npoint for s in self.sa]
        if counts != sorted(counts, reverse=True) or len(set(counts)) != len(counts):
            raise ValueError(f"PointNet2Config: SA npoint must strictly decrease, got {counts}")

    @property
    def feature_dim(self) -> int:
        """``N_e``."""
        return int(self.fp[-1][-1])

    def to_dict(self) -> dict:
        return {
            "sa": [
                {"npoint": s.npoint, "radius": s.radius, "nsample": s.nsample, "mlp": list(s.mlp)}
                for s in self.sa
            ],
            "fp": [list(m) for m in self.fp],
        }

    @classmethod
    def from_dict(cls, d: dict) -> PointNet2Config:
        unknown = set(d) - {"sa", "fp"}
        if unknown:
            raise ValueError(f"PointNet2Config: unknown keys {sorted(unknown)}")
        kwargs: dict = {}
        if "sa" in d:
            kwargs["sa"] = tuple(
                SetAbstractionSpec(int(s["npoint"]), float(s["radius"]), int(s["nsample"]), tuple(s["mlp"]))
                for s in d["sa"]
            )
        if "fp" in d:
            kwargs["fp"] = tuple(tuple(int(w) for w in m) for m in d["fp"])
        return cls(**kwargs)


class SetAbstraction(nn.Module):
    """One SA level.

    Args:
        spec: the level's sizes.
        in_channels: feature channels of the input points.
    """

    def __init__(self, spec: SetAbstractionSpec, in_channels: int) -> None:
        super().__init__()
        self.spec = spec
        layers: list[nn.Module] = []
        c = in_channels + 3
        for w in spec.mlp:
            layers += [nn.Conv2d(c, w, 1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True)]
            c = w
        self.mlp = nn.Sequential(*layers)
        self.out_channels = c

    def forward(self, xyz: torch.Tensor, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Abstract a level.

        Args:
            xyz: ``[B, N, 3]``.
            features: ``[B, C, N]``.

        Returns:
            ``(new_xyz [B, S, 3], new_features [B, C', S])``.
        """
        s = self.spec
        n = xyz.shape[1]
        if n < s.npoint:
            raise ValueError(f"SetAbstraction: {n} points cannot give {s.npoint} centroids")
        centre_idx = farthest_point_sample(xyz, s.npoint)
        new_xyz = gather_points(xyz, centre_idx)  # [B, S, 3]
        dist, idx = knn(new_xyz, xyz, min(s.nsample, n))  # [B, S, ns]
        idx = torch.where(dist > s.radius * s.radius, idx[..., :1], idx)
        local = (gather_points(xyz, idx) - new_xyz[:, :, None, :]) / s.radius  # [B, S, ns, 3]
        grouped = torch.cat((local.permute(0, 3, 1, 2), gather_features(features, idx)), dim=1)
        return new_xyz, self.mlp(grouped).amax(dim=3)


class FeaturePropagation(nn.Module):
    """One FP level: inverse-distance interpolation from 3 nearest coarse points + skip + MLP.

    Args:
        in_channels: coarse feature channels plus skip feature channels.
        widths: MLP widths.
    """

    def __init__(self, in_channels: int, widths: Sequence[int]) -> None:
        super().__init__()
        self.mlp = nn.Sequential(*shared_mlp_layers(in_channels, widths))
        self.out_channels = widths[-1] if widths else in_channels

    def forward(
        self, xyz: torch.Tensor, coarse_xyz: torch.Tensor, skip: torch.Tensor, coarse: torch.Tensor
    ) -> torch.Tensor:
        """Propagate features to the denser level.

        Args:
            xyz: ``[B, N, 3]`` dense points.
            coarse_xyz: ``[B, S, 3]`` coarse points, ``S >= 3``.
            skip: ``[B, C1, N]`` dense features.
            coarse: ``[B, C2, S]`` coarse features.

        Returns:
            ``[B, C', N]``.
        """
        dist, idx = knn(xyz, coarse_xyz, 3)  # [B, N, 3]
        # clamp_min rather than "+ eps": the ONNX optimiser folds "x + 1e-8" to "x" (it treats the
        # constant as zero), which turns a coincident point's weight into inf and the features into NaN.
        w = 1.0 / dist.clamp_min(1e-10)
        w = w / w.sum(-1, keepdim=True)
        interp = (gather_features(coarse, idx) * w[:, None]).sum(-1)  # [B, C2, N]
        return self.mlp(torch.cat((interp, skip), dim=1))


class PointNet2(nn.Module):
    """PointNet++ segmentation backbone: ``[B, N, 3]`` to per-point features ``[B, N_e, N]``.

    Args:
        config: levels and widths.
    """

    def __init__(self, config: PointNet2Config | None = None) -> None:
        super().__init__()
        self.config = config or PointNet2Config()
        in_ch = 3
        chans = [in_ch]
        self.sa = nn.ModuleList()
        for spec in self.config.sa:
            layer = SetAbstraction(spec, in_ch)
            self.sa.append(layer)
            in_ch = layer.out_channels
            chans.append(in_ch)
        self.fp = nn.ModuleList()
        coarse = chans[-1]
        for level, widths in enumerate(self.config.fp):
            skip = chans[len(chans) - 2 - level]
            fp_layer = FeaturePropagation(coarse + skip, widths)
            self.fp.append(fp_layer)
            coarse = fp_layer.out_channels
        self.feature_dim = coarse

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        """Per-point features.

        Args:
            xyz: ``[B, N, 3]`` with ``N`` at least the first level's ``npoint``.

        Returns:
            ``[B, N_e, N]``.
        """
        if xyz.dim() != 3 or xyz.shape[-1] != 3:
            raise ValueError(f"PointNet2 expects xyz [B,N,3], got {tuple(xyz.shape)}")
        feats = (xyz - xyz.mean(dim=1, keepdim=True)).transpose(1, 2)
        levels = [(xyz, feats)]
        for layer in self.sa:
            levels.append(layer(*levels[-1]))
        coarse_xyz, coarse = levels[-1]
        for i, layer in enumerate(self.fp):
            dense_xyz, skip = levels[len(levels) - 2 - i]
            coarse = layer(dense_xyz, coarse_xyz, skip, coarse)
            coarse_xyz = dense_xyz
        return coarse
