"""Mapping between the gRPC messages and the service's types.

Responses are built from the HTTP API's :class:`~service.api.schemas.PoseResponse`, so both front ends
report the very same numbers; requests become the pipeline's
:class:`~slprnet.pipeline.estimator.EstimateOptions` (which the pipeline validates).
"""

from __future__ import annotations

from typing import Any

from service.api.schemas import ModelInfoResponse, PoseResponse
from service.core.errors import InvalidInput
from service.grpc_api.generated import pose_estimation_pb2 as pb
from slprnet.pipeline.estimator import EstimateOptions
from slprnet.pipeline.types import MAX_PASSES

DEPTH_ENCODINGS = {
    pb.DEPTH_ENCODING_PNG: "png",
    pb.DEPTH_ENCODING_NPY: "npy",
    pb.DEPTH_ENCODING_RAW16: "raw16",
}


def options_from_proto(request: Any) -> EstimateOptions:
    """``EstimatePosesRequest`` -> :class:`EstimateOptions` (``frame_id`` from the request)."""
    o = request.options
    roi = None
    if o.HasField("roi"):
        lo, hi = o.roi.min, o.roi.max
        roi = [lo.x, lo.y, lo.z, hi.x, hi.y, hi.z]
    if o.HasField("max_instances") and o.max_instances < 1:
        raise InvalidInput("options.max_instances must be at least 1 (leave it unset for no cap)")
    if o.HasField("passes") and not 1 <= o.passes <= MAX_PASSES:
        raise InvalidInput(
            f"options.passes must lie in 1..{MAX_PASSES}, got {o.passes} (leave it unset for the server's)"
        )
    return EstimateOptions(
        roi=roi,
        classes=list(o.classes) or None,
        max_instances=o.max_instances if o.HasField("max_instances") else None,
        icp=o.icp if o.HasField("icp") else True,
        frame_id=request.frame_id or "camera",
        max_depth=o.max_depth if o.HasField("max_depth") else None,
        min_score=o.min_score if o.HasField("min_score") else None,
        stop_early=o.stop_early,
        passes=o.passes if o.HasField("passes") else None,
    )


def response_to_proto(response: PoseResponse) -> Any:
    """:class:`PoseResponse` -> ``EstimatePosesResponse``."""
    detections = []
    for d in response.detections:
        refinement = pb.Refinement(method=d.refinement.method, converged=d.refinement.converged)
        if d.refinement.fitness is not None:
            refinement.fitness = d.refinement.fitness
        if d.refinement.inlier_rmse_m is not None:
            refinement.inlier_rmse_m = d.refinement.inlier_rmse_m
        detections.append(
            pb.Detection(
                id=d.id,
                class_name=d.class_name,
                score=d.score,
                visibility=d.visibility,
                position=pb.Vector3(**d.position.model_dump()),
                orientation=pb.Quaternion(**d.orientation.model_dump()),
                matrix=d.matrix,
                refinement=refinement,
                support=d.support,
                tracked=d.tracked,
            )
        )
    return pb.EstimatePosesResponse(
        request_id=response.request_id,
        model=pb.ModelRef(name=response.model.name, version=response.model.version),
        frame_id=response.frame_id,
        units=response.units,
        detections=detections,
        timing_ms=pb.Timing(**response.timing_ms.model_dump()),
        n_points_input=response.n_points_input,
        n_points_used=response.n_points_used,
    )


def model_info_to_proto(info: ModelInfoResponse) -> Any:
    """:class:`ModelInfoResponse` -> ``ModelInfo``."""
    roi = info.default_roi or [0.0] * 6
    lo, hi = roi[:3], roi[3:]
    return pb.ModelInfo(
        name=info.name,
        version=info.version,
        units=info.units,
        n_points=info.n_points,
        k=info.k,
        config_hash=info.config_hash,
        classes=[pb.ClassInfo(**c.model_dump()) for c in info.classes],
        default_roi=None
        if info.default_roi is None
        else pb.Box(min=pb.Vector3(x=lo[0], y=lo[1], z=lo[2]), max=pb.Vector3(x=hi[0], y=hi[1], z=hi[2])),
    )
