"""The SDK's gRPC code (generated from the service's own .proto, kept current by
``tests/service/test_service_codegen.py``) coexists with the service's generated code in one process (one
descriptor, shared by both)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_descriptor_is_the_services() -> None:
    from slprnet_client._proto import pose_estimation_pb2 as sdk_pb

    from service.grpc_api.generated import pose_estimation_pb2 as service_pb

    assert sdk_pb.DESCRIPTOR.name == "slprnet/v1/pose_estimation.proto"
    assert sdk_pb.DESCRIPTOR.serialized_pb == service_pb.DESCRIPTOR.serialized_pb
    assert sdk_pb.DESCRIPTOR.services_by_name["PoseEstimation"].full_name == "slprnet.v1.PoseEstimation"


def test_sdk_and_service_import_in_one_process_in_either_order() -> None:
    code = """
import sys
order = sys.argv[1]
mods = ["slprnet_client._proto.pose_estimation_pb2", "service.grpc_api.generated.pose_estimation_pb2"]
import importlib
a, b = (importlib.import_module(m) for m in (mods if order == "sdk-first" else mods[::-1]))
msg = a.EstimatePosesRequest(frame_id="f", cloud=a.PointCloud(data=b"\\0" * 12, point_count=1))
back = b.EstimatePosesRequest.FromString(msg.SerializeToString())
assert back.frame_id == "f" and back.cloud.point_count == 1
import slprnet_client, service.grpc_api.server
print("ok")
"""
    for order in ("sdk-first", "service-first"):
        out = subprocess.run(
            [sys.executable, "-c", code, order], capture_output=True, text=True, timeout=120, cwd=REPO
        )
        assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
