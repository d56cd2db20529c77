"""A soak of the running service: several clients for minutes, mixing every kind of request, with clients
giving up mid-request; latency over time, errors by kind and the server's memory at the start and the end.

    python benchmarks/service/soak.py [--minutes 10] [--clients 4] [--out benchmarks/out/service/soak.json]

Starts its own ``slprnet serve`` (the shipped model, ``SLPRNET_*`` from the environment) and, after the
warm-up, runs ``--clients`` threads through the SDK (no retries: every failure is counted). Each request is
drawn at random: a robot's pick request (``max_instances=1, min_score=0.5, stop_early``) as an HTTP cloud,
an HTTP depth PNG or a gRPC unary call; a short gRPC stream (opened, three frames, closed); a whole frame
with a 3 s deadline (answered 504 when it takes longer: a documented outcome); and a client that gives up
after 50 ms (HTTP or gRPC: the server stops that estimate at its deadline); a pick request of a camera
never seen before (a new ``track_id`` each time: the server's track store fills and evicts), and the
picture of the client's last HTTP answer (``GET /v1/requests/{id}/overlay.png``: the store of recent
answers fills and evicts too). Reported: p50 / p95 per minute
of the pick requests, outcomes by kind (``ok``, ``deadline`` = 504 / DEADLINE_EXCEEDED, ``gave_up`` = the
client's own timeout, ``overload`` = 429 / 503, ``error`` = anything else: the goal is none), the server's
RSS after warm-up, after the first minute and at the end, and its growth after the first minute.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from slprnet_client import EstimateOptions, PoseClient, PoseServiceError

from slprnet.cli.bench import percentiles
from slprnet.cli.bench_frame import DEPTH_SCALE, INTRINSICS, encode_png, render_bin
from slprnet.geometry.camera import CameraIntrinsics, depth_to_points

PICK = EstimateOptions(max_instances=1, min_score=0.5, stop_early=True)
CLASSES = ["bunny", "candlestick", "gear", "brick", "bracket"]


def rss_mb(pid: int) -> float:
    """Resident memory of process ``pid`` and its children (estimator processes), MiB."""
    total = 0.0
    pids = [pid]
    children = Path(f"/proc/{pid}/task/{pid}/children")
    if children.exists():
        pids += [int(p) for p in children.read_text().split()]
    for p in pids:
        for line in Path(f"/proc/{p}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                total += float(line.split()[1]) / 1024.0
    return total


def outcome(exc: PoseServiceError) -> str:
    if exc.status == 504 or exc.code == "DEADLINE_EXCEEDED":
        return "deadline"
    if exc.status in (429, 503) or exc.code in ("RESOURCE_EXHAUSTED", "UNAVAILABLE"):
        return "overload"
    return "error"


class Soak:
    def __init__(self, http: str, grpc: str, seed: int) -> None:
        depth, self.parts = render_bin(CLASSES, 20, seed)
        self.png = encode_png(depth)
        camera = CameraIntrinsics(**{k: INTRINSICS[k] for k in ("width", "height", "fx", "fy", "cx", "cy")})
        self.points = depth_to_points(depth, camera, DEPTH_SCALE).astype(np.float32)
        self.http, self.grpc = http, grpc
        self.records: list[tuple[float, str, str, float]] = []  # (seconds since start, kind, outcome, ms)
        self.errors: list[str] = []
        self.lock = threading.Lock()

    def _record(self, start: float, t0: float, kind: str, result: str, detail: str = "") -> None:
        with self.lock:
            self.records.append((t0 - start, kind, result, (time.perf_counter() - t0) * 1000.0))
            if result == "error":
                self.errors.append(f"{kind}: {detail}"[:300])

    def client(self, index: int, start: float, until: float) -> None:
        rng = random.Random(index)
        http = PoseClient(self.http, retries=0, timeout=60)
        grpc = PoseClient(self.grpc, retries=0, timeout=60)
        cameras = 0
        last_http: Any = None
        try:
            while time.perf_counter() < until:
                kind = rng.choices(
                    ["pick_http_cloud", "pick_http_depth", "pick_grpc", "stream", "whole_frame", "give_up",
                     "new_camera", "overlay"],
                    weights=[3, 3, 3, 1, 1, 1, 2, 1],
                )[0]  # fmt: skip
                t0 = time.perf_counter()
                try:
                    if kind == "pick_http_cloud":
                        last_http = http.estimate(self.points, PICK)
                    elif kind == "pick_http_depth":
                        last_http = http.estimate_depth(self.png, INTRINSICS, DEPTH_SCALE, PICK)
                    elif kind == "new_camera":
                        cameras += 1
                        camera = f"soak-{index}-camera-{cameras}"
                        last_http = http.estimate_depth(
                            self.png, INTRINSICS, DEPTH_SCALE, PICK, track_id=camera
                        )
                    elif kind == "overlay":
                        if last_http is None:
                            continue
                        try:
                            http.overlay(last_http)
                        except PoseServiceError as exc:
                            if exc.status != 404:  # evicted by the other clients' answers: documented
                                raise
                            self._record(start, t0, kind, "evicted")
                            continue
                    elif kind == "pick_grpc":
                        grpc.estimate_depth(self.png, INTRINSICS, DEPTH_SCALE, PICK)
                    elif kind == "stream":
                        frames = [("soak", self.png)] * 3
                        replies = list(
                            grpc.stream(frames, PICK, intrinsics=INTRINSICS, depth_scale=DEPTH_SCALE)
                        )
                        bad = [r.error for r in replies if r.error is not None]
                        if bad:
                            raise PoseServiceError(str(bad[0]), code="STREAM_FRAME")
                    elif kind == "whole_frame":
                        http.estimate_depth(self.png, INTRINSICS, DEPTH_SCALE, timeout=3.0)
                    else:
                        quitter = http if rng.random() < 0.5 else grpc
                        try:
                            quitter.estimate_depth(self.png, INTRINSICS, DEPTH_SCALE, timeout=0.05)
                        except PoseServiceError as exc:
                            # The client's own clock ran out (or the server's 504 came first): both are
                            # the expected ends of a request given up.
                            if outcome(exc) == "deadline" or "within" in str(exc):
                                self._record(start, t0, kind, "gave_up")
                                continue
                            raise
                    self._record(start, t0, kind, "ok")
                except PoseServiceError as exc:
                    self._record(start, t0, kind, outcome(exc), str(exc))
        finally:
            http.close()
            grpc.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--http-port", type=int, default=18100)
    parser.add_argument("--grpc-port", type=int, default=15151)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/out/service/soak.json"))
    args = parser.parse_args()
    env = {**os.environ, "SLPRNET_HTTP_PORT": str(args.http_port), "SLPRNET_GRPC_PORT": str(args.grpc_port)}
    env.setdefault("SLPRNET_ACCESS_LOG", "false")
    log = open("/tmp/slprnet_soak_server.log", "wb")
    server = subprocess.Popen(
        [sys.executable, "-m", "slprnet.cli.main", "serve"], env=env, stdout=log, stderr=log
    )
    http, grpc = f"http://127.0.0.1:{args.http_port}", f"grpc://127.0.0.1:{args.grpc_port}"
    try:
        for _ in range(300):
            if server.poll() is not None:
                sys.exit(f"the server exited with {server.returncode}; log: /tmp/slprnet_soak_server.log")
            try:
                if httpx.get(f"{http}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(1)
        soak = Soak(http, grpc, args.seed)
        rss = [(0.0, rss_mb(server.pid))]
        start = time.perf_counter()
        until = start + args.minutes * 60.0
        threads = [threading.Thread(target=soak.client, args=(i, start, until)) for i in range(args.clients)]
        for t in threads:
            t.start()
        while any(t.is_alive() for t in threads):
            time.sleep(5)
            rss.append((time.perf_counter() - start, rss_mb(server.pid)))
        for t in threads:
            t.join()
        alive = server.poll() is None
    finally:
        server.send_signal(signal.SIGTERM)
        code = server.wait(120)
        log.close()
    minutes: dict[int, list[float]] = collections.defaultdict(list)
    for t, kind, result, ms in soak.records:
        if kind.startswith("pick") and result == "ok":
            minutes[int(t // 60)].append(ms)
    after_first = [r for t, r in rss if t >= 60.0] or [rss[-1][1]]
    report: dict[str, Any] = {
        "minutes": args.minutes,
        "clients": args.clients,
        "parts_in_frame": soak.parts,
        "requests": len(soak.records),
        "outcomes": {
            kind: dict(collections.Counter(r for _, k, r, _ in soak.records if k == kind))
            for kind in sorted({k for _, k, _, _ in soak.records})
        },
        "pick_ms_per_minute": {m: percentiles(v) for m, v in sorted(minutes.items())},
        "errors": soak.errors[:20],
        "rss_mb": {"after_warmup": rss[0][1], "after_first_minute": after_first[0], "end": rss[-1][1]},
        "rss_growth_after_first_minute": rss[-1][1] / after_first[0] - 1.0,
        "server_alive_at_end": alive,
        "server_exit_code": code,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
