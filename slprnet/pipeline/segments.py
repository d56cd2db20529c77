"""Each detected instance's segment of the scene: the points the rotation stage sees.

Two sources, one per stage of the model: the first stage's cluster (every scene point takes the instance of
its nearest sampled point, :func:`~slprnet.pipeline.rotation_stage.instance_segments`, optionally grown by
the class's unclaimed samples in reach, :func:`~slprnet.pipeline.rotation_stage.grow_members`), and the
segment stage's learned mask around the instance's centre (:mod:`~slprnet.pipeline.segment_stage`), which
replaces the cluster's where it marks enough points. The first stage's centre can lie a quarter of a part's
diameter off, so a ball around it misses the far end of a part; with ``segment_passes`` above one the ball
is cut again around the centre the previous mask implies (its centroid moved along the view by the depth of
the part's centre behind its visible side,
:meth:`~slprnet.pipeline.model_surface.ModelSurface.typical_centre_depth`). The pipeline asks for the
clusters' segments of the whole frame and the learned ones a wave of searched parts at a time
(:mod:`~slprnet.pipeline.search`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from slprnet.pipeline.config import PostprocessConfig
from slprnet.pipeline.model_info import ModelClasses
from slprnet.pipeline.refine import SceneCloud
from slprnet.pipeline.rotation_stage import grow_members, instance_segments
from slprnet.pipeline.segment_stage import SegmentStage
from slprnet.pipeline.types import Instance

# A ball whose centre the last mask moves by less than this (x diameter) is not cut again: the next ball
# would hold nearly the same points, and a pick request pays for each pass.
_SETTLED = 0.02


class Segmenter:
    """The segments of a model's instances.

    Args:
        model: the model's classes (their surfaces give the parts' radii).
        config: ``grow_segments``, ``segment_margin_factor`` and ``segment_passes``.
        segment_stage: the learned masks, or None (the clusters' segments only).
    """

    def __init__(
        self,
        model: ModelClasses,
        config: PostprocessConfig,
        segment_stage: SegmentStage | None = None,
    ) -> None:
        self.model = model
        self.config = config
        self.segment_stage = segment_stage
        self._radii: dict[str, float] = {}

    def radius_m(self, name: str) -> float:
        """How far a point of a ``name`` part lies from its origin (its centre); read once per class."""
        radius = self._radii.get(name)
        if radius is None:
            radius = float(np.linalg.norm(self.model.surface(name).points, axis=1).max())
            self._radii[name] = radius
        return radius

    def centre_depth_m(self, name: str) -> float:
        """How far a ``name`` part's centre lies behind the centroid of its visible side, averaged over
        poses (:meth:`~slprnet.pipeline.model_surface.ModelSurface.typical_centre_depth`)."""
        return self.model.surface(name).typical_centre_depth()

    def clusters(
        self,
        cloud: SceneCloud,
        votes: Mapping[str, np.ndarray],
        voters: np.ndarray,
        instances: Sequence[Instance],
    ) -> list[np.ndarray]:
        """Each instance's ``(M_i, 3)`` segment from its cluster's votes (grown: ``config.grow_segments``).

        Args:
            cloud: the full-resolution scene.
            votes: the first stage's merged outputs (``sample_index (S,)``, ``class_logits (S, C+1)``).
            voters: ``(V, 3)`` the clouds the network saw, stacked (what ``sample_index`` indexes).
            instances: the clustered instances (``members``: their rows of the votes).
        """
        samples = voters[np.asarray(votes["sample_index"], dtype=np.int64)]
        members = [inst.members if inst.members is not None else np.zeros(0, np.int64) for inst in instances]
        if self.config.grow_segments:
            margin = self.config.segment_margin_factor
            members = grow_members(
                samples,
                np.argmax(votes["class_logits"], axis=1),
                members,
                [inst.class_index for inst in instances],
                np.stack([inst.t for inst in instances]),
                [
                    self.radius_m(inst.class_name) + margin * self.model.spec(inst.class_index).diameter_m
                    for inst in instances
                ],
            )
        return instance_segments(cloud.points, samples, members)

    def learned(self, cloud: SceneCloud, instances: Sequence[Instance]) -> list[Instance]:
        """The instances with the segment stage's masks as their segments (an instance the stage marks
        too few points of keeps its own; all keep theirs without a segment stage). The instances' centres
        are unchanged: the balls' centres of later passes serve the masks only."""
        if self.segment_stage is None or not instances:
            return list(instances)
        centres = np.stack([inst.t for inst in instances]).astype(np.float64)
        classes = [inst.class_index for inst in instances]
        diameters = [self.model.spec(c).diameter_m for c in classes]
        radii = [self.radius_m(inst.class_name) for inst in instances]
        masks: list[np.ndarray | None] = [None] * len(instances)
        moving = list(range(len(instances)))
        for _ in range(self.config.segment_passes):
            latest = self.segment_stage.segments(
                cloud.points,
                centres[moving],
                [classes[i] for i in moving],
                [diameters[i] for i in moving],
                [radii[i] for i in moving],
                cloud.tree,
            )
            still = []
            for i, mask in zip(moving, latest, strict=True):
                if mask is None:
                    continue  # an empty ball or too few marked points: another ball would not differ
                masks[i] = mask
                seen = mask.mean(axis=0)
                distance = float(np.linalg.norm(seen))
                if distance == 0:
                    continue
                centre = seen + seen / distance * self.centre_depth_m(instances[i].class_name)
                if np.linalg.norm(centre - centres[i]) > _SETTLED * diameters[i]:
                    still.append(i)
                centres[i] = centre
            moving = still
            if not moving:
                break
        return [
            inst if own is None else inst.replace(segment=own)
            for inst, own in zip(instances, masks, strict=True)
        ]
