"""Data types of a request and its answer: the options, the instances found, the priors a tracked camera
passes on.

Conventions: poses are ``T_camera_object`` (``p_camera = R @ p_object + t``), ``R`` (3, 3), ``t`` (3,) in
metres, 4x4 matrices row-major, quaternions ``(x, y, z, w)``; class indices as
:mod:`slprnet.pipeline.model_info` states them. The thresholds are in :mod:`slprnet.pipeline.config`.

:mod:`slprnet.pipeline.estimator` re-exports everything here; import from there.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from slprnet.geometry.rotations import matrix_to_quaternion
from slprnet.geometry.transforms import make_transform

# Most network passes a request may ask for: each is one more cloud in the network's batch, and 16 already
# take several times the default three's inference time for little more than the votes three give.
MAX_PASSES = 16


@dataclass(frozen=True)
class EstimateOptions:
    """Per-request options.

    Attributes:
        roi: optional (2, 3) box ``[min_xyz, max_xyz]`` (or (6,)) in the camera frame; points outside are
            dropped before anything else.
        classes: optional class names to report; others are ignored (unknown names: ValueError).
        max_instances: optional cap overriding :attr:`PostprocessConfig.max_instances` downwards.
        icp: refine poses with ICP.
        frame_id: echoed in the result (ROS ``header.frame_id``).
        max_depth: optional maximum depth ``z`` in metres.
        min_score: optional override of :attr:`PostprocessConfig.min_score`.
        stop_early: with the pose search, search the instances in the network's order (its score: mean
            visibility and support, so the least buried parts first), a wave of worker threads at a time
            (no more parts than are still missing), and stop once ``max_instances`` of them score at least
            ``min_score``: the parts a robot picks next in a fraction of the time of searching every
            instance. They need not be the best ``max_instances`` of the whole frame. Needs
            ``max_instances``; without the search (``icp`` off or no search starts) it changes nothing.
        priors: optional :attr:`EstimateResult.priors` of an earlier frame of the same camera: an
            instance detected where one of them was is first refined from its pose and keeps it,
            unsearched, while the depth data still confirms it (:attr:`PostprocessConfig.track_keep_ratio`).
            A static bin seen frame after frame is then searched once. Used only with the search (see
            ``stop_early``).
        passes: network passes for this cloud (:attr:`PostprocessConfig.passes`, which None leaves in
            force): resamplings of the cloud the network votes on, 1 to 16. One pass suits a tracked pick
            request (about half its time); a whole frame loses parts with it (``docs/tuning.md``).
    """

    roi: Any = None
    classes: Sequence[str] | None = None
    max_instances: int | None = None
    icp: bool = True
    frame_id: str = "camera"
    max_depth: float | None = None
    min_score: float | None = None
    stop_early: bool = False
    priors: Sequence[PosePrior] | None = None
    passes: int | None = None

    def __post_init__(self) -> None:
        passes = self.passes
        if passes is not None and (
            isinstance(passes, bool)
            or not isinstance(passes, (int, np.integer))
            or not 1 <= passes <= MAX_PASSES
        ):
            raise ValueError(f"passes must be a whole number from 1 to {MAX_PASSES}, got {passes!r}")


@dataclass(frozen=True)
class Refinement:
    """How an instance's pose was refined.

    Attributes:
        method: ``"icp_generalized"`` or ``"icp_point_to_plane"`` (:attr:`IcpConfig.method`), or ``"none"``
            when refinement was off.
        fitness: fraction (0..1) of the camera-facing model points with a scene point within the final
            correspondence distance, *for the returned pose*; None when not measured.
        inlier_rmse_m: RMS distance (metres) of those correspondences; None when not measured.
        converged: the refined pose was accepted; False means ICP was not run, diverged or lacked points,
            and the returned pose is the network's. A tracked instance (:attr:`Instance.track`) may keep
            an earlier frame's refined pose that this frame's depth data confirms better than its
            refinement: without fitness or RMSE, converged as that earlier refinement was
            (:attr:`PosePrior.converged`).
    """

    method: str
    fitness: float | None
    inlier_rmse_m: float | None
    converged: bool


NO_REFINEMENT = Refinement(method="none", fitness=None, inlier_rmse_m=None, converged=False)


@dataclass(frozen=True)
class ScoreFeatures:
    """What the depth data says of one searched pose, the inputs of its score
    (:func:`~slprnet.pipeline.score_features.score_features`; the score calibration maps them to the
    probability that the pose is right, :mod:`~slprnet.pipeline.calibration`).

    Attributes:
        fit: the share of the part's visible side the depth data confirms, less the weighted violations
            (the pose search's own score, in ``[0, 1]``).
        continuation: area of scene surface that continues the part's visible side beyond its outline (at
            its depth, just outside it), per unit of the visible side's area. A part lying on a pile
            ends where its outline does; a pose fitted to a flat face of something larger (a box, a tray,
            another part's side) has that face running on around it.
        explained: share of the instance's segment (the points its stages gathered) within reach of the
            posed model's surface: a pose that explains only part of what was segmented as the part is
            suspect.
        rmse: RMS distance of ICP's final correspondences, per diameter of the part (0 when not measured).
    """

    fit: float
    continuation: float
    explained: float
    rmse: float

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The features' names, in order (a calibration file's ``features``)."""
        return tuple(f.name for f in dataclasses.fields(cls))

    def values(self, names: Sequence[str]) -> list[float]:
        """The named features' values (KeyError for an unknown name)."""
        known = dataclasses.asdict(self)
        return [float(known[name]) for name in names]


@dataclass(frozen=True, eq=False)
class Instance:
    """One detected object instance.

    Attributes:
        class_name: object class name.
        class_index: class index 1..C.
        R: (3, 3) rotation of ``T_camera_object``.
        t: (3,) translation (the object's centre in the camera frame), metres.
        score: ranking confidence in [0, 1] (see :mod:`slprnet.pipeline.postprocess`).
        visibility: mean predicted visibility (0..1) of the instance's points.
        support: number of sampled points that voted for the instance.
        refinement: :class:`Refinement`.
        track: :class:`Track` for a pose carried over from an earlier frame (:attr:`EstimateOptions.priors`);
            None for a pose found in this frame.
        members: the rows of the network's outputs (sampled points) that voted for the instance, or None.
        segment: ``(M_i, 3)`` the instance's share of the full-resolution cloud (each point labelled as its
            nearest sampled point, :func:`~slprnet.pipeline.rotation_stage.instance_segments`), or None.
        features: what the depth data says of the searched pose (:class:`ScoreFeatures`), the inputs of
            ``score``; None for a pose the search did not judge (``icp`` off, no search).
    """

    class_name: str
    class_index: int
    R: np.ndarray
    t: np.ndarray
    score: float
    visibility: float
    support: int
    refinement: Refinement = NO_REFINEMENT
    track: Track | None = None
    members: np.ndarray | None = dataclasses.field(default=None, repr=False)
    segment: np.ndarray | None = dataclasses.field(default=None, repr=False)
    features: ScoreFeatures | None = None

    @property
    def tracked(self) -> bool:
        """Whether the pose was carried over from an earlier frame and verified on this one."""
        return self.track is not None

    def matrix(self) -> np.ndarray:
        """(4, 4) ``T_camera_object``."""
        return make_transform(self.R, self.t)

    def quaternion_xyzw(self) -> np.ndarray:
        """(4,) rotation as a unit quaternion ``(x, y, z, w)``, ``w >= 0``."""
        return matrix_to_quaternion(self.R)

    def replace(self, **changes: Any) -> Instance:
        """A copy with some fields changed (e.g. ``R``, ``t``, ``refinement`` after ICP)."""
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class Track:
    """How an instance's pose was carried over from earlier frames.

    Attributes:
        searched_score: the score the pose search gave the part when it was last searched, which the
            carried pose was kept against.
        frames: frames in a row it has been carried over (1: found by the search in the previous frame).
    """

    searched_score: float
    frames: int


@dataclass(frozen=True, eq=False)
class PosePrior:
    """What the pose search found for one detected instance, kept to track it in the next frame of the same
    camera (:attr:`EstimateResult.priors`, :attr:`EstimateOptions.priors`).

    Attributes:
        class_name: the class the pose is of.
        R: (3, 3), t: (3,) the pose found, ``T_camera_object``.
        detected_t: (3,) the network's centre of the instance the pose was found for: the next frame's
            instances are matched to priors by their network centres, which stay put with the part
            wherever the search moved its pose (and two instances of one part keep their own priors).
        detected_visibility: the network's mean predicted visibility of that instance (0..1), to tell a
            part that was uncovered since (:attr:`PostprocessConfig.track_visibility_rise`).
        searched_score: the score the pose search gave the part when it was last searched. A tracked pose
            is kept against this, not against the previous frame's score, so small losses cannot add up
            frame after frame.
        tracked_frames: frames in a row the pose has been carried over since that search
            (:attr:`PostprocessConfig.track_max_frames`).
        converged: whether the refinement that left this pose was accepted (:attr:`Refinement.converged`):
            a tracked part whose pose is kept unmoved reports it again.
    """

    class_name: str
    R: np.ndarray
    t: np.ndarray
    detected_t: np.ndarray
    detected_visibility: float
    searched_score: float
    tracked_frames: int = 0
    converged: bool = True

    def __post_init__(self) -> None:
        R, t, c = (np.asarray(v, dtype=np.float64) for v in (self.R, self.t, self.detected_t))
        if R.shape != (3, 3) or t.shape != (3,) or c.shape != (3,):
            raise ValueError(
                f"a prior's R must have shape (3, 3), t and detected_t (3,), got {R.shape}, {t.shape} and "
                f"{c.shape}"
            )
        if not all(np.all(np.isfinite(v)) for v in (R, t, c)):
            raise ValueError(f"a prior of class {self.class_name!r} has non-finite values")
        # A prior's pose may come back unrefined (ICP lacking points): it must be a rotation already.
        if not (np.allclose(R @ R.T, np.eye(3), atol=1e-5) and np.linalg.det(R) > 0):
            raise ValueError(f"a prior's R is not a rotation (R R^T = I, det R = +1): {R.tolist()}")
        for name in ("detected_visibility", "searched_score"):
            value = getattr(self, name)
            try:
                number = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"a prior's {name} must be a number, got {value!r}") from None
            if not 0.0 <= number <= 1.0:
                raise ValueError(f"a prior's {name} must lie in [0, 1], got {value!r}")
            object.__setattr__(self, name, number)
        frames = self.tracked_frames
        if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 0:
            raise ValueError(f"a prior's tracked_frames must be a non-negative integer, got {frames!r}")
        if not isinstance(self.converged, (bool, np.bool_)):
            raise ValueError(f"a prior's converged must be True or False, got {self.converged!r}")
        object.__setattr__(self, "converged", bool(self.converged))
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "detected_t", c)
        object.__setattr__(self, "tracked_frames", int(frames))


@dataclass(frozen=True)
class EstimateResult:
    """Result of one cloud.

    Attributes:
        instances: detections, best score first.
        timing_ms: ``preprocess``, ``inference``, ``postprocess``, ``icp``, ``total`` in milliseconds. In a
            batch, ``inference`` is the time of the whole batch (one network call).
        frame_id: from :class:`EstimateOptions`.
        n_points_input: points received; ``n_points_used``: points left after cleaning and crops.
        priors: what the pose search found for each instance it searched or tracked, also those merged
            into another or below the request's score or count: pass them as the next frame's
            :attr:`EstimateOptions.priors` to track the parts (empty without the search).
    """

    instances: list[Instance]
    timing_ms: dict[str, float]
    frame_id: str = "camera"
    n_points_input: int = 0
    n_points_used: int = 0
    priors: list[PosePrior] = field(default_factory=list)
