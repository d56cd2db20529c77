"""``slprnet serve``: the HTTP + gRPC pose service with the shipped model by default.

Every option falls back to its ``SLPRNET_*`` environment variable (:class:`service.settings.Settings`),
then to the default. A missing or unusable model, or an unreadable or mismatched TLS file, exits with
status 2 and a one-line reason; nothing is served.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from slprnet.cli.errors import CliError

# (flag, settings field, type, help)
_OPTIONS: list[tuple[str, str, type, str]] = [
    ("--model", "model_path", Path, "ONNX model (default: $SLPRNET_MODEL_PATH or the shipped model)"),
    ("--host", "http_host", str, "HTTP bind address (default 0.0.0.0)"),
    ("--http-port", "http_port", int, "HTTP port (default 8000; 0 = any free port)"),
    ("--grpc-host", "grpc_host", str, "gRPC bind address (default 0.0.0.0)"),
    ("--grpc-port", "grpc_port", int, "gRPC port (default 50051; 0 = any free port)"),
    ("--threads", "intra_op_threads", int, "onnxruntime intra-op threads (default: the CPUs available)"),
    (
        "--max-concurrent",
        "max_concurrent",
        int,
        "estimates run at once (default: the CPUs available; with --processes, that count)",
    ),
    ("--max-queue", "max_queue", int, "estimates allowed to wait; beyond that 503 (default 8)"),
    ("--max-points", "max_points", int, "largest cloud (points) or depth image (pixels) (default 2000000)"),
    ("--max-body-bytes", "max_body_bytes", int, "largest HTTP body (default 64 MiB)"),
    ("--request-timeout", "request_timeout_s", float, "seconds a request may wait and run (default 120)"),
    ("--processes", "processes", int, "estimator processes, each pinned to a share of the CPUs (default 1)"),
    (
        "--stream-frames-in-flight",
        "stream_frames_in_flight",
        int,
        "frames of one camera stream estimated side by side, while workers are idle (default: --processes)",
    ),
    ("--log-level", "log_level", str, "DEBUG, INFO, WARNING or ERROR (default INFO)"),
    ("--tls-cert", "tls_cert", Path, "PEM certificate chain: HTTPS and gRPC with TLS (with --tls-key)"),
    ("--tls-key", "tls_key", Path, "PEM private key of --tls-cert"),
    ("--tls-client-ca", "tls_client_ca", Path, "PEM CA bundle of client certificates: mutual TLS"),
]


def register(parser: argparse.ArgumentParser) -> None:
    for flag, field, kind, help_text in _OPTIONS:
        parser.add_argument(flag, dest=field, type=kind, default=None, help=help_text)
    parser.add_argument(
        "--no-warmup",
        dest="warmup",
        action="store_false",
        default=None,
        help="report ready without a warm-up run",
    )
    parser.add_argument(
        "--no-stream-tracking",
        dest="stream_tracking",
        action="store_false",
        default=None,
        help="search every frame of a camera stream anew (default: refine the stream's last poses first)",
    )
    parser.add_argument(
        "--no-access-log",
        dest="access_log",
        action="store_false",
        default=None,
        help="no per-request log lines",
    )
    parser.set_defaults(handler=_serve)


def _settings(args: argparse.Namespace) -> Any:
    from pydantic import ValidationError
    from pydantic_settings import SettingsError

    from service.settings import Settings

    overrides = {
        field: getattr(args, field)
        for field in [f for _, f, _, _ in _OPTIONS] + ["warmup", "access_log", "stream_tracking"]
        if getattr(args, field, None) is not None
    }
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        # A check across fields has no location: it names its fields in its message.
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'settings'}: {e['msg']}" for e in exc.errors()
        )
        raise CliError(f"invalid settings: {problems}") from None
    except SettingsError as exc:
        # An environment value a list setting cannot even be parsed from (pydantic-settings reads those
        # as JSON) fails before validation, naming the field but not the fix.
        raise CliError(f"invalid settings: {exc}: a list is JSON there, e.g. '[0.2, 0.1, 0.05]'") from None


def _serve(args: argparse.Namespace) -> int:
    settings = _settings(args)
    from service.core.engine import ModelUnavailable
    from service.core.tls import TlsError
    from service.runner import run

    try:
        run(settings)
    except (ModelUnavailable, TlsError) as exc:
        raise CliError(f"cannot serve: {exc}") from None
    except OSError as exc:
        raise CliError(f"cannot serve: {exc}") from None
    return 0
