"""A training run's folder: its checkpoint folders and who may write them.

The complete ``step-XXXXXXXX`` checkpoints of a run (oldest first, the latest, the best by the
metric the run tracks in ``best.json``), the recovery of a checkpoint swap a killed run left
half done, the one-trainer lock (:class:`RunLock`), and what says a folder already holds a run
and clears it for ``--overwrite``. :class:`uncad.checkpoint.CheckpointManager` saves and prunes
the checkpoints of a run on top of these.
"""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path
from typing import Any, Optional

from .checkpoint_io import MODEL_FILE, STATE_FILE, STEP_PREFIX, _fsync, _read_json
from .errors import CheckpointError


# ----------------------------------------------------------------------------------------------
# A run's complete checkpoints: oldest first, the latest, the best
# ----------------------------------------------------------------------------------------------


def _complete(folder: Path) -> bool:
    return (folder / STATE_FILE).is_file() and (folder / MODEL_FILE).is_file()


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Complete checkpoint folders of a run, oldest step first (temporary folders ignored)."""
    d = Path(run_dir)
    if not d.is_dir():
        return []
    found = [p for p in d.iterdir() if p.is_dir() and p.name.startswith(STEP_PREFIX) and _complete(p)]
    return sorted(found, key=lambda p: int(p.name[len(STEP_PREFIX) :]) if p.name[len(STEP_PREFIX) :].isdigit() else -1)


def find_latest(run_dir: str | Path) -> Optional[Path]:
    """The newest complete checkpoint of a run, or None."""
    cks = list_checkpoints(run_dir)
    return cks[-1] if cks else None


def _tracked(run_dir: Path) -> dict:
    p = run_dir / "best.json"
    if p.exists():
        try:
            info = _read_json(p)
        except CheckpointError:  # a broken best.json is ignored: best_checkpoint falls back to the latest
            return {}
        return info if isinstance(info, dict) else {}
    return {}


def best_checkpoint(run_dir: str | Path) -> Optional[Path]:
    """The best complete checkpoint by the metric the run tracked (``best.json``), or None."""
    d = Path(run_dir)
    info = _tracked(d)
    metric, mode = info.get("metric"), info.get("mode", "min")
    scored = []
    for ck in list_checkpoints(d):
        value = _metric(ck, metric)
        if value is not None:
            scored.append((value if mode == "min" else -value, ck))
    return min(scored, key=lambda x: x[0])[1] if scored else None


def _metric(ck_folder: Path, metric: Any) -> Optional[float]:
    """The tracked metric of a checkpoint, or None when its state.json is unreadable (bit rot,
    a partial copy) or the value is not a finite number: such a checkpoint is never "best"."""
    if not isinstance(metric, str):
        return None
    try:
        metrics = _read_json(ck_folder / STATE_FILE).get("metrics", {})
        value = metrics.get(metric) if isinstance(metrics, dict) else None
    except (CheckpointError, AttributeError):
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return float(value)


# ----------------------------------------------------------------------------------------------
# Who writes the folder: recovery of a killed run's swap, the one-trainer lock, clearing a run
# ----------------------------------------------------------------------------------------------


def recover_run(run_dir: str | Path) -> list[str]:
    """Finish the checkpoint swaps a killed run left half done; returns what it did.

    Re-saving a step renames ``step-N`` to ``.old-step-N-PID``, the new ``.tmp-step-N-PID``
    (complete by then) to ``step-N``, and removes the old one. A kill between the renames leaves
    no ``step-N``: the new folder is put in place if it is there, else the old one; an ``.old-``
    folder beside a ``step-N`` is the finished swap's leftover and is removed. Call it only
    while holding the run's lock (:class:`RunLock`).
    """
    d = Path(run_dir)
    done: list[str] = []
    if not d.is_dir():
        return done
    for old in sorted(d.glob(".old-*")):
        name, _, pid = old.name[len(".old-") :].rpartition("-")
        if not name.startswith(STEP_PREFIX) or not pid.isdigit() or not old.is_dir():
            continue
        final, new = d / name, d / f".tmp-{name}-{pid}"
        if final.exists():
            shutil.rmtree(old, ignore_errors=True)
            done.append(f"removed {old.name}")
        elif new.is_dir() and _complete(new):
            new.rename(final)
            shutil.rmtree(old, ignore_errors=True)
            done.append(f"restored {name} from {new.name}")
        elif _complete(old):
            old.rename(final)
            done.append(f"restored {name} from {old.name}")
    if done:
        _fsync(d)
    return done


LOCK_FILE = ".lock"


class RunLock:
    """One trainer per run folder: an exclusive ``flock`` on ``run_dir/.lock``, which holds the
    owner's PID. The kernel drops the lock when its process dies, so a lock file left by a killed
    run is taken over; a live owner makes :meth:`acquire` raise one CheckpointError line."""

    def __init__(self, run_dir: str | Path):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_FILE
        self._fd: Optional[int] = None

    def acquire(self) -> "RunLock":
        import fcntl

        self.run_dir.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(str(self.path), os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                owner = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "?"
                os.close(fd)
                raise CheckpointError(
                    f"{self.run_dir}: another trainer (PID {owner}) is using this run folder; "
                    "wait for it to finish or train under another name"
                ) from None
            except OSError:  # a file system without flock: fall back to the PID in the file
                owner = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
                if owner.isdigit() and int(owner) != os.getpid() and _alive(int(owner)):
                    os.close(fd)
                    raise CheckpointError(
                        f"{self.run_dir}: another trainer (PID {owner}) is using this run folder; "
                        "wait for it to finish or train under another name"
                    ) from None
            try:  # the file we locked is still the one at the path (not unlinked by a finishing owner)
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# What a training run writes into its folder; --overwrite removes exactly these.
RUN_FILES = ("metrics.jsonl", "metrics.jsonl.tmp", "best.json", "config.yaml")


def run_in_folder(run_dir: str | Path) -> Optional[str]:
    """What says ``run_dir`` already holds a run (a checkpoint folder, complete or not, or a
    non-empty training log), or None for a new or empty folder."""
    d = Path(run_dir)
    if not d.is_dir():
        return None
    steps = sorted(p.name for p in d.iterdir() if p.name.startswith((STEP_PREFIX, ".old-" + STEP_PREFIX)))
    if steps:
        return f"checkpoint {steps[-1]}"
    log = d / "metrics.jsonl"
    if log.is_file() and log.stat().st_size > 0:
        return "a training log (metrics.jsonl)"
    return None


def clear_run(run_dir: str | Path) -> None:
    """Remove a run's checkpoints, log, best.json, config copy and TensorBoard events (files the
    user put there stay). Call it only while holding the run's lock."""
    d = Path(run_dir)
    if not d.is_dir():
        return
    for p in d.iterdir():
        if p.name.startswith((STEP_PREFIX, ".tmp-", ".old-")) and p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.name == "tb" and p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.name in RUN_FILES and (p.is_file() or p.is_symlink()):
            p.unlink()
    _fsync(d)


__all__ = [
    "list_checkpoints",
    "find_latest",
    "best_checkpoint",
    "recover_run",
    "RunLock",
    "LOCK_FILE",
    "RUN_FILES",
    "run_in_folder",
    "clear_run",
]
