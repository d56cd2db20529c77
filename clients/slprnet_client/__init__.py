"""Python client SDK for the SLPRNet pose service (HTTP and gRPC).

>>> from slprnet_client import PoseClient
>>> with PoseClient("http://localhost:8000") as client:         # or "grpc://localhost:50051"
...     result = client.estimate_depth(depth, {"fx": 365.0, "fy": 365.0, "cx": 255.5, "cy": 211.5}, 1e-4)
...     for d in result.detections:
...         print(d.class_name, d.score, d.as_matrix(), d.to_ros_pose())
...     pick = client.estimate(points, EstimateOptions(max_instances=1, stop_early=True))  # or as keywords

Conventions: metres; camera frame OpenCV optical (x right, y down, z forward); a pose is
``T_camera_object``; quaternions ``(x, y, z, w)``. Needs only numpy, httpx, grpcio and protobuf.
"""

__version__ = "0.1.0"

from slprnet_client.client import AsyncPoseClient, PoseClient
from slprnet_client.errors import PoseServiceError
from slprnet_client.options import EstimateOptions
from slprnet_client.results import (
    ClassInfo,
    Detection,
    Frame,
    Health,
    ModelInfo,
    ModelRef,
    PoseResult,
    Refinement,
    RotationStageInfo,
    StreamResult,
)

__all__ = [
    "AsyncPoseClient",
    "ClassInfo",
    "Detection",
    "EstimateOptions",
    "Frame",
    "Health",
    "ModelInfo",
    "ModelRef",
    "PoseClient",
    "PoseResult",
    "PoseServiceError",
    "Refinement",
    "RotationStageInfo",
    "StreamResult",
    "__version__",
]
