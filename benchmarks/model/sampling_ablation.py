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

With ``--finetune STEPS`` the comparison is also run the paper's way, scaled: for each sampler of
``--finetune-samplers`` (default: learned and FPS) and each K, the whole network (sampler and pose
network, Eq. 11) is fine-tuned for ``STEPS`` steps behind that sampler at that K, starting from the same
checkpoint (``slprnet train --init``; a learned sampler at another K keeps its encoder and hidden layers
and its ``K x 3`` output layer is resized from the trained one, ``LearnedSampler.resize_from``: restarted
from a real cloud instead, 200 steps gave AP 0.222 at K = 512), then evaluated with its own sampler.
The K = 1024 fine-tunes are the control: they get the same extra steps as the other sizes. Runs go to
``runs/ablation/<sampler>_<K>/`` (resumable; a finished run is reused, and so is its evaluation when it is
newer than the checkpoint), their configs are derived from the checkpoint's own.

Output (ignored by git): ``benchmarks/out/model/sampling/<sampler>_<K>[_ft]/`` (one ``slprnet eval`` report
each) and ``benchmarks/out/model/sampling_ablation.{json,md,png}``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
REPORTS = REPO / "benchmarks" / "out" / "model"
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
    parser.add_argument(
        "--finetune", type=int, default=0, help="also fine-tune STEPS steps behind each sampler and K"
    )
    parser.add_argument("--finetune-samplers", nargs="+", default=["learned", "fps"], choices=SAMPLERS)
    parser.add_argument("--train-data", type=Path, default=REPO / "data" / "train")
    parser.add_argument("--skip-fed", action="store_true", help="reuse the fed rows of the last run")
    args = parser.parse_args()
    if not args.model.exists():
        sys.exit(f"checkpoint not found: {args.model} (bash benchmarks/model/ship_model.sh trains it)")
    slprnet = str(Path(sys.executable).with_name("slprnet"))
    summary = {
        "command": "python benchmarks/model/sampling_ablation.py " + " ".join(sys.argv[1:]),
        "model": str(args.model.relative_to(REPO) if args.model.is_relative_to(REPO) else args.model),
        "data": str(args.data.relative_to(REPO) if args.data.is_relative_to(REPO) else args.data),
        "scenes": args.scenes,
        "finetune_steps": args.finetune,
        "rows": [],
    }

    def add(row: dict) -> None:
        # Written after every row: an interrupted run (each fine-tune takes minutes) keeps what it measured.
        summary["rows"].append(row)
        (REPORTS / "sampling_ablation.json").write_text(json.dumps(summary, indent=2) + "\n")
        write_markdown(summary, REPORTS / "sampling_ablation.md")
        plot(summary["rows"], REPORTS / "sampling_ablation.png")

    for row in fed_rows(args, slprnet):
        add(row)
    if args.finetune > 0:
        # K outer, in the order given: a run cut short still has whole rows of the table.
        for k in args.sizes:
            for sampler in args.finetune_samplers:
                add(finetuned_row(args, slprnet, sampler, k))


def evaluate(args: argparse.Namespace, slprnet: str, model: Path, out: Path, extra: list[str]) -> dict:
    """One ``slprnet eval`` (pose search, one pass) on the first ``--scenes`` bins; its report."""
    cmd = [
        slprnet, "eval", "--model", str(model), "--data", str(args.data), "--limit", str(args.scenes),
        "--threads", str(args.threads), "--passes", "1", "--out", str(out), "--no-plots", *extra,
    ]  # fmt: skip
    subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
    return json.loads((out / "report.json").read_text())


def finetuned_row(args: argparse.Namespace, slprnet: str, sampler: str, k: int) -> dict:
    """Fine-tune the checkpoint behind ``sampler`` at ``k`` (or reuse the finished run), then score it."""
    from slprnet.network.checkpoint import load_checkpoint
    from slprnet.training.config import TrainConfig

    run = REPO / "runs" / "ablation" / f"{sampler}_{k}"
    run.parent.mkdir(parents=True, exist_ok=True)
    base = load_checkpoint(args.model).config
    base["model"] = {**base["model"], "sampler": {"rs": "random"}.get(sampler, sampler), "num_samples": k}
    base["name"] = f"ablation-{sampler}-{k}"
    # A short fresh schedule at a third of the shipped run's peak rate: the pose network is already
    # trained, only the new sampler (and the network's fit to its samples) has to adapt.
    base["optim"] = {**base["optim"], "lr": base["optim"]["lr"] / 3, "warmup_steps": 20}
    base["train"] = {**base["train"], "steps": args.finetune, "checkpoint_every_steps": 50}
    config_path = run.with_suffix(".config.json")
    config_path.write_text(json.dumps(TrainConfig.from_dict(base).to_dict(), indent=1) + "\n")
    last = run / "checkpoints" / "last.pt"
    start = time.perf_counter()
    done = last.exists() and load_checkpoint(last).step >= args.finetune
    if not done:
        cmd = [
            slprnet, "train", "--data", str(args.train_data), "--out", str(run), "--config", str(config_path),
            "--init", str(args.model), "--threads", str(args.threads), "--no-progress",
            *(["--resume"] if last.exists() else []),
        ]  # fmt: skip
        subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
    train_s = time.perf_counter() - start
    out = REPORTS / "sampling" / f"{sampler}_{k}_ft"
    start = time.perf_counter()
    previous = out / "report.json"
    if done and previous.exists() and previous.stat().st_mtime > last.stat().st_mtime:
        report = json.loads(previous.read_text())  # this checkpoint was already evaluated
    else:
        report = evaluate(args, slprnet, last, out, [])
    row = {
        "sampler": sampler,
        "points": k,
        "finetuned_steps": args.finetune,
        "mean_ap": report["mean_ap"],
        "seconds_per_scene": report["seconds_per_scene"],
        "train_wall_s": round(train_s, 1) if not done else None,
        "wall_s": round(time.perf_counter() - start, 1),
        "paper_ap": PAPER.get(k, {}).get(sampler),
    }
    print(f"{sampler:8s} K={k:5d}  fine-tuned {args.finetune} steps  AP {report['mean_ap']:.3f}", flush=True)
    return row


def fed_rows(args: argparse.Namespace, slprnet: str) -> Iterator[dict]:
    """The checkpoint's pose network, unchanged, fed by each sampler at each K at test time."""
    if args.skip_fed:
        previous = json.loads((REPORTS / "sampling_ablation.json").read_text())["rows"]
        yield from (r for r in previous if not r.get("finetuned_steps"))
        return
    for k in args.sizes:
        for sampler in SAMPLERS:
            if sampler == "learned" and k != 1024:
                continue
            out = REPORTS / "sampling" / f"{sampler}_{k}"
            start = time.perf_counter()
            report = evaluate(args, slprnet, args.model, out, ["--sampler", sampler, "--points", str(k)])
            print(f"{sampler:8s} K={k:5d}  AP {report['mean_ap']:.3f}", flush=True)
            yield {
                "sampler": sampler,
                "points": k,
                "mean_ap": report["mean_ap"],
                "seconds_per_scene": report["seconds_per_scene"],
                "wall_s": round(time.perf_counter() - start, 1),
                "paper_ap": PAPER.get(k, {}).get(sampler),
            }


def _table(rows: list[dict], samplers: tuple[str, ...]) -> list[str]:
    sizes = sorted({r["points"] for r in rows})
    by = {(r["sampler"], r["points"]): r for r in rows}
    lines = [
        "| K | " + " | ".join(s.upper() if s != "learned" else "learned" for s in samplers) + " |",
        "|---|" + "---|" * len(samplers),
    ]
    for k in sizes:
        cells = []
        for s in samplers:
            r = by.get((s, k))
            paper = PAPER.get(k, {}).get(s)
            ref = f" [{paper:.2f}]" if paper is not None else ""
            cells.append(f"{r['mean_ap']:.3f}{ref}" if r else f"—{ref}")
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return lines


def write_markdown(summary: dict, path: Path) -> None:
    fed = [r for r in summary["rows"] if not r.get("finetuned_steps")]
    tuned = [r for r in summary["rows"] if r.get("finetuned_steps")]
    lines = [
        "# Sampling ablation (scaled; paper Table 5 in brackets)",
        "",
        f"`{summary['command'].strip()}` — Siléane AP, first {summary['scenes']} bins of "
        f"`{summary['data']}`; pose search, one pass.",
        "",
        f"**Fed at test time**: the pose network of `{summary['model']}` (trained behind its learned sampler "
        "at K = 1024), unchanged, fed by each sampler.",
        "",
        *_table(fed, SAMPLERS),
    ]
    if tuned:
        samplers = tuple(s for s in SAMPLERS if any(r["sampler"] == s for r in tuned))
        lines += [
            "",
            f"**Fine-tuned**: the same checkpoint fine-tuned {summary['finetune_steps']} steps behind each "
            "sampler at each K (`runs/ablation/<sampler>_<K>`), evaluated with that sampler.",
            "",
            *_table(tuned, samplers),
        ]
        trained = [r for r in tuned if r.get("train_wall_s")]
        if trained:
            lines += ["", "Training wall time (s): " + ", ".join(
                f"{r['sampler']}@{r['points']} {r['train_wall_s']}" for r in trained
            )]  # fmt: skip
    lines += ["", "Seconds per bin: " + ", ".join(
        f"{r['sampler']}@{r['points']}{' ft' if r.get('finetuned_steps') else ''} "
        f"{r['seconds_per_scene']:.1f}"
        for r in summary["rows"]
    ), ""]  # fmt: skip
    path.write_text("\n".join(lines))


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    colours = dict(zip(SAMPLERS, ("C0", "C1", "C2", "C3"), strict=True))
    for s, marker in zip(SAMPLERS, "osd*", strict=True):
        for tuned, style, label in ((False, "-", "fed"), (True, "--", "fine-tuned")):
            pts = sorted(
                (r["points"], r["mean_ap"])
                for r in rows
                if r["sampler"] == s and bool(r.get("finetuned_steps")) == tuned
            )
            if pts:
                ax.plot(
                    *zip(*pts, strict=True), style, marker=marker, color=colours[s], label=f"{s} ({label})"
                )
        paper = sorted((k, v[s]) for k, v in PAPER.items())
        ax.plot(
            *zip(*paper, strict=True), ":", marker=marker, color=colours[s], alpha=0.4, label=f"{s} (paper)"
        )
    ax.set_xscale("log", base=2)
    ax.set_xlabel("sampled points K")
    ax.set_ylabel("Siléane AP")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
