"""Run the HTTP (uvicorn) and gRPC (grpc.aio) front ends in one process, on one event loop and one engine.

Start-up: the model is loaded first (a missing or corrupt model raises
:class:`~service.core.engine.ModelUnavailable` before anything listens), then both servers start and
answer liveness at once while the engine warms up; ``/readyz`` and gRPC health report ready only after the
warm-up. A failed warm-up shuts both servers down and raises ``ModelUnavailable``.

Shutdown on SIGTERM / SIGINT: readiness turns false, both servers stop accepting, requests in flight get
up to ``shutdown_grace_s`` seconds to finish, then the engine's workers are joined. A second SIGINT
interrupts at once.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import socket
from collections.abc import Iterator

import uvicorn

from service.core.engine import InferenceEngine, ModelUnavailable
from service.core.tls import TlsFiles, load_tls
from service.grpc_api.server import GrpcFrontEnd
from service.main import create_app
from service.settings import Settings

log = logging.getLogger("service")


class _Server(uvicorn.Server):
    """uvicorn's server without its own signal handling (the runner stops HTTP and gRPC together; uvicorn
    would otherwise re-raise the captured signal after its shutdown and kill the process mid-way)."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        yield


def bind_http_socket(host: str, port: int) -> socket.socket:
    """A listening-ready TCP socket on ``host:port``.

    Bound here rather than by uvicorn, which answers a failed bind with ``sys.exit`` from inside the event
    loop; an ``OSError`` naming the address lets ``slprnet serve`` exit with one clear line instead.

    Raises:
        OSError: the address is in use, not local, or cannot be resolved.
    """
    try:
        family, kind, proto, _, address = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
        sock = socket.socket(family, kind, proto)
    except OSError as exc:
        raise OSError(f"cannot bind the HTTP server to {host}:{port}: {exc}") from None
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
    except OSError as exc:
        sock.close()
        raise OSError(f"cannot bind the HTTP server to {host}:{port}: {exc.strerror or exc}") from None
    return sock


def configure_logging(level: str) -> None:
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger().setLevel(level)


async def serve(
    engine: InferenceEngine,
    settings: Settings,
    stop: asyncio.Event | None = None,
    tls: TlsFiles | None = None,
) -> None:
    """Serve until ``stop`` is set (default: until SIGTERM / SIGINT); over TLS with ``tls``.

    Raises:
        ModelUnavailable: the warm-up failed, or the engine stopped serving (an estimator process died).
        OSError: a port cannot be bound.
    """
    loop = asyncio.get_running_loop()
    if stop is None:
        stop = asyncio.Event()

        def on_signal(sig: signal.Signals) -> None:
            log.info("received %s: shutting down gracefully", sig.name)
            stop.set()
            for s in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(s)  # a second Ctrl+C interrupts at once

        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, on_signal, sig)

    app = create_app(settings, engine)
    config = uvicorn.Config(
        app,
        host=settings.http_host,
        port=settings.http_port,
        log_level=settings.log_level.lower(),
        access_log=settings.access_log,
        lifespan="off",
        timeout_graceful_shutdown=int(settings.shutdown_grace_s) or None,
        **(tls.uvicorn_options() if tls is not None else {}),
    )
    http = _Server(config)
    sock = bind_http_socket(settings.http_host, settings.http_port)
    try:
        grpc_server = GrpcFrontEnd(engine, settings, tls)
    except OSError:
        sock.close()
        raise
    await grpc_server.start()
    http_task = asyncio.create_task(http.serve(sockets=[sock]))
    try:
        while not http.started:
            if http_task.done():
                await http_task
                raise OSError(f"the HTTP server on {settings.http_host}:{settings.http_port} did not start")
            await asyncio.sleep(0.01)
        http_port = sock.getsockname()[1]
        log.info(
            "listening: %s on %s:%d, gRPC%s on %s:%d",
            "HTTP" if tls is None else "HTTPS",
            settings.http_host,
            http_port,
            "" if tls is None else (" with mutual TLS" if tls.mutual else " with TLS"),
            settings.grpc_host,
            grpc_server.port,
        )

        # The engine's fatal error (an estimator process died) stops the server like a signal does.
        def stop_on_failure() -> None:
            loop.call_soon_threadsafe(stop.set)

        engine.on_fatal = stop_on_failure
        await asyncio.to_thread(engine.warm_up, settings.warmup)
        await grpc_server.set_serving(True)
        log.info("ready: model %s %s", engine.model_info.name, engine.model_info.version)
        stop_task = asyncio.create_task(stop.wait())
        await asyncio.wait({stop_task, http_task}, return_when=asyncio.FIRST_COMPLETED)
        stop_task.cancel()
    finally:
        engine.begin_shutdown()
        http.should_exit = True
        await asyncio.gather(grpc_server.stop(settings.shutdown_grace_s), return_exceptions=True)
        with contextlib.suppress(BaseException):
            await http_task
        await asyncio.to_thread(engine.close)
        log.info("stopped")
    if engine.failed:
        raise ModelUnavailable(engine.not_ready_reason)


def run(settings: Settings) -> None:
    """Load the model and serve until SIGTERM / SIGINT (what ``slprnet serve`` does).

    Raises:
        TlsError: a TLS file is unreadable or the key does not match the certificate (before the model
            loads).
        ModelUnavailable: the model is missing, corrupt, of unknown classes, or fails its warm-up.
    """
    configure_logging(settings.log_level)
    tls = load_tls(settings)
    engine = InferenceEngine.load(settings)
    try:
        asyncio.run(serve(engine, settings, tls=tls))
    except ModelUnavailable:
        raise
    finally:
        engine.close()


__all__ = ["ModelUnavailable", "configure_logging", "run", "serve"]
