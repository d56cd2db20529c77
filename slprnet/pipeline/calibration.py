"""Scores a robot can threshold: what the depth data says of a pose, mapped to the chance it is right.

The pose search scores a part by the share of its visible side the depth data confirms
(:meth:`~slprnet.pipeline.depth_test.DepthSupport.confirmed_fraction`, the *fit*). That share is a good
ranking of one part's poses but not a probability: how often a 0.8 fit is a correct pose depends on the
class (a bracket's flat leg fits a flat face of anything) and on the clutter around it, and a pose fitted
to a face of something larger is confirmed as well as a real part. A calibration maps the pose's
:class:`~slprnet.pipeline.types.ScoreFeatures` (the fit, the surface continuing beyond the part's outline,
the share of its segment the pose explains, ICP's residual), per class, through a logistic model fitted on
held-out bins, to the share of such detections that are correct poses (a true positive of the Siléane
protocol): a calibrated score of 0.8 means that four in five detections scoring about that are right, on
bins like those it was fitted on.

The calibration ships with the model: ``slprnet_calibration.json`` beside the first stage
(:data:`CALIBRATION_FILENAME`), written by ``slprnet calibrate``. Without one the scores are the fits.

File format (JSON), version 2::

    format   "slprnet-score-calibration"
    version  2
    classes  {name: {"features": [f, ...], "weights": [w, ...], "intercept": b, "center": [c, ...],
                     "scale": [s, ...], "detections": n, "true_positives": k}}
             the calibrated score of features x is 1 / (1 + exp(-(b + sum_i w_i (x_i - c_i) / s_i))),
             each f a field of ScoreFeatures
    fitted_on  free-form provenance (datasets, model, command)

Version 1 files (``{"slope": a, "intercept": b}`` per class: a curve of the fit alone) still load.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from slprnet.pipeline.types import ScoreFeatures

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
VERSION = 2
READABLE_VERSIONS = (1, 2)
# A class with fewer detections than this (or with only one outcome among them) takes the model fitted
# on every class together: a logistic fit on a handful of points is noise.
MIN_CLASS_DETECTIONS = 30


@dataclass(frozen=True)
class ClassCalibration:
    """One class's logistic model ``p = 1 / (1 + exp(-(intercept + sum_i weights[i] * (x_i - center[i]) /
    scale[i])))`` of the named :class:`ScoreFeatures` ``features``, and what it was fitted on."""

    features: tuple[str, ...]
    weights: tuple[float, ...]
    intercept: float
    center: tuple[float, ...]
    scale: tuple[float, ...]
    detections: int = 0
    true_positives: int = 0

    def __post_init__(self) -> None:
        known = ScoreFeatures.names()
        unknown = [name for name in self.features if name not in known]
        if not self.features or unknown:
            raise ValueError(f"features must be a non-empty list of {list(known)}, got {list(self.features)}")
        n = len(self.features)
        if not len(self.weights) == len(self.center) == len(self.scale) == n:
            raise ValueError(
                f"{n} features need {n} weights, centers and scales, got {len(self.weights)},"
                f" {len(self.center)} and {len(self.scale)}"
            )
        values = (*self.weights, self.intercept, *self.center, *self.scale)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"weights, intercept, center and scale must be finite, got {values}")
        if any(v <= 0 for v in self.scale):
            raise ValueError(f"scales must be positive, got {list(self.scale)}")

    @classmethod
    def of_fit(
        cls, slope: float, intercept: float, detections: int = 0, true_positives: int = 0
    ) -> ClassCalibration:
        """A curve of the fit alone (a version-1 file's ``slope`` and ``intercept``); ``slope`` must be
        positive, so that a better fit never scores lower."""
        if not (math.isfinite(slope) and math.isfinite(intercept)):
            raise ValueError(f"slope and intercept must be finite, got {slope}, {intercept}")
        if slope <= 0:
            raise ValueError(f"slope must be positive (the map must keep the fit's order), got {slope}")
        return cls(("fit",), (float(slope),), float(intercept), (0.0,), (1.0,), detections, true_positives)

    def __call__(self, features: ScoreFeatures) -> float:
        x = np.asarray(features.values(self.features), dtype=np.float64)
        z = self.intercept + float(np.dot(self.weights, (x - self.center) / np.asarray(self.scale)))
        return float(1.0 / (1.0 + math.exp(-z))) if z > -700 else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "features": list(self.features),
            "weights": list(self.weights),
            "intercept": self.intercept,
            "center": list(self.center),
            "scale": list(self.scale),
            "detections": self.detections,
            "true_positives": self.true_positives,
        }

    @classmethod
    def from_dict(cls, entry: Mapping[str, Any], version: int) -> ClassCalibration:
        """Raises KeyError, TypeError or ValueError for an entry that is not one of ``version``."""
        counts = (int(entry.get("detections", 0)), int(entry.get("true_positives", 0)))
        if version == 1:
            return cls.of_fit(float(entry["slope"]), float(entry["intercept"]), *counts)

        def floats(key: str) -> tuple[float, ...]:
            return tuple(float(v) for v in entry[key])

        features = tuple(str(name) for name in entry["features"])
        return cls(
            features, floats("weights"), float(entry["intercept"]), floats("center"), floats("scale"), *counts
        )


@dataclass(frozen=True)
class ScoreCalibration:
    """The per-class calibration of a model (see the module docstring)."""

    classes: Mapping[str, ClassCalibration]
    fitted_on: Mapping[str, Any] = field(default_factory=dict)

    def score(self, class_name: str, features: ScoreFeatures) -> float:
        """The calibrated score of a detection of ``class_name`` with ``features``.

        Raises:
            KeyError: a class the calibration does not cover.
        """
        return self.classes[class_name](features)

    def check_classes(self, class_names: Sequence[str]) -> None:
        """Raise ValueError unless every class of the model has a curve."""
        missing = [name for name in class_names if name not in self.classes]
        if missing:
            raise ValueError(f"the score calibration has no curve for the classes {missing}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "classes": {name: c.to_dict() for name, c in self.classes.items()},
            "fitted_on": dict(self.fitted_on),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ScoreCalibration:
        """Raises ValueError naming what is wrong with ``data``."""
        if not isinstance(data, Mapping) or data.get("format") != FORMAT:
            raise ValueError(f"not a score calibration (format must be {FORMAT!r})")
        version = data.get("version")
        if version not in READABLE_VERSIONS:
            raise ValueError(f"score calibration version {version!r} is not one of {list(READABLE_VERSIONS)}")
        raw = data.get("classes")
        if not isinstance(raw, Mapping) or not raw:
            raise ValueError("score calibration: 'classes' must be a non-empty object")
        classes: dict[str, ClassCalibration] = {}
        for name, entry in raw.items():
            try:
                classes[str(name)] = ClassCalibration.from_dict(entry, int(version))
            except KeyError as exc:
                raise ValueError(f"score calibration of class {name!r}: missing {exc}") from None
            except (TypeError, ValueError) as exc:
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


def _logistic(x: np.ndarray, correct: np.ndarray, names: tuple[str, ...], n: int, k: int) -> ClassCalibration:
    """The maximum-likelihood logistic model of ``correct`` on the standardised features ``x`` (D, F)
    (scikit-learn; the default L2 prior keeps a separable set finite and the weights of correlated
    features tame)."""
    from sklearn.linear_model import LogisticRegression

    center = x.mean(axis=0)
    spread = x.std(axis=0)
    scale = np.where(spread > 1e-9, spread, 1.0)
    model = LogisticRegression(C=1.0, max_iter=2000)
    model.fit((x - center) / scale, correct.astype(np.int64))
    return ClassCalibration(
        names,
        tuple(float(w) for w in model.coef_[0]),
        float(model.intercept_[0]),
        tuple(float(c) for c in center),
        tuple(float(s) for s in scale),
        n,
        k,
    )


def fit_calibration(
    class_names: Sequence[str],
    classes: Sequence[str],
    features: Sequence[ScoreFeatures],
    correct: Sequence[bool],
    fitted_on: Mapping[str, Any] | None = None,
    use: Sequence[str] | None = None,
) -> ScoreCalibration:
    """Fit each class's model on detections ``(class, features, correct)``.

    Args:
        class_names: the model's classes (each gets a model).
        classes: ``(D,)`` each detection's class; features: ``(D,)`` its :class:`ScoreFeatures`;
            correct: ``(D,)`` whether it is a true positive.
        fitted_on: provenance recorded in the file.
        use: the features the models take (default: all of :meth:`ScoreFeatures.names`).

    Raises:
        ValueError: lengths differ, an unknown feature, or the detections hold only one outcome.
    """
    names = tuple(use) if use is not None else ScoreFeatures.names()
    unknown = [name for name in names if name not in ScoreFeatures.names()]
    if unknown or not names:
        raise ValueError(f"unknown score features {unknown}; they are {list(ScoreFeatures.names())}")
    cls_arr = np.asarray(list(classes), dtype=object)
    ok = np.asarray(correct, dtype=bool).reshape(-1)
    if not len(cls_arr) == len(features) == len(ok):
        raise ValueError(f"got {len(cls_arr)} classes, {len(features)} feature sets and {len(ok)} outcomes")
    if len(np.unique(ok)) < 2:
        raise ValueError(
            f"{len(ok)} detections with {int(ok.sum())} correct: both outcomes are needed to fit a"
            " calibration"
        )
    x = np.asarray([f.values(names) for f in features], dtype=np.float64).reshape(len(ok), len(names))
    pooled = _logistic(x, ok, names, 0, 0)
    models: dict[str, ClassCalibration] = {}
    for name in class_names:
        sel = cls_arr == name
        n, k = int(sel.sum()), int(ok[sel].sum())
        if n >= MIN_CLASS_DETECTIONS and 0 < k < n:
            models[name] = _logistic(x[sel], ok[sel], names, n, k)
        else:
            models[name] = dataclasses.replace(pooled, detections=n, true_positives=k)
    return ScoreCalibration(models, dict(fitted_on or {}))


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
            json.dump(data, fh, indent=2)
            fh.write("\n")
        os.chmod(tmp, 0o644)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
