"""``uncad train CONFIG.yaml [key.sub=value ...]``: the training loop, single process or DDP.

One code path for a laptop and a cluster: run it plainly for one process, or under
``torchrun --nproc_per_node N`` for DistributedDataParallel (gloo on CPU, NCCL on GPU). Rank 0
alone logs (progress bar, ``metrics.jsonl``, TensorBoard) and writes checkpoints.

Determinism and resume: the data order of epoch ``e`` is a permutation drawn from
``seed + e`` (``DistributedSampler``), every checkpoint stores the step, the optimizer, the
scheduler and all RNG states, and a resumed run skips the batches of the current epoch it has
already taken. Stopping and resuming therefore gives the loss sequence of an uninterrupted run.

This module sets a run up and runs its steps; the config sections are :mod:`uncad.train_config`
(importable from here as well), the process group :mod:`uncad.distributed`, and rank 0's
checkpoints and logs :mod:`uncad.train_log`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Optional

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from . import checkpoint as ck
from .config import load_config, to_dict
from .data.sources import DataSection, build_eval_set, build_train_set, collate_fn_of
from .data.sources import SampleList, _data_configs, load_split, training_dataset  # noqa: F401 (re-exported: they lived here)
from .distributed import DistInfo, all_reduce_sum, barrier, pick_device, setup_distributed
from .ema import WeightAverage, online_tensors
from .errors import ConfigError
from .model.anchors import fit_anchors
from .model.ego_status import ego_status_arrays, mirror_examples
from .model.planning import fit_plan_priors
from .model.registry import build_model, image_size_of, model_config
from .selection import apply_selection
from .train_log import RunLogs, open_logs
from .train_config import CheckpointSection, LogSection, ModelSection, OptimSection, ScheduleSection, TrainConfig

# ----------------------------------------------------------------------------------------------
# Planning anchors (models come from uncad.model.registry.build_model, data from uncad.data.sources)
# ----------------------------------------------------------------------------------------------


def _init_anchors(model: torch.nn.Module, how: str, train_set: Dataset, mirror: bool = False, seed: int = 0) -> dict:
    """Planning anchors are K-means centres of the training GT futures (DESIGN.md §6), relative to
    the plan prior's origin (:func:`uncad.model.planning.fit_plan_priors`, which also fits an
    ``ego_mlp`` prior, on mirrored copies too when ``mirror``, and a score prior): fitted once
    before the first step, then carried in the weights, so a resumed run keeps them."""
    if not hasattr(model, "set_anchors") or how == "default":
        return {}
    if how != "fit":
        model.set_anchors(Path(how))
        return {}
    # the un-augmented samples: anchors describe how the logs drive
    samples = getattr(train_set, "samples", None) or [train_set[i] for i in range(len(train_set))]
    arrays = ego_status_arrays(samples)
    head = getattr(model, "plan_head", None)
    if head is None:
        model.set_anchors(fit_anchors(arrays[2], arrays[1], model.config.num_plan_modes, mask=arrays[3]))
        return {}
    return fit_plan_priors(head, *arrays, seed=seed, prior_examples=mirror_examples(*arrays) if mirror else None)


class _SkipSampler(Sampler):
    """The indices of ``inner`` after the first ``skip`` (a resumed run's partial epoch)."""

    def __init__(self, inner: Sampler, skip: int):
        self.inner, self.skip = inner, skip

    def __iter__(self) -> Iterator[int]:
        return iter(list(self.inner)[self.skip :])

    def __len__(self) -> int:
        return max(0, len(self.inner) - self.skip)


# ----------------------------------------------------------------------------------------------
# Learning rate, validation, the loss as one module, and train()
# ----------------------------------------------------------------------------------------------


def lr_factor(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """Multiplier of the base LR at ``step``: linear warm-up over ``warmup`` steps from
    1/warmup to 1, then cosine from 1 to ``min_ratio`` at ``total``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    span = max(1, total - warmup)
    progress = min(1.0, (step - warmup) / span)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


@dataclass
class TrainResult:
    """What a run did: the final step, the run folder, the last checkpoint, the last
    validation metrics and the trained model (unwrapped from DDP; with ``optim.ema_decay`` its
    online weights, while the checkpoints hold the average)."""

    step: int
    run_dir: Path
    last_checkpoint: Optional[Path]
    metrics: dict
    model: torch.nn.Module


def _scalars(losses: dict) -> dict[str, float]:
    return {k: float(v.detach()) for k, v in losses.items() if isinstance(v, torch.Tensor) and v.numel() == 1}


@torch.no_grad()
def validate(
    model: torch.nn.Module, dataset: Dataset, batch_size: int, device: torch.device, info: DistInfo, amp_dtype=None
) -> dict[str, float]:
    """Mean loss terms and the plan's L2 (metres, over valid steps of the selected trajectory)
    over ``dataset`` (sharded across ranks, reduced), keys prefixed ``val/``."""
    planner = model
    was_training = planner.training
    planner.eval()
    idx = list(range(info.rank, len(dataset), info.world))
    sums: dict[str, float] = {}
    n = 0
    l2_sum = torch.zeros((), dtype=torch.float64)
    l2_count = torch.zeros((), dtype=torch.float64)
    for start in range(0, len(idx), batch_size):
        inputs, targets = collate_fn_of(dataset)([dataset[i] for i in idx[start : start + batch_size]])
        inputs, targets = inputs.to(device), targets.to(device)
        with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
            out = planner(inputs)
            losses = planner.loss(out, targets)
        b = inputs.batch_size
        for k, v in _scalars(losses).items():
            sums[k] = sums.get(k, 0.0) + v * b
        n += b
        traj = planner.select(out, inputs.command).traj.float()
        mask = targets.ego_future_mask
        err = (traj - targets.ego_future).norm(dim=-1)
        l2_sum += (err * mask).sum().double().cpu()
        l2_count += mask.sum().double().cpu()
    keys = sorted(sums)
    packed = torch.tensor([sums[k] for k in keys] + [float(n), float(l2_sum), float(l2_count)], dtype=torch.float64)
    packed = all_reduce_sum(packed, info)
    total_n = max(1.0, float(packed[len(keys)]))
    result = {f"val/{k}": float(packed[i]) / total_n for i, k in enumerate(keys)}
    result["val/l2"] = float(packed[-2]) / max(1.0, float(packed[-1]))
    planner.train(was_training)
    return result


class _LossStep(torch.nn.Module):
    """``planner.loss(planner(inputs), targets)`` as one module, so DDP traces unused parameters
    from the loss (outputs that no loss term reads must not count as used)."""

    def __init__(self, planner: torch.nn.Module):
        super().__init__()
        self.planner = planner

    def forward(self, inputs, targets) -> dict:
        return self.planner.loss(self.planner(inputs), targets)


def train(
    cfg: TrainConfig,
    *,
    resume: bool = False,
    overwrite: bool = False,
    train_set: Optional[Dataset] = None,
    val_set: Optional[Dataset] = None,
    stop_at_step: Optional[int] = None,
) -> TrainResult:
    """Run (or resume) training as ``cfg`` says; returns what it did.

    The run folder holds one run. A folder that already holds one (a checkpoint or a training
    log) is refused unless ``resume`` (continue its latest checkpoint) or ``overwrite`` (remove
    its checkpoints, log and TensorBoard events first, so only the new run is left). One trainer
    at a time: rank 0 holds the folder's lock (:class:`uncad.checkpoint.RunLock`) for the whole
    run; a second trainer is refused, the lock of a killed one is taken over.

    ``train_set``/``val_set`` replace the config's data splits (datasets of ``Sample``).
    ``stop_at_step`` ends the run early after that global step, as a preemption would (the
    schedule stays that of the full run, so a resumed run continues the same curve).
    """
    if resume and overwrite:
        raise ConfigError("--resume and --overwrite: expected at most one (continue the run, or replace it)")
    lock = ck.RunLock(cfg.run_dir) if int(os.environ.get("RANK", "0")) == 0 else None
    if lock is not None:
        lock.acquire()
    try:
        if lock is not None:
            ck.recover_run(cfg.run_dir)
            held = ck.run_in_folder(cfg.run_dir)
            if held and overwrite:
                ck.clear_run(cfg.run_dir)
            elif held and not resume:
                raise ConfigError(
                    f"{cfg.run_dir}: already holds a run ({held}); pass --resume to continue it or --overwrite "
                    "to replace it (or choose another name=...)"
                )
        return _train(cfg, resume=resume, train_set=train_set, val_set=val_set, stop_at_step=stop_at_step)
    finally:
        if lock is not None:
            lock.release()


def _train(
    cfg: TrainConfig, *, resume: bool, train_set: Optional[Dataset], val_set: Optional[Dataset], stop_at_step: Optional[int]
) -> TrainResult:
    return _run_steps(_prepare(cfg, resume, train_set, val_set), stop_at_step)


# ----------------------------------------------------------------------------------------------
# Setting a run up: process, seeds, data, model, optimizer, resume, logs
# ----------------------------------------------------------------------------------------------


@dataclass
class _Training:
    """A run set up for its step loop: what :func:`_prepare` builds and :func:`_run_steps` advances
    (``step``: global steps taken so far; ``latest``: the checkpoint resumed from; ``logs``: rank 0's)."""

    cfg: TrainConfig
    info: DistInfo
    device: torch.device
    resolved: dict
    train_set: Dataset
    val_set: Optional[Dataset]
    model: torch.nn.Module
    net: torch.nn.Module
    identity: ck.ModelIdentity
    optimizer: torch.optim.Optimizer
    scheduler: Any
    scaler: Any
    amp_dtype: Optional[torch.dtype]
    steps_per_epoch: int
    total: int
    step: int
    latest: Optional[Path]
    logs: Optional[RunLogs]
    average: Optional[WeightAverage] = None


def _check_raster_channels(cfg: TrainConfig) -> None:
    """A raster model must read as many channels as ``data.perception`` renders (memory channels
    add some): checked from the configs alone, before any data is built."""
    if not cfg.model.name or ":" in cfg.model.name:  # a user factory: its config is not known before it is built
        return
    pc = model_config(cfg.model.name, **dict(cfg.model.overrides or {}))
    if getattr(pc, "encoder", None) != "raster":
        return
    want = cfg.data.perception.shape[0]
    if pc.in_channels != want:
        raise ConfigError(
            f"model.overrides.in_channels: the model reads {pc.in_channels} raster channels but data.perception renders {want} "
            f"(memory_channels: {cfg.data.perception.memory_channels}); set model.overrides.in_channels: {want}"
        )


def _prepare(cfg: TrainConfig, resume: bool, train_set: Optional[Dataset], val_set: Optional[Dataset]) -> _Training:
    """Everything the step loop needs, built in a fixed order (the order the RNGs are drawn from, so
    a run is reproducible from its seed): process and device, seeds, data, model, schedule,
    optimizer, the checkpoint resumed from (or the fitted anchors), rank 0's logs, the loss module."""
    info, device = _process_setup(cfg)
    resolved = to_dict(cfg)
    _seed_everything(cfg.seed)
    image_size = image_size_of(cfg.model.name, cfg.model.overrides)  # of camera sources: the model's input
    _check_raster_channels(cfg)
    if train_set is None:
        train_set = build_train_set(cfg.data.train, cfg.data, cfg.seed, image_size)
    if val_set is None and cfg.data.val:
        val_set = build_eval_set(cfg.data.val, cfg.data, cfg.seed, image_size)

    model = build_model(cfg.model.name, cfg.model.overrides, allow_custom=cfg.model.allow_custom).to(device)
    apply_selection(model, cfg.selection)
    identity = ck.model_identity(model, cfg.model.name, cfg.model.overrides)
    steps_per_epoch, total = _schedule_length(cfg, len(train_set), info)
    optimizer, scheduler, amp_dtype, scaler = _optimization(cfg, model, total, device)
    step, latest = _resume_or_init(cfg, model, train_set, info, resume, optimizer, scheduler, scaler)
    average = _weight_average(cfg, model, latest)
    logs = open_logs(cfg, latest, step) if info.main else None
    net = _loss_module(model, cfg, info, device)
    model.train()
    return _Training(
        cfg=cfg,
        info=info,
        device=device,
        resolved=resolved,
        train_set=train_set,
        val_set=val_set,
        model=model,
        net=net,
        identity=identity,
        optimizer=optimizer,
        scheduler=scheduler,
        scaler=scaler,
        amp_dtype=amp_dtype,
        steps_per_epoch=steps_per_epoch,
        total=total,
        step=step,
        latest=latest,
        logs=logs,
        average=average,
    )


def _process_setup(cfg: TrainConfig) -> tuple[DistInfo, torch.device]:
    """Torch's CPU threads, the process group torchrun describes and this rank's device."""
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    info = setup_distributed(torch.device("cuda" if cfg.device != "cpu" and torch.cuda.is_available() else "cpu"))
    device = pick_device(cfg.device, info)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    return info, device


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % (2**32))
    random.seed(seed)


def _schedule_length(cfg: TrainConfig, num_train: int, info: DistInfo) -> tuple[int, int]:
    """``(steps per epoch, total steps)`` of the run on ``num_train`` samples sharded over the ranks."""
    per_rank = num_train // info.world
    steps_per_epoch = per_rank // cfg.data.batch_size
    if steps_per_epoch < 1:
        raise ConfigError(f"data.batch_size: {cfg.data.batch_size} is larger than the {per_rank} training samples per process")
    total = cfg.schedule.max_steps if cfg.schedule.max_steps > 0 else cfg.schedule.epochs * steps_per_epoch
    if total < 1:
        raise ConfigError(
            f"schedule: expected epochs >= 1 or max_steps >= 1, got epochs={cfg.schedule.epochs}, max_steps={cfg.schedule.max_steps}"
        )
    return steps_per_epoch, total


def _optimization(cfg: TrainConfig, model: torch.nn.Module, total: int, device: torch.device) -> tuple:
    """``(optimizer, scheduler, amp dtype or None, grad scaler)``: AdamW without weight decay on
    biases and norms, the warm-up + cosine schedule of :func:`lr_factor`, mixed precision on CUDA."""
    decay, no_decay = [], []
    for n_, p in model.named_parameters():
        if p.requires_grad:
            (no_decay if p.ndim <= 1 or n_.endswith(".bias") else decay).append(p)
    optimizer = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.optim.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=cfg.optim.lr,
        betas=cfg.optim.betas,
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, cfg.optim.warmup_steps, total, cfg.optim.min_lr_ratio))
    amp_dtype = None
    if cfg.amp and device.type == "cuda":
        amp_dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)
    return optimizer, scheduler, amp_dtype, scaler


def _resume_or_init(
    cfg: TrainConfig, model: torch.nn.Module, train_set: Dataset, info: DistInfo, resume: bool, optimizer, scheduler, scaler
) -> tuple[int, Optional[Path]]:
    """``(step, checkpoint)``: with ``resume``, the run's latest checkpoint restored (weights,
    optimizer, scheduler, scaler, RNGs); otherwise step 0 and the planning anchors fitted."""
    latest = ck.find_latest(cfg.run_dir) if resume else None
    if latest is not None:
        ck.load_weights(model, latest)
        state = ck.load_training_state(latest, optimizer, scheduler, scaler)
        return int(state["step"]), latest
    prior_info = _init_anchors(model, cfg.model.anchors, train_set, mirror=cfg.data.augment.mirror_prob > 0, seed=cfg.seed)
    if prior_info and info.main:
        print(f"plan priors: {json.dumps(prior_info)}", flush=True)
    return 0, None


def _weight_average(cfg: TrainConfig, model: torch.nn.Module, latest: Optional[Path]) -> Optional[WeightAverage]:
    """With ``optim.ema_decay`` > 0, the weight average (:mod:`uncad.ema`), started from the
    model's weights (as initialised, or on resume the checkpoint's saved weights: the average).
    On resume the online weights the checkpoint keeps in its training state go back into the
    model, with or without an average now: the optimiser continues from what it stepped (a
    checkpoint saved without an average has none; then both start from its weights)."""
    average = WeightAverage(model, cfg.optim.ema_decay) if cfg.optim.ema_decay > 0 else None
    online = ck.read_online_weights(latest) if latest is not None else None
    if online is not None:
        try:
            model.load_state_dict(online)
        except RuntimeError as exc:
            raise ck.CheckpointError(f"{latest}: the online weights do not fit this model ({str(exc).splitlines()[0][:100]})") from None
    return average


def _loss_module(model: torch.nn.Module, cfg: TrainConfig, info: DistInfo, device: torch.device) -> torch.nn.Module:
    """The model's loss as one module (:class:`_LossStep`), wrapped in DDP when there are several ranks."""
    if info.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        return DDP(
            _LossStep(model), device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=cfg.ddp_find_unused
        )
    return _LossStep(model)


# ----------------------------------------------------------------------------------------------
# The step loop
# ----------------------------------------------------------------------------------------------


def _run_steps(t: _Training, stop_at_step: Optional[int]) -> TrainResult:
    """Steps from ``t.step`` to the end of the schedule (or ``stop_at_step``): rank 0 logs every
    ``log.every_steps`` and at the last step; validation and a checkpoint every
    ``checkpoint.every_steps`` (each epoch when 0) and at the end of the schedule."""
    from tqdm import tqdm

    cfg, info = t.cfg, t.info
    bar = tqdm(
        total=t.total, initial=t.step, desc=cfg.name, disable=not (info.main and cfg.log.progress), dynamic_ncols=True, file=sys.stderr
    )
    end = min(t.total, stop_at_step) if stop_at_step is not None else t.total
    ckpt_every = cfg.checkpoint.every_steps if cfg.checkpoint.every_steps > 0 else t.steps_per_epoch
    last_ck: Optional[Path] = t.latest
    metrics: dict = {}
    t0, seen = time.perf_counter(), 0
    while t.step < end:
        epoch = t.step // t.steps_per_epoch
        for inputs, targets in _epoch_loader(t, epoch):
            inputs, targets = inputs.to(t.device), targets.to(t.device)
            losses, gnorm = _optimizer_step(t, inputs, targets)
            t.step += 1
            if t.average is not None:
                t.average.update(t.model, t.step)
            seen += inputs.batch_size * info.world
            if info.main:
                scal = _scalars(losses)
                bar.update(1)
                if t.step % cfg.log.every_steps == 0 or t.step == end:
                    row = {
                        "step": t.step,
                        "epoch": epoch,
                        "lr": t.scheduler.get_last_lr()[0],
                        "grad_norm": float(gnorm),
                        **{f"train/{k}": v for k, v in scal.items()},
                    }
                    row["samples_per_s"] = seen / max(1e-9, time.perf_counter() - t0)
                    t.logs.write(row, t.step, skip=("step", "epoch"))
                    bar.set_postfix({k: f"{v:.3g}" for k, v in scal.items()}, refresh=False)
            if t.step % ckpt_every == 0 or t.step == t.total:
                metrics, last_ck = _validate_and_save(t, last_ck)
            if t.step >= end:
                break
    bar.close()
    if info.main:
        t.logs.close()
    return TrainResult(step=t.step, run_dir=cfg.run_dir, last_checkpoint=last_ck, metrics=metrics, model=t.model)


def _epoch_loader(t: _Training, epoch: int) -> DataLoader:
    """The batches of ``epoch`` still to take: the epoch's permutation (seed + epoch, sharded over
    the ranks) after the batches a resumed run took already; new augmentations each epoch."""
    cfg, info = t.cfg, t.info
    sampler = DistributedSampler(t.train_set, num_replicas=info.world, rank=info.rank, shuffle=True, seed=cfg.seed, drop_last=True)
    sampler.set_epoch(epoch)
    if hasattr(t.train_set, "set_epoch"):  # new augmentations each epoch
        t.train_set.set_epoch(epoch)
    skip = (t.step - epoch * t.steps_per_epoch) * cfg.data.batch_size
    return DataLoader(
        t.train_set,
        batch_size=cfg.data.batch_size,
        sampler=_SkipSampler(sampler, skip),
        drop_last=True,
        collate_fn=collate_fn_of(t.train_set),
        num_workers=cfg.data.num_workers,
        generator=torch.Generator().manual_seed(cfg.seed * 100003 + epoch),
        persistent_workers=False,
    )


def _optimizer_step(t: _Training, inputs, targets) -> tuple[dict, torch.Tensor]:
    """One optimizer step on a batch: ``(loss terms, gradient norm before clipping)``."""
    with torch.autocast(t.device.type, dtype=t.amp_dtype, enabled=t.amp_dtype is not None):
        losses = t.net(inputs, targets)
    t.optimizer.zero_grad(set_to_none=True)
    t.scaler.scale(losses["total"]).backward()
    t.scaler.unscale_(t.optimizer)
    clip = t.cfg.optim.grad_clip if t.cfg.optim.grad_clip > 0 else float("inf")
    gnorm = torch.nn.utils.clip_grad_norm_(t.model.parameters(), clip)
    t.scaler.step(t.optimizer)
    t.scaler.update()
    t.scheduler.step()
    return losses, gnorm


def _validate_and_save(t: _Training, last_ck: Optional[Path]) -> tuple[dict, Optional[Path]]:
    """Validation metrics at ``t.step`` (every rank takes part) and, on rank 0, their log lines and a
    checkpoint; returns the metrics and the newest checkpoint. With a weight average both see the
    average, and the online weights go into the checkpoint's training state."""
    if t.average is None:
        return _validate_and_save_weights(t, last_ck, None)
    with t.average.applied(t.model) as online:
        return _validate_and_save_weights(t, last_ck, online_tensors(online))


def _validate_and_save_weights(t: _Training, last_ck: Optional[Path], training_tensors: Optional[dict]) -> tuple[dict, Optional[Path]]:
    cfg = t.cfg
    metrics = (
        validate(t.model, t.val_set, cfg.data.batch_size, t.device, t.info, t.amp_dtype) if t.val_set is not None and len(t.val_set) else {}
    )
    if t.info.main:
        if metrics:
            t.logs.write({"step": t.step, **metrics}, t.step, skip=("step",))
        last_ck = t.logs.manager.save(
            t.model,
            t.identity,
            step=t.step,
            epoch=t.step // t.steps_per_epoch,
            metrics=metrics,
            config=t.resolved,
            optimizer=t.optimizer,
            scheduler=t.scheduler,
            scaler=t.scaler,
            training_tensors=training_tensors,
        )
    barrier(t.info)
    return metrics, last_ck


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------


def _cmd_train(args: argparse.Namespace) -> int:
    overrides = list(args.overrides) + (["model.allow_custom=true"] if args.allow_custom_model else [])
    cfg = load_config(args.config, TrainConfig, overrides)
    result = train(cfg, resume=args.resume, overwrite=args.overwrite, stop_at_step=args.stop_at_step)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"trained {cfg.model.name} for {result.step} steps; run folder {result.run_dir}; last checkpoint {result.last_checkpoint}")
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        import torch.distributed as dist

        dist.destroy_process_group()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a planner from a YAML config (torchrun for DDP)",
        description="Train a planner. Overrides are dotted keys, e.g. optim.lr=3e-4 data.batch_size=16. "
        "Run under `torchrun --nproc_per_node N` for DistributedDataParallel. A run folder (out_dir/name) holds one run: "
        "training into one that already has checkpoints needs --resume (continue it) or --overwrite (replace it), "
        "and a second trainer on the same folder is refused while the first runs.",
    )
    p.add_argument("config", help="YAML config (see configs/)")
    p.add_argument("overrides", nargs="*", help="key.sub=value overrides")
    p.add_argument("--resume", action="store_true", help="continue from the run's latest complete checkpoint")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the run already in the run folder (its checkpoints, log and events are removed first)",
    )
    p.add_argument(
        "--allow-custom-model",
        action="store_true",
        help="let model.name be your own package.module:factory (imported and called; off by default)",
    )
    p.add_argument("--stop-at-step", type=int, default=None, help="stop after this global step (the schedule stays that of the full run)")
    p.set_defaults(func=_cmd_train)


__all__ = [
    "TrainConfig",
    "ModelSection",
    "DataSection",
    "OptimSection",
    "ScheduleSection",
    "CheckpointSection",
    "LogSection",
    "train",
    "validate",
    "build_model",
    "lr_factor",
    "TrainResult",
]
