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
from slprnet.pipeline.types import ScoreFeatures


def _detections(
    rng: np.random.Generator, n: int, slope: float, intercept: float
) -> tuple[list[ScoreFeatures], np.ndarray]:
    fits = rng.uniform(0.0, 1.0, n)
    correct = rng.random(n) < 1.0 / (1.0 + np.exp(-(slope * fits + intercept)))
    return [_features(f) for f in fits], correct


def _features(fit: float, continuation: float = 0.0) -> ScoreFeatures:
    return ScoreFeatures(fit=float(fit), continuation=float(continuation), explained=1.0, rmse=0.0)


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
        fb + fk + fg,
        np.concatenate([cb, ck, cg]),
        fitted_on={"data": ["synthetic"]},
        use=["fit"],
    )
    assert cal.classes["brick"].features == ("fit",)
    assert cal.score("brick", _features(0.5)) == pytest.approx(0.5, abs=0.05)
    assert cal.score("bracket", _features(0.8)) == pytest.approx(0.5, abs=0.05)
    assert cal.score("bracket", _features(0.95)) == pytest.approx(
        1 / (1 + np.exp(-(12 * 0.95 - 9.6))), abs=0.05
    )
    # Of the brackets scoring >= 0.8 calibrated, about the share the score says are right.
    scores = np.array([cal.score("bracket", f) for f in fk])
    high = scores >= 0.8
    assert ck[high].mean() == pytest.approx(scores[high].mean(), abs=0.04)
    # The gear has too few detections: it takes the model of all classes together.
    gear = cal.classes["gear"]
    assert gear.detections == len(fg) and gear.weights != cal.classes["brick"].weights
    # Increasing in the fit: a class's ranking is its fit's.
    grid = np.linspace(0, 1, 50)
    for name in ("brick", "bracket", "gear"):
        assert np.all(np.diff([cal.score(name, _features(f)) for f in grid]) > 0)
    with pytest.raises(ValueError, match="both outcomes"):
        fit_calibration(["brick"], ["brick"] * 5, [_features(0.9)] * 5, [True] * 5)
    with pytest.raises(ValueError, match="got 2 classes, 3 feature sets"):
        fit_calibration(
            ["brick"], ["brick"] * 2, [_features(f) for f in (0.1, 0.5, 0.9)], [True, False, True]
        )
    with pytest.raises(ValueError, match=r"unknown score features \['depth'\]"):
        fit_calibration(["brick"], ["brick"] * 2, [_features(0.1)] * 2, [True, False], use=["depth"])


def test_the_evidence_around_a_pose_lowers_a_fit_it_contradicts() -> None:
    """Half the well-fitting detections are faces of something larger (surface runs on around them) and
    wrong: a model of the fit alone cannot tell them apart, one with the continuation can."""
    rng = np.random.default_rng(1)
    n = 4000
    fits = rng.uniform(0.5, 1.0, n)
    on_a_face = rng.random(n) < 0.5
    continuation = np.where(on_a_face, rng.uniform(0.3, 1.5, n), rng.uniform(0.0, 0.4, n))
    correct = ~on_a_face & (rng.random(n) < fits)
    features = [_features(f, c) for f, c in zip(fits, continuation, strict=True)]
    fit_only = fit_calibration(["brick"], ["brick"] * n, features, correct, use=["fit"])
    full = fit_calibration(["brick"], ["brick"] * n, features, correct)
    assert full.classes["brick"].features == ScoreFeatures.names()

    def precision_at(cal: ScoreCalibration, threshold: float) -> tuple[float, int]:
        scores = np.array([cal.score("brick", f) for f in features])
        kept = scores >= threshold
        return float(correct[kept].mean()) if kept.any() else 1.0, int(kept.sum())

    assert precision_at(fit_only, 0.8)[1] == 0  # the fit alone never reaches 0.8: half of any fit is wrong
    precision, kept = precision_at(full, 0.8)
    assert kept > 300 and precision > 0.8
    # A clean fit on a face scores low, the same fit with the surface ending at the outline high.
    assert full.score("brick", _features(0.95, 1.0)) < 0.1 < 0.8 < full.score("brick", _features(0.95, 0.05))


def test_a_calibration_file_round_trips_and_a_wrong_one_is_refused(tmp_path: Path) -> None:
    cal = ScoreCalibration({"bunny": ClassCalibration.of_fit(8.0, -4.0, 100, 60)}, {"data": ["val"]})
    path = tmp_path / CALIBRATION_FILENAME
    cal.save(path)
    again = ScoreCalibration.load(path)
    assert again.to_dict() == cal.to_dict() and again.score("bunny", _features(0.5)) == pytest.approx(0.5)
    # A version-1 file (a curve of the fit per class) still loads and scores as it did.
    v1 = {
        "format": "slprnet-score-calibration",
        "version": 1,
        "classes": {"bunny": {"slope": 8.0, "intercept": -4.0}},
    }
    path.write_text(json.dumps(v1))
    assert ScoreCalibration.load(path).score("bunny", _features(0.75)) == pytest.approx(
        1 / (1 + np.exp(-2.0))
    )
    cal.save(path)
    model = tmp_path / "slprnet.onnx"  # the calibration is found beside the model's path
    assert load_calibration(model, ["bunny"]) is not None
    assert load_calibration(tmp_path / "elsewhere" / "slprnet.onnx", ["bunny"]) is None
    with pytest.raises(ModelLoadError, match=r"no curve for the classes \['duck'\]"):
        load_calibration(model, ["bunny", "duck"])
    entry = cal.to_dict()["classes"]["bunny"]
    bad = {
        "not JSON": "{",
        "format must be": json.dumps({"format": "other"}),
        r"version 3 is not one of \[1, 2\]": json.dumps({**cal.to_dict(), "version": 3}),
        "slope must be positive": json.dumps({**v1, "classes": {"bunny": {"slope": -1.0, "intercept": 0.0}}}),
        "'classes' must be a non-empty": json.dumps({**cal.to_dict(), "classes": {}}),
        "finite": json.dumps({**v1, "classes": {"bunny": {"slope": "nan", "intercept": 0.0}}}),
        "missing 'scale'": json.dumps(
            {**cal.to_dict(), "classes": {"bunny": {k: v for k, v in entry.items() if k != "scale"}}}
        ),
        r"features must be a non-empty list of \['fit'": json.dumps(
            {**cal.to_dict(), "classes": {"bunny": {**entry, "features": ["depth"]}}}
        ),
        "1 features need 1 weights": json.dumps(
            {**cal.to_dict(), "classes": {"bunny": {**entry, "weights": [1, 2]}}}
        ),
        "scales must be positive": json.dumps(
            {**cal.to_dict(), "classes": {"bunny": {**entry, "scale": [0.0]}}}
        ),
    }
    for message, text in bad.items():
        path.write_text(text)
        with pytest.raises(ModelLoadError, match=message):
            load_calibration(model, ["bunny"])
    with pytest.raises(KeyError):
        cal.score("duck", _features(0.5))
