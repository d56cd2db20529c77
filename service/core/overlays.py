"""Pictures of recent answers: what the service keeps of its last requests to draw them on demand.

``GET /v1/requests/{id}/overlay.png`` draws one of the last ``overlay_requests`` answers over its input
(:mod:`slprnet.visualize.overlay`): a depth request's frame, or a pinhole view that frames a cloud. The
frame is kept raw (a depth image as sent with its encoding; a cloud thinned to at most
:data:`MAX_KEPT_POINTS` points) and drawn only when asked for, so a request pays nothing but a copy. The
least recently kept answer goes first; a request id the store no longer holds is a 404.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from slprnet.geometry.camera import CameraIntrinsics, DepthEncoding, depth_to_metres
from slprnet.pipeline.types import EstimateResult

__all__ = ["MAX_KEPT_POINTS", "RecentAnswers"]

MAX_KEPT_POINTS = 200_000


@dataclass(frozen=True)
class _Kept:
    depth: np.ndarray | None
    camera: CameraIntrinsics | None
    encoding: DepthEncoding | float
    points: np.ndarray | None
    result: EstimateResult
    title: str


class RecentAnswers:
    """The last ``capacity`` answers (0: none kept, every overlay is a 404).

    Args:
        capacity: answers kept.
        objects: per class name, the catalog object (``load_mesh()``, ``diameter_m``) to draw.
    """

    def __init__(self, capacity: int, objects: Mapping[str, Any]) -> None:
        self.capacity = int(capacity)
        self._objects = objects
        self._meshes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._kept: OrderedDict[str, _Kept] = OrderedDict()
        self._lock = threading.Lock()

    def _keep(self, request_id: str, kept: _Kept) -> None:
        if self.capacity <= 0 or not request_id:
            return
        with self._lock:
            self._kept[request_id] = kept
            self._kept.move_to_end(request_id)
            while len(self._kept) > self.capacity:
                self._kept.popitem(last=False)

    def keep_depth(
        self,
        request_id: str,
        depth: np.ndarray,
        camera: CameraIntrinsics,
        encoding: DepthEncoding | float,
        result: EstimateResult,
    ) -> None:
        """Keep a depth request's frame and answer under its id."""
        self._keep(
            request_id, _Kept(np.array(depth), camera, encoding, None, result, f"request {request_id}")
        )

    def keep_cloud(self, request_id: str, points: np.ndarray, result: EstimateResult) -> None:
        """Keep a cloud request's points (thinned) and answer under its id."""
        pts = np.asarray(points, dtype=np.float32)
        if len(pts) > MAX_KEPT_POINTS:
            pts = pts[np.random.default_rng(0).choice(len(pts), MAX_KEPT_POINTS, replace=False)]
        self._keep(request_id, _Kept(None, None, 1.0, np.array(pts), result, f"request {request_id}"))

    def result(self, request_id: str) -> EstimateResult | None:
        """The kept answer of ``request_id``, or None."""
        with self._lock:
            kept = self._kept.get(request_id)
        return None if kept is None else kept.result

    def __contains__(self, request_id: str) -> bool:
        with self._lock:
            return request_id in self._kept

    def _mesh(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        if name not in self._meshes:
            mesh = self._objects[name].load_mesh()
            self._meshes[name] = (np.asarray(mesh.vertices), np.asarray(mesh.faces))
        return self._meshes[name]

    def overlay(self, request_id: str) -> bytes | None:
        """The PNG of a kept answer over its frame, or None when it is not (or no longer) kept."""
        from slprnet.visualize.overlay import OverlayItem, cloud_view, overlay_png

        with self._lock:
            kept = self._kept.get(request_id)
        if kept is None:
            return None
        depth: np.ndarray
        if kept.depth is not None and kept.camera is not None:
            depth, camera = depth_to_metres(kept.depth, kept.encoding), kept.camera
        else:
            depth, camera = cloud_view(kept.points if kept.points is not None else np.zeros((0, 3)))
        instances = kept.result.instances
        names = {inst.class_name for inst in instances if inst.class_name in self._objects}
        items = [OverlayItem(i.class_name, i.class_index, i.R, i.t, i.score) for i in instances]
        return overlay_png(
            depth,
            camera,
            items,
            {name: self._mesh(name) for name in names},
            {name: float(self._objects[name].diameter_m) for name in names},
            title=f"{kept.title}: {len(instances)} detection{'s' if len(instances) != 1 else ''}",
        )
