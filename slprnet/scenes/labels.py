"""Per-point labels of a scene cloud: back-projection, resampling to N points, class, instance, visibility.

Conventions: class ``0`` is the background (bin floor and walls), ``1..C`` the dataset's object classes in
the order of its object list; instance ``-1`` is the background, ``0..M-1`` the scene's instances.

Visibility is the paper's Eq. 7, ``V_i = N_i / N_max``: ``N_i`` is the number of points of the cloud that
belong to point ``i``'s instance and ``N_max`` the largest such count in the scene; background points get
``0``. Counts are taken on the resampled cloud the network sees.

Resampling: ``N`` of the ``P`` valid pixels are drawn uniformly *without* replacement when ``P >= N``;
only a scene with fewer valid pixels than ``N`` draws with replacement (the shard records which).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from slprnet.geometry.camera import CameraIntrinsics, backproject

__all__ = ["LabelledCloud", "label_cloud", "visibility_from_instances"]


@dataclasses.dataclass
class LabelledCloud:
    """A resampled, labelled scene cloud.

    Attributes:
        points: ``(N, 3)`` float32 camera frame.
        class_id: ``(N,)`` int16.
        instance_id: ``(N,)`` int32.
        visibility: ``(N,)`` float32.
        pixel_index: ``(N,)`` int32 flat pixel ``v * W + u`` each point came from.
        instance_points: ``(M,)`` int32 number of points per instance.
        n_valid_pixels: valid depth pixels before resampling.
        with_replacement: whether resampling had to draw with replacement.
    """

    points: npt.NDArray[np.float32]
    class_id: npt.NDArray[np.int16]
    instance_id: npt.NDArray[np.int32]
    visibility: npt.NDArray[np.float32]
    pixel_index: npt.NDArray[np.int32]
    instance_points: npt.NDArray[np.int32]
    n_valid_pixels: int
    with_replacement: bool


def visibility_from_instances(instance_id: npt.ArrayLike, n_instances: int) -> npt.NDArray[np.float32]:
    """Eq. 7 visibility of every point from its instance id.

    Args:
        instance_id: ``(N,)`` int, ``-1`` = background.
        n_instances: ``M``; ids must be in ``[-1, M)``.

    Returns:
        ``(N,)`` float32 ``N_i / N_max``, ``0`` for background points.
    """
    ids = np.asarray(instance_id, dtype=np.int64)
    if ids.ndim != 1:
        raise ValueError(f"instance_id must have shape (N,), got {ids.shape}")
    if ids.size and (ids.min() < -1 or ids.max() >= n_instances):
        raise ValueError(f"instance_id must lie in [-1, {n_instances}), got [{ids.min()}, {ids.max()}]")
    obj = ids >= 0
    counts = np.bincount(ids[obj], minlength=n_instances)
    vis = np.zeros(ids.shape, dtype=np.float32)
    if counts.size and counts.max() > 0:
        vis[obj] = (counts[ids[obj]] / counts.max()).astype(np.float32)
    return vis


def label_cloud(
    depth_m: npt.ArrayLike,
    instance_image: npt.ArrayLike,
    instance_class: npt.ArrayLike,
    intrinsics: CameraIntrinsics,
    n_points: int,
    rng: np.random.Generator,
) -> LabelledCloud:
    """Back-project a depth image, resample it to ``n_points`` and label every point.

    Args:
        depth_m: ``(H, W)`` depth in metres, ``0`` = no data.
        instance_image: ``(H, W)`` int instance seen by each pixel, negative = background (``-1`` the bin,
            ``-2 - j`` distractor ``j``).
        instance_class: ``(M,)`` class ``1..C`` of each instance.
        intrinsics: the camera.
        n_points: ``N``, the size of the output cloud.
        rng: source of the resampling.

    Returns:
        The :class:`LabelledCloud`.

    Raises:
        ValueError: the depth image has no valid pixel, or shapes disagree.
    """
    if n_points <= 0:
        raise ValueError(f"n_points must be positive, got {n_points}")
    inst_img = np.asarray(instance_image)
    if inst_img.shape != (intrinsics.height, intrinsics.width):
        raise ValueError(
            f"instance_image has shape {inst_img.shape}, camera is {intrinsics.height}x{intrinsics.width}"
        )
    cls = np.asarray(instance_class, dtype=np.int64).reshape(-1)
    points, pixel_index = backproject(depth_m, intrinsics)
    n_valid = len(pixel_index)
    if n_valid == 0:
        raise ValueError("the depth image has no valid pixel: nothing to sample")
    replace = n_valid < n_points
    pick = rng.choice(n_valid, size=n_points, replace=replace)
    # Distractors (-2 - j) are background to the network, like the bin.
    inst = np.maximum(inst_img.reshape(-1)[pixel_index[pick]].astype(np.int64), -1)
    if inst.size and inst.max() >= len(cls):
        raise ValueError(
            f"instance_image refers to instance {inst.max()} but only {len(cls)} classes are given"
        )
    class_id = np.where(inst >= 0, cls[np.maximum(inst, 0)], 0)
    counts = np.bincount(inst[inst >= 0], minlength=len(cls))
    return LabelledCloud(
        points=points[pick].astype(np.float32),
        class_id=class_id.astype(np.int16),
        instance_id=inst.astype(np.int32),
        visibility=visibility_from_instances(inst, len(cls)),
        pixel_index=pixel_index[pick].astype(np.int32),
        instance_points=counts.astype(np.int32),
        n_valid_pixels=n_valid,
        with_replacement=replace,
    )
