"""The segment stage's network: the scene points around an instance's centre in, a mask over them out.

Inputs are those of :mod:`slprnet.pipeline.segment_stage` (a ball centred on the instance centre and
divided by the class's diameter, camera axes). A PointNet segmentation network: a per-point MLP, its
max-pooled feature (the ball's context: which parts are there) with the view direction and the class
(one-hot) joined back to every point, then a per-point MLP to one logit per point. The points are centred
on the instance's centre, so "the part nearest the centre" is a position the per-point MLP sees.

With ``edge_k`` the first MLP is an edge convolution (DGCNN's EdgeConv): each point's feature is the max
over its ``edge_k`` nearest ball points of an MLP of (its position, the neighbour's offset), so it sees
the local surface (a crease, a gap between two parts) that independent point features cannot.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from slprnet.network.ops import gather_points, knn, shared_mlp_layers


class BallSegmentNet(nn.Module):
    """Per-point instance mask of a ball, conditioned on the instance's class.

    Args:
        num_classes: C object classes (class indices 1..C at the input).
        local: widths of the first per-point MLP.
        context: widths of a second per-point MLP before the pool (the pooled feature's source).
        head: widths of the per-point MLP from the point and pooled features to the logit.
        edge_k: neighbours of the first layer's edge convolution (0: a per-point MLP).
    """

    def __init__(
        self,
        num_classes: int,
        local: Sequence[int] = (64, 128),
        context: Sequence[int] = (256,),
        head: Sequence[int] = (256, 128),
        edge_k: int = 0,
    ) -> None:
        super().__init__()
        if num_classes < 1 or edge_k < 0:
            raise ValueError(f"need num_classes >= 1 and edge_k >= 0, got {num_classes}, {edge_k}")
        self.num_classes = num_classes
        self.edge_k = edge_k
        if edge_k:
            layers: list[nn.Module] = []
            width = 6
            for w in local:
                layers += [nn.Conv2d(width, w, 1, bias=False), nn.BatchNorm2d(w), nn.ReLU(inplace=True)]
                width = w
            self.local = nn.Sequential(*layers)
        else:
            self.local = nn.Sequential(*shared_mlp_layers(3, local))
        self.context = nn.Sequential(*shared_mlp_layers(local[-1], context))
        width = local[-1] + context[-1] + 3 + num_classes
        self.head = nn.Sequential(*shared_mlp_layers(width, head), nn.Conv1d(head[-1], 1, 1))

    def forward(self, points: torch.Tensor, view: torch.Tensor, classes: torch.Tensor) -> torch.Tensor:
        """Mask logits.

        Args:
            points: ``[M, P, 3]`` balls.
            view: ``[M, 3]`` unit view directions.
            classes: ``[M]`` int64 class indices 1..C.

        Returns:
            ``[M, P]`` logits (positive: the point is the instance's).
        """
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be [M, P, 3], got {tuple(points.shape)}")
        if self.edge_k:
            _, idx = knn(points, points, self.edge_k)  # [M, P, k]
            offsets = gather_points(points, idx) - points[:, :, None]  # [M, P, k, 3]
            edges = torch.cat((points[:, :, None].expand_as(offsets), offsets), dim=3)
            x = self.local(edges.permute(0, 3, 1, 2)).amax(dim=3)  # [M, L, P]
        else:
            x = self.local(points.transpose(1, 2))  # [M, L, P]
        g = self.context(x).amax(dim=2)  # [M, S]
        one_hot = torch.nn.functional.one_hot(classes - 1, self.num_classes).to(points.dtype)
        cond = torch.cat((g, view, one_hot), dim=1).unsqueeze(2).expand(-1, -1, x.shape[2])
        return self.head(torch.cat((x, cond), dim=1)).squeeze(1)
