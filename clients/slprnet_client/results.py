"""Typed results of the pose service, the same for HTTP and gRPC.

Conventions (those of the service, once): metres; the camera frame is OpenCV optical (x right, y down,
z forward); a pose is ``T_camera_object`` (``p_camera = R @ p_object + t``), the object frame being the
part's mesh frame; quaternions are ``(x, y, z, w)`` (ROS order); matrices are 4x4 with row-major storage
on the wire. A :class:`Detection` maps one-to-one onto ROS ``vision_msgs/Detection3D``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "ClassInfo",
    "Detection",
    "Frame",
    "Health",
    "ModelInfo",
    "ModelRef",
    "PoseResult",
    "Refinement",
    "StreamResult",
]

FloatArray = npt.NDArray[np.float64]


def _readonly(values: Any, shape: tuple[int, ...], name: str) -> FloatArray:
    array = np.array(values, dtype=np.float64)
    if array.size != int(np.prod(shape)):
        raise ValueError(f"{name} must have {int(np.prod(shape))} values, got shape {array.shape}")
    array = array.reshape(shape)
    array.flags.writeable = False
    return array


@dataclasses.dataclass(frozen=True)
class Refinement:
    """How the pose was refined: ``method`` is ``"icp_point_to_plane"`` or ``"none"``.

    Attributes:
        fitness: fraction of the camera-facing model points matched by the scene (None: not measured).
        inlier_rmse_m: RMS distance of those matches, metres.
        converged: the refined pose was accepted (False: the pose is the network's).
    """

    method: str
    fitness: float | None
    inlier_rmse_m: float | None
    converged: bool


@dataclasses.dataclass(frozen=True, eq=False)
class Detection:
    """One object instance.

    Attributes:
        id: index of the detection in its result, best score first.
        class_name: the object class (a catalog name).
        score: ranking confidence in ``[0, 1]``.
        visibility: mean predicted visibility of the instance's points, ``0..1``.
        position: ``(3,)`` translation of ``T_camera_object``, metres (read-only).
        quaternion: ``(4,)`` rotation of ``T_camera_object``, ``(x, y, z, w)`` (read-only).
        matrix: ``(4, 4)`` ``T_camera_object`` (read-only; :meth:`as_matrix` gives a writable copy).
        refinement: ICP statistics.
        support: sampled points that voted for the instance.
        tracked: the pose was carried over from an earlier frame of a gRPC stream
            (``stream(track=...)``) or an earlier request with the same ``track_id`` and verified against
            this one rather than searched anew.
    """

    id: int
    class_name: str
    score: float
    visibility: float
    position: FloatArray
    quaternion: FloatArray
    matrix: FloatArray
    refinement: Refinement
    support: int = 0
    tracked: bool = False

    @property
    def rotation(self) -> FloatArray:
        """``(3, 3)`` rotation of ``T_camera_object`` (read-only view)."""
        return self.matrix[:3, :3]

    def as_matrix(self) -> FloatArray:
        """``(4, 4)`` ``T_camera_object`` as a fresh, writable array."""
        return np.array(self.matrix, dtype=np.float64)

    def to_ros_pose(self) -> dict[str, dict[str, float]]:
        """The pose in ``geometry_msgs/Pose`` layout.

        Returns:
            ``{"position": {"x", "y", "z"}, "orientation": {"x", "y", "z", "w"}}`` of floats.
        """
        x, y, z = (float(v) for v in self.position)
        qx, qy, qz, qw = (float(v) for v in self.quaternion)
        return {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}

    def to_bop(self, scene_id: int, im_id: int, obj_id: int, time: float = -1.0) -> str:
        """One row of a BOP results CSV: ``scene_id,im_id,obj_id,score,R,t,time``.

        ``R`` is the rotation's 9 values row-major and ``t`` the translation in millimetres, each
        space-separated (the BOP challenge format); ``time`` is the per-image run time in seconds, or -1.
        """
        rot = " ".join(repr(float(v)) for v in self.rotation.reshape(-1))
        t_mm = " ".join(repr(float(v) * 1000.0) for v in self.position)
        return (
            f"{int(scene_id)},{int(im_id)},{int(obj_id)},{float(self.score)!r},{rot},{t_mm},{float(time)!r}"
        )

    @classmethod
    def from_fields(
        cls,
        *,
        id: int,
        class_name: str,
        score: float,
        visibility: float,
        position: Sequence[float],
        quaternion: Sequence[float],
        matrix: Sequence[float],
        refinement: Refinement,
        support: int = 0,
        tracked: bool = False,
    ) -> Detection:
        return cls(
            id=int(id),
            class_name=str(class_name),
            score=float(score),
            visibility=float(visibility),
            position=_readonly(position, (3,), "position"),
            quaternion=_readonly(quaternion, (4,), "quaternion"),
            matrix=_readonly(matrix, (4, 4), "matrix"),
            refinement=refinement,
            support=int(support),
            tracked=bool(tracked),
        )

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Detection:
        """From one entry of the HTTP response's ``detections``."""
        p, o, r = data["position"], data["orientation"], data["refinement"]
        return cls.from_fields(
            id=data["id"],
            class_name=data["class_name"],
            score=data["score"],
            visibility=data["visibility"],
            position=(p["x"], p["y"], p["z"]),
            quaternion=(o["x"], o["y"], o["z"], o["w"]),
            matrix=data["matrix"],
            refinement=Refinement(
                method=str(r["method"]),
                fitness=None if r.get("fitness") is None else float(r["fitness"]),
                inlier_rmse_m=None if r.get("inlier_rmse_m") is None else float(r["inlier_rmse_m"]),
                converged=bool(r["converged"]),
            ),
            support=data.get("support", 0),
            tracked=data.get("tracked", False),
        )

    @classmethod
    def from_proto(cls, msg: Any) -> Detection:
        """From a ``slprnet.v1.Detection`` message."""
        r = msg.refinement
        return cls.from_fields(
            id=msg.id,
            class_name=msg.class_name,
            score=msg.score,
            visibility=msg.visibility,
            position=(msg.position.x, msg.position.y, msg.position.z),
            quaternion=(msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w),
            matrix=list(msg.matrix),
            refinement=Refinement(
                method=r.method,
                fitness=r.fitness if r.HasField("fitness") else None,
                inlier_rmse_m=r.inlier_rmse_m if r.HasField("inlier_rmse_m") else None,
                converged=bool(r.converged),
            ),
            support=msg.support,
            tracked=msg.tracked,
        )


@dataclasses.dataclass(frozen=True)
class ModelRef:
    name: str
    version: str


TIMING_KEYS = ("decode", "queue", "preprocess", "inference", "postprocess", "icp", "total")


@dataclasses.dataclass(frozen=True)
class PoseResult:
    """The poses of one point cloud or depth image.

    Attributes:
        request_id: the server's id of the request (in its logs).
        model: name and version of the model that answered.
        frame_id: the frame the poses are expressed in (echoed from the request).
        detections: the instances, best score first.
        timing_ms: server time per stage in milliseconds (``decode``, ``queue``, ``preprocess``,
            ``inference``, ``postprocess``, ``icp``, ``total``).
        units: always ``"m"``.
        n_points_input: points (valid pixels) received; n_points_used: left after cleaning and crops.
    """

    request_id: str
    model: ModelRef
    frame_id: str
    detections: tuple[Detection, ...]
    timing_ms: Mapping[str, float]
    units: str = "m"
    n_points_input: int = 0
    n_points_used: int = 0

    def __len__(self) -> int:
        return len(self.detections)

    def __iter__(self):  # type: ignore[no-untyped-def]
        return iter(self.detections)

    def to_bop(self, scene_id: int, im_id: int, obj_ids: Mapping[str, int], time: float = -1.0) -> list[str]:
        """BOP CSV rows of every detection; ``obj_ids`` maps class names to BOP object ids.

        Raises:
            KeyError: a detected class has no entry in ``obj_ids``.
        """
        rows = []
        for d in self.detections:
            if d.class_name not in obj_ids:
                raise KeyError(f"no BOP object id for class {d.class_name!r}; obj_ids has {sorted(obj_ids)}")
            rows.append(d.to_bop(scene_id, im_id, obj_ids[d.class_name], time))
        return rows

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> PoseResult:
        """From the HTTP API's response body."""
        timing = data.get("timing_ms", {})
        return cls(
            request_id=str(data["request_id"]),
            model=ModelRef(str(data["model"]["name"]), str(data["model"]["version"])),
            frame_id=str(data["frame_id"]),
            detections=tuple(Detection.from_json(d) for d in data["detections"]),
            timing_ms={k: float(timing.get(k, 0.0)) for k in TIMING_KEYS},
            units=str(data.get("units", "m")),
            n_points_input=int(data.get("n_points_input", 0)),
            n_points_used=int(data.get("n_points_used", 0)),
        )

    @classmethod
    def from_proto(cls, msg: Any) -> PoseResult:
        """From a ``slprnet.v1.EstimatePosesResponse`` message."""
        return cls(
            request_id=msg.request_id,
            model=ModelRef(msg.model.name, msg.model.version),
            frame_id=msg.frame_id,
            detections=tuple(Detection.from_proto(d) for d in msg.detections),
            timing_ms={k: float(getattr(msg.timing_ms, k)) for k in TIMING_KEYS},
            units=msg.units or "m",
            n_points_input=int(msg.n_points_input),
            n_points_used=int(msg.n_points_used),
        )


@dataclasses.dataclass(frozen=True)
class ClassInfo:
    """One class of the served model: index ``1..C``, name, symmetry spec, bounding-sphere diameter."""

    index: int
    name: str
    symmetry: str
    diameter_m: float


@dataclasses.dataclass(frozen=True)
class RotationStageInfo:
    """The served model's rotation stage: its version, grid size, crop points and hypotheses per part, and
    the points per ball of the segment stage that gives it each part's points (0: it has none)."""

    version: str
    grid_size: int
    crop_points: int
    hypotheses: int
    segment_points: int = 0


@dataclasses.dataclass(frozen=True)
class ModelInfo:
    """The served model: classes, N (points per network input), K (sampled points), version.

    ``default_roi`` is the camera-frame box ``(xmin, ymin, zmin, xmax, ymax, zmax)`` the server crops a
    frame sent without an roi to (the model's training crop, the bin's cavity), or None for no crop.
    ``rotation_stage`` describes the model's rotation stage, or None when it has none (or the server
    does not use it). ``score_calibrated``: a detection's score is the probability that its pose is right
    (the model's score calibration); otherwise the share of the part's visible side the depth confirms.
    """

    name: str
    version: str
    units: str
    n_points: int
    k: int
    config_hash: str
    classes: tuple[ClassInfo, ...]
    default_roi: tuple[float, ...] | None = None
    rotation_stage: RotationStageInfo | None = None
    score_calibrated: bool = False

    @property
    def class_names(self) -> list[str]:
        return [c.name for c in self.classes]

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> ModelInfo:
        return cls(
            name=str(data["name"]),
            version=str(data["version"]),
            units=str(data.get("units", "m")),
            n_points=int(data["n_points"]),
            k=int(data["k"]),
            config_hash=str(data.get("config_hash", "")),
            classes=tuple(
                ClassInfo(int(c["index"]), str(c["name"]), str(c["symmetry"]), float(c["diameter_m"]))
                for c in data["classes"]
            ),
            default_roi=None
            if data.get("default_roi") is None
            else tuple(float(v) for v in data["default_roi"]),
            rotation_stage=None
            if data.get("rotation_stage") is None
            else RotationStageInfo(
                str(data["rotation_stage"]["version"]),
                int(data["rotation_stage"]["grid_size"]),
                int(data["rotation_stage"]["crop_points"]),
                int(data["rotation_stage"]["hypotheses"]),
                int(data["rotation_stage"].get("segment_points", 0)),
            ),
            score_calibrated=bool(data.get("score_calibrated", False)),
        )

    @classmethod
    def from_proto(cls, msg: Any) -> ModelInfo:
        return cls(
            name=msg.name,
            version=msg.version,
            units=msg.units or "m",
            n_points=int(msg.n_points),
            k=int(msg.k),
            config_hash=msg.config_hash,
            classes=tuple(
                ClassInfo(int(c.index), c.name, c.symmetry, float(c.diameter_m)) for c in msg.classes
            ),
            default_roi=(
                msg.default_roi.min.x,
                msg.default_roi.min.y,
                msg.default_roi.min.z,
                msg.default_roi.max.x,
                msg.default_roi.max.y,
                msg.default_roi.max.z,
            )
            if msg.HasField("default_roi")
            else None,
            rotation_stage=RotationStageInfo(
                msg.rotation_stage.version,
                int(msg.rotation_stage.grid_size),
                int(msg.rotation_stage.crop_points),
                int(msg.rotation_stage.hypotheses),
                int(msg.rotation_stage.segment_points),
            )
            if msg.HasField("rotation_stage")
            else None,
            score_calibrated=bool(msg.score_calibrated),
        )


@dataclasses.dataclass(frozen=True)
class Health:
    """Liveness (the server answers) and readiness (its model is loaded and warm)."""

    live: bool
    ready: bool
    detail: str | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class Frame:
    """One frame of :meth:`PoseClient.stream`: a point cloud *or* a depth image, with an id.

    Attributes:
        points: ``(N, 3)`` cloud in the camera frame, metres.
        depth: ``(H, W)`` depth image (uint16 or float) in depth units.
        intrinsics: ``fx, fy, cx, cy`` (and optionally ``width, height``) for a depth image; defaults
            to those given to ``stream``.
        depth_scale: metres per depth unit; defaults to the one given to ``stream``.
        depth_offset, depth_invalid: the rest of the depth encoding (``estimate_depth``); default to
            those given to ``stream``.
        frame_id: echoed in the result (e.g. a ROS ``header.frame_id`` or a frame counter).
    """

    points: Any = None
    depth: Any = None
    intrinsics: Mapping[str, float] | None = None
    depth_scale: float | None = None
    frame_id: str = ""
    depth_offset: float | None = None
    depth_invalid: Sequence[float] | None = None


@dataclasses.dataclass(frozen=True)
class StreamResult:
    """One reply of a stream: the frame it answers and its result, or the error of that frame.

    Attributes:
        frame_id: the frame's id as sent.
        frame_index: 0-based index of the frame among those sent on this stream.
        frames_received: frames the server had received on this stream so far.
        frames_dropped: frames it skipped so far because a newer one arrived first (latest frame wins).
        result: the poses, or None when this frame failed.
        error: why this frame failed (the stream goes on), or None.
    """

    frame_id: str
    frame_index: int
    frames_received: int
    frames_dropped: int
    result: PoseResult | None
    error: Exception | None = None

    @property
    def ok(self) -> bool:
        return self.result is not None
