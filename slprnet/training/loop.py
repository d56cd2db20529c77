"""The training loop of SLPRNet.

A run directory ``RUN`` holds:

- ``config.json``: the complete training config, its hash and the classes;
- ``metrics.jsonl``: one JSON object per line, ``{"kind": "train", "step", "epoch", "lr", "grad_norm",
  "s_per_step", <loss terms>}`` every ``log_every`` steps and ``{"kind": "val", "step", "epoch",
  <loss terms>, <metrics of slprnet.training.metrics>}`` after each validation;
- ``checkpoints/last.pt`` (after every epoch, every ``checkpoint_every_steps`` and at the end) and
  ``checkpoints/best.pt`` (lowest validation loss; lowest mean training loss of an epoch without
  validation data).

Optimiser AdamW, learning rate with linear warm-up then cosine decay, gradient-norm clipping applied
separately to the sampler and to the pose network (backbone + heads): the sampler's gradients are
several times the pose network's (measured at the start of the default recipe), and one global norm
would let them scale down the pose network's steps.
Step ``s`` is batch ``s mod E`` of epoch ``s div E`` (``E`` batches per epoch) and every sample's
randomness depends only on (seed, epoch, batch), so ``resume`` continues exactly where the run stopped.
:mod:`slprnet.training.run_start` checks and loads what a run starts from (``resume``, ``init_from``,
``init_sampler_from``).
"""

from __future__ import annotations

import json
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from slprnet.network.checkpoint import Checkpoint, save_checkpoint
from slprnet.network.losses import slpr_losses
from slprnet.network.model import SLPRNet
from slprnet.network.symmetry import SymmetryTable
from slprnet.training.config import OptimConfig, TrainConfig
from slprnet.training.data import ClassInfo, SampleBatcher, SceneSource
from slprnet.training.metrics import PointMetrics
from slprnet.training.run_start import (
    TrainError,
    init_network,
    load_initial,
    load_resumable,
    restore_resumed,
    sampler_donor,
)


@dataclass
class TrainResult:
    """What a finished (or stopped) run produced."""

    run_dir: Path
    steps: int
    epochs: int
    wall_time_s: float
    s_per_step: float  # training steps only (data, forward, backward, update), no validation
    last_checkpoint: Path
    best_checkpoint: Path
    first_train_loss: float
    final_train_loss: float
    final_val: dict[str, float] | None = None
    history: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "run_dir": str(self.run_dir),
            "steps": self.steps,
            "epochs": self.epochs,
            "wall_time_s": round(self.wall_time_s, 3),
            "s_per_step": round(self.s_per_step, 4),
            "last_checkpoint": str(self.last_checkpoint),
            "best_checkpoint": str(self.best_checkpoint),
            "first_train_loss": self.first_train_loss,
            "final_train_loss": self.final_train_loss,
            "final_val": self.final_val,
        }


def lr_factor(step: int, optim: OptimConfig, total_steps: int) -> float:
    """Learning-rate multiplier at ``step`` (0-based): linear warm-up, then cosine or constant."""
    if optim.warmup_steps > 0 and step < optim.warmup_steps:
        return (step + 1) / optim.warmup_steps
    if optim.schedule == "constant":
        return 1.0
    span = max(total_steps - optim.warmup_steps, 1)
    progress = min(max(step - optim.warmup_steps, 0) / span, 1.0)
    return optim.min_lr_ratio + (1.0 - optim.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def _scalars(losses: dict[str, torch.Tensor]) -> dict[str, float]:
    return {k: float(v.detach()) for k, v in losses.items()}


def _append_jsonl(path: Path, record: dict[str, Any]) -> None:
    with path.open("a", encoding="utf-8") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")


def _to(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


@torch.no_grad()
def validate(
    model: SLPRNet, batcher: SampleBatcher, table: SymmetryTable, config: TrainConfig, device: torch.device
) -> dict[str, float]:
    """Validation losses (batch-weighted means) and per-point metrics, with the model in eval mode."""
    was_training = model.training
    model.eval()
    sums: dict[str, float] = {}
    count = 0
    metrics = PointMetrics()
    try:
        for batch in batcher.eval_batches():
            batch = _to(batch, device)
            out = model(batch["points"], return_aux=True)
            losses = _scalars(slpr_losses(out, batch["points"], batch, table, config.loss))
            b = batch["points"].shape[0]
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + v * b
            count += b
            metrics.update(out, batch, table)
    finally:
        model.train(was_training)
    result = {k: v / count for k, v in sums.items()}
    result.update(metrics.summary())
    return result


def _write_run_config(
    run_dir: Path,
    config: TrainConfig,
    classes: ClassInfo,
    init_from: str | None,
    init_sampler_from: str | None,
) -> None:
    data = {
        "config": config.to_dict(),
        "config_hash": config.hash(),
        "classes": classes.to_dict(),
        "init_from": init_from,
        "init_sampler_from": init_sampler_from,
    }
    tmp = run_dir / ".config.json.tmp"
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    tmp.replace(run_dir / "config.json")


def train(
    config: TrainConfig,
    train_source: SceneSource,
    classes: ClassInfo,
    run_dir: str | Path,
    val_source: SceneSource | None = None,
    device: str = "cpu",
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    stop_after: int | None = None,
    init_from: str | Path | None = None,
    init_sampler_from: str | Path | None = None,
) -> TrainResult:
    """Train (or resume training) SLPRNet.

    Args:
        config: the complete training config (``config.train.steps`` is the total step count).
        train_source: training scenes.
        classes: the object classes (their order defines the class indices 1..C of the data).
        run_dir: the run directory (created).
        val_source: validation scenes, or None.
        device: ``'cpu'`` or ``'cuda'``.
        resume: continue from ``run_dir/checkpoints/last.pt``.
        progress: show a tqdm progress bar.
        log: where one-line messages go (default: nowhere).
        stop_after: stop after this many steps of this call (the schedule still spans
            ``config.train.steps``); ``last.pt`` is written, so a later ``resume`` continues.
        init_from: a checkpoint whose network weights start this run (fine-tuning: the optimiser, the
            schedule and the step count start afresh). Its pose network must equal this run's; its classes
            may differ (the classes both know keep their trained channels, new ones start as the mean of
            the old: :func:`~slprnet.network.heads.remap_class_channels`); its sampler may differ in kind
            or ``num_samples`` (the tensors that no longer fit restart).
            Ignored on ``resume`` (the run's own checkpoint wins).
        init_sampler_from: with ``init_from``, a checkpoint whose learned sampler replaces ``init_from``'s
            sampler (resized when its ``K`` differs). A pose network trains ~17x faster per step behind
            random sampling than behind the learned one (whose encoder and matching see all ``N`` input
            points), so a long run behind random sampling can be joined to an already trained learned
            sampler and fine-tuned end to end (the pose and join stages of
            ``benchmarks/model/ship_model.sh``).

    Raises:
        FileExistsError: ``run_dir`` already holds a run and ``resume`` is false.
        FileNotFoundError: ``resume`` without a ``last.pt``.
        TrainError: the config or classes differ from the checkpoint's (the config from ``init_from``'s);
            ``init_sampler_from`` without ``init_from``, or where this run's or that checkpoint's sampler is
            not learned, or its sampler's layers differ; CUDA asked for but absent.
        CheckpointError: ``last.pt`` is not a readable checkpoint.
        FloatingPointError: the loss became NaN or infinite.
    """
    from tqdm import tqdm

    say = log or (lambda _msg: None)
    run = Path(run_dir)
    ckpt_dir = run / "checkpoints"
    last_path, best_path = ckpt_dir / "last.pt", ckpt_dir / "best.pt"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise TrainError("device 'cuda' requested but torch sees no CUDA device")
    dev = torch.device(device)
    try:
        roi = config.data.roi_box()
    except ValueError as exc:
        raise TrainError(str(exc)) from None
    resumed: Checkpoint | None = None
    if resume:
        resumed = load_resumable(last_path, config, classes)
    elif last_path.exists():
        raise FileExistsError(f"{run} already holds a training run; pass resume (--resume) or another --out")
    initial: Checkpoint | None = None
    if init_from is not None and resumed is None:
        initial = load_initial(init_from, config)
    # Where the sampler's weights come from: init_from's own, or another checkpoint's learned sampler.
    sampler_origin = initial
    if init_sampler_from is not None and resumed is None:
        sampler_origin = sampler_donor(init_sampler_from, initial, config)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    init_record = None if initial is None else str(init_from)
    sampler_record = None if sampler_origin is initial else str(init_sampler_from)
    if resumed is not None and (run / "config.json").exists():
        saved_run = json.loads((run / "config.json").read_text(encoding="utf-8"))
        init_record, sampler_record = saved_run.get("init_from"), saved_run.get("init_sampler_from")
    _write_run_config(run, config, classes, init_record, sampler_record)
    metrics_path = run / "metrics.jsonl"

    loop = config.train
    torch.manual_seed(loop.seed)
    random.seed(loop.seed)
    table = classes.table().to(dev)
    model = SLPRNet(config.model, classes.num_classes).to(dev)
    opt = torch.optim.AdamW(
        model.parameters(),
        lr=config.optim.lr,
        betas=config.optim.betas,
        weight_decay=config.optim.weight_decay,
    )
    sampler_params = [] if model.sampler is None else list(model.sampler.parameters())
    sampler_ids = {id(p) for p in sampler_params}
    param_groups = [
        g for g in (sampler_params, [p for p in model.parameters() if id(p) not in sampler_ids]) if g
    ]
    total = loop.steps
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, config.optim, total))
    step, best = 0, math.inf
    if resumed is not None:
        step, best = restore_resumed(resumed, model, opt, sched)
        say(f"resumed from {last_path} at step {step}")
    elif initial is not None:
        assert sampler_origin is not None
        say(init_network(model, initial, sampler_origin, classes, config, init_from, init_sampler_from))

    batcher = SampleBatcher(
        train_source,
        config.model.num_points,
        loop.batch_size,
        loop.seed,
        config.data.jitter_std,
        config.data.rotate_optical_axis,
        roi,
    )
    val_batcher = (
        SampleBatcher(val_source, config.model.num_points, loop.batch_size, loop.seed + 1, roi=roi)
        if val_source is not None and len(val_source) > 0
        else None
    )
    per_epoch = batcher.batches_per_epoch()

    def checkpoint(path: Path, epoch: int) -> None:
        save_checkpoint(
            Checkpoint(
                path=path,
                model_config=config.model,
                config=config.to_dict(),
                config_hash=config.hash(),
                class_names=list(classes.names),
                symmetries=list(classes.symmetries),
                Lambda=[list(x) for x in classes.Lambda],
                diameters=list(classes.diameters),
                model_state=model.state_dict(),
                optimizer_state=opt.state_dict(),
                scheduler_state=sched.state_dict(),
                step=step,
                epoch=epoch,
                best_metric=best,
                rng={"torch": torch.get_rng_state(), "python": random.getstate()},
            ),
            path,
        )

    sampler_is_new = (
        sampler_origin is not None and sampler_origin.model_config.sampler != config.model.sampler
    )
    if resumed is None and (initial is None or sampler_is_new) and model.sampler is not None:
        model.sampler.init_from_points(
            batcher.batch(0, 0)["points"].to(dev), torch.Generator().manual_seed(loop.seed)
        )

    if loop.freeze_sampler:
        try:
            model.freeze_sampler()
        except ValueError as exc:
            raise TrainError(f"train.freeze_sampler: {exc}") from None
        if resumed is None and initial is None:
            say("train.freeze_sampler without --init: the sampler stays at its random initialisation")

    start_step = step
    stop_at = total if stop_after is None else min(total, step + max(int(stop_after), 0))
    first_loss = math.nan
    epoch_losses: list[float] = []
    last_losses: dict[str, float] = {}
    final_val: dict[str, float] | None = None
    history: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    step_time = 0.0
    model.train()
    bar = tqdm(total=total, initial=step, disable=not progress, desc="train", unit="step", dynamic_ncols=True)
    try:
        while step < stop_at:
            epoch, b = divmod(step, per_epoch)
            t0 = time.perf_counter()
            batch = _to(batcher.batch(epoch, b), dev)
            out = model(batch["points"])
            losses = slpr_losses(out, batch["points"], batch, table, config.loss)
            loss = losses["loss"]
            if not torch.isfinite(loss):
                raise FloatingPointError(
                    f"non-finite loss at step {step}: {_scalars(losses)}; last good checkpoint: {last_path}"
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            clip = config.optim.grad_clip if config.optim.grad_clip > 0 else math.inf
            grad_norm = 0.0
            for group in param_groups:
                grad_norm = max(grad_norm, float(torch.nn.utils.clip_grad_norm_(group, clip)))
            lr = opt.param_groups[0]["lr"]
            opt.step()
            sched.step()
            step += 1
            last_losses = _scalars(losses)
            epoch_losses.append(last_losses["loss"])
            if math.isnan(first_loss):
                first_loss = last_losses["loss"]
            dt = time.perf_counter() - t0
            step_time += dt
            bar.update(1)
            bar.set_postfix(
                loss=f"{last_losses['loss']:.3f}",
                se=f"{last_losses['L_se']:.3f}",
                tr=f"{last_losses['L_tr']:.3f}",
                sl=f"{last_losses['L_sl']:.3f}",
            )
            if step % loop.log_every == 0 or step == total:
                rec = {"kind": "train", "step": step, "epoch": epoch, "lr": lr, "grad_norm": grad_norm}
                rec.update(last_losses)
                rec["s_per_step"] = dt
                _append_jsonl(metrics_path, rec)
                history.append(rec)
            end_of_epoch = b == per_epoch - 1 or step == total
            if end_of_epoch:
                validate_now = (epoch + 1) % loop.val_every_epochs == 0 or step == total
                metric = sum(epoch_losses) / max(len(epoch_losses), 1)
                epoch_losses = []
                if val_batcher is not None and validate_now:
                    final_val = validate(model, val_batcher, table, config, dev)
                    rec = {"kind": "val", "step": step, "epoch": epoch, **final_val}
                    _append_jsonl(metrics_path, rec)
                    history.append(rec)
                    metric = final_val["loss"]
                    say(
                        f"epoch {epoch} step {step}: val loss {final_val['loss']:.4f} seg_acc "
                        f"{final_val['seg_acc']:.3f} centre {final_val['center_err_median_m'] * 1000:.1f} mm "
                        f"rot {final_val['rot_err_median_deg']:.1f} deg"
                    )
                if (val_batcher is None or validate_now) and metric < best:
                    best = metric
                    checkpoint(best_path, epoch + 1)
                checkpoint(last_path, epoch + 1)
            elif step == stop_at or (loop.checkpoint_every_steps and step % loop.checkpoint_every_steps == 0):
                checkpoint(last_path, epoch)
    except KeyboardInterrupt:
        bar.close()
        checkpoint(last_path, step // per_epoch)
        say(f"interrupted: saved {last_path} at step {step}")
        raise
    finally:
        bar.close()
    if not best_path.exists():
        checkpoint(best_path, step // per_epoch)
    wall = time.perf_counter() - t_start
    done = step - start_step
    return TrainResult(
        run_dir=run,
        steps=step,
        epochs=-(-step // per_epoch),
        wall_time_s=wall,
        s_per_step=step_time / done if done else math.nan,
        last_checkpoint=last_path,
        best_checkpoint=best_path,
        first_train_loss=first_loss,
        final_train_loss=last_losses.get("loss", math.nan),
        final_val=final_val,
        history=history,
    )
