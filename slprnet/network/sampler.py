"""Point samplers: the learned sample-learning network (paper §3.1, Table 1) and the classical ones.

Learned sampler. Points ``P [B, N, 3]`` are normalised per cloud (centred on their mean, divided by
their RMS distance to it) so the network and its losses do not depend on where the bin sits in the
camera frame or on its metric size. Then:

- encoder: per-point 1x1 convolutions with batch-norm and ReLU, widths ``encoder_widths`` (Table 1:
  four layers ending at 1024), then a max-pool over points to one global feature;
- decoder: fully connected layers (batch-norm, ReLU) of widths ``decoder_widths``, then a linear layer
  to ``k x 3``. The paper decodes with deconvolutions to ``k x 96`` and per-point FC layers; a plain FC
  decoder producing ``k x 3`` is the S-NET design the paper builds on and is cheaper on a CPU;
- the output is mapped back to the camera frame: ``G = decoded * scale + centre``.

The last layer's weights start small and its bias as a fixed random spread of ``k`` points (unit
normal in normalised units), so the generated points start spread out instead of collapsed at the
centre; training replaces that bias by a random subset of a real cloud (:meth:`LearnedSampler.
init_from_points`) so the first samples already follow the cloud's point density.

Widths of the shipped configs: ``default.json`` encoder 64-128-128-1024, decoder 256-256 then
``k x 3`` (1.28 M parameters at k = 1024); ``smoke.json`` encoder 32-64-64-256, decoder 128.

Sampler losses (Eq. 2-5), with distances squared in *normalised* units (divided by the cloud's
``scale²``), averaged over the batch:

- ``L_a = mean_s min_p |s-p|²`` (generated points close to the cloud on average),
- ``L_w = max_s min_p |s-p|²`` (... and in the worst case),
- ``L_s = mean_p min_s |s-p|²`` (generated points spread over the cloud),
- ``L_sl = L_a + γ L_w + (η + σ|S|) L_s`` with ``|S| = k``. ``L_s`` shrinks like ``1/k`` as more
  points cover the cloud; the ``σ|S|`` factor keeps its weight against ``L_a`` independent of ``k``.

Classical samplers: ``'fps'`` (farthest point sampling over the whole input), ``'random'`` (uniform
without replacement via ``topk`` of uniform noise) and ``'gs'``, the paper's geometry sampling (§2):
the angle between a point's normal and its neighbours' normals approximates curvature, a threshold
splits the cloud into geometry and flat regions, and each region is sampled at its own ratio
(:func:`geometric_sample`). These three serve the sampling ablation (paper Table 5); they are not
exported.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from slprnet.network.ops import farthest_point_sample, gather_points, knn, shared_mlp_layers, square_distance

SAMPLERS = ("learned", "fps", "random", "gs")


def normalize_cloud(
    points: torch.Tensor, eps: float = 1e-6
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centre each cloud on its mean and scale it to unit RMS radius.

    Args:
        points: ``[B, N, 3]``.

    Returns:
        ``(normalised [B, N, 3], centre [B, 1, 3], scale [B, 1, 1])`` with
        ``points = normalised * scale + centre``.
    """
    centre = points.mean(dim=1, keepdim=True)
    rel = points - centre
    scale = (rel**2).sum(-1).mean(dim=1).clamp_min(eps * eps).sqrt()[:, None, None]
    return rel / scale, centre, scale


class LearnedSampler(nn.Module):
    """The sample-learning network: ``P [B, N, 3]`` to generated points ``G [B, k, 3]``.

    Args:
        num_samples: ``k``.
        encoder_widths: 1x1 convolution widths (Table 1: ``[64, 128, 128, 1024]``).
        decoder_widths: hidden FC widths before the ``k x 3`` output layer.
        init_seed: seed of the initial spread of the output bias.
    """

    def __init__(
        self,
        num_samples: int,
        encoder_widths: Sequence[int] = (64, 128, 128, 1024),
        decoder_widths: Sequence[int] = (256, 256),
        init_seed: int = 0,
    ) -> None:
        super().__init__()
        if num_samples < 1 or not encoder_widths:
            raise ValueError(
                f"LearnedSampler: need k >= 1 and encoder widths, got {num_samples}, {encoder_widths}"
            )
        self.num_samples = int(num_samples)
        self.encoder = nn.Sequential(*shared_mlp_layers(3, encoder_widths))
        layers: list[nn.Module] = []
        in_f = int(encoder_widths[-1])
        for w in decoder_widths:
            layers += [nn.Linear(in_f, w, bias=False), nn.BatchNorm1d(w), nn.ReLU(inplace=True)]
            in_f = w
        self.decoder = nn.Sequential(*layers)
        self.out = nn.Linear(in_f, 3 * self.num_samples)
        gen = torch.Generator().manual_seed(init_seed)
        with torch.no_grad():
            self.out.weight.mul_(0.1)
            self.out.bias.copy_(torch.randn(3 * self.num_samples, generator=gen))

    @torch.no_grad()
    def init_from_points(self, points: torch.Tensor, generator: torch.Generator | None = None) -> None:
        """Data-dependent start: the output bias becomes ``k`` random points of a real cloud (normalised).

        A random bias spreads the first generated points uniformly over space, while a scene's points
        are dense on the parts and sparse elsewhere; the pose network then sees few object points until
        the sampler has learned. Starting from a random subset of a real cloud matches the density
        from the first step. Call once before training (not on resume).

        Args:
            points: ``[B, N, 3]`` with ``N >= k``; the first cloud is used.
            generator: randomness of the subset.
        """
        if points.dim() != 3 or points.shape[1] < self.num_samples:
            raise ValueError(f"init_from_points needs [B,N>={self.num_samples},3], got {tuple(points.shape)}")
        norm, _, _ = normalize_cloud(points[:1].float())
        pick = torch.randperm(points.shape[1], generator=generator)[: self.num_samples]
        self.out.bias.copy_(norm[0, pick.to(points.device)].reshape(-1))

    @torch.no_grad()
    def resize_from(
        self, weight: torch.Tensor, bias: torch.Tensor, generator: torch.Generator | None = None
    ) -> None:
        """Warm start from a trained sampler's output layer at another ``k`` (the sampling ablation).

        The output layer decodes ``3 k`` numbers, three per generated point, so a sampler trained at
        ``k0`` has one row triple per point it learned to place. To ``k < k0``: the triples of ``k`` of
        those points spread by farthest point sampling over their bias positions (the sampler's mean
        layout); to ``k > k0``: every point repeated, the copies' biases nudged apart (0.01 in normalised
        units) so that matching sends them to distinct input points. The encoder and hidden layers are
        the trained ones, so the new sampler starts where the old one was instead of from scratch.

        Args:
            weight: ``[3 k0, F]`` the trained ``out.weight`` (``F`` this sampler's last hidden width).
            bias: ``[3 k0]`` the trained ``out.bias``.
            generator: randomness of the nudges.
        """
        if weight.dim() != 2 or weight.shape[1] != self.out.in_features or weight.shape[0] % 3:
            raise ValueError(
                f"resize_from needs weight [3 k0, {self.out.in_features}], got {tuple(weight.shape)}"
            )
        k0 = weight.shape[0] // 3
        if bias.shape != (3 * k0,):
            raise ValueError(f"resize_from needs bias [{3 * k0}], got {tuple(bias.shape)}")
        w = weight.reshape(k0, 3, -1).to(self.out.weight)
        b = bias.reshape(k0, 3).to(self.out.bias)
        k = self.num_samples
        if k <= k0:
            pick = farthest_point_sample(b[None], k)[0]
            w, b = w[pick], b[pick]
        else:
            rep = -(-k // k0)
            w = w.repeat(rep, 1, 1)[:k]
            noise = torch.randn(rep * k0, 3, generator=generator).to(b) * 0.01
            noise[:k0] = 0.0  # the first copy of every point stays where it was trained
            b = (b.repeat(rep, 1) + noise)[:k]
        self.out.weight.copy_(w.reshape(3 * k, -1))
        self.out.bias.copy_(b.reshape(3 * k))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """Generate ``k`` points.

        Args:
            points: ``[B, N, 3]``.

        Returns:
            ``[B, k, 3]`` in the frame of ``points``.
        """
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"LearnedSampler expects points [B,N,3], got {tuple(points.shape)}")
        norm, centre, scale = normalize_cloud(points)
        feat = self.encoder(norm.transpose(1, 2)).amax(dim=2)  # [B, C]
        out = self.out(self.decoder(feat)).reshape(points.shape[0], self.num_samples, 3)
        return out * scale + centre


def sampler_losses(
    generated: torch.Tensor,
    points: torch.Tensor,
    gamma: float = 1.0,
    eta: float = 1.0,
    sigma: float = 0.5,
    nearest_input: torch.Tensor | None = None,
    nearest_generated: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Sample-learning losses ``L_a``, ``L_w``, ``L_s`` and ``L_sl`` (Eq. 2-5) in normalised units.

    The nearest pairs are found without autograd and the distances recomputed for those pairs only:
    the same values and (sub)gradients as a min over the ``[B, k, N]`` distance matrix, without that
    matrix's backward pass (which cost more than the rest of a training step).

    Args:
        generated: ``[B, k, 3]``.
        points: ``[B, N, 3]`` the input cloud.
        gamma, eta, sigma: weights of Eq. 2 (Table 2: 1, 1, 0.5).
        nearest_input: optional ``[B, k]`` nearest input point of each generated point (already known
            from the matching); computed when missing.
        nearest_generated: optional ``[B, N]`` nearest generated point of each input point.

    Returns:
        Scalars ``{'L_a', 'L_w', 'L_s', 'L_sl'}``, each averaged over the batch.
    """
    if generated.dim() != 3 or points.dim() != 3 or generated.shape[0] != points.shape[0]:
        raise ValueError(
            f"sampler_losses expects [B,k,3] and [B,N,3], got {tuple(generated.shape)}, {tuple(points.shape)}"
        )
    points = points.detach()
    _, centre, scale = normalize_cloud(points)
    g = (generated - centre) / scale
    p = (points - centre) / scale
    if nearest_input is None or nearest_generated is None:
        with torch.no_grad():
            d = square_distance(g, p)  # [B, k, N]
            nearest_input = d.argmin(dim=2)
            nearest_generated = d.argmin(dim=1)
    g_to_p = ((g - gather_points(p, nearest_input)) ** 2).sum(-1)  # [B, k]
    p_to_g = ((p - gather_points(g, nearest_generated)) ** 2).sum(-1)  # [B, N]
    l_a = g_to_p.mean(dim=1).mean()
    l_w = g_to_p.amax(dim=1).mean()
    l_s = p_to_g.mean(dim=1).mean()
    k = generated.shape[1]
    l_sl = l_a + gamma * l_w + (eta + sigma * k) * l_s
    return {"L_a": l_a, "L_w": l_w, "L_s": l_s, "L_sl": l_sl}


def fps_sample(points: torch.Tensor, k: int) -> torch.Tensor:
    """Farthest point sampling of ``k`` input indices.

    Args:
        points: ``[B, N, 3]``.

    Returns:
        ``[B, k]`` int64.
    """
    return farthest_point_sample(points, k)


def random_sample(points: torch.Tensor, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """``k`` distinct uniformly random input indices (``topk`` of uniform noise; exportable).

    Args:
        points: ``[B, N, 3]``.

    Returns:
        ``[B, k]`` int64.
    """
    noise = torch.rand(points.shape[:2], device=points.device, generator=generator)
    return torch.topk(noise, k, dim=1).indices


def normal_variation(points: torch.Tensor, neighbours: int = 16) -> torch.Tensor:
    """The paper's curvature proxy: mean angle between a point's normal and its neighbours' normals.

    Normals come from the smallest-eigenvalue direction of each point's neighbourhood covariance; their
    sign is irrelevant (the angle uses ``|n_i . n_j|``).

    Args:
        points: ``[B, N, 3]`` with ``N > neighbours``.
        neighbours: neighbourhood size for the normals and the angles.

    Returns:
        ``[B, N]`` angles in radians, in ``[0, pi / 2]``.
    """
    if points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape [B, N, 3], got {tuple(points.shape)}")
    if points.shape[1] <= neighbours:
        raise ValueError(f"need more than {neighbours} points, got shape {tuple(points.shape)}")
    _, idx = knn(points, points, neighbours)  # [B, N, n], the point itself first
    hood = gather_points(points, idx.reshape(points.shape[0], -1)).reshape(*idx.shape, 3)
    centred = hood - hood.mean(dim=2, keepdim=True)
    cov = centred.transpose(2, 3) @ centred  # [B, N, 3, 3]
    normals = torch.linalg.eigh(cov).eigenvectors[..., 0]  # eigenvalues ascend
    around = gather_points(normals, idx.reshape(points.shape[0], -1)).reshape(*idx.shape, 3)
    cos = (around * normals.unsqueeze(2)).sum(dim=-1).abs().clamp(max=1.0)
    return torch.acos(cos[:, :, 1:]).mean(dim=2)


def geometric_sample(
    points: torch.Tensor,
    k: int,
    threshold_deg: float = 25.0,
    geometry_share: float = 0.6,
    neighbours: int = 16,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Geometry sampling (GS): ``k`` distinct indices, a fixed share of them from curved regions.

    Points whose normal variation (:func:`normal_variation`) exceeds ``threshold_deg`` form the geometry
    region; ``geometry_share * k`` indices are drawn uniformly from it (all of it when it is smaller) and
    the rest uniformly from the flat region (topped up from the geometry region when that is too small).

    The paper gives no threshold or ratios. On a hard test bin at N = 4096 (depth noise included; scene 0
    of test_single, read off :func:`normal_variation` once) the variation has median 18 and 66th percentile
    24 degrees, so 25 degrees puts about a third of the points
    (edges, rims, contacts between parts) in the geometry region.

    Args:
        points: ``[B, N, 3]``.
        k: samples per cloud, ``<= N``.
        threshold_deg: curvature threshold.
        geometry_share: share of ``k`` drawn from the geometry region.
        neighbours: neighbourhood of the curvature proxy.
        generator: optional random generator.

    Returns:
        ``[B, k]`` int64.
    """
    if not 0 < k <= points.shape[1]:
        raise ValueError(
            f"k must be in 1..{points.shape[1]} for points of shape {tuple(points.shape)}, got {k}"
        )
    curved = normal_variation(points, neighbours) > torch.deg2rad(torch.tensor(float(threshold_deg)))
    noise = torch.rand(points.shape[:2], device=points.device, generator=generator)
    quota = round(geometry_share * k)
    rows = []
    for b in range(points.shape[0]):
        # The quota from the geometry region at random; the rest from the flat region at random, topped up
        # with unchosen geometry points when the flat region is too small.
        geo = torch.nonzero(curved[b]).flatten()
        geo = geo[torch.argsort(noise[b, geo])][:quota]
        rest_score = noise[b] + (~curved[b]).to(noise.dtype)
        rest_score[geo] = -1.0
        rest = torch.topk(rest_score, k - len(geo)).indices
        rows.append(torch.cat([geo, rest]))
    return torch.stack(rows)
