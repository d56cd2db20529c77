"""Generated artefacts match their sources: gRPC code vs the .proto, openapi/openapi.json vs the app."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import pytest

from service.tools import gen_openapi, gen_proto


def test_generated_grpc_code_matches_the_proto(capsys: pytest.CaptureFixture[str]) -> None:
    for target in gen_proto.TARGETS:
        stale = gen_proto.differences(target)
        assert not stale, (
            f"{target.name}: regenerate with `python -m service.tools.gen_proto`: {stale} differ"
        )
    assert gen_proto.main(["--check"]) == 0
    assert capsys.readouterr().out.count("is up to date") == len(gen_proto.TARGETS)


def test_generation_is_reproducible_and_import_fixed() -> None:
    with tempfile.TemporaryDirectory() as a, tempfile.TemporaryDirectory() as b:
        first = {p.name: p.read_bytes() for p in gen_proto.generate(Path(a))}
        second = {p.name: p.read_bytes() for p in gen_proto.generate(Path(b))}
    assert first == second
    grpc_code = first["pose_estimation_pb2_grpc.py"].decode()
    assert "from service.grpc_api.generated import pose_estimation_pb2" in grpc_code
    assert "from slprnet.v1" not in grpc_code


def test_openapi_document_matches_the_app() -> None:
    committed = gen_openapi.OPENAPI_PATH.read_text()
    fresh = gen_openapi.render(gen_openapi.openapi_document())
    assert committed == fresh, "openapi/openapi.json is stale: run `python -m service.tools.gen_openapi`"


def test_openapi_documents_the_contract() -> None:
    doc = json.loads(gen_openapi.OPENAPI_PATH.read_text())
    paths = doc["paths"]
    for path in (
        "/v1/poses",
        "/v1/poses/depth",
        "/v1/models",
        "/healthz",
        "/readyz",
        "/metrics",
        "/v2/health/live",
        "/v2/health/ready",
    ):
        assert path in paths, path
    body = paths["/v1/poses"]["post"]["requestBody"]["content"]
    assert {
        "application/octet-stream",
        "application/x-npy",
        "application/x-ply",
        "application/x-pcd",
        "application/json",
        "multipart/form-data",
    } <= set(body)
    assert set(paths["/v1/poses/depth"]["post"]["requestBody"]["content"]) >= {
        "image/png",
        "application/x-npy",
    }
    for status in ("400", "413", "415", "422", "503"):
        content = paths["/v1/poses"]["post"]["responses"][status]["content"]
        assert list(content) == ["application/problem+json"], status
    assert "Retry-After" in paths["/v1/poses"]["post"]["responses"]["503"]["headers"]
    detection = doc["components"]["schemas"]["Detection"]["properties"]
    assert {
        "id",
        "class_name",
        "score",
        "visibility",
        "position",
        "orientation",
        "matrix",
        "refinement",
    } <= set(detection)
    timing = doc["components"]["schemas"]["Timing"]["properties"]
    assert {"preprocess", "inference", "postprocess", "icp", "total"} <= set(timing)
    assert doc["components"]["securitySchemes"]["APIKeyHeader"]["name"] == "X-API-Key"


def test_the_document_requires_a_key_only_where_one_is_configured() -> None:
    """Without SLPRNET_API_KEY no operation requires one (the server answers without it); with a key, the
    estimates, the recent answers and the model descriptions do (v1 and KServe v2), and health, metrics,
    the viewer page and /v2 never."""
    from pydantic import SecretStr

    from service.main import create_app
    from service.settings import Settings

    def required(doc: dict) -> set[str]:
        return {path for path, ops in doc["paths"].items() for op in ops.values() if op.get("security")}

    assert required(create_app(Settings.model_construct()).openapi()) == set()
    keyed = create_app(Settings.model_construct(api_key=SecretStr("k"))).openapi()
    assert required(keyed) == {
        "/v1/poses",
        "/v1/poses/depth",
        "/v1/requests/{request_id}",
        "/v1/requests/{request_id}/overlay.png",
        "/v1/models",
        "/v2/models/{model_name}",
        "/v2/models/{model_name}/ready",
        "/v2/models/{model_name}/infer",
    }
    assert keyed["paths"]["/v1/models"]["get"]["security"] == [{"APIKeyHeader": []}]
