"""One options contract: a request option is declared by the pipeline's ``EstimateOptions``
(``slprnet.pipeline.types``) and the ``.proto``'s ``EstimateOptions`` message; the HTTP query, the gRPC
conversion (``service.grpc_api.convert``), the SDK (``slprnet_client.options``) and ``slprnet bench``
derive from them by name. This test checks that they all name the same options and that a value of every
option reaches the pipeline the same through both front ends, so that a new option needs the contract and
its use, and nothing else by hand (the sample values below come from the proto's field types)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Annotated, Any

import pytest
from fastapi import Depends, FastAPI
from google.protobuf.descriptor import FieldDescriptor

from service.api.deps import pose_options, track_id_param
from service.grpc_api.generated import pose_estimation_pb2 as service_pb
from slprnet.pipeline.types import MAX_PASSES
from slprnet.pipeline.types import EstimateOptions as PipelineOptions

REPO = Path(__file__).resolve().parents[2]
# Kept by the server for itself (its tracking fills it in), never on the wire.
INTERNAL = {"priors"}
# The front ends' tracking, not the pipeline's: a stream's (gRPC StreamPoses) and a single request's.
STREAM_ONLY = {"track"}
SINGLE_ONLY = {"track_id"}
# Options that are fields of EstimatePosesRequest rather than of its options message.
REQUEST_FIELDS = {"frame_id"}
INTRINSICS = {"fx", "fy", "cx", "cy", "depth_scale", "depth_offset", "depth_invalid", "width", "height"}
# The request's deadline: HTTP's query, gRPC's own call deadline; the SDK's ``timeout`` argument sends it.
DEADLINE = {"timeout"}


def pipeline_options() -> set[str]:
    return {f.name for f in dataclasses.fields(PipelineOptions)} - INTERNAL


def contract() -> set[str]:
    """Every request option: the pipeline's and the front ends' own."""
    return pipeline_options() | STREAM_ONLY | SINGLE_ONLY


def samples() -> dict[str, Any]:
    """A value of every option other than its default, chosen by the proto field's type."""
    defaults = PipelineOptions()
    values: dict[str, Any] = {"frame_id": "cell-3/camera"}
    for field in service_pb.EstimateOptions.DESCRIPTOR.fields:
        name = field.name
        if field.type == FieldDescriptor.TYPE_MESSAGE:
            assert name == "roi", f"options.{name}: a message field needs a sample here"
            values[name] = (-0.5, -0.4, 0.1, 0.5, 0.4, 1.5)
        elif field.is_repeated:
            values[name] = ("bunny",)
        elif field.type == FieldDescriptor.TYPE_BOOL:
            values[name] = not getattr(defaults, name, False)
        elif field.type in (FieldDescriptor.TYPE_DOUBLE, FieldDescriptor.TYPE_FLOAT):
            values[name] = 0.25
        elif field.type in (FieldDescriptor.TYPE_UINT32, FieldDescriptor.TYPE_INT32):
            values[name] = 2
        elif field.type == FieldDescriptor.TYPE_STRING:
            values[name] = "cell-3.bin-camera"
        else:
            pytest.fail(f"options.{name}: no sample for proto type {field.type}")
    return values


def as_pipeline(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def test_the_proto_carries_every_option() -> None:
    proto = set(service_pb.EstimateOptions.DESCRIPTOR.fields_by_name)
    request = set(service_pb.EstimatePosesRequest.DESCRIPTOR.fields_by_name)
    assert REQUEST_FIELDS <= request
    assert proto | REQUEST_FIELDS == contract()


def test_the_sdk_declares_the_same_options_and_limits() -> None:
    from slprnet_client import options as sdk

    from service.core.tracks import TRACK_ID_PATTERN

    assert {f.name for f in dataclasses.fields(sdk.EstimateOptions)} == contract()
    assert sdk.STREAM_ONLY == STREAM_ONLY and sdk.SINGLE_ONLY == SINGLE_ONLY
    assert sdk.MAX_PASSES == MAX_PASSES and sdk.TRACK_ID_PATTERN == TRACK_ID_PATTERN


def test_the_http_query_names_the_same_options() -> None:
    """In the app's (drift-checked) OpenAPI document: the options are the query of both pose routes."""
    spec = json.loads((REPO / "openapi" / "openapi.json").read_text())
    for path, extra in (("/v1/poses", set()), ("/v1/poses/depth", INTRINSICS)):
        params = spec["paths"][path]["post"]["parameters"]
        query = {p["name"] for p in params if p["in"] == "query"}
        assert query == (contract() - STREAM_ONLY) | DEADLINE | extra, path


def _through_grpc(options: Any) -> PipelineOptions:
    from slprnet_client._grpc import proto_options

    from service.grpc_api.convert import options_from_proto

    sdk_msg = proto_options(options)
    request = service_pb.EstimatePosesRequest(frame_id=options.frame_id)
    request.options.ParseFromString(sdk_msg.SerializeToString())  # the SDK's message, as the server reads it
    for name in STREAM_ONLY | SINGLE_ONLY:  # the server's tracking reads these off the message itself
        if getattr(options, name) is not None:
            assert getattr(request.options, name) == getattr(options, name), name
    return options_from_proto(request)


def _through_http(options: Any) -> tuple[PipelineOptions, str | None]:
    from fastapi.testclient import TestClient
    from slprnet_client._http import query

    app = FastAPI()
    seen: list[tuple[PipelineOptions, str | None]] = []

    # The routes' own dependencies (their annotations resolve in this module's globals).
    @app.get("/options")
    def echo(
        o: Annotated[PipelineOptions, Depends(pose_options)],
        t: Annotated[str | None, Depends(track_id_param)],
    ) -> None:
        seen.append((o, t))

    with TestClient(app) as client:
        response = client.get("/options", params=query(options))
    assert response.status_code == 200, response.text
    return seen[0]


def test_every_option_reaches_the_pipeline_alike_over_http_and_grpc() -> None:
    from slprnet_client import EstimateOptions

    values = samples()
    single = EstimateOptions(**{k: v for k, v in values.items() if k not in STREAM_ONLY})
    stream = EstimateOptions(**{k: v for k, v in values.items() if k not in SINGLE_ONLY})
    over_http, track_id = _through_http(single)
    assert track_id == values["track_id"]
    for options in (single, stream):
        over_grpc = _through_grpc(options)
        for name in pipeline_options():
            expected = as_pipeline(values[name])
            assert as_pipeline(getattr(over_grpc, name)) == expected, f"gRPC lost {name}"
            assert as_pipeline(getattr(over_http, name)) == expected, f"HTTP lost {name}"


def test_bench_forwards_every_option_it_has_a_flag_for() -> None:
    from slprnet_client import EstimateOptions

    from slprnet.cli import bench

    parser = argparse.ArgumentParser()
    bench.register(parser)
    names = {f.name for f in dataclasses.fields(EstimateOptions)}
    values = samples()
    argv, expected = ["--no-icp"], {"icp": False}
    for action in parser._actions:
        if action.dest not in names:
            continue
        flag = action.option_strings[0]
        if action.nargs == 0:  # a switch
            argv.append(flag)
            expected[action.dest] = True
        else:
            value = values[action.dest]
            argv += [flag, ",".join(map(str, value)) if isinstance(value, tuple) else str(value)]
            expected[action.dest] = value
    assert len(expected) >= 6, expected  # icp, max_instances, min_score, stop_early, passes, track_id
    options = bench._options(parser.parse_args(argv))
    for name, value in expected.items():
        assert getattr(options, name) == value, name


def test_grpc_answers_are_built_from_the_core_views_not_the_http_schemas() -> None:
    for path in (REPO / "service" / "grpc_api").glob("*.py"):
        assert "service.api" not in path.read_text(), path
