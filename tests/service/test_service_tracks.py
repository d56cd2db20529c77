"""The store of poses kept between requests that name a track id (:mod:`service.core.tracks`)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.core.tracks import TrackStore, check_track_id
from slprnet.pipeline.types import PosePrior


def prior(x: float) -> PosePrior:
    t = np.array([x, 0.0, 0.5])
    return PosePrior("bunny", np.eye(3), t, t, 0.8, 0.9)


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_a_request_starts_from_the_newest_answer_of_its_id() -> None:
    store = TrackStore(capacity=4, ttl_s=60.0)
    ticket, priors = store.begin("cam-a")
    assert priors == []
    assert store.finish("cam-a", ticket, [prior(0.1)])
    _, priors = store.begin("cam-a")
    assert [p.t[0] for p in priors] == [0.1]
    _, other = store.begin("cam-b")
    assert other == []


def test_an_older_request_answered_late_does_not_replace_a_newer_answer() -> None:
    store = TrackStore(capacity=4, ttl_s=60.0)
    older, _ = store.begin("cam")
    newer, _ = store.begin("cam")
    assert store.finish("cam", newer, [prior(0.2)])
    assert not store.finish("cam", older, [prior(0.1)])
    assert [p.t[0] for p in store.begin("cam")[1]] == [0.2]
    # An answer that leaves no poses (nothing found) still replaces older ones.
    latest, _ = store.begin("cam")
    assert store.finish("cam", latest, [])
    assert store.begin("cam")[1] == []


def test_ids_are_bounded_least_recently_answered_first_and_expire() -> None:
    clock = Clock()
    store = TrackStore(capacity=2, ttl_s=10.0, clock=clock)
    for name in ("a", "b"):
        store.finish(name, store.begin(name)[0], [prior(0.1)])
    clock.now = 5.0
    store.finish("a", store.begin("a")[0], [prior(0.3)])  # a answered again: b is now the oldest
    store.finish("c", store.begin("c")[0], [prior(0.4)])
    assert len(store) == 2 and store.begin("b")[1] == []
    assert [p.t[0] for p in store.begin("a")[1]] == [0.3]
    clock.now = 15.5  # c and a were answered at 5.0: both kept 10 s, so gone
    assert store.begin("a")[1] == [] and store.begin("c")[1] == [] and len(store) == 0


def test_capacity_zero_keeps_nothing() -> None:
    store = TrackStore(capacity=0, ttl_s=10.0)
    ticket, _ = store.begin("cam")
    assert not store.finish("cam", ticket, [prior(0.1)])
    assert store.begin("cam")[1] == [] and len(store) == 0


@pytest.mark.parametrize("bad", ["", "has space", "x" * 129, "naïve", "a\nb", "cam\n"])
def test_malformed_track_ids_are_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="track_id must be 1 to 128 characters"):
        check_track_id(bad)
    assert check_track_id("cell-3/bin_camera:0@site.a") == "cell-3/bin_camera:0@site.a"


def test_store_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="capacity"):
        TrackStore(-1, 1.0)
    with pytest.raises(ValueError, match="ttl_s"):
        TrackStore(1, 0.0)


def test_an_endless_ttl_keeps_poses_for_the_stores_life() -> None:
    clock = Clock()
    store = TrackStore(capacity=1, ttl_s=math.inf, clock=clock)
    store.finish("any frame id, spaces too", store.begin("any frame id, spaces too")[0], [prior(0.1)])
    clock.now = 1e9
    assert [p.t[0] for p in store.begin("any frame id, spaces too")[1]] == [0.1]
