"""The request options of the pose service, as one object: :class:`EstimateOptions`.

Every method of the clients that asks for poses takes an ``EstimateOptions`` and/or its fields as keyword
arguments (``client.estimate(points, max_instances=2)`` is ``client.estimate(points,
EstimateOptions(max_instances=2))``). The transports encode it field by field, by name (HTTP query
parameters, the gRPC ``EstimateOptions`` message), so an option is declared here once. The fields are
the service's options (``slprnet.pipeline.types.EstimateOptions`` and the ``.proto``); the repository's
``tests/architecture/test_options_contract.py`` checks that they name the same ones.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["MAX_PASSES", "SINGLE_ONLY", "STREAM_ONLY", "TRACK_ID_PATTERN", "EstimateOptions", "resolve"]

# The server's track ids (service.core.tracks.TRACK_ID_PATTERN) and most network passes a request
# (slprnet.pipeline.types.MAX_PASSES), checked before sending; the SDK installs without the service, so
# both are restated here (and compared with the service's by the options contract test).
TRACK_ID_PATTERN = r"^[A-Za-z0-9._:/@-]{1,128}$"
MAX_PASSES = 16
_TRACK_ID = re.compile(TRACK_ID_PATTERN)

# Options of one kind of call only: ``track`` is a stream's (gRPC ``StreamPoses``), ``track_id`` a single
# request's (HTTP, gRPC ``EstimatePoses``).
STREAM_ONLY = frozenset({"track"})
SINGLE_ONLY = frozenset({"track_id"})


@dataclasses.dataclass(frozen=True)
class EstimateOptions:
    """Per-request options, validated for form (the server checks them against its model).

    Attributes:
        frame_id: echoed in the result (ROS ``header.frame_id``).
        roi: ``(6,)`` ``xmin, ymin, zmin, xmax, ymax, zmax`` in the camera frame, metres (or
            ``((xmin, ymin, zmin), (xmax, ymax, zmax))``); points outside are ignored.
        classes: report only these class names.
        max_instances: at most this many detections, best score first.
        min_score: drop detections scoring below this (0..1).
        max_depth: ignore points farther than this z, metres.
        icp: refine poses with ICP (None: the server's default, on).
        stop_early: search the parts in the network's order (least buried first) and stop once
            ``max_instances`` of them score at least ``min_score``: the next parts to pick in a fraction of
            the time of a whole frame, not necessarily the frame's best. Needs ``max_instances``.
        track: streams only: start each frame from the poses of the stream's last answer for the same
            ``frame_id`` and search only the parts that moved or appeared (None: on, over gRPC the server's
            default). False for a camera that moves between frames. Over HTTP the frames of one stream
            share a ``track_id`` of their own.
        track_id: single requests only (HTTP, gRPC ``EstimatePoses``): a name for a camera that stays put
            between requests; each request starts from the poses of the server's newest answer to a request
            with the same ``track_id`` and searches only the parts that moved or appeared (1 to 128
            letters, digits and ``. _ : / @ -``; None: no tracking). Leave it out for a moving camera.
        passes: network passes, 1 to 16 (None: the server's, 3): 1 halves a tracked pick request's time
            but finds fewer parts of a whole frame.

    Raises:
        ValueError: a malformed option (the message names it), on construction.
    """

    frame_id: str = "camera"
    roi: tuple[float, ...] | None = None
    classes: tuple[str, ...] | None = None
    max_instances: int | None = None
    min_score: float | None = None
    max_depth: float | None = None
    icp: bool | None = None
    stop_early: bool = False
    track: bool | None = None
    track_id: str | None = None
    passes: int | None = None

    def __post_init__(self) -> None:
        """Check and normalise (tuples, ints, floats); idempotent, so ``dataclasses.replace`` works."""
        set_ = object.__setattr__
        set_(self, "frame_id", str(self.frame_id))
        roi, classes, max_instances = self.roi, self.classes, self.max_instances
        if roi is not None:
            values = np.asarray(roi, dtype=np.float64).reshape(-1)
            if values.shape != (6,) or not np.all(np.isfinite(values)):
                raise ValueError(
                    "roi must be 6 finite numbers xmin, ymin, zmin, xmax, ymax, zmax (or"
                    f" ((xmin, ymin, zmin), (xmax, ymax, zmax))), got shape {np.shape(roi)}"
                )
            set_(self, "roi", tuple(float(v) for v in values))
        if classes is not None:
            names = (classes,) if isinstance(classes, str) else tuple(str(c) for c in classes)
            if not names or any(not n for n in names):
                raise ValueError(f"classes must be non-empty class names, got {classes!r}")
            set_(self, "classes", names)
        if max_instances is not None:
            if int(max_instances) != max_instances or max_instances < 1:
                raise ValueError(f"max_instances must be a positive integer, got {max_instances!r}")
            set_(self, "max_instances", int(max_instances))
        for name in ("min_score", "max_depth"):
            value = getattr(self, name)
            if value is not None:
                if not math.isfinite(float(value)):
                    raise ValueError(f"{name} must be a finite number, got {value!r}")
                set_(self, name, float(value))
        if self.icp is not None:
            set_(self, "icp", bool(self.icp))
        if not isinstance(self.stop_early, bool):
            raise ValueError(f"stop_early must be True or False, got {self.stop_early!r}")
        if self.stop_early and self.max_instances is None:
            raise ValueError("stop_early needs max_instances: the count of parts to stop at")
        if self.track is not None and not isinstance(self.track, bool):
            raise ValueError(f"track must be True, False or None, got {self.track!r}")
        passes = self.passes
        if passes is not None and (
            isinstance(passes, bool) or not isinstance(passes, int) or not 1 <= passes <= MAX_PASSES
        ):
            raise ValueError(f"passes must be a whole number from 1 to {MAX_PASSES}, got {passes!r}")
        track_id = self.track_id
        if track_id is not None and not (isinstance(track_id, str) and _TRACK_ID.fullmatch(track_id)):
            raise ValueError(
                f"track_id must be 1 to 128 characters of letters, digits and . _ : / @ -, got {track_id!r}"
            )


_DEFAULTS = EstimateOptions()


def resolve(
    options: EstimateOptions | None, values: Mapping[str, Any], *, stream: bool, method: str
) -> EstimateOptions:
    """The options of one call: ``options`` (or the defaults) with the keyword arguments ``values`` over it.

    Raises:
        TypeError: ``options`` is not an :class:`EstimateOptions`, or ``values`` names no option or one
            the call does not take (``track`` for a single request, ``track_id`` for a stream).
        ValueError: a malformed option, or an ``options`` that sets one the call does not take.
    """
    if options is None:
        options = _DEFAULTS
    elif not isinstance(options, EstimateOptions):
        raise TypeError(f"{method}() options must be an EstimateOptions, got {type(options).__name__}")
    refused = SINGLE_ONLY if stream else STREAM_ONLY
    names = {f.name for f in dataclasses.fields(EstimateOptions)} - refused
    for name in values:
        if name not in names:
            known = ", ".join(sorted(names))
            raise TypeError(f"{method}() got an unexpected keyword argument {name!r} (its options: {known})")
    for name in refused:
        if getattr(options, name) != getattr(_DEFAULTS, name):
            kind = "a stream's" if name in STREAM_ONLY else "a single request's"
            raise ValueError(f"{method}(): {name} is {kind} option")
    return dataclasses.replace(options, **values) if values else options
