"""Per-point prediction heads of the pose-regression network (paper §3.2, Fig. 2).

From the backbone feature ``F_e [B, N_e, K]``:

- semantic segmentation: MLP to ``C + 1`` logits (class 0 = background);
- ``F_se = [F_e, softmax(logits)]`` (the paper concatenates the semantic prediction to the feature);
- centre: MLP on ``F_se`` to an offset, ``centre = point + offset`` (translation invariance);
- rotation: MLP on ``F_se`` to Euler angles (``R = Rx @ Ry @ Rz``, the paper's baseline) or to the
  continuous 6-D representation, converted to ``[B, K, 3, 3]``;
- visibility: MLP on ``F_e`` to a sigmoid in ``[0, 1]``.

Each MLP is 1x1 ``Conv1d`` layers of the ``hidden`` widths with batch-norm and ReLU, then a plain 1x1
convolution to the output size.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from slprnet.network.ops import shared_mlp_layers
from slprnet.network.rotations import euler_to_matrix, rotation_6d_to_matrix

ROTATIONS = ("euler", "6d")


def _mlp(in_ch: int, hidden: Sequence[int], out_ch: int) -> nn.Sequential:
    last = hidden[-1] if hidden else in_ch
    return nn.Sequential(*shared_mlp_layers(in_ch, hidden), nn.Conv1d(last, out_ch, 1))


class PoseHeads(nn.Module):
    """Segmentation, centre, rotation and visibility heads.

    Args:
        feature_dim: ``N_e``.
        num_classes: ``C`` object classes (the logits have ``C + 1`` channels).
        hidden: hidden widths of every head MLP.
        rotation: ``'euler'`` or ``'6d'``.
    """

    def __init__(
        self, feature_dim: int, num_classes: int, hidden: Sequence[int] = (128,), rotation: str = "euler"
    ):
        super().__init__()
        if rotation not in ROTATIONS:
            raise ValueError(f"PoseHeads: rotation must be one of {ROTATIONS}, got {rotation!r}")
        if num_classes < 1:
            raise ValueError(f"PoseHeads: need at least one object class, got {num_classes}")
        self.rotation_kind = rotation
        self.seg = _mlp(feature_dim, hidden, num_classes + 1)
        se = feature_dim + num_classes + 1
        self.center = _mlp(se, hidden, 3)
        self.rotation = _mlp(se, hidden, 3 if rotation == "euler" else 6)
        self.visibility = _mlp(feature_dim, hidden, 1)
        with torch.no_grad():
            # Offsets start at zero (centre = point) and the 6-D output near the identity.
            last = self.center[-1]
            assert isinstance(last, nn.Conv1d) and last.bias is not None
            last.weight.mul_(0.01)
            last.bias.zero_()
            if rotation == "6d":
                rot = self.rotation[-1]
                assert isinstance(rot, nn.Conv1d) and rot.bias is not None
                rot.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]))

    def forward(self, features: torch.Tensor, points: torch.Tensor) -> dict[str, torch.Tensor]:
        """Predict per-point outputs.

        Args:
            features: ``[B, N_e, K]``.
            points: ``[B, K, 3]`` the sampled points the features belong to.

        Returns:
            ``class_logits [B, K, C+1]``, ``center [B, K, 3]``, ``rotation [B, K, 3, 3]``,
            ``rotation_params [B, K, 3 or 6]``, ``visibility [B, K]``.
        """
        logits = self.seg(features)  # [B, C+1, K]
        f_se = torch.cat((features, torch.softmax(logits, dim=1)), dim=1)
        offset = self.center(f_se).transpose(1, 2)
        params = self.rotation(f_se).transpose(1, 2)
        if self.rotation_kind == "euler":
            rot = euler_to_matrix(params)
        else:
            rot = rotation_6d_to_matrix(params)
        vis = torch.sigmoid(self.visibility(features))[:, 0]
        return {
            "class_logits": logits.transpose(1, 2),
            "center": points + offset,
            "rotation": rot,
            "rotation_params": params,
            "visibility": vis,
        }
