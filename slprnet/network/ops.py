"""Point-cloud tensor operations shared by the sampler, the matching and PointNet++.

Shapes: ``B`` batch, ``N`` points, ``S`` query points, ``C`` channels. Point sets are ``[B, N, 3]``
(channels last); features are ``[B, C, N]`` (channels first, as ``Conv1d`` wants them). Index tensors
are int64.

These are written by hand rather than taken from a library because the maintained implementations
(pytorch3d, torch-points-kernels, the PointNet++ CUDA ops) are CUDA extensions that neither install
on a CPU-only machine nor export to ONNX.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch._higher_order_ops import while_loop


def shared_mlp_layers(in_channels: int, widths: Sequence[int]) -> list[nn.Module]:
    """PointNet's shared MLP over features ``[B, C, N]``: per width a 1x1 ``Conv1d`` (no bias: the batch
    norm's shift replaces it), ``BatchNorm1d`` and ReLU. A flat list, so that the callers' ``nn.Sequential``
    keeps its layer indices (the checkpoints' parameter names)."""
    layers: list[nn.Module] = []
    for w in widths:
        layers += [nn.Conv1d(in_channels, w, 1, bias=False), nn.BatchNorm1d(w), nn.ReLU(inplace=True)]
        in_channels = w
    return layers


def square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise squared Euclidean distances.

    Args:
        a: ``[B, S, 3]``.
        b: ``[B, N, 3]``.

    Returns:
        ``[B, S, N]``, clamped at 0 (the expanded form can go slightly negative in float32).
    """
    if a.dim() != 3 or b.dim() != 3 or a.shape[-1] != b.shape[-1]:
        raise ValueError(
            f"square_distance expects [B,S,D] and [B,N,D], got {tuple(a.shape)} and {tuple(b.shape)}"
        )
    # The expanded form |a|^2 - 2ab + |b|^2 is one matmul: far less memory than (a[:,:,None]-b[:,None]).
    d = (a * a).sum(-1, keepdim=True) - 2.0 * torch.bmm(a, b.transpose(1, 2)) + (b * b).sum(-1)[:, None, :]
    return d.clamp_min(0.0)


def gather_points(points: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Select points (or any channels-last rows) by index.

    Args:
        points: ``[B, N, D]``.
        index: ``[B, ...]`` int64 indices into ``N``.

    Returns:
        ``[B, ..., D]``.
    """
    b, _, d = points.shape
    flat = index.reshape(b, -1)
    out = torch.gather(points, 1, flat[:, :, None].expand(b, flat.shape[1], d))
    return out.reshape(*index.shape, d)


def gather_features(features: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Select channels-first features by index.

    Args:
        features: ``[B, C, N]``.
        index: ``[B, ...]`` int64 indices into ``N``.

    Returns:
        ``[B, C, ...]``.
    """
    b, c, _ = features.shape
    flat = index.reshape(b, 1, -1)
    out = torch.gather(features, 2, flat.expand(b, c, flat.shape[2]))
    return out.reshape(b, c, *index.shape[1:])


def knn(query: torch.Tensor, points: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest ``points`` of each query point, nearest first.

    Uses ``topk`` rather than a full sort: a ``[B, S, N]`` sort is hundreds of MB at 16k points and
    exports to a much larger ONNX graph.

    Args:
        query: ``[B, S, 3]``.
        points: ``[B, N, 3]`` with ``N >= k``.
        k: neighbours per query.

    Returns:
        ``(sq_dist [B, S, k], index [B, S, k])``.
    """
    d = square_distance(query, points)
    dist, idx = torch.topk(d, k, dim=-1, largest=False, sorted=True)
    return dist, idx


def _fps_body(points: torch.Tensor):
    b = points.shape[0]

    def body(i: torch.Tensor, index: torch.Tensor, min_dist: torch.Tensor, farthest: torch.Tensor):
        # Loop outputs must not alias inputs for the ONNX Loop conversion: every output is a new tensor.
        index = index.scatter(1, i.reshape(1, 1).expand(b, 1), farthest[:, None])
        centre = torch.gather(points, 1, farthest[:, None, None].expand(b, 1, 3))
        d = ((points - centre) ** 2).sum(-1)
        min_dist = torch.minimum(min_dist, d)
        farthest = torch.argmax(min_dist, dim=1)
        return i + 1, index, min_dist, farthest

    return body


def farthest_point_sample(points: torch.Tensor, n: int) -> torch.Tensor:
    """Farthest point sampling, starting from point 0 of each cloud.

    In eager mode this is a Python loop (fast, no tracing); under ``torch.export``/``torch.compile`` it
    is a ``torch._higher_order_ops.while_loop`` so that the exported graph holds one loop instead of
    ``n`` unrolled copies. Both run the same body, so they give identical indices.

    Args:
        points: ``[B, N, 3]``.
        n: number of points to pick, ``1 <= n <= N``.

    Returns:
        ``[B, n]`` int64, distinct indices.
    """
    if points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f"farthest_point_sample expects points [B,N,3], got {tuple(points.shape)}")
    if not 1 <= n <= points.shape[1]:
        raise ValueError(f"farthest_point_sample: n={n} must be in 1..N={points.shape[1]}")
    points = points.detach()
    b, num, _ = points.shape
    state = (
        torch.zeros((), dtype=torch.int64, device=points.device),
        torch.zeros(b, n, dtype=torch.int64, device=points.device),
        torch.full((b, num), float("inf"), dtype=points.dtype, device=points.device),
        torch.zeros(b, dtype=torch.int64, device=points.device),
    )
    body = _fps_body(points)
    if torch.compiler.is_exporting() or torch.compiler.is_compiling():
        return while_loop(lambda i, *_: i < n, body, state)[1]
    for _ in range(n):
        state = body(*state)
    return state[1]
