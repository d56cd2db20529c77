"""SLPRNet: sampler -> matching -> PointNet++ -> heads, as one ``nn.Module``.

``forward(points [B, N, 3])`` returns the model outputs of docs/ARCHITECTURE.md:
``sample_index [B, K] int64``, ``class_logits [B, K, C+1]``, ``center [B, K, 3]`` (absolute, camera
frame), ``rotation [B, K, 3, 3]``, ``visibility [B, K]``. In training mode it adds what the losses need:
``label_index [B, K]`` (the input point whose labels each sampled point takes), ``pose_points [B, K, 3]``
(what the pose network saw), ``rotation_params`` and, for the learned sampler, ``generated [B, K, 3]``,
``nearest_input [B, K]`` and ``nearest_generated [B, N]`` (nearest pairs, for the sampler losses).

What the pose network sees in training with the learned sampler (``pose_input``):

- ``'straight_through'`` (default): the matched real points in the forward pass, with the gradient
  passed to the generated points (``matched + (G - G.detach())``). The pose network trains on exactly
  what it sees at inference (real points, exact labels), and ``φ L_pr`` still reaches the sampler.
- ``'generated'``: the generated points themselves, labelled by their nearest real point (S-NET's
  training trick): the task gradient is exact but the pose network trains on off-surface points it
  never sees at inference.
- ``'matched'``: the matched real points, no task gradient to the sampler (it learns ``L_sl`` only).

In eval mode (and in the exported graph) the pose network always sees the matched real points.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import torch
from torch import nn

from slprnet.network.heads import ROTATIONS, PoseHeads
from slprnet.network.matching import match_from_distance
from slprnet.network.ops import gather_points, square_distance
from slprnet.network.pointnet2 import PointNet2, PointNet2Config
from slprnet.network.sampler import (
    SAMPLERS,
    LearnedSampler,
    fps_sample,
    geometric_sample,
    random_sample,
)

POSE_INPUTS = ("straight_through", "generated", "matched")


@dataclass(frozen=True)
class SLPRNetConfig:
    """Architecture of SLPRNet. Every field is a hyper-parameter saved in the training config.

    Attributes:
        num_points: ``N``, the input size the model is trained and exported for.
        num_samples: ``K`` (``k`` of the paper), the points the pose network sees.
        sampler: ``'learned'`` | ``'fps'`` | ``'random'`` | ``'gs'``.
        rotation: ``'euler'`` (``R = Rx @ Ry @ Rz``) | ``'6d'``.
        pose_input: see the module docstring.
        task_grad_scale: scale of the pose-network gradient passed to the generated points.
        sampler_encoder: 1x1 conv widths of the sampler (Table 1 ends at 1024).
        sampler_decoder: FC widths of the sampler before the ``K x 3`` layer.
        match_candidates: nearest candidates per generated point in the matching.
        match_rounds: claim rounds of the matching.
        pointnet2: backbone levels and widths (``N_e`` = its last FP width).
        head_hidden: hidden widths of each head MLP.
    """

    num_points: int = 4096
    num_samples: int = 1024
    sampler: str = "learned"
    rotation: str = "euler"
    pose_input: str = "straight_through"
    task_grad_scale: float = 1.0
    sampler_encoder: tuple[int, ...] = (64, 128, 128, 1024)
    sampler_decoder: tuple[int, ...] = (256, 256)
    match_candidates: int = 8
    match_rounds: int = 4
    pointnet2: PointNet2Config = field(default_factory=PointNet2Config)
    head_hidden: tuple[int, ...] = (128,)

    def __post_init__(self) -> None:
        if self.sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {self.sampler!r}")
        if self.rotation not in ROTATIONS:
            raise ValueError(f"rotation must be one of {ROTATIONS}, got {self.rotation!r}")
        if self.pose_input not in POSE_INPUTS:
            raise ValueError(f"pose_input must be one of {POSE_INPUTS}, got {self.pose_input!r}")
        if not 1 <= self.num_samples <= self.num_points:
            raise ValueError(
                f"need 1 <= num_samples <= num_points, got {self.num_samples}, {self.num_points}"
            )
        if self.pointnet2.sa[0].npoint > self.num_samples:
            raise ValueError(
                f"the first PointNet++ level takes {self.pointnet2.sa[0].npoint} centroids from "
                f"num_samples={self.num_samples} points: it must not take more"
            )
        if self.match_candidates < 1 or self.match_rounds < 0:
            raise ValueError("match_candidates must be >= 1 and match_rounds >= 0")

    def to_dict(self) -> dict:
        """JSON-able dict (tuples as lists)."""
        d = asdict(self)
        d["pointnet2"] = self.pointnet2.to_dict()
        for k in ("sampler_encoder", "sampler_decoder", "head_hidden"):
            d[k] = list(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SLPRNetConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error (a typo must not be silently ignored)."""
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"SLPRNetConfig: unknown keys {sorted(unknown)}")
        kwargs = dict(d)
        if "pointnet2" in kwargs:
            kwargs["pointnet2"] = PointNet2Config.from_dict(kwargs["pointnet2"])
        for k in ("sampler_encoder", "sampler_decoder", "head_hidden"):
            if k in kwargs:
                kwargs[k] = tuple(int(w) for w in kwargs[k])
        return cls(**kwargs)


class SLPRNet(nn.Module):
    """The whole network.

    Args:
        config: architecture.
        num_classes: ``C`` object classes (logits have ``C + 1`` channels, 0 = background).
    """

    def __init__(self, config: SLPRNetConfig, num_classes: int) -> None:
        super().__init__()
        self.config = config
        self.num_classes = int(num_classes)
        self.sampler: LearnedSampler | None = None
        if config.sampler == "learned":
            self.sampler = LearnedSampler(config.num_samples, config.sampler_encoder, config.sampler_decoder)
        self.backbone = PointNet2(config.pointnet2)
        self.heads = PoseHeads(self.backbone.feature_dim, num_classes, config.head_hidden, config.rotation)
        self.sampler_frozen = False

    def freeze_sampler(self) -> None:
        """Fix the learned sampler: no gradients, its batch-norm statistics kept (it stays in eval mode),
        and its forward pass run without autograd, so a training step costs about what one behind random
        sampling does while the pose network learns on the learned sampler's points.

        Raises:
            ValueError: the model has no learned sampler.
        """
        if self.sampler is None:
            raise ValueError(
                f"freeze_sampler needs the learned sampler, this model samples {self.config.sampler!r}"
            )
        self.sampler.requires_grad_(False)
        self.sampler.eval()
        self.sampler_frozen = True

    def train(self, mode: bool = True) -> SLPRNet:
        super().train(mode)
        if self.sampler_frozen and self.sampler is not None:
            self.sampler.eval()
        return self

    def forward(self, points: torch.Tensor, return_aux: bool = False) -> dict[str, torch.Tensor]:
        """Run the network.

        Args:
            points: ``[B, N, 3]`` float32, camera frame, ``N >= num_samples``.
            return_aux: also return the loss inputs in eval mode (validation losses); always on in
                training mode.

        Returns:
            The model outputs (see the module docstring); more keys in training mode or with ``return_aux``.
        """
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f"SLPRNet expects points [B,N,3], got {tuple(points.shape)}")
        k = self.config.num_samples
        extra: dict[str, torch.Tensor] = {}
        if self.sampler is not None:
            with torch.set_grad_enabled(torch.is_grad_enabled() and not self.sampler_frozen):
                generated = self.sampler(points)
            dist = square_distance(generated.detach(), points)
            index, nearest = match_from_distance(dist, self.config.match_candidates, self.config.match_rounds)
            matched = gather_points(points, index)
            pose_points, label_index = matched, index
            # A frozen sampler's losses are constants: their nearest pairs (an argmin over N x K
            # distances) would cost a quarter of the step and teach nothing. Validation still reports them.
            if return_aux or (self.training and not self.sampler_frozen):
                extra["generated"] = generated
                extra["nearest_input"] = nearest
                extra["nearest_generated"] = dist.argmin(dim=1)
            if self.training:
                mode = self.config.pose_input
                if mode == "straight_through":
                    pose_points = matched + self.config.task_grad_scale * (generated - generated.detach())
                elif mode == "generated":
                    pose_points, label_index = generated, nearest
        else:
            if self.config.sampler == "fps":
                index = fps_sample(points, k)
            elif self.config.sampler == "gs":
                index = geometric_sample(points, k)
            else:
                index = random_sample(points, k)
            pose_points = gather_points(points, index)
            label_index = index
        features = self.backbone(pose_points)
        # The centre residual (centre = point + offset) passes no gradient to the points: through it
        # L_tr would pull each sampled point towards its object's centre, which is not what choosing a
        # better point means. The task gradient reaches the points through the backbone only.
        heads = self.heads(features, pose_points.detach())
        out = {
            "sample_index": index,
            "class_logits": heads["class_logits"],
            "center": heads["center"],
            "rotation": heads["rotation"],
            "visibility": heads["visibility"],
        }
        if self.training or return_aux:
            out.update(extra)
            out["label_index"] = label_index
            out["pose_points"] = pose_points
            out["rotation_params"] = heads["rotation_params"]
        return out
