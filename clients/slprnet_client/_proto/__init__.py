"""gRPC messages and stubs generated from service/proto/slprnet/v1/pose_estimation.proto; do not edit.

Regenerate with ``python -m service.tools.gen_proto``."""
