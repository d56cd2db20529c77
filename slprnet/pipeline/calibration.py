"""Scores a robot can threshold: the searched fit mapped to the probability that the pose is right.

The pose search scores a part by the share of its visible side the depth data confirms
(:meth:`~slprnet.pipeline.depth_test.DepthSupport.confirmed_fraction`). That share is a good ranking but
not a probability: how often a 0.8 fit is a correct pose depends on the class (a bracket's flat leg fits
a flat face of anything) and on the clutter around it. A calibration maps it, per class, through a
logistic curve fitted on held-out bins, to the share of such detections that are correct poses (a true
positive of the Siléane protocol): a calibrated score of 0.8 means that four in five detections scoring
about that are right, on bins like those it was fitted on.

The calibration ships with the model: ``slprnet_calibration.json`` beside the first stage
(:data:`CALIBRATION_FILENAME`), written by ``slprnet calibrate``. Without one the scores are the fits.

File format (JSON)::

    format   "slprnet-score-calibration"
    version  1
    classes  {name: {"slope": a, "intercept": b, "detections": n, "true_positives": k}}
             the calibrated score of a fit s is 1 / (1 + exp(-(a * s + b))); a > 0, so the map is
             increasing and the ranking within a class is the fit's
    fitted_on  free-form provenance (datasets, model, command)
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "CALIBRATION_FILENAME",
    "ClassCalibration",
    "ScoreCalibration",
    "card_section",
    "fit_calibration",
    "record_in_card",
]

CALIBRATION_FILENAME = "slprnet_calibration.json"
FORMAT = "slprnet-score-calibration"
VERSION = 1
# A class with fewer detections than this (or with only one outcome among them) takes the curve fitted
# on every class together: a logistic fit on a handful of points is noise.
MIN_CLASS_DETECTIONS = 30


@dataclass(frozen=True)
class ClassCalibration:
    """One class's curve ``p = 1 / (1 + exp(-(slope * fit + intercept)))`` and what it was fitted on."""

    slope: float
    intercept: float
    detections: int = 0
    true_positives: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.slope) and math.isfinite(self.intercept)):
            raise ValueError(f"slope and intercept must be finite, got {self.slope}, {self.intercept}")
        if self.slope <= 0:
            raise ValueError(f"slope must be positive (the map must keep the fit's order), got {self.slope}")

    def __call__(self, fit: float) -> float:
        z = self.slope * float(fit) + self.intercept
        return float(1.0 / (1.0 + math.exp(-z))) if z > -700 else 0.0


@dataclass(frozen=True)
class ScoreCalibration:
    """The per-class calibration of a model (see the module docstring)."""

    classes: Mapping[str, ClassCalibration]
    fitted_on: Mapping[str, Any] = field(default_factory=dict)

    def score(self, class_name: str, fit: float) -> float:
        """The calibrated score of a detection of ``class_name`` whose search fit is ``fit``.

        Raises:
            KeyError: a class the calibration does not cover.
        """
        return self.classes[class_name](fit)

    def check_classes(self, class_names: Sequence[str]) -> None:
        """Raise ValueError unless every class of the model has a curve."""
        missing = [name for name in class_names if name not in self.classes]
        if missing:
            raise ValueError(f"the score calibration has no curve for the classes {missing}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "classes": {
                name: {
                    "slope": c.slope,
                    "intercept": c.intercept,
                    "detections": c.detections,
                    "true_positives": c.true_positives,
                }
                for name, c in self.classes.items()
            },
            "fitted_on": dict(self.fitted_on),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ScoreCalibration:
        """Raises ValueError naming what is wrong with ``data``."""
        if not isinstance(data, Mapping) or data.get("format") != FORMAT:
            raise ValueError(f"not a score calibration (format must be {FORMAT!r})")
        if data.get("version") != VERSION:
            raise ValueError(f"score calibration version {data.get('version')!r} is not {VERSION}")
        raw = data.get("classes")
        if not isinstance(raw, Mapping) or not raw:
            raise ValueError("score calibration: 'classes' must be a non-empty object")
        classes: dict[str, ClassCalibration] = {}
        for name, entry in raw.items():
            try:
                classes[str(name)] = ClassCalibration(
                    float(entry["slope"]),
                    float(entry["intercept"]),
                    int(entry.get("detections", 0)),
                    int(entry.get("true_positives", 0)),
                )
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"score calibration of class {name!r}: {exc}") from None
        return cls(classes, dict(data.get("fitted_on") or {}))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ScoreCalibration:
        """Raises ValueError for a file that is not JSON or not a calibration (OSError when unreadable)."""
        try:
            data = json.loads(Path(path).read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"not JSON ({exc})") from None
        return cls.from_dict(data)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write atomically: a crash leaves the old file or none, never half of one."""
        target = Path(path)
        fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
        try:
            with os.fdopen(fd, "w") as fh:
                json.dump(self.to_dict(), fh, indent=2)
                fh.write("\n")
            os.chmod(tmp, 0o644)  # a shipped file, read by the service's own user (mkstemp makes 0600)
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


def _logistic(fits: np.ndarray, correct: np.ndarray) -> tuple[float, float]:
    """Slope and intercept of the maximum-likelihood logistic curve (scikit-learn; a weak L2 prior keeps
    a separable set finite)."""
    from sklearn.linear_model import LogisticRegression

    model = LogisticRegression(C=100.0, max_iter=1000)
    model.fit(fits.reshape(-1, 1), correct.astype(np.int64))
    slope, intercept = float(model.coef_[0, 0]), float(model.intercept_[0])
    # A flat or inverted curve would reorder a class's detections; a hair of slope keeps the fit's order.
    return max(slope, 1e-3), intercept


def fit_calibration(
    class_names: Sequence[str],
    classes: Sequence[str],
    fits: Sequence[float],
    correct: Sequence[bool],
    fitted_on: Mapping[str, Any] | None = None,
) -> ScoreCalibration:
    """Fit each class's curve on detections ``(class, fit, correct)``.

    Args:
        class_names: the model's classes (each gets a curve).
        classes: ``(D,)`` each detection's class; fits: ``(D,)`` its search fit; correct: ``(D,)`` whether
            it is a true positive.
        fitted_on: provenance recorded in the file.

    Raises:
        ValueError: lengths differ, or the detections hold only one outcome (nothing to fit).
    """
    cls_arr = np.asarray(list(classes), dtype=object)
    fit_arr = np.asarray(fits, dtype=np.float64).reshape(-1)
    ok = np.asarray(correct, dtype=bool).reshape(-1)
    if not len(cls_arr) == len(fit_arr) == len(ok):
        raise ValueError(f"got {len(cls_arr)} classes, {len(fit_arr)} fits and {len(ok)} outcomes")
    if len(np.unique(ok)) < 2:
        raise ValueError(
            f"{len(ok)} detections with {int(ok.sum())} correct: both outcomes are needed to fit a"
            " calibration"
        )
    pooled = _logistic(fit_arr, ok)
    curves: dict[str, ClassCalibration] = {}
    for name in class_names:
        sel = cls_arr == name
        n, k = int(sel.sum()), int(ok[sel].sum())
        slope, intercept = (
            _logistic(fit_arr[sel], ok[sel]) if n >= MIN_CLASS_DETECTIONS and 0 < k < n else pooled
        )
        curves[name] = ClassCalibration(slope, intercept, n, k)
    return ScoreCalibration(curves, dict(fitted_on or {}))


def card_section(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The model card's ``score_calibration`` section of the calibration file at ``path``: the file, its
    sha256, the curves and what they were fitted on (the data, the precision at thresholds before and
    after)."""
    import hashlib

    file = Path(path)
    data = ScoreCalibration.load(file).to_dict()
    return {
        "file": file.name,
        "sha256": hashlib.sha256(file.read_bytes()).hexdigest(),
        "classes": data["classes"],
        "fitted_on": data["fitted_on"],
    }


def record_in_card(card: str | os.PathLike[str], path: str | os.PathLike[str]) -> None:
    """Write :func:`card_section` of the calibration at ``path`` into the model card at ``card``."""
    target = Path(card)
    data = json.loads(target.read_text())
    data["score_calibration"] = card_section(path)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh, indent=1)
            fh.write("\n")
        os.chmod(tmp, 0o644)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
