"""Rank 0's record of a training run in its folder.

The run's checkpoint manager (:class:`uncad.checkpoint.CheckpointManager`), its ``config.yaml``,
``metrics.jsonl`` (one JSON line per logged step and per validation; trimmed to the checkpoint a
resumed run continues from, so the log never holds steps the run will take again) and the
optional TensorBoard events (``tb/``). :mod:`uncad.train` opens them with :func:`open_logs`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, TextIO

from . import checkpoint as ck
from .config import dump_yaml
from .safe_io import atomic_write
from .train_config import TrainConfig


@dataclass
class RunLogs:
    """Rank 0's outputs of a run: its checkpoints, ``metrics.jsonl`` and the optional TensorBoard writer."""

    manager: ck.CheckpointManager
    logf: TextIO
    tb: Any

    def write(self, row: dict, step: int, skip: tuple[str, ...]) -> None:
        """``row`` as one JSON line of the log (flushed), and its values but ``skip`` as TensorBoard scalars at ``step``."""
        self.logf.write(json.dumps(row) + "\n")
        self.logf.flush()
        if self.tb is not None:
            for k, v in row.items():
                if k not in skip:
                    self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        self.logf.close()
        if self.tb is not None:
            self.tb.close()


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


def open_logs(cfg: TrainConfig, latest: Optional[Path], step: int) -> RunLogs:
    """Rank 0's checkpoint manager, the run's ``config.yaml`` and its log: trimmed to ``step`` when
    resuming from ``latest``, started afresh otherwise."""
    run_dir = cfg.run_dir
    manager = ck.CheckpointManager(run_dir, cfg.checkpoint.keep_last, cfg.checkpoint.keep_best, cfg.checkpoint.metric, cfg.checkpoint.mode)
    dump_yaml(cfg, run_dir / "config.yaml")
    log_path = run_dir / "metrics.jsonl"
    if latest is not None:
        _trim_log(log_path, step)
    elif log_path.exists():
        log_path.unlink()
    logf = log_path.open("a")
    return RunLogs(manager, logf, _open_tensorboard(cfg, run_dir))


__all__ = ["RunLogs", "open_logs"]
