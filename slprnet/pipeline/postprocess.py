"""From per-point network predictions to object instances (``docs/ARCHITECTURE.md``), torch-free.

Conventions: one batch element at a time; ``K`` sampled points with predictions, ``N`` network input points.
Poses are ``T_camera_object`` (``p_camera = R @ p_object + t``), metres. Class index ``0`` is background.
A symmetry ``g`` acts on the right: poses ``R`` and ``R @ g`` look the same.

Per class, in order:

1. each sampled point's class is the argmax of its logits; background points are dropped, and so are
   points of classes the caller filtered out;
2. points whose predicted visibility is below ``min_visibility`` are dropped, and so are votes whose
   predicted centre lies farther than one diameter from the point itself (geometrically impossible);
3. the predicted centres are clustered with **mean shift** (flat kernel, bandwidth = 0.25 x diameter);
4. each cluster with at least ``min_support`` votes becomes an instance:

   - translation: trimmed mean of the member centres (members within twice the median distance to the
     coordinate-wise median) — as robust as the median to stray votes, as precise as the mean otherwise;
   - rotation: the member closest to all others under the symmetry (the medoid) is the reference, every
     member's ``R`` is canonicalised against it within the symmetry group, members farther than
     ``rotation_outlier_deg`` from it are left out, and the rest are averaged by SVD projection of their
     mean (the chordal L2 mean). For revolution objects only the axis ``R @ a`` is defined: the member axes
     are averaged (sign-aligned to the medoid's when the object has a flip) and the medoid's rotation is
     turned minimally onto that mean axis;
   - score: ``mean predicted visibility x support / max support`` where the maximum runs over every
     cluster of the cloud. The second factor is the measured counterpart of the paper's visibility
     ``N_i / N_max`` (Eq. 7); the product ranks fully visible, well-supported instances first — those a
     robot should pick — and penalises clusters the network calls visible but few points back;

5. non-maximum suppression drops an instance whose centre lies within ``nms_radius_factor`` x diameter of
   a better-scored one (by default across classes too, using the smaller diameter: two parts cannot share a
   centre), then the best ``max_instances`` are kept.

Why mean shift rather than DBSCAN: DBSCAN is much faster but chains neighbouring instances through stray
votes as soon as the votes get noisy (a half-trained network, heavy occlusion), and no single ``eps`` works
across noise levels; mean shift seeks the density modes, is insensitive to the bridges, and its few false
positives are split clusters that NMS removes. It costs about what ICP of a full bin does, so robustness
wins (the measurement on hand-made piles is in ``docs/tuning.md``).
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from slprnet.geometry.pose_distance import canonicalize_rotation
from slprnet.geometry.rotations import geodesic_angle, project_to_rotation
from slprnet.geometry.symmetry import Symmetry
from slprnet.pipeline.config import PostprocessConfig
from slprnet.pipeline.types import Instance

OUTPUT_KEYS = ("sample_index", "class_logits", "center", "rotation", "visibility")

# Bound the medoid search to this many candidates: an O(candidates x members x |G|) evaluation keeps large
# clusters of highly symmetric parts (|G| = 24) in milliseconds, and the medoid of a subset is as good a
# canonicalisation reference as that of the whole cluster.
_MAX_MEDOID_CANDIDATES = 64


@dataclass(frozen=True)
class ClassSpec:
    """What post-processing needs to know about one object class.

    Attributes:
        index: class index 1..C.
        name: class name.
        symmetry: the symmetry the model was trained with.
        diameter_m: diameter of the smallest bounding sphere, metres.
        Lambda: optional (3,) surface covariance eigenvalues (``ObjectSpec.Lambda``); when given, finite
            symmetries are canonicalised with the pose-distance weighting.
    """

    index: int
    name: str
    symmetry: Symmetry
    diameter_m: float
    Lambda: np.ndarray | None = None


def check_outputs(
    outputs: Mapping[str, np.ndarray], n_points: int, num_classes: int
) -> dict[str, np.ndarray]:
    """Validate one batch element's outputs and return them as plain arrays.

    Args:
        outputs: ``sample_index`` (K,), ``class_logits`` (K, C+1), ``center`` (K, 3), ``rotation``
            (K, 3, 3), ``visibility`` (K,) or (K, 1).
        n_points: N, the number of input points (``sample_index`` must lie in ``0..N-1``).
        num_classes: C.

    Returns:
        The same keys: int64 indices, float64 arrays, visibility flattened to (K,).

    Raises:
        ValueError: a missing key or a shape that does not match.
    """
    missing = [key for key in OUTPUT_KEYS if key not in outputs]
    if missing:
        raise ValueError(f"model outputs lack {missing}; got {sorted(outputs)}")
    idx = np.asarray(outputs["sample_index"])
    if idx.ndim != 1:
        raise ValueError(f"sample_index must have shape (K,), got {idx.shape}")
    k = idx.shape[0]
    expected = {
        "class_logits": (k, num_classes + 1),
        "center": (k, 3),
        "rotation": (k, 3, 3),
    }
    out: dict[str, np.ndarray] = {}
    for key, shape in expected.items():
        arr = np.asarray(outputs[key], dtype=np.float64)
        if arr.shape != shape:
            raise ValueError(f"{key} must have shape {shape} (K={k}, C={num_classes}), got {arr.shape}")
        out[key] = arr
    vis = np.asarray(outputs["visibility"], dtype=np.float64)
    if vis.shape == (k, 1):
        vis = vis[:, 0]
    if vis.shape != (k,):
        raise ValueError(f"visibility must have shape ({k},) or ({k}, 1), got {vis.shape}")
    out["visibility"] = vis
    if not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"sample_index must be integer, got {idx.dtype}")
    if k and (idx.min() < 0 or idx.max() >= n_points):
        raise ValueError(f"sample_index must lie in 0..{n_points - 1}, got {idx.min()}..{idx.max()}")
    out["sample_index"] = idx.astype(np.int64)
    return out


def cluster_centres(
    centres: np.ndarray, bandwidth: float, max_iter: int = 300, tol_factor: float = 1e-3
) -> np.ndarray:
    """Mean-shift cluster labels of predicted centres (flat kernel, seeds on a bandwidth grid).

    The algorithm is scikit-learn's ``MeanShift(bin_seeding=True, min_bin_freq=1, cluster_all=False)``:
    one seed per occupied bandwidth cell, each moved to the mean of the votes within ``bandwidth`` until it
    stops, modes closer than ``bandwidth`` to a better-supported one dropped, every vote labelled with its
    nearest mode. Written here, vectorised over all seeds, because scikit-learn runs one Python loop per
    seed with input validation at each step, over twenty times slower for the same labels (``python
    benchmarks/model/pipeline_speed.py`` times both; tests check the agreement).

    Args:
        centres: (M, 3) predicted object centres.
        bandwidth: flat-kernel radius, metres (> 0).
        max_iter: mean-shift iterations at most.
        tol_factor: a seed has converged when it moves less than this times ``bandwidth``.

    Returns:
        (M,) int labels ``0..L-1``, modes ordered by decreasing support; ``-1`` for votes that no mode
        claimed (farther than ``bandwidth`` from every mode).
    """
    x = np.asarray(centres, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"centres must have shape (M, 3), got {x.shape}")
    if not bandwidth > 0:
        raise ValueError(f"bandwidth must be positive, got {bandwidth}")
    if len(x) == 0:
        return np.zeros(0, dtype=np.int64)
    votes = cKDTree(x)
    seeds = np.unique(np.round(x / bandwidth), axis=0) * bandwidth
    for _ in range(int(max_iter)):
        # Pairs (seed, vote) within the bandwidth; the stored distances are not needed (zeros are kept).
        pairs = cKDTree(seeds).sparse_distance_matrix(votes, bandwidth, output_type="coo_matrix")
        member = coo_matrix((np.ones(pairs.nnz), (pairs.row, pairs.col)), shape=(len(seeds), len(x))).tocsr()
        counts = np.asarray(member.sum(axis=1)).ravel()
        alive = counts > 0
        moved = np.where(alive[:, None], (member @ x) / np.maximum(counts, 1)[:, None], seeds)
        shift = np.linalg.norm(moved - seeds, axis=1)
        seeds = moved[alive]
        if len(seeds) == 0:
            return np.full(len(x), -1, dtype=np.int64)
        if np.all(shift[alive] <= tol_factor * bandwidth):
            break
    support = votes.query_ball_point(seeds, bandwidth, return_length=True)
    order = np.argsort(-support, kind="stable")
    modes = seeds[order]
    keep = np.ones(len(modes), dtype=bool)
    mode_tree = cKDTree(modes)
    for i in range(len(modes)):
        if keep[i]:
            near = np.asarray(mode_tree.query_ball_point(modes[i], bandwidth), dtype=np.int64)
            keep[near[near != i]] = False
    modes = modes[keep]
    dist, label = cKDTree(modes).query(x)
    return np.where(dist <= bandwidth, label, -1).astype(np.int64)


def robust_translation(centres: np.ndarray) -> np.ndarray:
    """Trimmed mean of centre votes: the mean of those within twice the median distance to the median.

    Args:
        centres: (M, 3), M >= 1.

    Returns:
        (3,).
    """
    med = np.median(centres, axis=0)
    dist = np.linalg.norm(centres - med, axis=1)
    keep = dist <= 2.0 * np.median(dist) + 1e-12
    return centres[keep].mean(axis=0)


def _symmetric_angles(candidates: np.ndarray, rotations: np.ndarray, group: np.ndarray) -> np.ndarray:
    """(C, M) angle between ``candidates[c]`` and the nearest ``rotations[m] @ g`` over ``g`` in ``group``."""
    # trace((R_m g)^T R_c) for all c, m, g at once; the angle follows from the largest trace.
    rg = rotations[:, None] @ group[None]  # (M, G, 3, 3)
    traces = np.einsum("mgad,cad->cmg", rg, candidates)
    best = traces.max(axis=2)
    return np.arccos(np.clip((best - 1.0) / 2.0, -1.0, 1.0))


def _medoid(distances: np.ndarray, candidates: np.ndarray) -> int:
    """Index (into the members) of the candidate with the smallest summed distance to all members."""
    return int(candidates[int(np.argmin(distances.sum(axis=1)))])


def _candidate_indices(m: int) -> np.ndarray:
    if m <= _MAX_MEDOID_CANDIDATES:
        return np.arange(m)
    return np.linspace(0, m - 1, _MAX_MEDOID_CANDIDATES).round().astype(np.int64)


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) smallest rotation taking unit vector ``a`` onto unit vector ``b``."""
    # With a single vector pair scipy returns the shortest such rotation (half a turn when opposite).
    rot, _ = Rotation.align_vectors(b[None], a[None])
    return rot.as_matrix()


def average_rotation(
    rotations: np.ndarray,
    symmetry: Symmetry,
    outlier_deg: float = 45.0,
    Lambda: np.ndarray | None = None,
) -> np.ndarray:
    """Symmetry-aware average of a cluster's predicted rotations.

    Args:
        rotations: (M, 3, 3) member rotations, M >= 1 (projected onto SO(3) first, so raw network matrices
            are fine).
        symmetry: the object's symmetry.
        outlier_deg: members farther than this from the medoid (under the symmetry) are not averaged.
        Lambda: optional (3,) covariance eigenvalues weighting the canonicalisation of finite groups.

    Returns:
        (3, 3) rotation. For revolution objects only ``R @ symmetry.axis`` is meaningful.
    """
    rots = project_to_rotation(rotations)
    cand = _candidate_indices(len(rots))
    limit = np.deg2rad(outlier_deg)
    if symmetry.kind == "revolution":
        cos = (rots[cand] @ symmetry.axis) @ (rots @ symmetry.axis).T
        if symmetry.flip:
            cos = np.abs(cos)
        ref = _medoid(np.arccos(np.clip(cos, -1.0, 1.0)), cand)
        # With a flip, canonicalisation turns each axis to the medoid's side so that they do not cancel.
        axes = canonicalize_rotation(rots, rots[ref], symmetry) @ symmetry.axis
        ref_axis = rots[ref] @ symmetry.axis
        inliers = np.arccos(np.clip(axes @ ref_axis, -1.0, 1.0)) <= limit
        mean_axis = axes[inliers].sum(axis=0)
        norm = np.linalg.norm(mean_axis)
        mean_axis = ref_axis if norm < 1e-9 else mean_axis / norm
        return _rotation_between(ref_axis, mean_axis) @ rots[ref]
    ref = _medoid(_symmetric_angles(rots[cand], rots, symmetry.group), cand)
    canon = canonicalize_rotation(rots, rots[ref], symmetry, Lambda)
    inliers = geodesic_angle(canon, rots[ref]) <= limit
    return project_to_rotation(canon[inliers].mean(axis=0))


def suppress_duplicates(
    instances: list[Instance], diameters: Mapping[int, float], radius_factor: float, across: bool
) -> list[Instance]:
    """Greedy NMS on centres, ``instances`` sorted by decreasing score; ``diameters`` by class index."""
    kept: list[Instance] = []
    for inst in instances:
        duplicate = False
        for other in kept:
            if other.class_index != inst.class_index and not across:
                continue
            radius = radius_factor * min(diameters[inst.class_index], diameters[other.class_index])
            if np.linalg.norm(inst.t - other.t) < radius:
                duplicate = True
                break
        if not duplicate:
            kept.append(inst)
    return kept


def postprocess(
    outputs: Mapping[str, np.ndarray],
    points: np.ndarray,
    classes: Sequence[ClassSpec],
    config: PostprocessConfig,
    class_filter: Collection[int] | None = None,
    max_instances: int | None = None,
    min_score: float | None = None,
) -> list[Instance]:
    """Instances from one batch element's predictions.

    Args:
        outputs: the model outputs of one batch element (see :func:`check_outputs`).
        points: (N, 3) the network's input points (``sample_index`` indexes them).
        classes: one :class:`ClassSpec` per object class, indices 1..C.
        config: thresholds.
        class_filter: optional class indices to keep; others are ignored.
        max_instances: optional cap (the smaller of it and ``config.max_instances`` applies).
        min_score: optional override of ``config.min_score``.

    Returns:
        Instances sorted by decreasing score, ``refinement`` = "none".
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    specs = {spec.index: spec for spec in classes}
    if sorted(specs) != list(range(1, len(classes) + 1)):
        raise ValueError(f"classes must have indices 1..{len(classes)}, got {sorted(specs)}")
    out = check_outputs(outputs, len(pts), len(classes))
    labels = np.argmax(out["class_logits"], axis=1)
    vis = out["visibility"]
    offsets = np.linalg.norm(out["center"] - pts[out["sample_index"]], axis=1)

    clusters: list[tuple[ClassSpec, np.ndarray]] = []
    for index, spec in specs.items():
        if class_filter is not None and index not in class_filter:
            continue
        mask = (labels == index) & (vis >= config.min_visibility)
        mask &= offsets <= config.max_vote_offset_factor * spec.diameter_m
        members = np.flatnonzero(mask)
        if len(members) < config.min_support:
            continue
        cluster = cluster_centres(out["center"][members], config.bandwidth_factor * spec.diameter_m)
        for label in range(int(cluster.max()) + 1 if len(cluster) else 0):
            chosen = members[cluster == label]
            if len(chosen) >= config.min_support:
                clusters.append((spec, chosen))
    if not clusters:
        return []

    max_support = max(len(chosen) for _, chosen in clusters)
    instances = []
    for spec, chosen in clusters:
        mean_vis = float(np.clip(vis[chosen], 0.0, 1.0).mean())
        instances.append(
            Instance(
                class_name=spec.name,
                class_index=spec.index,
                R=average_rotation(
                    out["rotation"][chosen], spec.symmetry, config.rotation_outlier_deg, spec.Lambda
                ),
                t=robust_translation(out["center"][chosen]),
                score=mean_vis * len(chosen) / max_support,
                visibility=mean_vis,
                support=len(chosen),
                members=chosen,
            )
        )
    instances.sort(key=lambda inst: -inst.score)
    diameters = {index: spec.diameter_m for index, spec in specs.items()}
    instances = suppress_duplicates(instances, diameters, config.nms_radius_factor, config.nms_across_classes)
    return select_instances(instances, config, max_instances, min_score)


def select_instances(
    instances: Sequence[Instance],
    config: PostprocessConfig,
    max_instances: int | None = None,
    min_score: float | None = None,
) -> list[Instance]:
    """The instances scoring at least ``min_score`` (default ``config.min_score``), at most
    ``max_instances`` of them (never more than ``config.max_instances``), in their given order (best
    first). The network path and the pose search both end with it."""
    threshold = config.min_score if min_score is None else min_score
    kept = [inst for inst in instances if inst.score >= threshold]
    cap = config.max_instances if max_instances is None else min(max_instances, config.max_instances)
    return kept[:cap]


def alternative_classes(
    outputs: Mapping[str, np.ndarray],
    instances: Sequence[Instance],
    classes: Sequence[ClassSpec],
    config: PostprocessConfig,
    class_filter: Collection[int] | None = None,
) -> list[tuple[int, ...]]:
    """Other classes each instance may be, by the network's class probabilities near its centre.

    The votes (visible enough, see :func:`postprocess`) whose predicted centre lies within the mean-shift
    bandwidth of the instance's centre are the ones that could have formed it, whatever class they were
    labelled; their softmax probabilities over the object classes (background left out, renormalised) are
    averaged, and every other class reaching ``config.alternative_class_prob`` is returned.

    Args:
        outputs: one cloud's model outputs: ``class_logits (K, C+1)``, ``center (K, 3)``,
            ``visibility (K,)``.
        instances: the cloud's instances.
        classes: one :class:`ClassSpec` per class, indices 1..C.
        config: thresholds.
        class_filter: optional class indices allowed.

    Returns:
        Per instance, alternative class indices, most probable first (often empty).
    """
    logits = np.asarray(outputs["class_logits"], dtype=np.float64)
    centres = np.asarray(outputs["center"], dtype=np.float64)
    if logits.ndim != 2 or logits.shape[1] != len(classes) + 1 or centres.shape != (len(logits), 3):
        raise ValueError(
            f"class_logits must be (K, {len(classes) + 1}) and center (K, 3), got {logits.shape} and "
            f"{centres.shape}"
        )
    if config.alternative_class_prob >= 1.0 or not instances:
        return [() for _ in instances]
    usable = np.asarray(outputs["visibility"], dtype=np.float64) >= config.min_visibility
    shifted = np.exp(logits - logits.max(axis=1, keepdims=True))
    objects = shifted[:, 1:] / shifted[:, 1:].sum(axis=1, keepdims=True)
    diameters = {spec.index: spec.diameter_m for spec in classes}
    found: list[tuple[int, ...]] = []
    for inst in instances:
        near = usable & (
            np.linalg.norm(centres - inst.t, axis=1) <= config.bandwidth_factor * diameters[inst.class_index]
        )
        if not np.any(near):
            found.append(())
            continue
        prob = objects[near].mean(axis=0)
        order = np.argsort(-prob, kind="stable")
        found.append(
            tuple(
                int(c + 1)
                for c in order
                if c + 1 != inst.class_index
                and prob[c] >= config.alternative_class_prob
                and (class_filter is None or c + 1 in class_filter)
            )[: config.max_alternative_classes]
        )
    return found
