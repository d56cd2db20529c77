"""Whether a detection's score means what it says: precision at thresholds, calibration, false detections.

A robot thresholds on the score, so the evaluation reports, over every detection of a split (each class
matched by the Siléane protocol, :mod:`slprnet.evaluation.sileane_ap`):

- **precision at a threshold**: of the detections scoring at least ``s``, the share that are true
  positives (detections of instances too occluded to count are left out, as in the protocol);
- **calibration**: the same in score bins of 0.1, the reliability diagram's points;
- **false detections per frame**, and those **on a distractor**: a false positive whose neighbourhood in
  the scene's cloud (points within half its class's diameter of its centre) is mostly a distractor's
  (``instance_image <= -2``, :mod:`slprnet.scenes.distractors`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from slprnet.evaluation.sileane_ap import FP, IGNORED, TP, SceneMatch
from slprnet.pipeline.types import ScoreFeatures
from slprnet.scenes.shard import Scene

__all__ = [
    "CALIBRATION_BINS",
    "THRESHOLDS",
    "ScoredDetections",
    "distractor_fraction",
    "outcomes_in_input_order",
    "plot_calibration",
]

THRESHOLDS = (0.5, 0.8)
CALIBRATION_BINS = 10


def outcomes_in_input_order(match: SceneMatch) -> npt.NDArray[np.int8]:
    """``(D,)`` each detection's outcome (``TP``, ``FP``, ``IGNORED``) in the order it was given."""
    out = np.empty(len(match.order), dtype=np.int8)
    out[match.order] = match.outcome
    return out


def distractor_fraction(
    scene: Scene, centres: npt.ArrayLike, radii: npt.ArrayLike, tree: cKDTree | None = None
) -> npt.NDArray[np.float64]:
    """``(D,)`` share of the scene's points within ``radii`` ``(D,)`` of ``centres`` ``(D, 3)`` that lie on
    a distractor (0 where no point is that near, or the scene has no distractor)."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    if len(r) != len(c):
        raise ValueError(f"radii has shape {r.shape}, expected ({len(c)},)")
    on = scene.instance_image.reshape(-1)[scene.pixel_index] <= -2
    out = np.zeros(len(c))
    if not on.any() or not len(c):
        return out
    tree = tree or cKDTree(scene.points)
    for i, (centre, radius) in enumerate(zip(c, r, strict=True)):
        near = tree.query_ball_point(centre, radius)
        if near:
            out[i] = float(on[near].mean())
    return out


@dataclass
class ScoredDetections:
    """Every detection of a split: its class, score, outcome, whether it lies on a distractor, and what
    its score was computed from (:attr:`Detection.features <slprnet.evaluation.runner.Detection>`)."""

    classes: list[str]
    scores: list[float]
    outcomes: list[int]
    on_distractor: list[bool]
    features: list[ScoreFeatures | None] = field(default_factory=list)
    frames: int = 0
    frames_with_distractors: int = 0

    @classmethod
    def empty(cls) -> ScoredDetections:
        return cls([], [], [], [])

    def add(
        self,
        class_name: str,
        scores: Sequence[float],
        outcomes: Sequence[int],
        on_distractor: Sequence[bool],
        features: Sequence[ScoreFeatures | None] | None = None,
    ) -> None:
        features = [None] * len(scores) if features is None else list(features)
        if not len(scores) == len(outcomes) == len(on_distractor) == len(features):
            raise ValueError(
                f"got {len(scores)} scores, {len(outcomes)} outcomes, {len(on_distractor)} distractor flags"
                f" and {len(features)} feature sets"
            )
        self.classes.extend(class_name for _ in scores)
        self.scores.extend(float(s) for s in scores)
        self.outcomes.extend(int(o) for o in outcomes)
        self.on_distractor.extend(bool(d) for d in on_distractor)
        self.features.extend(features)

    def summary(self) -> dict[str, Any]:
        """The report's ``scores`` section (see the module docstring)."""
        s = np.asarray(self.scores, dtype=np.float64)
        o = np.asarray(self.outcomes, dtype=np.int64)
        d = np.asarray(self.on_distractor, dtype=bool)
        counted = o != IGNORED

        def precision(sel: npt.NDArray[np.bool_]) -> dict[str, Any]:
            tp, fp = int(np.sum(sel & (o == TP))), int(np.sum(sel & (o == FP)))
            return {
                "detections": tp + fp,
                "true_positives": tp,
                "precision": round(tp / (tp + fp), 4) if tp + fp else None,
            }

        edges = np.linspace(0.0, 1.0, CALIBRATION_BINS + 1)
        which = np.clip(np.digitize(s, edges[1:-1]), 0, CALIBRATION_BINS - 1)
        frames = max(self.frames, 1)
        return {
            "detections": len(s),
            "frames": self.frames,
            "frames_with_distractors": self.frames_with_distractors,
            "false_per_frame": round(float(np.sum(o == FP)) / frames, 3),
            "false_on_distractors_per_frame": round(float(np.sum((o == FP) & d)) / frames, 3),
            "false_on_distractors_scoring_0.5": int(np.sum((o == FP) & d & (s >= 0.5))),
            "max_score_on_distractors": round(float(s[(o == FP) & d].max()), 4)
            if np.any((o == FP) & d)
            else None,
            "precision_at": {f"{t:g}": precision(counted & (s >= t)) for t in THRESHOLDS},
            "calibration": [
                {"score_from": round(float(edges[b]), 2), "score_to": round(float(edges[b + 1]), 2)}
                | precision(counted & (which == b))
                for b in range(CALIBRATION_BINS)
            ],
        }


def plot_calibration(summary: dict[str, Any], title: str, path: Any) -> None:
    """The reliability diagram of a report's ``scores`` section: precision per score bin against the bin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bins = [b for b in summary["calibration"] if b["detections"]]
    fig, ax = plt.subplots(figsize=(5, 4.5), dpi=100)
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="calibrated")
    if bins:
        mids = [(b["score_from"] + b["score_to"]) / 2 for b in bins]
        ax.plot(mids, [b["precision"] for b in bins], "o-", label="precision in the bin")
        for x, b in zip(mids, bins, strict=True):
            ax.annotate(
                str(b["detections"]),
                (x, b["precision"]),
                fontsize=7,
                xytext=(2, 4),
                textcoords="offset points",
            )
    ax.set_xlabel("score")
    ax.set_ylabel("precision (true positives / detections)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
