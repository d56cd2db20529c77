"""Property-based run of schemathesis against the real server from openapi/openapi.json: no 5xx, status
codes, content types and schemas as documented, data outside the document refused, data inside it
accepted (up to what a document cannot say: tests/service/schemathesis.toml), and nothing hangs."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from service_testlib import REPO


def schemathesis_command() -> list[str]:
    exe = Path(sys.executable).with_name("schemathesis")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("schemathesis")
    if found is None:
        pytest.fail("schemathesis is a development dependency and must be installed")
    return [found]


def test_schemathesis_finds_no_server_errors(server, tmp_path) -> None:
    cmd = [
        *schemathesis_command(),
        "--config-file",
        str(Path(__file__).with_name("schemathesis.toml")),
        "run",
        str(REPO / "openapi" / "openapi.json"),
        "--url",
        server.url,
        "--checks",
        "not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance,"
        "response_headers_conformance,negative_data_rejection,positive_data_acceptance",
        "--max-examples",
        "30",
        "--workers",
        "1",
        "--seed",
        "20210211",
        "--request-timeout",
        "30",
        "--max-response-time",
        "30",
        "--continue-on-failure",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-6000:] + proc.stderr[-2000:]
    assert "passed" in proc.stdout
    # Still serving, and no request ended in a server fault.
    assert httpx.get(f"{server.url}/readyz").status_code == 200
    metrics = httpx.get(f"{server.url}/metrics").text
    assert 'code="500"' not in metrics
