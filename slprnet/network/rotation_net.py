"""The rotation stage's network: one instance's crop in, logits over a rotation grid out.

Inputs and the grid are those of :mod:`slprnet.pipeline.rotation_stage` (crops centred on the segment's
centroid and divided by the class's diameter, camera axes). The network is a two-level PointNet: a
per-point MLP, its max-pooled feature concatenated back to every point, a second per-point MLP, a max
pool, then the view direction and the class (one-hot) join the shape feature in an MLP to ``G`` logits.
The second level lets each point's feature see the whole crop (where on the part it lies), which a single
max pool of independent point features cannot.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from slprnet.network.ops import shared_mlp_layers


class CropRotationNet(nn.Module):
    """Rotation-grid classifier of one instance's crop, conditioned on its class.

    Args:
        num_classes: C object classes (class indices 1..C at the input).
        grid_size: G, the number of grid rotations (logits).
        local: widths of the first per-point MLP.
        shape: widths of the second per-point MLP (after the pooled feature joins).
        hidden: widths of the MLP from the pooled feature (plus view and class) to the logits.
    """

    def __init__(
        self,
        num_classes: int,
        grid_size: int,
        local: Sequence[int] = (64, 128),
        shape: Sequence[int] = (128, 256),
        hidden: Sequence[int] = (512, 512),
    ) -> None:
        super().__init__()
        if num_classes < 1 or grid_size < 2:
            raise ValueError(f"need num_classes >= 1 and grid_size >= 2, got {num_classes}, {grid_size}")
        self.num_classes = num_classes
        self.grid_size = grid_size
        self.local = nn.Sequential(*shared_mlp_layers(3, local))
        self.shape = nn.Sequential(*shared_mlp_layers(2 * local[-1], shape))
        layers: list[nn.Module] = []
        width = shape[-1] + 3 + num_classes
        for w in hidden:
            layers += [nn.Linear(width, w, bias=False), nn.BatchNorm1d(w), nn.ReLU(inplace=True)]
            width = w
        layers.append(nn.Linear(width, grid_size))
        self.head = nn.Sequential(*layers)

    def forward(self, points: torch.Tensor, view: torch.Tensor, classes: torch.Tensor) -> torch.Tensor:
        """Logits over the grid.

        Args:
            points: ``[M, P, 3]`` crops.
            view: ``[M, 3]`` unit view directions.
            classes: ``[M]`` int64 class indices 1..C.

        Returns:
            ``[M, G]`` logits.
        """
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be [M, P, 3], got {tuple(points.shape)}")
        x = self.local(points.transpose(1, 2))  # [M, L, P]
        pooled = x.amax(dim=2, keepdim=True).expand_as(x)
        g = self.shape(torch.cat((x, pooled), dim=1)).amax(dim=2)  # [M, S]
        one_hot = torch.nn.functional.one_hot(classes - 1, self.num_classes).to(points.dtype)
        return self.head(torch.cat((g, view, one_hot), dim=1))
