"""The score calibration: fitted curves recover how often a fit is right, keep each class's order, and a
calibration file that is wrong is refused with its reason."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from slprnet.pipeline.calibration import (
    CALIBRATION_FILENAME,
    MIN_CLASS_DETECTIONS,
    ClassCalibration,
    ScoreCalibration,
    fit_calibration,
)
from slprnet.pipeline.loading import load_calibration
from slprnet.pipeline.onnx_runner import ModelLoadError


def _detections(
    rng: np.random.Generator, n: int, slope: float, intercept: float
) -> tuple[np.ndarray, np.ndarray]:
    fits = rng.uniform(0.0, 1.0, n)
    correct = rng.random(n) < 1.0 / (1.0 + np.exp(-(slope * fits + intercept)))
    return fits, correct


def test_the_fitted_curves_say_how_often_a_fit_is_right_per_class() -> None:
    rng = np.random.default_rng(0)
    # Bricks are right from a fit of 0.5 on, brackets only from 0.8 on; a gear is seen too rarely.
    fb, cb = _detections(rng, 3000, 12.0, -6.0)
    fk, ck = _detections(rng, 3000, 12.0, -9.6)
    fg, cg = _detections(rng, MIN_CLASS_DETECTIONS - 1, 12.0, -6.0)
    classes = ["brick"] * len(fb) + ["bracket"] * len(fk) + ["gear"] * len(fg)
    cal = fit_calibration(
        ["brick", "bracket", "gear"],
        classes,
        np.concatenate([fb, fk, fg]),
        np.concatenate([cb, ck, cg]),
        fitted_on={"data": ["synthetic"]},
    )
    assert cal.classes["brick"].slope == pytest.approx(12.0, rel=0.2)
    assert cal.classes["bracket"].intercept == pytest.approx(-9.6, rel=0.2)
    assert cal.score("brick", 0.5) == pytest.approx(0.5, abs=0.05)
    assert cal.score("bracket", 0.8) == pytest.approx(0.5, abs=0.05)
    # Of the brackets scoring >= 0.8 calibrated, about the share the score says are right.
    scores = np.array([cal.score("bracket", f) for f in fk])
    high = scores >= 0.8
    assert ck[high].mean() == pytest.approx(scores[high].mean(), abs=0.04)
    # The gear has too few detections: it takes the curve of all classes together.
    gear = cal.classes["gear"]
    assert gear.detections == len(fg) and gear.slope != cal.classes["brick"].slope
    # Increasing in the fit: a class's ranking is its fit's.
    grid = np.linspace(0, 1, 50)
    for name in ("brick", "bracket", "gear"):
        assert np.all(np.diff([cal.score(name, f) for f in grid]) > 0)
    with pytest.raises(ValueError, match="both outcomes"):
        fit_calibration(["brick"], ["brick"] * 5, [0.9] * 5, [True] * 5)
    with pytest.raises(ValueError, match="got 2 classes, 3 fits"):
        fit_calibration(["brick"], ["brick"] * 2, [0.1, 0.5, 0.9], [True, False, True])


def test_a_calibration_file_round_trips_and_a_wrong_one_is_refused(tmp_path: Path) -> None:
    cal = ScoreCalibration({"bunny": ClassCalibration(8.0, -4.0, 100, 60)}, {"data": ["val"]})
    path = tmp_path / CALIBRATION_FILENAME
    cal.save(path)
    again = ScoreCalibration.load(path)
    assert again.to_dict() == cal.to_dict() and again.score("bunny", 0.5) == pytest.approx(0.5)
    model = tmp_path / "slprnet.onnx"  # the calibration is found beside the model's path
    assert load_calibration(model, ["bunny"]) is not None
    assert load_calibration(tmp_path / "elsewhere" / "slprnet.onnx", ["bunny"]) is None
    with pytest.raises(ModelLoadError, match=r"no curve for the classes \['duck'\]"):
        load_calibration(model, ["bunny", "duck"])
    bad = {
        "not JSON": "{",
        "format must be": json.dumps({"format": "other"}),
        "version 2": json.dumps({**cal.to_dict(), "version": 2}),
        "slope must be positive": json.dumps(
            {**cal.to_dict(), "classes": {"bunny": {"slope": -1.0, "intercept": 0.0}}}
        ),
        "'classes' must be a non-empty": json.dumps({**cal.to_dict(), "classes": {}}),
        "finite": json.dumps({**cal.to_dict(), "classes": {"bunny": {"slope": "nan", "intercept": 0.0}}}),
    }
    for message, text in bad.items():
        path.write_text(text)
        with pytest.raises(ModelLoadError, match=message):
            load_calibration(model, ["bunny"])
    with pytest.raises(KeyError):
        cal.score("duck", 0.5)
