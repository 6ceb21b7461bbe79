"""The configuration of ``uncad train``: a YAML file read into these frozen dataclasses.

:class:`TrainConfig` is a whole run (its folder ``out_dir/name``, seed, device, precision) made
of sections: :class:`ModelSection` (which planner, its overrides and anchors),
:class:`uncad.data.sources.DataSection` (splits, batch size, augmentation),
:class:`OptimSection`, :class:`ScheduleSection`, :class:`CheckpointSection`,
:class:`LogSection` and the plan selection (:class:`uncad.selection.SelectionConfig`). Every
value is checked when the config is built; a bad one is one :class:`ConfigError` line naming its
dotted key. :mod:`uncad.train` runs it (and its names are importable from there as well).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from .data.sources import DataSection
from .errors import ConfigError
from .model.registry import REGISTRY, check_overrides, list_models, model_config
from .selection import SelectionConfig


@dataclass(frozen=True)
class ModelSection:
    """``name``: a registered model (``uncad.model.registry``) or ``package.module:factory``
    for your own planner; ``overrides``: keyword arguments of the factory (e.g. ``mue: false``).
    ``anchors`` (planners with ``set_anchors``): ``fit`` = K-means over the training GT futures,
    ``default`` = the planner's built-in arcs, or a path to an ``uncad anchors`` ``.npz``.
    ``allow_custom``: a ``package.module:factory`` name is imported and called only when this is
    true (``uncad train --allow-custom-model``); checkpoints never build one (uncad eval and the
    other loaders take registry names only).

    For a registered ``name`` the overrides are checked when the section is built (so a bad one
    fails in ``load_config``, not when training starts): every key is a ``PlannerConfig`` field,
    every value has its type and the bounds a checkpoint's overrides must keep
    (:func:`uncad.model.registry.check_overrides`; a run outside them would save a checkpoint
    no loader reads), and the resolved ``PlannerConfig`` is built (its own checks, e.g. ``ugpnp``
    needs ``mue``) without building the network. ``overrides`` itself stays the mapping as
    written (it is what ``config.yaml`` and the checkpoint record). A ``package.module:factory``
    name's overrides are its own keyword arguments, checked when it is called."""

    name: str = "vad_uncad_small"
    overrides: dict = field(default_factory=dict)
    anchors: str = "fit"
    allow_custom: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.overrides, dict):
            raise ConfigError(f"model.overrides: expected a mapping of PlannerConfig fields, got {type(self.overrides).__name__}")
        if ":" in self.name:
            return
        if self.name not in REGISTRY:
            raise ConfigError(
                f"model.name: expected a registered model ({', '.join(list_models())}) or package.module:factory, got {self.name!r}"
            )
        try:
            model_config(self.name, **check_overrides(self.overrides, "model.overrides"))
        except ConfigError as exc:  # "PlannerConfig.ugpnp: ..." is the override "model.overrides.ugpnp"
            msg = str(exc)
            raise ConfigError("model.overrides." + msg[len("PlannerConfig.") :] if msg.startswith("PlannerConfig.") else msg) from None


@dataclass(frozen=True)
class OptimSection:
    """AdamW with linear warm-up then cosine decay to ``lr * min_lr_ratio``; ``grad_clip`` is the
    max global gradient norm (0 = off); ``ema_decay`` > 0 validates and saves an exponential moving
    average of the weights with that decay (:mod:`uncad.ema`; 0 = off, the weights as stepped)."""

    lr: float = 1e-3
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 50
    min_lr_ratio: float = 0.05
    grad_clip: float = 10.0
    ema_decay: float = 0.0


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
            ("optim.ema_decay", o.ema_decay, 0.0 <= o.ema_decay < 1.0, "a number in [0, 1) (0 = off)"),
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


__all__ = ["TrainConfig", "ModelSection", "DataSection", "OptimSection", "ScheduleSection", "CheckpointSection", "LogSection"]
