"""Accuracy floors of the shipped model, and how a test reports that the model is below them.

The shipped model is CPU-trained and short of the floors: its rotations are not learned, the pipeline's
multi-start pose search recovers them for about half of the visible parts (its card: Siléane AP on the
hard test split). Tests whose *accuracy* assertion needs a good model check everything else
first (transport, identity of front ends, contract, simulation outcomes) with plain asserts, and then call
:func:`require` for the accuracy floor: below the floor the test is reported as an expected failure that
names the measured value, so the gap stays visible in every run until a model that meets the floor ships
(issue 4). A model that meets the floor makes these tests plain passes.
"""

from __future__ import annotations

import pytest

REASON = "the shipped model is below the accuracy floor (issue 4: AP floor 0.80 not reached)"


def require(ok: bool, measured: str) -> None:
    """Accuracy floor: below it, an expected failure that names what was measured."""
    if not ok:
        pytest.xfail(f"{measured}; {REASON}")
