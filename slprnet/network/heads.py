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


def remap_class_channels(
    state: dict[str, torch.Tensor], old_names: Sequence[str], new_names: Sequence[str], prefix: str = "heads."
) -> tuple[dict[str, torch.Tensor], list[str]]:
    """A trained network's state for another class list: fine-tuning to new parts from trained weights.

    The class-dependent tensors are the segmentation head's output layer (``C + 1`` rows) and the first
    layer of the centre and rotation heads (``F + C + 1`` input channels, the class probabilities
    appended to the features). Background and every class of ``new_names`` also in ``old_names`` keep their
    trained rows and channels; a new class starts from the mean of the old classes' (a generic "object",
    which the data then tells apart). Every other tensor is returned as it is.

    Args:
        state: a :class:`SLPRNet` ``state_dict`` trained on ``old_names``.
        old_names, new_names: ``C_old`` and ``C_new`` class names in class-index order (1..C).

    Returns:
        ``(state, new)``: the remapped state and the names of the classes that start from the mean.

    Raises:
        ValueError: ``state`` does not hold heads of ``len(old_names)`` classes.
    """
    c_old = len(old_names) + 1
    seg = sorted(
        (k for k in state if k.startswith(f"{prefix}seg.") and k.endswith(".weight") and state[k].ndim == 3),
        key=lambda k: int(k[len(f"{prefix}seg.") :].split(".")[0]),
    )
    if not seg or state[seg[-1]].shape[0] != c_old:
        raise ValueError(
            f"the state's segmentation head does not have {c_old} outputs ({len(old_names)} classes)"
        )
    source = [0] + [old_names.index(n) + 1 if n in old_names else -1 for n in new_names]
    fresh = [n for n in new_names if n not in old_names]

    def pick(rows: torch.Tensor) -> torch.Tensor:
        """``rows`` ``[C_old + 1, ...]`` in the new class order (a new class: the old classes' mean)."""
        mean = rows[1:].mean(dim=0) if c_old > 1 else rows[0]
        return torch.stack([rows[i] if i >= 0 else mean for i in source])

    out = dict(state)
    last = seg[-1]
    out[last] = pick(state[last])
    bias = last[: -len("weight")] + "bias"
    if bias in state:
        out[bias] = pick(state[bias])
    for head in ("center", "rotation"):
        key = f"{prefix}{head}.0.weight"
        if key not in state:
            continue
        weight = state[key]  # [hidden, F + C_old + 1, 1]
        features = weight.shape[1] - c_old
        if features < 0:
            raise ValueError(f"{key} has {weight.shape[1]} input channels, fewer than {c_old} classes")
        classes = pick(weight[:, features:].transpose(0, 1)).transpose(0, 1)
        out[key] = torch.cat([weight[:, :features], classes], dim=1).contiguous()
    return out, fresh
