"""The sampling ablation (paper Table 5, Figure 3), scaled to this machine: ``python benchmarks/model/
sampling_ablation.py``.

The shipped pose network (checkpoint ``runs/shipped-v2/checkpoints/best.pt``, trained behind its learned
sampler at K = 1024; ``bash benchmarks/model/ship_model.sh`` rebuilds it) is fed by random sampling (RS),
farthest point sampling (FPS) and geometry sampling (GS) at K = 512, 1024 and 2048 of the N = 4096 input
points, and by its own learned sampler at K = 1024, then scored with ``slprnet eval`` (pose search, one
pass) on the first ``--scenes`` hard test_single bins.

What is scaled, and why: the paper trains one pose network per sampler and size (24 trainings). One
training of this network takes about 1.5 h on the 2-core machine, so here the pose network is trained
once and only its input sampler changes at test time; a learned sampler decodes exactly the K it was
trained for, so it appears at K = 1024 only. The comparison therefore measures how well each sampler
feeds a network trained on learned samples, not what each sampler could reach with its own training.

Output: ``benchmarks/model/reports/sampling/<sampler>_<K>/`` (one ``slprnet eval`` report each) and
``benchmarks/model/reports/sampling_ablation.{json,md,png}``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
REPORTS = REPO / "benchmarks" / "model" / "reports"
# Paper Table 5 (object_4e, AP) at the sizes run here.
PAPER = {
    512: {"rs": 0.42, "fps": 0.56, "gs": 0.50, "learned": 0.65},
    1024: {"rs": 0.67, "fps": 0.72, "gs": 0.70, "learned": 0.79},
    2048: {"rs": 0.75, "fps": 0.78, "gs": 0.76, "learned": 0.82},
}
SAMPLERS = ("rs", "fps", "gs", "learned")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    checkpoint = REPO / "runs" / "shipped-v2" / "checkpoints" / "best.pt"
    parser.add_argument("--model", type=Path, default=checkpoint)
    parser.add_argument("--data", type=Path, default=REPO / "data" / "test_single")
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 1024, 2048])
    args = parser.parse_args()
    if not args.model.exists():
        sys.exit(f"checkpoint not found: {args.model} (bash benchmarks/model/ship_model.sh trains it)")
    slprnet = str(Path(sys.executable).with_name("slprnet"))
    rows = []
    for k in args.sizes:
        for sampler in SAMPLERS:
            if sampler == "learned" and k != 1024:
                continue
            out = REPORTS / "sampling" / f"{sampler}_{k}"
            cmd = [
                slprnet, "eval", "--model", str(args.model), "--data", str(args.data),
                "--limit", str(args.scenes), "--threads", str(args.threads), "--passes", "1",
                "--sampler", sampler, "--points", str(k), "--out", str(out), "--no-plots",
            ]  # fmt: skip
            start = time.perf_counter()
            subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
            report = json.loads((out / "report.json").read_text())
            rows.append(
                {
                    "sampler": sampler,
                    "points": k,
                    "mean_ap": report["mean_ap"],
                    "seconds_per_scene": report["seconds_per_scene"],
                    "wall_s": round(time.perf_counter() - start, 1),
                    "paper_ap": PAPER.get(k, {}).get(sampler),
                }
            )
            print(f"{sampler:8s} K={k:5d}  AP {report['mean_ap']:.3f}", flush=True)
    summary = {
        "command": "python benchmarks/model/sampling_ablation.py " + " ".join(sys.argv[1:]),
        "model": str(args.model.relative_to(REPO) if args.model.is_relative_to(REPO) else args.model),
        "data": str(args.data.relative_to(REPO) if args.data.is_relative_to(REPO) else args.data),
        "scenes": args.scenes,
        "rows": rows,
    }
    (REPORTS / "sampling_ablation.json").write_text(json.dumps(summary, indent=2) + "\n")
    write_markdown(summary, REPORTS / "sampling_ablation.md")
    plot(rows, REPORTS / "sampling_ablation.png")


def write_markdown(summary: dict, path: Path) -> None:
    sizes = sorted({r["points"] for r in summary["rows"]})
    by = {(r["sampler"], r["points"]): r for r in summary["rows"]}
    lines = [
        "# Sampling ablation (scaled; paper Table 5 in brackets)",
        "",
        f"`{summary['command'].strip()}` — Siléane AP, first {summary['scenes']} bins of "
        f"`{summary['data']}`, pose network of `{summary['model']}` (trained behind its learned sampler "
        "at K = 1024) fed by each sampler at test time; pose search, one pass.",
        "",
        "| K | " + " | ".join(s.upper() if s != "learned" else "learned" for s in SAMPLERS) + " |",
        "|---|" + "---|" * len(SAMPLERS),
    ]
    for k in sizes:
        cells = []
        for s in SAMPLERS:
            r = by.get((s, k))
            paper = PAPER.get(k, {}).get(s)
            ref = f" [{paper:.2f}]" if paper is not None else ""
            cells.append(f"{r['mean_ap']:.3f}{ref}" if r else f"—{ref}")
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    lines += ["", "Seconds per bin: " + ", ".join(
        f"{r['sampler']}@{r['points']} {r['seconds_per_scene']:.1f}" for r in summary["rows"]
    ), ""]  # fmt: skip
    path.write_text("\n".join(lines))


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for s, marker in zip(SAMPLERS, "osd*", strict=True):
        pts = sorted((r["points"], r["mean_ap"]) for r in rows if r["sampler"] == s)
        if pts:
            ax.plot(*zip(*pts, strict=True), marker=marker, label=f"{s} (this work)")
        paper = sorted((k, v[s]) for k, v in PAPER.items())
        ax.plot(*zip(*paper, strict=True), marker=marker, linestyle=":", alpha=0.5, label=f"{s} (paper)")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("sampled points K")
    ax.set_ylabel("Siléane AP")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
