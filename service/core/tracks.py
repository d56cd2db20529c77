"""The poses a camera's next estimate starts from (:attr:`~slprnet.pipeline.types.EstimateOptions.priors`),
kept per camera name: a stream's ``frame_id`` or a single request's ``track_id``.

A gRPC stream keeps one :class:`TrackStore` for its own frames, keyed by their ``frame_id``, for as long as it
is open. A robot cell that instead sends one request per capture (HTTP, unary gRPC) names its camera with a
``track_id``; the engine's store then starts the request from the poses of the newest answered request
with that id, as a tracked stream starts a frame, and keeps the new answer's poses for the next one.

Why bounded: names come from clients, so a store keeps only the ``capacity`` most recently answered ones,
each for ``ttl_s`` seconds (an old pose costs a refinement that the depth test then rejects, not a wrong
answer, but there is no use keeping it). Estimates of one camera may be in flight side by side and finish
out of order: only an answer to an estimate that began later than the stored one replaces it.
"""

from __future__ import annotations

import collections
import itertools
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from slprnet.pipeline.types import PosePrior

__all__ = ["TRACK_ID_PATTERN", "TrackStore", "check_track_id"]

# What a client may name a camera with: short and printable, so it is safe to log.
TRACK_ID_PATTERN = r"^[A-Za-z0-9._:/@-]{1,128}$"
_TRACK_ID = re.compile(TRACK_ID_PATTERN)


def check_track_id(value: str) -> str:
    """``value`` when it is a valid track id, else ValueError naming what is allowed."""
    if not isinstance(value, str) or not _TRACK_ID.fullmatch(value):
        raise ValueError(
            f"track_id must be 1 to 128 characters of letters, digits and . _ : / @ -, got {value!r}"
        )
    return value


@dataclass(frozen=True)
class _Entry:
    ticket: int  # when the estimate that left these poses began (tickets only grow)
    priors: list[PosePrior]
    stored_at: float  # the clock's time


class TrackStore:
    """The newest answered poses per camera name, bounded in names and age; safe to use from any thread.
    Names are not checked here (a stream's ``frame_id`` is any string); a request's ``track_id`` is, by
    :func:`check_track_id`, before it reaches a store.

    Args:
        capacity: names kept (the least recently answered forgotten first); 0 keeps none (estimates then
            start without priors and leave none).
        ttl_s: seconds a name's poses are kept after its last answer (``math.inf``: for as long as the
            store lives).
        clock: monotonic seconds (tests pass their own).
    """

    def __init__(self, capacity: int, ttl_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if int(capacity) != capacity or capacity < 0:
            raise ValueError(f"capacity must be a non-negative integer, got {capacity!r}")
        if not ttl_s > 0:
            raise ValueError(f"ttl_s must be positive, got {ttl_s!r}")
        self.capacity = int(capacity)
        self.ttl_s = float(ttl_s)
        self._clock = clock
        self._entries: collections.OrderedDict[str, _Entry] = collections.OrderedDict()
        self._tickets = itertools.count(1)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            self._expire(self._clock())
            return len(self._entries)

    def _expire(self, now: float) -> None:
        # Entries are ordered by their last answer, oldest first.
        while self._entries:
            key, entry = next(iter(self._entries.items()))
            if now - entry.stored_at <= self.ttl_s:
                break
            del self._entries[key]

    def begin(self, track_id: str) -> tuple[int, list[PosePrior]]:
        """An estimate of ``track_id`` begins: its ticket, and the poses to start it from (empty: none kept,
        expired, or a store of capacity 0)."""
        with self._lock:
            ticket = next(self._tickets)
            self._expire(self._clock())
            entry = self._entries.get(track_id)
            return ticket, [] if entry is None else list(entry.priors)

    def finish(self, track_id: str, ticket: int, priors: list[PosePrior]) -> bool:
        """The estimate with ``ticket`` was answered with ``priors``; kept unless one of the same name that
        began later was answered first. Returns whether they were kept."""
        if self.capacity == 0:
            return False
        with self._lock:
            now = self._clock()
            self._expire(now)
            entry = self._entries.get(track_id)
            if entry is not None and entry.ticket > ticket:
                return False
            self._entries[track_id] = _Entry(ticket, list(priors), now)
            self._entries.move_to_end(track_id)
            while len(self._entries) > self.capacity:
                self._entries.popitem(last=False)
            return True
