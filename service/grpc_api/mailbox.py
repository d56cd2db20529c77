"""A single-slot mailbox for camera streams: the latest frame wins.

A stream's reader puts every incoming frame; the processing loop takes one when it is free. A frame still
waiting when a newer one arrives is replaced and counted as dropped, so a slow server answers the most
recent frame instead of building up latency behind a queue. asyncio-only (one event loop, no locks).
"""

from __future__ import annotations

import asyncio
from typing import Generic, TypeVar

T = TypeVar("T")


class LatestMailbox(Generic[T]):
    """Holds at most one item; :meth:`put` replaces a waiting one.

    Attributes:
        received: items put so far.
        dropped: items replaced before anyone took them.
    """

    def __init__(self) -> None:
        self._item: T | None = None
        self._full = False
        self._closed = False
        self._changed = asyncio.Event()
        self.received = 0
        self.dropped = 0

    def put(self, item: T) -> bool:
        """Store ``item``; returns True when it replaced a waiting item (which counts as dropped)."""
        if self._closed:
            raise RuntimeError("put on a closed mailbox")
        replaced = self._full
        if replaced:
            self.dropped += 1
        self.received += 1
        self._item, self._full = item, True
        self._changed.set()
        return replaced

    def close(self) -> None:
        """No more items will come; :meth:`get` returns None once the mailbox is empty."""
        self._closed = True
        self._changed.set()

    async def wait_ready(self) -> bool:
        """Wait until an item waits (True) or the mailbox is closed and empty (False), taking nothing:
        the caller decides whether to take it (:meth:`take`) once it is there."""
        while not self._full:
            if self._closed:
                return False
            self._changed.clear()
            await self._changed.wait()
        return True

    def take(self) -> T:
        """The waiting item, at once.

        Raises:
            LookupError: no item waits.
        """
        if not self._full:
            raise LookupError("no item waits in the mailbox")
        item, self._item, self._full = self._item, None, False
        return item  # type: ignore[return-value]

    async def get(self) -> T | None:
        """The waiting item (waiting for one if needed), or None when closed and empty."""
        return self.take() if await self.wait_ready() else None
