"""``slprnet bench``: latency and throughput of a running pose service (HTTP and gRPC).

One synthetic 640 x 480 depth frame of a bin with ``--objects`` parts of the served model's classes is
generated (physics drop + rendering, :mod:`slprnet.scenes`) and sent as a 16-bit PNG:

1. latency, one client: ``--requests`` sequential requests over HTTP and over gRPC (p50 / p95 / max ms,
   measured by the client, end to end);
2. throughput over HTTP with 1 and with 4 concurrent clients (requests per second, and their ratio);
3. streaming: frames offered at ``--stream-fps`` for ``--stream-seconds`` on one ``StreamPoses`` call;
   reports the frames answered per second, the frames the server dropped (latest frame wins), the
   median time from sending an answered frame to its reply and the share of detections the server
   tracked (carried over from the stream's previous answer: every frame is the same static bin, so with
   the server's tracking on, the frames after the first are refined, not searched; ``--no-stream-track``
   asks for every frame to be searched anew).

Every request asks for the whole frame, or with ``--max-instances`` / ``--min-score`` / ``--stop-early``
for what a robot's pick request asks (the next few parts, the search stopping once it has them). With
``--track-id`` every single request (HTTP, unary gRPC) names that track id: a fixed camera polled one
request at a time, whose requests after the first start from the poses of the last answer (the latency
runs then report the share of detections tracked).
Errors are counted, never hidden; ``--json`` prints every figure for scripts.

It is a client of the service like any other, built on the SDK (:mod:`slprnet_client`, ``clients/``): its
request options are the SDK's :class:`~slprnet_client.options.EstimateOptions`, each flag forwarded by
the option's name (``--max-instances`` is ``max_instances``; ``--no-icp`` is ``icp``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from slprnet.cli.bench_frame import DEPTH_SCALE, HEIGHT, INTRINSICS, WIDTH, encode_png, render_bin
from slprnet.cli.errors import CliError
from slprnet.pipeline.types import MAX_PASSES


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--http", default="http://127.0.0.1:8000", help="HTTP base URL (default %(default)s)")
    parser.add_argument(
        "--grpc",
        default="127.0.0.1:50051",
        help="gRPC target host:port or grpc://host:port (default %(default)s)",
    )
    parser.add_argument("--api-key", default=None, help="API key, when the server requires one")
    parser.add_argument("--objects", type=int, default=20, help="parts in the bin (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default %(default)s)")
    parser.add_argument(
        "--requests", type=int, default=30, help="requests per latency run (default %(default)s)"
    )
    parser.add_argument("--warmup", type=int, default=3, help="untimed requests first (default %(default)s)")
    parser.add_argument(
        "--concurrency", type=int, default=4, help="clients of the throughput run (default 4)"
    )
    parser.add_argument("--stream-fps", type=float, default=15.0, help="frame rate offered on the stream")
    parser.add_argument("--stream-seconds", type=float, default=10.0, help="length of the stream run")
    parser.add_argument("--no-icp", action="store_true", help="ask for poses without ICP refinement")
    parser.add_argument(
        "--no-stream-tracking",
        action="store_true",
        help="ask the stream not to track (every frame searched anew; default: the server's setting)",
    )
    parser.add_argument(
        "--max-instances", type=int, default=None, help="ask for at most this many parts (default: all)"
    )
    parser.add_argument("--min-score", type=float, default=None, help="ask for parts scoring at least this")
    parser.add_argument(
        "--stop-early",
        action="store_true",
        help="a pick request: stop once --max-instances parts reach --min-score (see the API's stop_early)",
    )
    parser.add_argument(
        "--passes",
        type=int,
        default=None,
        help=f"network passes per request, 1 to {MAX_PASSES} (default: the server's)",
    )
    parser.add_argument(
        "--track-id",
        default=None,
        help="name this track id in every single request (a fixed camera polled request by request: the "
        "requests after the first are tracked; default: none)",
    )
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.set_defaults(handler=_bench)


def percentiles(ms: list[float]) -> dict[str, float]:
    """p50 / p95 / max / mean of latencies in milliseconds."""
    a = np.asarray(ms, dtype=np.float64)
    if a.size == 0:
        return {"p50": float("nan"), "p95": float("nan"), "max": float("nan"), "mean": float("nan")}
    return {
        "p50": float(np.percentile(a, 50)),
        "p95": float(np.percentile(a, 95)),
        "max": float(a.max()),
        "mean": float(a.mean()),
    }


def _options(args: argparse.Namespace) -> Any:
    """The requests' :class:`~slprnet_client.options.EstimateOptions`: every flag named as an option.

    Raises:
        CliError: a malformed option (the message names its flag).
    """
    from slprnet_client import EstimateOptions

    names = {f.name for f in dataclasses.fields(EstimateOptions)}
    values = {k: v for k, v in vars(args).items() if k in names and v is not None}
    values["icp"] = not args.no_icp
    try:
        return EstimateOptions(**values)
    except ValueError as exc:  # its message begins with the option's name
        name = str(exc).split(" ", 1)[0]
        raise CliError(f"--{name.replace('_', '-')}: {exc}" if name in names else str(exc)) from None


class _Clients:
    """HTTP and gRPC callers of one depth frame, through the SDK (no retries: errors are counted); each
    call returns (ok, milliseconds, detections)."""

    def __init__(self, args: argparse.Namespace, png: bytes, options: Any) -> None:
        from slprnet_client import PoseClient

        self.args = args
        self.png = png
        self.options = options
        self.local = threading.local()
        self.lock = threading.Lock()
        # The server's own per-stage timings of each answered HTTP request (list.append is atomic).
        self.stages: list[dict[str, float]] = []
        # Per answered single request: (detections tracked, detections).
        self.tracked: list[tuple[int, int]] = []
        target = args.grpc if "://" in args.grpc else f"grpc://{args.grpc}"
        self.grpc = PoseClient(target, api_key=args.api_key, timeout=120, retries=0)
        self.clients = [self.grpc]

    def _http_client(self) -> Any:
        client = getattr(self.local, "client", None)
        if client is None:
            from slprnet_client import PoseClient

            client = self.local.client = PoseClient(
                self.args.http, api_key=self.args.api_key, timeout=120, retries=0
            )
            with self.lock:
                self.clients.append(client)
        return client

    def _call(self, client: Any, stages: bool) -> tuple[bool, float, int]:
        from slprnet_client import PoseServiceError

        start = time.perf_counter()
        try:
            result = client.estimate_depth(self.png, INTRINSICS, DEPTH_SCALE, self.options)
        except PoseServiceError:
            return False, (time.perf_counter() - start) * 1000.0, 0
        ms = (time.perf_counter() - start) * 1000.0
        found = result.detections
        if stages:
            self.stages.append(dict(result.timing_ms))
        self.tracked.append((sum(d.tracked for d in found), len(found)))
        return True, ms, len(found)

    def http(self) -> tuple[bool, float, int]:
        return self._call(self._http_client(), stages=True)

    def grpc_unary(self) -> tuple[bool, float, int]:
        return self._call(self.grpc, stages=False)

    def close(self) -> None:
        for client in self.clients:
            client.close()


def _tracked_fraction(counts: list[tuple[int, int]]) -> float | None:
    detections = sum(n for _, n in counts)
    return sum(k for k, _ in counts) / detections if detections else None


def _latency(call: Any, n: int, warmup: int, label: str, tracked: list[tuple[int, int]]) -> dict[str, Any]:
    from tqdm import tqdm

    for _ in range(warmup):
        call()
    tracked.clear()
    ms, errors, dets = [], 0, []
    for _ in tqdm(range(n), desc=label, leave=False):
        ok, t, d = call()
        if ok:
            ms.append(t)
            dets.append(d)
        else:
            errors += 1
    return {
        **percentiles(ms),
        "requests": n,
        "errors": errors,
        "detections": int(np.median(dets)) if dets else 0,
        "tracked_fraction": _tracked_fraction(tracked),
    }


def _throughput(call: Any, clients: int, n_per_client: int) -> dict[str, Any]:
    def worker(_: int) -> tuple[int, int]:
        ok_count = err = 0
        for _ in range(n_per_client):
            ok, _t, _d = call()
            ok_count += ok
            err += not ok
        return ok_count, err

    start = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        results = list(pool.map(worker, range(clients)))
    wall = time.perf_counter() - start
    done = sum(r[0] for r in results)
    return {
        "clients": clients,
        "requests": clients * n_per_client,
        "errors": sum(r[1] for r in results),
        "seconds": wall,
        "rps": done / wall,
    }


def _stream(c: _Clients, fps: float, seconds: float, track: bool | None) -> dict[str, Any]:
    from slprnet_client import PoseServiceError

    n_frames = max(1, int(fps * seconds))
    period = 1.0 / fps

    sent: dict[int, float] = {}  # by frame_index: every frame has the camera's one frame_id

    def frames() -> Any:
        start = time.perf_counter()
        for i in range(n_frames):
            delay = start + i * period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            sent[i] = time.perf_counter()
            yield ("bench", c.png)

    # A stream tracks by frame_id (--track-id is for single requests).
    options = dataclasses.replace(c.options, track_id=None, track=track)
    answered = errors = detections = tracked = 0
    ages: list[float] = []  # seconds from sending an answered frame to its reply
    last = None
    start = time.perf_counter()
    try:
        for reply in c.grpc.stream(frames(), options, intrinsics=INTRINSICS, depth_scale=DEPTH_SCALE):
            last = reply
            if reply.result is not None:
                answered += 1
                ages.append(time.perf_counter() - sent[reply.frame_index])
                detections += len(reply.result.detections)
                tracked += sum(d.tracked for d in reply.result.detections)
            else:
                errors += 1
    except PoseServiceError:
        errors += 1
    wall = time.perf_counter() - start
    return {
        "offered_fps": fps,
        "frames": n_frames,
        "answered": answered,
        "errors": errors,
        "dropped": int(last.frames_dropped) if last is not None else n_frames,
        "answered_fps": answered / wall,
        "reply_ms_p50": float(np.percentile(ages, 50)) * 1000.0 if ages else None,
        # A tracked stream's frames are mostly fast, with a full search now and then (new parts, or
        # parts carried over track_max_frames): the tail is what a robot waiting on a pose notices.
        "reply_ms_p95": float(np.percentile(ages, 95)) * 1000.0 if ages else None,
        "reply_ms_max": float(np.max(ages)) * 1000.0 if ages else None,
        "tracked_fraction": tracked / detections if detections else None,
        "seconds": wall,
    }


def _bench(args: argparse.Namespace) -> int:
    try:
        from slprnet_client import PoseClient, PoseServiceError
    except ImportError:
        raise CliError("slprnet bench needs the SDK (pip install -e ./clients)") from None
    if args.requests < 1 or args.concurrency < 1 or args.stream_fps <= 0 or args.stream_seconds <= 0:
        raise CliError("--requests, --concurrency, --stream-fps and --stream-seconds must be positive")
    if args.max_instances is not None and args.max_instances < 1:
        raise CliError(f"--max-instances must be at least 1, got {args.max_instances}")
    if args.stop_early and args.max_instances is None:
        raise CliError("--stop-early needs --max-instances: the count of parts to stop at")
    if args.passes is not None and not 1 <= args.passes <= MAX_PASSES:
        raise CliError(f"--passes must lie in 1..{MAX_PASSES}, got {args.passes}")
    options = _options(args)
    try:
        with PoseClient(args.http, api_key=args.api_key, timeout=10, retries=0) as probe:
            info = probe.model_info()
    except ValueError as exc:
        raise CliError(f"--http: {exc}") from None
    except PoseServiceError as exc:
        if exc.status is None:
            raise CliError(f"cannot reach the service at {args.http}: {exc.detail}") from None
        raise CliError(f"GET /v1/models answered {exc.status}: {exc.detail[:300]}") from None
    model = {"name": info.name, "version": info.version}
    classes = info.class_names
    depth, n_parts = render_bin(classes, args.objects, args.seed)
    png = encode_png(depth)
    clients = _Clients(args, png, options)
    try:
        results: dict[str, Any] = {
            "model": model,
            "frame": {
                "width": WIDTH,
                "height": HEIGHT,
                "parts": n_parts,
                "png_bytes": len(png),
                "valid_pixels": int((depth > 0).sum()),
                "icp": not args.no_icp,
            },
            "request": {
                "max_instances": args.max_instances,
                "min_score": args.min_score,
                "stop_early": args.stop_early,
                "track_id": args.track_id,
                "passes": args.passes,
            },
        }
        for _ in range(args.warmup):
            clients.http()
        clients.stages.clear()
        results["http_latency_ms"] = _latency(clients.http, args.requests, 0, "HTTP latency", clients.tracked)
        # Where the time goes inside the server (median per stage over the timed single-client requests):
        # the end-to-end figures alone cannot tell transport from the pose pipeline.
        timed = list(clients.stages)
        results["http_latency_ms"]["server_stages_ms"] = {
            stage: float(np.median([t[stage] for t in timed if stage in t]))
            for stage in (timed[0] if timed else {})
        }
        results["grpc_latency_ms"] = _latency(
            clients.grpc_unary, args.requests, args.warmup, "gRPC latency", clients.tracked
        )
        one = _throughput(clients.http, 1, args.requests)
        many = _throughput(clients.http, args.concurrency, max(1, args.requests // 2))
        # No speedup to report when every single-client request failed (they are counted as errors).
        speedup = many["rps"] / one["rps"] if one["rps"] > 0 else None
        results["throughput"] = {"one_client": one, "concurrent": many, "speedup": speedup}
        results["stream"] = _stream(
            clients, args.stream_fps, args.stream_seconds, False if args.no_stream_tracking else None
        )
    finally:
        clients.close()
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    h, g = results["http_latency_ms"], results["grpc_latency_ms"]
    t, s = results["throughput"], results["stream"]
    icp = "off" if args.no_icp else "on"
    print(f"model {model['name']} {model['version']}; frame {WIDTH}x{HEIGHT}, {n_parts} parts, ICP {icp}")
    if args.max_instances is not None or args.min_score is not None:
        stop = ", stop early" if args.stop_early else ""
        print(f"request: max_instances {args.max_instances}, min_score {args.min_score}{stop}")
    if args.track_id is not None:
        print(f"single requests tracked as {args.track_id!r}")
    if args.passes is not None:
        print(f"network passes per request: {args.passes}")
    for name, lat in (("HTTP", h), ("gRPC", g)):
        share = lat["tracked_fraction"]
        print(
            f"{name} latency: p50 {lat['p50']:.1f} ms, p95 {lat['p95']:.1f} ms, max {lat['max']:.1f} ms "
            f"({lat['requests']} requests, {lat['errors']} errors, {lat['detections']} detections"
            + ("" if share is None or args.track_id is None else f", {100 * share:.0f} % tracked")
            + ")"
        )
    if h.get("server_stages_ms"):
        split = ", ".join(f"{stage} {ms:.0f}" for stage, ms in h["server_stages_ms"].items())
        print(f"server stages (HTTP, median ms): {split}")
    errors = t["one_client"]["errors"] + t["concurrent"]["errors"]
    speedup = "one client failed: no speedup" if t["speedup"] is None else f"x{t['speedup']:.2f}"
    print(
        f"throughput: 1 client {t['one_client']['rps']:.2f} req/s, {args.concurrency} clients "
        f"{t['concurrent']['rps']:.2f} req/s ({speedup}), errors {errors}"
    )
    print(
        f"stream: offered {s['offered_fps']:g} fps, answered {s['answered_fps']:.2f} fps, "
        f"dropped {s['dropped']} of {s['frames']} frames, errors {s['errors']}"
        + (
            ""
            if s["reply_ms_p50"] is None
            else f", reply p50 {s['reply_ms_p50']:.0f} ms / p95 {s['reply_ms_p95']:.0f} ms / max "
            f"{s['reply_ms_max']:.0f} ms after its frame"
        )
        + (
            ""
            if s["tracked_fraction"] is None
            else f", {100 * s['tracked_fraction']:.0f} % detections tracked"
        )
    )
    return 0
