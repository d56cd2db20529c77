"""Evaluation reports: ``report.json``, a Markdown summary and precision-recall plots (PNG)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any


def _write_text_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def markdown_summary(report: dict[str, Any]) -> str:
    """A Markdown table of a report: per object AP, ADD, ADD-S, scenes, instances."""
    lines = [
        f"# Evaluation: {report['method']}",
        "",
        f"- dataset: `{report.get('dataset', '?')}` ({report['scenes']} scenes)",
        f"- model: `{report.get('model', '-')}`",
        f"- mean AP: **{report['mean_ap']:.3f}**; median seconds per scene: {report['seconds_per_scene']}",
        f"- command: `{report.get('command', '')}`",
        "",
        "| object | symmetry | AP | ADD | ADD-S | scenes | instances to find | TP | FP |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def fmt(v: float | None) -> str:
        return "-" if v is None else f"{v:.3f}"

    for name, o in report["objects"].items():
        lines.append(
            f"| {name} | {o['symmetry']} | {fmt(o['ap'])} | {fmt(o['add'])} | {fmt(o['adds'])} "
            f"| {o['scenes']} | {o['instances']} | {o['true_positives']} | {o['false_positives']} |"
        )
    occ = report["occlusion"]
    lines += [
        "",
        f"Occlusion of the split: mean {occ['mean']}, share above 0.5: {occ['share_above_0.5']}, "
        f"{occ['instances']} instances.",
        "",
        "| occlusion | "
        + " | ".join(
            f"{a:.1f}-{b:.1f}"
            for a, b in zip(occ["histogram"]["edges"][:-1], occ["histogram"]["edges"][1:], strict=True)
        )
        + " |",
        "|---|" + "---|" * len(occ["histogram"]["counts"]),
        "| instances | " + " | ".join(str(c) for c in occ["histogram"]["counts"]) + " |",
        "",
    ]
    sc = report.get("scores")
    if sc and sc["detections"]:
        at = sc["precision_at"]
        lines += [
            f"Scores: {sc['detections']} detections over {sc['frames']} frames "
            f"({sc['frames_with_distractors']} with distractors); false detections per frame "
            f"{sc['false_per_frame']}, on distractors {sc['false_on_distractors_per_frame']}.",
            "",
            "| score >= | detections | precision |",
            "|---|---|---|",
            *(f"| {t} | {v['detections']} | {fmt(v['precision'])} |" for t, v in at.items()),
            "",
        ]
    return "\n".join(lines)


def plot_curves(report: dict[str, Any], path: Path) -> None:
    """Mean precision-recall curve of each object in one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=100)
    for name, curve in report["_curves"].items():
        ap = report["objects"][name]["ap"]
        ax.plot(curve["recall"], curve["precision"], label=f"{name} (AP {ap:.2f})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision (mean over scenes)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(f"{report['method']}: precision-recall")
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_report(report: dict[str, Any], out_dir: str | os.PathLike[str], plots: bool = True) -> Path:
    """Write ``report.json``, ``report.md``, ``pr_curves.png`` and ``calibration.png`` under ``out_dir``;
    returns the JSON path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    public = {k: v for k, v in report.items() if not k.startswith("_")}
    _write_text_atomic(out / "report.json", json.dumps(public, indent=2) + "\n")
    _write_text_atomic(out / "report.md", markdown_summary(report))
    if plots and report.get("_curves"):
        plot_curves(report, out / "pr_curves.png")
    if plots and report.get("scores", {}).get("detections"):
        from slprnet.evaluation.scores import plot_calibration

        plot_calibration(report["scores"], f"{report['method']}: score calibration", out / "calibration.png")
    return out / "report.json"
