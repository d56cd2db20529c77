"""The pose sources of an episode: the pose service through the SDK, or the simulation's own poses.

Conventions: poses from a source are ``T_camera_object`` (OpenCV optical frame, metres) and become
``T_world_object = T_world_camera @ T_camera_object`` in the :class:`~slprnet.demo.pick_types.ObservedPart`
the picker is given. :class:`ServicePoses` is the demo's: depth frame in, detections out, nothing else;
:class:`SimulatedPoses` tests the robot stack alone (reports say so in ``mode``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import queue
import time
from collections.abc import Iterator, Sequence
from typing import Any

from slprnet.demo.pick_types import ObservedPart
from slprnet.demo.world import Capture

__all__ = ["MODE_SERVICE", "MODE_SIMULATED", "Perception", "ServicePoses", "SimulatedPoses"]

MODE_SERVICE = "perception: poses estimated by the service from the depth frame"
MODE_SIMULATED = "robot stack only, no perception: poses taken from the simulation"


@dataclasses.dataclass
class Perception:
    """What a pose source returns for one frame."""

    parts: list[ObservedPart]  # world poses
    detections: list[dict[str, Any]]  # per detection: class_name, score, visibility, T_camera_object
    latency_ms: float
    server_ms: float | None = None


class ServicePoses:
    """Poses from the pose service through the SDK (``slprnet_client``): the demo's only source.

    Args:
        client: a ``PoseClient`` (HTTP or gRPC).
        stream: send an episode's captures on one gRPC ``StreamPoses`` call, a capture at a time, so that
            the service tracks the parts between them: after a pick only what moved or appeared is
            searched again (the camera is fixed). Needs a ``grpc://`` client. Off: one request per capture.
    """

    mode = MODE_SERVICE

    def __init__(self, client: Any, stream: bool = False) -> None:
        if stream and client.transport != "grpc":
            raise ValueError(f"stream mode needs a grpc:// pose service, got {client.url}")
        self.client = client
        self.stream = stream
        self.info = client.model_info()
        self.class_names = list(self.info.class_names)
        self._frames: queue.Queue[Any] | None = None
        self._replies: Iterator[Any] | None = None

    def __call__(self, capture: Capture, frame_id: str) -> Perception:
        start = time.perf_counter()
        roi = None if capture.bin_roi is None else capture.bin_roi.reshape(-1).tolist()
        if self.stream:
            result = self._streamed(capture, roi)
        else:
            result = self.client.estimate_depth(
                capture.depth, capture.intrinsics_dict(), capture.depth_scale, frame_id=frame_id, roi=roi
            )
        latency = (time.perf_counter() - start) * 1000.0
        parts, dets = [], []
        for d in result.detections:
            T_cam = d.as_matrix()
            dets.append(
                {
                    "class_name": d.class_name,
                    "score": d.score,
                    "visibility": d.visibility,
                    "T_camera_object": T_cam,
                    "id": d.id,
                    "tracked": d.tracked,
                }
            )
            parts.append(
                ObservedPart(d.class_name, capture.T_world_camera @ T_cam, d.score, d.visibility, ref=d.id)
            )
        return Perception(parts, dets, latency, float(result.timing_ms.get("total", 0.0)))

    def _streamed(self, capture: Capture, roi: list[float] | None) -> Any:
        from slprnet_client import Frame, PoseServiceError

        if self._replies is None:
            frames: queue.Queue[Any] = queue.Queue()
            # Every capture has the camera's one frame_id (the service tracks per frame_id); the bin's
            # region is the episode's, the camera being fixed.
            self._replies = iter(self.client.stream(iter(frames.get, None), frame_id="camera", roi=roi))
            self._frames = frames
        assert self._frames is not None
        self._frames.put(
            Frame(depth=capture.depth, intrinsics=capture.intrinsics_dict(), depth_scale=capture.depth_scale)
        )
        try:
            reply = next(self._replies, None)
        except BaseException:
            self.end_episode()  # the stream is dead: the next capture opens a new one
            raise
        if reply is None:
            self.end_episode()
            raise PoseServiceError("the pose stream ended before answering the capture", code="UNAVAILABLE")
        if reply.error is not None:
            raise reply.error
        return reply.result

    def end_episode(self) -> None:
        """Close the episode's stream (the next bin is another scene: nothing to track)."""
        frames, replies = self._frames, self._replies
        self._frames = self._replies = None
        if frames is None or replies is None:
            return
        frames.put(None)  # ends the requests, which frees the gRPC thread waiting for the next frame
        # A stream that already failed has nothing left to close; its error was raised where it happened.
        with contextlib.suppress(Exception):
            for _ in replies:
                pass


class SimulatedPoses:
    """The simulation's poses of the parts the camera sees: tests the robot stack without perception."""

    mode = MODE_SIMULATED

    def __init__(self, class_names: Sequence[str]) -> None:
        self.class_names = list(class_names)

    def __call__(self, capture: Capture, frame_id: str) -> Perception:
        parts, dets = [], []
        for part, T_cam in capture.truth:
            dets.append(
                {
                    "class_name": part.name,
                    "score": 1.0,
                    "visibility": 1.0,
                    "T_camera_object": T_cam,
                    "id": part.body,
                }
            )
            parts.append(ObservedPart(part.name, capture.T_world_camera @ T_cam, ref=part.body))
        return Perception(parts, dets, 0.0, None)
