"""TLS on both front ends, over real sockets, with certificates made here (the ``cryptography`` package):
HTTPS and gRPC with TLS through the SDK, a client that does not trust the server, mutual TLS with and
without a client certificate, and ``slprnet serve`` refusing unreadable or mismatched files in one line."""

from __future__ import annotations

import datetime
import ipaddress
import ssl
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import grpc
import httpx
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from service_testlib import REPO, ServerProcess, free_port, serve_command, server_env
from slprnet_client import PoseClient, PoseServiceError


@dataclass(frozen=True)
class Pki:
    ca: Path
    rogue_ca: Path
    server_cert: Path
    server_key: Path
    client_cert: Path
    client_key: Path
    other_key: Path


def _name(common: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common)])


def _write_key(key: ec.EllipticCurvePrivateKey, path: Path) -> Path:
    path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
    )
    return path


def _certificate(
    subject: str,
    key: ec.EllipticCurvePrivateKey,
    issuer: tuple[x509.Certificate, ec.EllipticCurvePrivateKey] | None,
    usage: ExtendedKeyUsageOID | None = None,
) -> x509.Certificate:
    now = datetime.datetime.now(datetime.UTC)
    signer_name = _name(subject) if issuer is None else issuer[0].subject
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(subject))
        .issuer_name(signer_name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=issuer is None, path_length=None), critical=True)
    )
    if issuer is None:
        builder = builder.add_extension(
            x509.KeyUsage(True, False, False, False, False, True, True, False, False), critical=True
        )
    if usage is not None:
        builder = builder.add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
    if usage == ExtendedKeyUsageOID.SERVER_AUTH:
        builder = builder.add_extension(
            x509.SubjectAlternativeName(
                [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
            ),
            critical=False,
        )
    return builder.sign(key if issuer is None else issuer[1], hashes.SHA256())


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Pki:
    root = tmp_path_factory.mktemp("pki")

    def pem(cert: x509.Certificate, name: str) -> Path:
        path = root / name
        path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        return path

    keys = {
        name: ec.generate_private_key(ec.SECP256R1()) for name in ("ca", "rogue", "server", "client", "other")
    }
    ca = _certificate("slprnet test CA", keys["ca"], None)
    rogue = _certificate("someone else's CA", keys["rogue"], None)
    server = _certificate("127.0.0.1", keys["server"], (ca, keys["ca"]), ExtendedKeyUsageOID.SERVER_AUTH)
    client = _certificate("robot-cell-3", keys["client"], (ca, keys["ca"]), ExtendedKeyUsageOID.CLIENT_AUTH)
    return Pki(
        ca=pem(ca, "ca.pem"),
        rogue_ca=pem(rogue, "rogue-ca.pem"),
        server_cert=pem(server, "server.pem"),
        server_key=_write_key(keys["server"], root / "server.key"),
        client_cert=pem(client, "client.pem"),
        client_key=_write_key(keys["client"], root / "client.key"),
        other_key=_write_key(keys["other"], root / "other.key"),
    )


def _tls_server(model: Path, log_path: Path, pki: Pki, mutual: bool) -> ServerProcess:
    """``slprnet serve`` over TLS, once ``/readyz`` answers over HTTPS."""
    http_port, grpc_port = free_port(), free_port()
    settings = {"tls_cert": pki.server_cert, "tls_key": pki.server_key}
    if mutual:
        settings["tls_client_ca"] = pki.ca
    env = server_env(model, http_port=http_port, grpc_port=grpc_port, **settings)
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(serve_command(), env=env, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
    server = ServerProcess(proc, http_port, grpc_port, log_path)
    context = ssl.create_default_context(cafile=str(pki.ca))
    if mutual:
        context.load_cert_chain(str(pki.client_cert), str(pki.client_key))
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}:\n{server.log()[-3000:]}")
        try:
            if (
                httpx.get(f"https://127.0.0.1:{http_port}/readyz", verify=context, timeout=2).status_code
                == 200
            ):
                return server
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    server.stop()
    raise RuntimeError(f"TLS server not ready:\n{server.log()[-3000:]}")


@pytest.fixture(scope="module")
def tls_server(tmp_path_factory, transport_model, pki):
    server = _tls_server(transport_model, tmp_path_factory.mktemp("logs") / "tls.log", pki, mutual=False)
    yield server
    assert server.stop() == 0


@pytest.fixture(scope="module")
def mtls_server(tmp_path_factory, transport_model, pki):
    server = _tls_server(transport_model, tmp_path_factory.mktemp("logs") / "mtls.log", pki, mutual=True)
    yield server
    assert server.stop() == 0


def _urls(server: ServerProcess) -> dict[str, str]:
    return {"http": f"https://127.0.0.1:{server.http_port}", "grpc": f"grpcs://127.0.0.1:{server.grpc_port}"}


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_tls_answers_a_client_that_trusts_the_server(tls_server, pki, transport) -> None:
    with PoseClient(_urls(tls_server)[transport], ca_bundle=pki.ca, retries=0) as client:
        info = client.model_info()
        assert info.class_names
        assert client.health().ready
    assert "HTTPS on 127.0.0.1" in tls_server.log() and "gRPC with TLS" in tls_server.log()


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_a_client_that_does_not_trust_the_server_is_refused(tls_server, pki, transport) -> None:
    with PoseClient(_urls(tls_server)[transport], ca_bundle=pki.rogue_ca, retries=0, timeout=10) as client:
        with pytest.raises(PoseServiceError) as info:
            client.model_info()
    if transport == "http":
        assert info.value.code == "UNAUTHENTICATED" and "TLS handshake" in str(info.value), info.value
        assert not info.value.retryable
    else:
        assert info.value.code == "UNAVAILABLE", info.value


def test_plain_clients_get_no_answer_from_a_tls_port(tls_server) -> None:
    with pytest.raises(httpx.HTTPError):
        httpx.get(f"http://127.0.0.1:{tls_server.http_port}/readyz", timeout=5)
    channel = grpc.insecure_channel(f"127.0.0.1:{tls_server.grpc_port}")
    try:
        with pytest.raises(grpc.FutureTimeoutError):
            grpc.channel_ready_future(channel).result(timeout=3)
    finally:
        channel.close()


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_mutual_tls_wants_a_client_certificate(mtls_server, pki, transport) -> None:
    url = _urls(mtls_server)[transport]
    with PoseClient(
        url, ca_bundle=pki.ca, client_cert=(pki.client_cert, pki.client_key), retries=0
    ) as client:
        assert client.model_info().class_names
    with PoseClient(url, ca_bundle=pki.ca, retries=0, timeout=10) as client:
        with pytest.raises(PoseServiceError) as info:
            client.model_info()
    assert info.value.code in ("UNAUTHENTICATED", "UNAVAILABLE"), info.value
    assert "with mutual TLS" in mtls_server.log()


def test_the_sdk_checks_its_tls_arguments(pki, tmp_path) -> None:
    with pytest.raises(ValueError, match="https:// or grpcs://"):
        PoseClient("http://127.0.0.1:8000", ca_bundle=pki.ca)
    with pytest.raises(ValueError, match="cannot read the CA bundle"):
        PoseClient("https://127.0.0.1:8000", ca_bundle=tmp_path / "missing.pem")
    with pytest.raises(ValueError, match="does not match the client certificate"):
        PoseClient("https://127.0.0.1:8000", ca_bundle=pki.ca, client_cert=(pki.client_cert, pki.other_key))


def _serve_fails(model: Path, **settings: object) -> str:
    env = server_env(model, http_port=free_port(), grpc_port=free_port(), **settings)
    proc = subprocess.run(serve_command(), env=env, capture_output=True, text=True, timeout=60, cwd=REPO)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    return lines[0]


def test_serve_refuses_unreadable_or_mismatched_tls_files(transport_model, pki, tmp_path) -> None:
    line = _serve_fails(transport_model, tls_cert=pki.server_cert, tls_key=pki.other_key)
    assert "SLPRNET_TLS_KEY" in line and "does not match" in line, line
    line = _serve_fails(transport_model, tls_cert=tmp_path / "nope.pem", tls_key=pki.server_key)
    assert "cannot read SLPRNET_TLS_CERT" in line, line
    line = _serve_fails(transport_model, tls_cert=pki.server_cert)
    assert "tls_cert and tls_key go together" in line, line
    not_pem = tmp_path / "ca.txt"
    not_pem.write_text("not a certificate")
    line = _serve_fails(
        transport_model, tls_cert=pki.server_cert, tls_key=pki.server_key, tls_client_ca=not_pem
    )
    assert "SLPRNET_TLS_CLIENT_CA" in line and "not a PEM file" in line, line
