"""TLS for both front ends from PEM files: ``SLPRNET_TLS_CERT`` and ``SLPRNET_TLS_KEY`` (the server's
certificate chain and private key), and optionally ``SLPRNET_TLS_CLIENT_CA`` (the CA bundle client
certificates must chain to: mutual TLS, a client without a valid certificate is refused by the handshake).

The files are read and checked once, before the model loads, so that a wrong path, an unreadable file or a
key that does not belong to the certificate stops ``slprnet serve`` with one line naming the setting, not a
traceback from inside uvicorn or grpcio after start-up. The handshakes themselves are the standard library's
``ssl`` (uvicorn) and grpcio's BoringSSL: nothing here implements TLS.
"""

from __future__ import annotations

import ssl
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import grpc

    from service.settings import Settings

__all__ = ["TlsError", "TlsFiles", "load_tls"]


class TlsError(ValueError):
    """A TLS file is missing, unreadable, not PEM, or the key does not match the certificate."""


@dataclass(frozen=True)
class TlsFiles:
    """The checked PEM files and their bytes (grpcio takes bytes, uvicorn takes paths)."""

    cert_path: Path
    key_path: Path
    client_ca_path: Path | None
    cert: bytes
    key: bytes
    client_ca: bytes | None

    @property
    def mutual(self) -> bool:
        """Whether clients must present a certificate."""
        return self.client_ca is not None

    def uvicorn_options(self) -> dict[str, Any]:
        """``uvicorn.Config`` keyword arguments for HTTPS (and client certificates with a client CA)."""
        options: dict[str, Any] = {"ssl_certfile": str(self.cert_path), "ssl_keyfile": str(self.key_path)}
        if self.client_ca_path is not None:
            options.update(ssl_ca_certs=str(self.client_ca_path), ssl_cert_reqs=ssl.CERT_REQUIRED)
        return options

    def grpc_credentials(self) -> grpc.ServerCredentials:
        """grpcio server credentials of the same files."""
        import grpc

        return grpc.ssl_server_credentials(
            [(self.key, self.cert)], root_certificates=self.client_ca, require_client_auth=self.mutual
        )


def _read(setting: str, path: Path) -> bytes:
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise TlsError(f"cannot read {setting} {path}: {exc.strerror or exc}") from None
    if b"-----BEGIN " not in data:
        raise TlsError(f"{setting} {path} is not a PEM file (no -----BEGIN line)")
    return data


def load_tls(settings: Settings) -> TlsFiles | None:
    """The TLS files of ``settings``, checked; None when TLS is off (no certificate configured).

    Raises:
        TlsError: one line naming the setting and the problem.
    """
    if settings.tls_cert is None:
        return None
    assert settings.tls_key is not None  # Settings requires both
    cert = _read("SLPRNET_TLS_CERT", settings.tls_cert)
    key = _read("SLPRNET_TLS_KEY", settings.tls_key)
    context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    try:
        context.load_cert_chain(str(settings.tls_cert), str(settings.tls_key))
    except ssl.SSLError as exc:
        raise TlsError(
            f"SLPRNET_TLS_KEY {settings.tls_key} does not match SLPRNET_TLS_CERT {settings.tls_cert}, or one "
            f"of them is malformed ({exc.reason or exc})"
        ) from None
    client_ca = None
    if settings.tls_client_ca is not None:
        client_ca = _read("SLPRNET_TLS_CLIENT_CA", settings.tls_client_ca)
        try:
            context.load_verify_locations(cafile=str(settings.tls_client_ca))
        except ssl.SSLError as exc:
            raise TlsError(
                f"SLPRNET_TLS_CLIENT_CA {settings.tls_client_ca} holds no usable certificate "
                f"({exc.reason or exc})"
            ) from None
    return TlsFiles(settings.tls_cert, settings.tls_key, settings.tls_client_ca, cert, key, client_ca)
