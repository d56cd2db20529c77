"""``slprnet fit``: one command from a user's CAD part to a model folder ``slprnet serve --model`` serves.

Stages, each written into ``--out`` and skipped when its output is already there (rerun the same command
to resume; the training stage resumes from its last checkpoint):

1. ``objects``: the meshes registered into ``OUT/objects/`` (as ``slprnet objects add`` does, units
   checked: a part whose size is implausible for ``--units`` is refused);
2. ``data``: bins of the user's cell (``--bin``, ``--camera-height``, ``--intrinsics``; the ``cell``
   preset's clutter and sensor artefacts unless ``--preset hard``), train / val / test splits;
3. ``train``: the shipped first stage fine-tuned on them (its learned sampler frozen; the class head grows
   to the user's parts, the rest starts trained: :func:`~slprnet.network.heads.remap_class_channels`);
4. ``export``: ONNX with the parity check against torch, the card beside it;
5. ``eval``: Siléane AP on the held-out test bins, written into the card;
6. ``calibrate``: the score calibration on the validation bins.

Nothing is written outside ``--out``: the shipped model and the user catalog stay as they are. The
folder holds ``slprnet.onnx``, its card, ``slprnet_calibration.json``, ``objects/`` (the parts the model
needs), ``data/``, ``run/`` and ``eval/``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from slprnet.cli.errors import CliError

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
# The parity tolerance of the shipped recipe (benchmarks/model/ship_model.sh: Gram-Schmidt of the 6-D
# rotation output amplifies float32 rounding), a sample-index agreement of 0.98 and instance rotations
# within 5e-4 rad (0.03 deg): bins of one part kind show more flat faces, whose ties the sampler's matching
# breaks either way (measured on a plate: agreement 0.985, rotations 1.8e-4 rad apart).
PARITY = ("--rtol", "5e-4", "--index-agreement", "0.98", "--pose-atol", "5e-4")


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mesh", type=Path, action="append", required=True, help="STL, OBJ or PLY (repeat)")
    parser.add_argument(
        "--name", action="append", default=None, help="catalog name of each mesh (default: its file stem)"
    )
    parser.add_argument(
        "--symmetry",
        action="append",
        default=None,
        help="symmetry of each mesh (none, box, revolution:z, cyclic:z:N, dihedral:z:N; default none)",
    )
    parser.add_argument("--units", choices=sorted(UNITS), required=True, help="the meshes' length unit")
    parser.add_argument("--out", type=Path, required=True, help="the model folder to write")
    parser.add_argument("--preset", choices=("cell", "hard"), default="cell", help="bins' clutter (cell)")
    parser.add_argument(
        "--bin", default=None, help="inner bin size X,Y,Z in metres (default: sized to the parts)"
    )
    parser.add_argument("--camera-height", type=float, default=None, help="camera above the bin floor, m")
    parser.add_argument("--intrinsics", default=None, help="W,H,fx,fy,cx,cy of the depth camera (Kinect v2)")
    parser.add_argument("--parts", default=None, metavar="MIN,MAX", help="parts per bin (the preset's 20,45)")
    parser.add_argument("--scenes", type=int, default=300, help="training bins (300)")
    parser.add_argument("--val-scenes", type=int, default=20, help="validation bins (20)")
    parser.add_argument("--test-scenes", type=int, default=20, help="held-out test bins (20)")
    parser.add_argument("--steps", type=int, default=1500, help="training steps (1500)")
    parser.add_argument(
        "--from", dest="init", type=Path, default=None, help="weights to fine-tune (the shipped slprnet.pt)"
    )
    parser.add_argument("--workers", type=int, default=2, help="data generation processes (2)")
    parser.add_argument("--threads", type=int, default=2, help="training and inference threads (2)")
    parser.add_argument("--seed", type=int, default=0, help="data seed (0)")
    parser.set_defaults(handler=run)


def _say(stage: int, name: str, text: str) -> None:
    print(f"[fit {stage}/6 {name}] {text}", file=sys.stderr, flush=True)


def _call(argv: list[str]) -> None:
    """One ``slprnet`` subcommand in this process; its own refusal becomes fit's."""
    from slprnet.cli.main import main

    code = main(argv)
    if code != 0:
        raise CliError(f"slprnet {argv[0]} {argv[1] if len(argv) > 1 else ''} failed (exit {code})")


def _shipped_weights() -> Path:
    import model_export

    return Path(model_export.__file__).parent / "artifacts" / "slprnet.pt"


def _objects(args: argparse.Namespace, folder: Path, names: list[str], symmetries: list[str]) -> None:
    for mesh, name, symmetry in zip(args.mesh, names, symmetries, strict=True):
        if (folder / name / "object.json").is_file():
            _say(1, "objects", f"{name}: registered already")
            continue
        _call(["objects", "add", str(mesh), "--name", name, "--symmetry", symmetry,
               "--scale", repr(UNITS[args.units])])  # fmt: skip


def _data(args: argparse.Namespace, data: Path, names: list[str]) -> None:
    # "check": two bins for the export's parity check, full ones with the hard preset's sensor. Where most
    # of a cloud is bare floor (few parts) or exact planes (disparity steps), the learned sampler's
    # points pile up on ties that torch and onnxruntime resolve differently, and the comparison measures
    # the ties, not the graph.
    splits = (
        ("train", "train", args.scenes, args.preset),
        ("val", "val", args.val_scenes, args.preset),
        ("test", "test", args.test_scenes, args.preset),
        ("check", "test", 2, "hard"),
    )
    for name, split, count, preset in splits:
        out = data / name
        if (out / "manifest.json").is_file():
            _say(2, "data", f"{name}: {count} bins there already")
            continue
        _say(2, "data", f"{name}: {count} bins")
        argv = ["data", "generate", "--out", str(out), "--scenes", str(count), "--objects", ",".join(names),
                "--preset", preset, "--mode", "single" if len(names) == 1 else "mixed", "--split", split,
                "--seed", str(args.seed + (name == "check")), "--workers", str(args.workers), "--no-progress",
                "--overwrite"]  # fmt: skip
        for flag, value in (("--bin", args.bin), ("--camera-height", args.camera_height),
                            ("--intrinsics", args.intrinsics)):  # fmt: skip
            if value is not None:
                argv += [flag, str(value)]
        if args.parts is not None and name != "check":
            lo, _, hi = args.parts.partition(",")
            argv += ["--min-objects", lo, "--max-objects", hi]
        _call(argv)


def _train_config(init: Path, steps: int, out: Path) -> Path:
    """The fine-tuning config: the donor's own network and loss, a fresh short schedule, its sampler
    frozen, the clouds cropped to this data's bin."""
    from slprnet.network.checkpoint import load_checkpoint

    donor = load_checkpoint(init)
    config: dict[str, Any] = json.loads(json.dumps(donor.config))
    config["name"] = "fit"
    config["notes"] = f"slprnet fit: {init} fine-tuned to the user's parts"
    config["optim"] = {**config["optim"], "lr": 0.00025, "warmup_steps": min(30, max(steps // 10, 1))}
    config["data"] = {**config["data"], "roi": "bin"}
    config["train"] = {
        **config["train"],
        "steps": steps,
        "checkpoint_every_steps": max(1, min(100, steps)),
        "freeze_sampler": True,
    }
    out.write_text(json.dumps(config, indent=1) + "\n")
    return out


def run(args: argparse.Namespace) -> int:
    from slprnet.objects.prepare import MeshError, check_name

    start = time.perf_counter()
    names = args.name or [m.stem.lower().replace(" ", "_") for m in args.mesh]
    symmetries = args.symmetry or ["none"] * len(args.mesh)
    if len(names) != len(args.mesh) or len(symmetries) != len(args.mesh):
        raise CliError(
            f"{len(args.mesh)} meshes need as many --name and --symmetry values (or none), got "
            f"{len(names)} and {len(symmetries)}"
        )
    try:
        names = [check_name(n) for n in names]
    except MeshError as exc:
        raise CliError(f"--name: {exc}") from None
    counts = (("--scenes", args.scenes), ("--val-scenes", args.val_scenes),
              ("--test-scenes", args.test_scenes), ("--steps", args.steps))  # fmt: skip
    for flag, value in counts:
        if value < 1:
            raise CliError(f"{flag} must be at least 1, got {value}")
    init = args.init or _shipped_weights()
    if not init.is_file():
        raise CliError(f"no weights to fine-tune at {init} (pass --from)")
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    # Every stage reads and writes the catalog of this folder only: the user's own catalog is untouched.
    before = os.environ.get("SLPRNET_OBJECTS_DIR")
    os.environ["SLPRNET_OBJECTS_DIR"] = str((out / "objects").resolve())
    try:
        return _stages(args, out, names, symmetries, init, start)
    finally:
        if before is None:
            os.environ.pop("SLPRNET_OBJECTS_DIR", None)
        else:
            os.environ["SLPRNET_OBJECTS_DIR"] = before


def _stages(
    args: argparse.Namespace, out: Path, names: list[str], symmetries: list[str], init: Path, start: float
) -> int:
    objects = out / "objects"
    _say(1, "objects", f"{', '.join(names)} ({args.units}) -> {objects}")
    _objects(args, objects, names, symmetries)
    data = out / "data"
    _data(args, data, names)

    run_dir, last = out / "run", out / "run" / "checkpoints" / "last.pt"
    summary = out / "run.summary.json"
    if summary.is_file():
        _say(3, "train", "trained already")
    else:
        config = _train_config(init, args.steps, out / "train_config.json")
        _say(3, "train", f"{args.steps} steps from {init}")
        resume = ["--resume"] if last.is_file() else ["--init", str(init)]
        from contextlib import redirect_stdout

        with open(summary.with_suffix(".partial"), "w") as fh, redirect_stdout(fh):
            _call(["train", "--data", str(data / "train"), "--val-data", str(data / "val"),
                   "--out", str(run_dir), "--config", str(config), "--threads", str(args.threads),
                   "--no-progress", "--json", *resume])  # fmt: skip
        summary.with_suffix(".partial").replace(summary)

    model = out / "slprnet.onnx"
    export = ["export", "--checkpoint", str(last), "--out", str(model), "--version", f"fit-{names[0]}",
              "--check-data", str(data / "check"), "--check-scenes", "2", "--train-data", str(data / "train"),
              "--train-summary", str(summary), "--threads", str(args.threads), "--overwrite",
              *PARITY]  # fmt: skip
    if model.is_file():
        _say(4, "export", f"{model} there already")
    else:
        _say(4, "export", f"{model} (parity against torch)")
        _call(export)

    report = out / "eval" / "report.json"
    if report.is_file():
        _say(5, "eval", "evaluated already")
    else:
        _say(5, "eval", f"{args.test_scenes} held-out bins")
        _call(["eval", "--model", str(model), "--data", str(data / "test"), "--out", str(out / "eval"),
               "--threads", str(args.threads), "--overlays", "2"])  # fmt: skip
        _call([*export, "--eval-report", str(report)])  # the card with the held-out figures

    calibration = out / "slprnet_calibration.json"
    if calibration.is_file():
        _say(6, "calibrate", "calibrated already")
    else:
        _say(6, "calibrate", f"{args.val_scenes} validation bins")
        _call(["calibrate", "--model", str(model), "--data", str(data / "val"), "--out", str(calibration),
               "--card", str(out / "slprnet.card.json"), "--threads", str(args.threads)])  # fmt: skip
    ap = json.loads(report.read_text())["mean_ap"]
    minutes = (time.perf_counter() - start) / 60.0
    print(f"model {out}: held-out AP {ap:.3f} over {args.test_scenes} bins, {minutes:.1f} min; "
          f"serve it with: slprnet serve --model {out}")  # fmt: skip
    return 0
