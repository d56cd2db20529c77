"""The response views both front ends answer with, built once from the pipeline's results.

HTTP returns them as JSON (they are the OpenAPI document's response schemas); gRPC maps them field by
field onto its messages (:mod:`service.grpc_api.convert`), so both report the very same numbers.

Conventions (DESIGN §3): metres, camera frame OpenCV optical, a pose is ``T_camera_object``
(``p_camera = R @ p_object + t``), quaternions ``(x, y, z, w)``, matrices 4x4 row-major (16 floats).
A detection maps one-to-one onto ROS ``vision_msgs/Detection3D``: ``position`` / ``orientation`` are
``results[0].pose.pose``, ``class_name`` / ``score`` its ``hypothesis``, ``id`` the detection id.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from slprnet.pipeline.estimator import EstimateResult, Instance, ModelInfo

__all__ = [
    "ClassInfo",
    "Detection",
    "ModelInfoResponse",
    "ModelRef",
    "PoseResponse",
    "Quaternion",
    "Refinement",
    "Timing",
    "Vector3",
]


class Vector3(BaseModel):
    x: float
    y: float
    z: float


class Quaternion(BaseModel):
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0``."""

    x: float
    y: float
    z: float
    w: float


class Refinement(BaseModel):
    method: str = Field(
        description='"icp_generalized" (the default) or "icp_point_to_plane"; "none" when refinement was off'
    )
    fitness: float | None = Field(
        description="fraction of the camera-facing model points with a scene point within the final "
        "correspondence distance; null when not measured"
    )
    inlier_rmse_m: float | None = Field(description="RMS distance of those correspondences, metres")
    converged: bool = Field(description="the refined pose was accepted (false: the pose is the network's)")


class Detection(BaseModel):
    id: int = Field(description="index of the detection in this response, best score first")
    class_name: str
    score: float = Field(description="ranking confidence in [0, 1]")
    visibility: float = Field(description="mean predicted visibility of the instance's points, 0..1")
    position: Vector3 = Field(description="translation of T_camera_object (object centre), metres")
    orientation: Quaternion = Field(description="rotation of T_camera_object")
    matrix: list[float] = Field(min_length=16, max_length=16, description="T_camera_object, row-major")
    refinement: Refinement
    support: int = Field(description="number of sampled points that voted for the instance")
    tracked: bool = Field(
        default=False,
        description="the pose was carried over from an earlier request with the same track_id (or an "
        "earlier frame of a gRPC stream) and verified against this one's depth instead of searched anew",
    )

    @classmethod
    def from_instance(cls, index: int, inst: Instance) -> Detection:
        t = [float(v) for v in inst.t]
        q = [float(v) for v in inst.quaternion_xyzw()]
        r = inst.refinement
        return cls(
            id=index,
            class_name=inst.class_name,
            score=float(inst.score),
            visibility=float(inst.visibility),
            position=Vector3(x=t[0], y=t[1], z=t[2]),
            orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
            matrix=[float(v) for v in inst.matrix().reshape(-1)],
            refinement=Refinement(
                method=r.method,
                fitness=None if r.fitness is None else float(r.fitness),
                inlier_rmse_m=None if r.inlier_rmse_m is None else float(r.inlier_rmse_m),
                converged=bool(r.converged),
            ),
            support=int(inst.support),
            tracked=bool(inst.tracked),
        )


class ModelRef(BaseModel):
    name: str
    version: str


class Timing(BaseModel):
    """Milliseconds per stage; ``total`` is their sum (the server's time for the request)."""

    decode: float = Field(description="transport decoding of the body")
    queue: float = Field(description="waiting for an inference worker")
    preprocess: float = Field(description="cleaning, cropping, resampling (and depth back-projection)")
    inference: float
    postprocess: float
    icp: float
    total: float


class PoseResponse(BaseModel):
    """Poses of the instances in one cloud or depth image."""

    request_id: str
    model: ModelRef
    frame_id: str
    units: Literal["m"] = "m"
    detections: list[Detection]
    timing_ms: Timing
    n_points_input: int = Field(description="points received (valid depth pixels for a depth image)")
    n_points_used: int = Field(description="points left after cleaning and crops")

    @classmethod
    def from_result(cls, result: EstimateResult, model: ModelInfo, request_id: str) -> PoseResponse:
        timing = result.timing_ms
        return cls(
            request_id=request_id,
            model=ModelRef(name=model.name, version=model.version),
            frame_id=result.frame_id,
            detections=[Detection.from_instance(i, inst) for i, inst in enumerate(result.instances)],
            timing_ms=Timing(**{k: float(timing.get(k, 0.0)) for k in Timing.model_fields}),
            n_points_input=int(result.n_points_input),
            n_points_used=int(result.n_points_used),
        )


class ClassInfo(BaseModel):
    index: int = Field(description="class index 1..C (0 is the background)")
    name: str
    symmetry: str = Field(description='symmetry spec, e.g. "none", "revolution:z", "cyclic:z:6"')
    diameter_m: float = Field(description="diameter of the smallest bounding sphere, metres")


class RotationStageInfo(BaseModel):
    """The model's rotation stage: a second network whose hypotheses the pose search starts from."""

    version: str
    grid_size: int = Field(description="rotations of the grid the stage classifies over")
    crop_points: int = Field(description="points per instance crop")
    hypotheses: int = Field(description="hypotheses per part and class the pose search starts from")
    segment_points: int = Field(
        default=0,
        description="points per ball of the segment stage, the network that gives the rotation stage each "
        "part's points; 0: the model has none (a part's points are its cluster's)",
    )


class ModelInfoResponse(BaseModel):
    name: str
    version: str
    units: Literal["m"] = "m"
    n_points: int = Field(description="N, points per network input (clouds are resampled to it)")
    k: int = Field(description="K, sampled points with predictions")
    config_hash: str
    default_roi: list[float] | None = Field(
        default=None,
        description="[xmin, ymin, zmin, xmax, ymax, zmax] camera-frame box (metres) that a cloud or depth "
        "image sent without an roi is cropped to: the model's training crop (its bin's cavity) unless "
        "SLPRNET_DEFAULT_ROI says otherwise; null: no crop",
    )
    classes: list[ClassInfo]
    rotation_stage: RotationStageInfo | None = Field(
        default=None,
        description="the model's rotation stage; null: it has none, or the server does not use it",
    )
    score_calibrated: bool = Field(
        default=False,
        description="whether a detection's score is the probability that its pose is right (the model's "
        "score calibration, fitted on held-out bins); false: the share of the part's visible side the "
        "depth data confirms",
    )
