"""``uncad train CONFIG.yaml [key.sub=value ...]``: the training loop, single process or DDP.

One code path for a laptop and a cluster: run it plainly for one process, or under
``torchrun --nproc_per_node N`` for DistributedDataParallel (gloo on CPU, NCCL on GPU). Rank 0
alone logs (progress bar, ``metrics.jsonl``, TensorBoard) and writes checkpoints.

Determinism and resume: the data order of epoch ``e`` is a permutation drawn from
``seed + e`` (``DistributedSampler``), every checkpoint stores the step, the optimizer, the
scheduler and all RNG states, and a resumed run skips the batches of the current epoch it has
already taken. Stopping and resuming therefore gives the loss sequence of an uninterrupted run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Optional

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler

from . import checkpoint as ck
from .config import dump_yaml, load_config, to_dict
from .data.sources import DataSection, build_eval_set, build_train_set, collate_fn_of
from .data.sources import SampleList, _data_configs, load_split, training_dataset  # noqa: F401 (re-exported: they lived here)
from .errors import ConfigError
from .model.anchors import fit_anchors
from .model.ego_status import ego_status_arrays, mirror_examples
from .model.planning import fit_plan_priors
from .model.registry import build_model
from .safe_io import atomic_write
from .selection import SelectionConfig, apply_selection

# ----------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelSection:
    """``name``: a registered model (``uncad.model.registry``) or ``package.module:factory``
    for your own planner; ``overrides``: keyword arguments of the factory (e.g. ``mue: false``).
    ``anchors`` (planners with ``set_anchors``): ``fit`` = K-means over the training GT futures,
    ``default`` = the planner's built-in arcs, or a path to an ``uncad anchors`` ``.npz``.
    ``allow_custom``: a ``package.module:factory`` name is imported and called only when this is
    true (``uncad train --allow-custom-model``); checkpoints never build one (uncad eval and the
    other loaders take registry names only)."""

    name: str = "vad_uncad_small"
    overrides: dict = field(default_factory=dict)
    anchors: str = "fit"
    allow_custom: bool = False


@dataclass(frozen=True)
class OptimSection:
    """AdamW with linear warm-up then cosine decay to ``lr * min_lr_ratio``; ``grad_clip`` is the
    max global gradient norm (0 = off)."""

    lr: float = 1e-3
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 50
    min_lr_ratio: float = 0.05
    grad_clip: float = 10.0


@dataclass(frozen=True)
class ScheduleSection:
    """Length of training: ``epochs`` over the training set, or ``max_steps`` if > 0."""

    epochs: int = 10
    max_steps: int = 0


@dataclass(frozen=True)
class CheckpointSection:
    """Save every ``every_steps`` (0 = at each epoch end); keep the last ``keep_last`` and the
    ``keep_best`` best by ``metric`` (a validation key such as ``val/total``) in ``mode``."""

    every_steps: int = 0
    keep_last: int = 2
    keep_best: int = 1
    metric: str = "val/total"
    mode: str = "min"


@dataclass(frozen=True)
class LogSection:
    """Log scalars every ``every_steps``; ``tensorboard`` writes event files if installed."""

    every_steps: int = 10
    tensorboard: bool = True
    progress: bool = True


@dataclass(frozen=True)
class TrainConfig:
    """A whole training run. The run folder is ``out_dir/name``. ``device``: ``auto`` (CUDA if
    present), ``cpu`` or ``cuda``. ``amp`` mixed precision, used only on CUDA. ``threads``: torch
    CPU threads per process (0 = leave torch's default). ``selection``: the plan selection the
    model runs (validation, and what its checkpoints' evaluation starts from; :mod:`uncad.selection`)."""

    name: str = "run"
    out_dir: str = "runs"
    seed: int = 0
    device: str = "auto"
    amp: bool = True
    threads: int = 0
    ddp_find_unused: bool = True
    model: ModelSection = field(default_factory=ModelSection)
    data: DataSection = field(default_factory=DataSection)
    optim: OptimSection = field(default_factory=OptimSection)
    schedule: ScheduleSection = field(default_factory=ScheduleSection)
    checkpoint: CheckpointSection = field(default_factory=CheckpointSection)
    log: LogSection = field(default_factory=LogSection)
    selection: SelectionConfig = field(default_factory=SelectionConfig)

    def __post_init__(self) -> None:
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"device: expected auto, cpu or cuda, got {self.device!r}")
        if self.data.batch_size < 1:
            raise ConfigError(f"data.batch_size: expected >= 1, got {self.data.batch_size}")
        if self.checkpoint.mode not in ("min", "max"):
            raise ConfigError(f"checkpoint.mode: expected min or max, got {self.checkpoint.mode!r}")
        o = self.optim
        checks = (
            ("optim.lr", o.lr, math.isfinite(o.lr) and o.lr >= 0, "a finite number >= 0"),
            ("optim.weight_decay", o.weight_decay, math.isfinite(o.weight_decay) and o.weight_decay >= 0, "a finite number >= 0"),
            ("optim.betas", o.betas, all(0.0 <= b < 1.0 for b in o.betas), "two numbers in [0, 1)"),
            ("optim.warmup_steps", o.warmup_steps, o.warmup_steps >= 0, "an integer >= 0"),
            ("optim.min_lr_ratio", o.min_lr_ratio, 0.0 <= o.min_lr_ratio <= 1.0, "a number in [0, 1]"),
            ("optim.grad_clip", o.grad_clip, o.grad_clip >= 0 and not math.isnan(o.grad_clip), "a number >= 0 (0 = off)"),
            ("data.num_workers", self.data.num_workers, self.data.num_workers >= 0, "an integer >= 0"),
            ("schedule.epochs", self.schedule.epochs, self.schedule.epochs >= 0, "an integer >= 0"),
            ("schedule.max_steps", self.schedule.max_steps, self.schedule.max_steps >= 0, "an integer >= 0 (0 = use epochs)"),
            ("checkpoint.every_steps", self.checkpoint.every_steps, self.checkpoint.every_steps >= 0, "an integer >= 0 (0 = each epoch)"),
            (
                "checkpoint.keep_last",
                self.checkpoint.keep_last,
                self.checkpoint.keep_last >= 1,
                "an integer >= 1 (the last checkpoint is always kept)",
            ),
            ("checkpoint.keep_best", self.checkpoint.keep_best, self.checkpoint.keep_best >= 0, "an integer >= 0"),
            ("log.every_steps", self.log.every_steps, self.log.every_steps >= 1, "an integer >= 1"),
            ("threads", self.threads, self.threads >= 0, "an integer >= 0 (0 = torch's default)"),
        )
        for key, value, ok, want in checks:
            if not ok:
                raise ConfigError(f"{key}: expected {want}, got {value!r}")

    @property
    def run_dir(self) -> Path:
        return Path(self.out_dir) / self.name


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
# Distributed helpers
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: torch.device) -> DistInfo:
    """Join the process group torchrun describes (``WORLD_SIZE`` > 1); single process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return DistInfo(rank=dist.get_rank(), world=dist.get_world_size(), local_rank=int(os.environ.get("LOCAL_RANK", "0")))


def _all_reduce_sum(values: torch.Tensor, info: DistInfo) -> torch.Tensor:
    if info.world > 1:
        import torch.distributed as dist

        dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values


def _barrier(info: DistInfo) -> None:
    if info.world > 1:
        import torch.distributed as dist

        dist.barrier()


def pick_device(name: str, info: DistInfo) -> torch.device:
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ConfigError("device: cuda requested but no CUDA device is available")
    return torch.device("cuda", info.local_rank)


# ----------------------------------------------------------------------------------------------
# The loop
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
    validation metrics and the trained model (unwrapped from DDP)."""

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
    packed = _all_reduce_sum(packed, info)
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


def _open_tensorboard(cfg: TrainConfig, run_dir: Path):
    if not cfg.log.tensorboard:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # optional extra: uncad[tensorboard]
        return None
    return SummaryWriter(log_dir=str(run_dir / "tb"))


def _trim_log(path: Path, last_step: int) -> None:
    """Drop log lines past the checkpoint being resumed from (a killed run may have logged
    steps it never saved); the resumed run writes them again."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= last_step:
                kept.append(line)
        except json.JSONDecodeError:  # a half-written last line of a killed run
            continue
    # Rewrite beside and swap: a kill during the rewrite must not cut the curve already logged.
    text = "".join(x + "\n" for x in kept)
    atomic_write(path, lambda tmp: tmp.write_text(text), path.with_name(path.name + ".tmp"))  # RUN_FILES names this tmp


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
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    info = setup_distributed(torch.device("cuda" if cfg.device != "cpu" and torch.cuda.is_available() else "cpu"))
    device = pick_device(cfg.device, info)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    run_dir = cfg.run_dir
    resolved = to_dict(cfg)

    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % (2**32))
    import random

    random.seed(cfg.seed)

    if train_set is None:
        train_set = build_train_set(cfg.data.train, cfg.data, cfg.seed, cfg.model.name, cfg.model.overrides)
    if val_set is None and cfg.data.val:
        val_set = build_eval_set(cfg.data.val, cfg.data, cfg.seed, cfg.model.name, cfg.model.overrides)

    model = build_model(cfg.model.name, cfg.model.overrides, allow_custom=cfg.model.allow_custom).to(device)
    apply_selection(model, cfg.selection)
    identity = ck.model_identity(model, cfg.model.name, cfg.model.overrides)

    per_rank = len(train_set) // info.world
    steps_per_epoch = per_rank // cfg.data.batch_size
    if steps_per_epoch < 1:
        raise ConfigError(f"data.batch_size: {cfg.data.batch_size} is larger than the {per_rank} training samples per process")
    total = cfg.schedule.max_steps if cfg.schedule.max_steps > 0 else cfg.schedule.epochs * steps_per_epoch
    if total < 1:
        raise ConfigError(
            f"schedule: expected epochs >= 1 or max_steps >= 1, got epochs={cfg.schedule.epochs}, max_steps={cfg.schedule.max_steps}"
        )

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

    step = 0
    latest = ck.find_latest(run_dir) if resume else None
    if latest is not None:
        ck.load_weights(model, latest)
        state = ck.load_training_state(latest, optimizer, scheduler, scaler)
        step = int(state["step"])
    else:
        prior_info = _init_anchors(
            model, cfg.model.anchors, train_set, mirror=float(cfg.data.augment.get("mirror_prob", 0.0)) > 0, seed=cfg.seed
        )
        if prior_info and info.main:
            print(f"plan priors: {json.dumps(prior_info)}", flush=True)

    manager = None
    logf = tb = None
    if info.main:
        manager = ck.CheckpointManager(
            run_dir, cfg.checkpoint.keep_last, cfg.checkpoint.keep_best, cfg.checkpoint.metric, cfg.checkpoint.mode
        )
        dump_yaml(cfg, run_dir / "config.yaml")
        log_path = run_dir / "metrics.jsonl"
        if latest is not None:
            _trim_log(log_path, step)
        elif log_path.exists():
            log_path.unlink()
        logf = log_path.open("a")
        tb = _open_tensorboard(cfg, run_dir)

    if info.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        net: torch.nn.Module = DDP(
            _LossStep(model), device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=cfg.ddp_find_unused
        )
    else:
        net = _LossStep(model)
    model.train()

    from tqdm import tqdm

    bar = tqdm(total=total, initial=step, desc=cfg.name, disable=not (info.main and cfg.log.progress), dynamic_ncols=True, file=sys.stderr)
    end = min(total, stop_at_step) if stop_at_step is not None else total
    ckpt_every = cfg.checkpoint.every_steps if cfg.checkpoint.every_steps > 0 else steps_per_epoch
    last_ck: Optional[Path] = latest
    metrics: dict = {}
    t0, seen = time.perf_counter(), 0
    while step < end:
        epoch = step // steps_per_epoch
        sampler = DistributedSampler(train_set, num_replicas=info.world, rank=info.rank, shuffle=True, seed=cfg.seed, drop_last=True)
        sampler.set_epoch(epoch)
        if hasattr(train_set, "set_epoch"):  # new augmentations each epoch
            train_set.set_epoch(epoch)
        skip = (step - epoch * steps_per_epoch) * cfg.data.batch_size
        loader = DataLoader(
            train_set,
            batch_size=cfg.data.batch_size,
            sampler=_SkipSampler(sampler, skip),
            drop_last=True,
            collate_fn=collate_fn_of(train_set),
            num_workers=cfg.data.num_workers,
            generator=torch.Generator().manual_seed(cfg.seed * 100003 + epoch),
            persistent_workers=False,
        )
        for inputs, targets in loader:
            inputs, targets = inputs.to(device), targets.to(device)
            with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
                losses = net(inputs, targets)
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(losses["total"]).backward()
            scaler.unscale_(optimizer)
            gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.grad_clip if cfg.optim.grad_clip > 0 else float("inf"))
            scaler.step(optimizer)
            scaler.update()
            scheduler.step()
            step += 1
            seen += inputs.batch_size * info.world
            if info.main:
                scal = _scalars(losses)
                bar.update(1)
                if step % cfg.log.every_steps == 0 or step == end:
                    row = {
                        "step": step,
                        "epoch": epoch,
                        "lr": scheduler.get_last_lr()[0],
                        "grad_norm": float(gnorm),
                        **{f"train/{k}": v for k, v in scal.items()},
                    }
                    row["samples_per_s"] = seen / max(1e-9, time.perf_counter() - t0)
                    logf.write(json.dumps(row) + "\n")
                    logf.flush()
                    bar.set_postfix({k: f"{v:.3g}" for k, v in scal.items()}, refresh=False)
                    if tb is not None:
                        for k, v in row.items():
                            if k not in ("step", "epoch"):
                                tb.add_scalar(k, v, step)
            if step % ckpt_every == 0 or step == total:
                metrics = (
                    validate(model, val_set, cfg.data.batch_size, device, info, amp_dtype) if val_set is not None and len(val_set) else {}
                )
                if info.main:
                    if metrics:
                        logf.write(json.dumps({"step": step, **metrics}) + "\n")
                        logf.flush()
                        if tb is not None:
                            for k, v in metrics.items():
                                tb.add_scalar(k, v, step)
                    last_ck = manager.save(
                        model,
                        identity,
                        step=step,
                        epoch=step // steps_per_epoch,
                        metrics=metrics,
                        config=resolved,
                        optimizer=optimizer,
                        scheduler=scheduler,
                        scaler=scaler,
                    )
                _barrier(info)
            if step >= end:
                break
    bar.close()
    if info.main:
        logf.close()
        if tb is not None:
            tb.close()
    return TrainResult(step=step, run_dir=run_dir, last_checkpoint=last_ck, metrics=metrics, model=model)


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
