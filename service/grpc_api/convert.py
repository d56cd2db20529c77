"""Mapping between the gRPC messages and the service's types.

Responses are built from the core's views (:mod:`service.core.views`), the same the HTTP API answers
with, so both front ends report the very same numbers. Requests become the pipeline's
:class:`~slprnet.pipeline.estimator.EstimateOptions` (which the pipeline validates) field by field, by
name: an option of the message that the pipeline also has is carried over without a line of its own here.
The message's ``track`` and ``track_id`` are the server's tracking (:mod:`service.grpc_api.server`), not
the pipeline's; ``tests/architecture/test_options_contract.py`` checks that the message, the pipeline, the
HTTP query and the SDK name the same options.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from service.core.errors import InvalidInput
from service.core.views import ModelInfoResponse, PoseResponse
from service.grpc_api.generated import pose_estimation_pb2 as pb
from slprnet.pipeline.estimator import EstimateOptions
from slprnet.pipeline.types import MAX_PASSES

DEPTH_ENCODINGS = {
    pb.DEPTH_ENCODING_PNG: "png",
    pb.DEPTH_ENCODING_NPY: "npy",
    pb.DEPTH_ENCODING_RAW16: "raw16",
}


# The pipeline's options, by name; ``priors`` is the server's tracking, never on the wire.
PIPELINE_OPTIONS = frozenset(f.name for f in dataclasses.fields(EstimateOptions)) - {"priors"}


def options_from_proto(request: Any) -> EstimateOptions:
    """``EstimatePosesRequest`` -> :class:`EstimateOptions` (``frame_id`` from the request).

    An unset optional field, or an empty repeated one, leaves the pipeline's default.
    """
    o = request.options
    if o.HasField("max_instances") and o.max_instances < 1:
        raise InvalidInput("options.max_instances must be at least 1 (leave it unset for no cap)")
    if o.HasField("passes") and not 1 <= o.passes <= MAX_PASSES:
        raise InvalidInput(
            f"options.passes must lie in 1..{MAX_PASSES}, got {o.passes} (leave it unset for the server's)"
        )
    values: dict[str, Any] = {"frame_id": request.frame_id or "camera"}
    for field in o.DESCRIPTOR.fields:
        name = field.name
        if name not in PIPELINE_OPTIONS:
            continue
        if field.is_repeated:
            if len(getattr(o, name)):
                values[name] = list(getattr(o, name))
        elif not field.has_presence or o.HasField(name):
            values[name] = getattr(o, name)
    if "roi" in values:
        lo, hi = o.roi.min, o.roi.max
        values["roi"] = [lo.x, lo.y, lo.z, hi.x, hi.y, hi.z]
    return EstimateOptions(**values)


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
        rotation_stage=None
        if info.rotation_stage is None
        else pb.RotationStage(**info.rotation_stage.model_dump()),
        score_calibrated=info.score_calibrated,
    )
