"""The time by which an estimate must be done, checked between its steps so that abandoned work stops.

A running thread cannot be cancelled from outside, so the estimate itself looks at the clock: before the
network, before clustering, before each wave of the pose search and before each part and class it searches.
Work past the deadline then ends within one step (one part's search, at most a few hundred milliseconds)
instead of running to the end for an answer nobody waits for.

Times are ``time.monotonic()`` seconds: on Linux one clock for every process of the machine, so a deadline
set in the server holds in its estimator processes too.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

__all__ = ["Deadline", "DeadlineExceeded"]


class DeadlineExceeded(RuntimeError):
    """The estimate's deadline passed; the message names the step it stopped before."""


@dataclass(eq=False)  # identity: a server keeps its live deadlines in a WeakSet
class Deadline:
    """A point on ``time.monotonic()``'s clock, which :meth:`tighten` may bring forward (a server shutting
    down gives its in-flight estimates its grace period, not their own longer deadlines).

    Attributes:
        at: the deadline, ``time.monotonic()`` seconds.
        budget_s: the seconds it was set to when made with :meth:`within` (for messages), or None.
    """

    at: float
    budget_s: float | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.at, (int, float)) or math.isnan(self.at):
            raise ValueError(f"a deadline must be a time.monotonic() instant, got {self.at!r}")

    @classmethod
    def within(cls, seconds: float) -> Deadline:
        """The deadline ``seconds`` from now (``> 0``)."""
        if not (isinstance(seconds, (int, float)) and seconds > 0 and not math.isnan(seconds)):
            raise ValueError(f"a deadline needs a positive number of seconds, got {seconds!r}")
        return cls(time.monotonic() + float(seconds), float(seconds))

    def remaining(self) -> float:
        """Seconds left (negative once passed)."""
        return self.at - time.monotonic()

    @property
    def expired(self) -> bool:
        return self.remaining() <= 0

    def check(self, step: str) -> None:
        """Raise :class:`DeadlineExceeded` naming ``step`` (what would come next) once the deadline passed."""
        late = -self.remaining()
        if late >= 0:
            budget = f"{self.budget_s:g} s " if self.budget_s is not None else ""
            raise DeadlineExceeded(f"the {budget}deadline passed {late:.2f} s ago, before {step}")

    def tighten(self, at: float) -> None:
        """Bring the deadline forward to ``at`` if that is sooner (thread-safe)."""
        with self._lock:
            self.at = min(self.at, float(at))

    def __getstate__(self) -> dict[str, float | None]:
        # The lock does not cross into an estimator process; the instant does (one monotonic clock).
        return {"at": self.at, "budget_s": self.budget_s}

    def __setstate__(self, state: dict[str, float | None]) -> None:
        at = state["at"]
        assert at is not None
        self.at, self.budget_s, self._lock = at, state["budget_s"], threading.Lock()
