"""Checkpoints without pickle: safetensors for every tensor, JSON for everything else.

A checkpoint is a folder::

    step-00001200/
        model.safetensors   model weights
        optim.safetensors   optimizer tensors + RNG states (training checkpoints only)
        state.json          format, step, epoch, metrics, model identity, optimizer/scheduler
                            scalars, resolved config
        config.yaml         the resolved run config, human readable

Folders are written under a hidden temporary name and renamed into place, so a run killed at any
moment leaves either a complete checkpoint or none; ``find_latest`` ignores the rest. Files that
are pickles (``torch.save`` zips, ``.pt``/``.pth``/``.ckpt``) are refused by their first bytes and are
never unpickled. Every failure is one :class:`CheckpointError` line naming the file.
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from .errors import CheckpointError

FORMAT = "uncad-checkpoint/1"
MODEL_FILE = "model.safetensors"
OPTIM_FILE = "optim.safetensors"
STATE_FILE = "state.json"
CONFIG_FILE = "config.yaml"
STEP_PREFIX = "step-"
# A safetensors header is JSON; anything far beyond this is garbage, not a header.
_MAX_HEADER_BYTES = 100 * 1024 * 1024
_PICKLE_SUFFIXES = (".pt", ".pth", ".ckpt", ".pkl", ".pickle", ".bin")


# ----------------------------------------------------------------------------------------------
# Safe reading of tensor files
# ----------------------------------------------------------------------------------------------


def _refuse_pickle(path: Path, head: bytes) -> None:
    if head[:4] == b"PK\x03\x04":
        raise CheckpointError(f"{path}: a torch.save/zip pickle archive; refused without unpickling (uncad reads only safetensors)")
    if head[:1] == b"\x80" or path.suffix in _PICKLE_SUFFIXES:
        raise CheckpointError(f"{path}: a pickle file; refused without unpickling (uncad reads only safetensors)")


def read_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    """Load a safetensors file after checking it is one and complete (never unpickles)."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: file not found")
    size = p.stat().st_size
    with p.open("rb") as fh:
        head = fh.read(8)
        _refuse_pickle(p, head)
        if len(head) < 8:
            raise CheckpointError(f"{p}: truncated (expected a safetensors header, file has {size} bytes)")
        (n,) = struct.unpack("<Q", head)
        if n > _MAX_HEADER_BYTES:
            raise CheckpointError(f"{p}: not a safetensors file (header length {n} is not plausible)")
        if size < 8 + n:
            raise CheckpointError(f"{p}: truncated (header says {n} bytes, file has {size})")
        raw = fh.read(n)
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):  # RecursionError: a nesting bomb
        raise CheckpointError(f"{p}: corrupt safetensors header (not JSON)") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{p}: corrupt safetensors header (expected a mapping)")
    ends = []
    for k, v in header.items():
        if k == "__metadata__" or not isinstance(v, dict):
            continue
        off = v.get("data_offsets", [0, 0])
        if not (isinstance(off, list) and len(off) == 2 and all(type(x) is int and x >= 0 for x in off)):
            raise CheckpointError(f"{p}: corrupt safetensors header ({str(k)[:40]}.data_offsets: expected [begin, end] byte offsets, got {str(off)[:40]})")
        ends.append(off[1])
    need = 8 + n + max(ends, default=0)
    if size < need:
        raise CheckpointError(f"{p}: truncated (expected {need} bytes, file has {size})")
    try:
        return load_file(str(p))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{p}: corrupt safetensors data ({str(exc).splitlines()[0]})") from None


def _write_tensors(tensors: dict[str, torch.Tensor], path: Path) -> None:
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(path))
    _fsync(path)


def _fsync(path: Path) -> None:
    fd = os.open(str(path), os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ----------------------------------------------------------------------------------------------
# Optimizer / scheduler / RNG state as tensors + JSON
# ----------------------------------------------------------------------------------------------


def _optimizer_to(opt: torch.optim.Optimizer, prefix: str, tensors: dict) -> dict:
    sd = opt.state_dict()
    meta: dict[str, Any] = {"param_groups": sd["param_groups"], "state": {}}
    for idx, st in sd["state"].items():
        entry = {}
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"{prefix}.{idx}.{k}"] = v
                entry[k] = {"tensor": f"{prefix}.{idx}.{k}"}
            else:
                entry[k] = v
        meta["state"][str(idx)] = entry
    return meta


def _optimizer_from(meta: dict, tensors: dict) -> dict:
    state = {}
    for idx, entry in meta["state"].items():
        state[int(idx)] = {k: (tensors[v["tensor"]] if isinstance(v, dict) and "tensor" in v else v) for k, v in entry.items()}
    return {"state": state, "param_groups": meta["param_groups"]}


def _rng_to(tensors: dict) -> dict:
    tensors["rng.torch"] = torch.get_rng_state()
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    tensors["rng.numpy"] = torch.from_numpy(keys.astype(np.int64))
    version, pystate, pygauss = random.getstate()
    tensors["rng.python"] = torch.tensor(pystate, dtype=torch.int64)
    return {"numpy": [kind, int(pos), int(has_gauss), float(gauss)], "python": [version, pygauss]}


def _rng_from(meta: dict, tensors: dict) -> None:
    torch.set_rng_state(tensors["rng.torch"])
    cuda = [tensors[k] for k in sorted(k for k in tensors if k.startswith("rng.cuda."))]
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda[: torch.cuda.device_count()])
    kind, pos, has_gauss, gauss = meta["numpy"]
    np.random.set_state((kind, tensors["rng.numpy"].numpy().astype(np.uint32), pos, has_gauss, gauss))
    version, pygauss = meta["python"]
    random.setstate((version, tuple(int(x) for x in tensors["rng.python"].tolist()), pygauss))


# ----------------------------------------------------------------------------------------------
# Saving and reading checkpoints
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelIdentity:
    """What model a checkpoint holds: registry ``name``, ``family``, constructor ``overrides``."""

    name: str
    family: str
    overrides: dict


def model_identity(model: torch.nn.Module, name: str, overrides: dict) -> ModelIdentity:
    return ModelIdentity(name=name, family=str(getattr(model, "family", type(model).__name__)), overrides=dict(overrides))


def save_checkpoint(
    folder: str | Path,
    model: torch.nn.Module,
    identity: ModelIdentity,
    *,
    step: int,
    epoch: int,
    metrics: Optional[dict] = None,
    config: Optional[dict] = None,
    optimizer: Optional[torch.optim.Optimizer] = None,
    scheduler: Any = None,
    scaler: Any = None,
    extra: Optional[dict] = None,
) -> Path:
    """Write a checkpoint folder atomically; with ``optimizer`` it can resume training exactly.

    ``config`` is the resolved run config (plain dict), written as JSON and YAML beside the
    weights. Returns the folder.
    """
    import yaml

    final = Path(folder)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / f".tmp-{final.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    state: dict[str, Any] = {
        "format": FORMAT,
        "step": int(step),
        "epoch": int(epoch),
        "metrics": {k: float(v) for k, v in (metrics or {}).items()},
        "model": {"name": identity.name, "family": identity.family, "overrides": identity.overrides},
        "model_config": _plain(getattr(model, "config", None)),
        "config": config or {},
        "extra": extra or {},
    }
    try:
        _write_tensors(model.state_dict(), tmp / MODEL_FILE)
        if optimizer is not None:
            tensors: dict[str, torch.Tensor] = {}
            state["optimizer"] = _optimizer_to(optimizer, "optim", tensors)
            state["scheduler"] = scheduler.state_dict() if scheduler is not None else None
            state["scaler"] = scaler.state_dict() if scaler is not None and scaler.is_enabled() else None
            state["rng"] = _rng_to(tensors)
            _write_tensors(tensors, tmp / OPTIM_FILE)
        (tmp / STATE_FILE).write_text(json.dumps(state, indent=1))
        _fsync(tmp / STATE_FILE)
        if config:
            (tmp / CONFIG_FILE).write_text(yaml.safe_dump(config, sort_keys=False))
    except BaseException:  # a full disk (ENOSPC), an interrupt: leave no half-written folder behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if final.exists():  # re-saving a step after a resume: swap, never leave a half folder
        old = final.parent / f".old-{final.name}-{os.getpid()}"
        final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old)
    else:
        tmp.rename(final)
    _fsync(final.parent)
    return final


def _plain(cfg: Any) -> Any:
    import dataclasses

    if cfg is None:
        return None
    if dataclasses.is_dataclass(cfg):
        return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))
    return json.loads(json.dumps(cfg, default=str))


def resolve(path: str | Path) -> Path:
    """Checkpoint folder for ``path``: a checkpoint folder, its ``model.safetensors``, or a run
    folder (its best checkpoint by the tracked metric, else the latest)."""
    p = Path(path)
    if p.is_file():
        with p.open("rb") as fh:
            _refuse_pickle(p, fh.read(8))
        if p.name == MODEL_FILE:
            return p.parent
        raise CheckpointError(f"{p}: expected a checkpoint folder or its {MODEL_FILE}")
    if not p.exists():
        raise CheckpointError(f"{p}: checkpoint not found")
    if (p / STATE_FILE).exists() or (p / MODEL_FILE).exists():
        return p
    pickles = sorted(x.name for x in p.iterdir() if x.suffix in _PICKLE_SUFFIXES)
    if pickles:
        raise CheckpointError(f"{p / pickles[0]}: a pickle file; refused without unpickling (uncad reads only safetensors)")
    found = best_checkpoint(p) or find_latest(p)
    if found is None:
        raise CheckpointError(f"{p}: no checkpoint ({STATE_FILE} + {MODEL_FILE}) in this folder")
    return found


def read_state(path: str | Path) -> dict:
    """The validated ``state.json`` of a checkpoint folder."""
    folder = resolve(path)
    sp = folder / STATE_FILE
    if not sp.is_file():
        raise CheckpointError(f"{sp}: missing (every checkpoint folder has one)")
    try:
        state = json.loads(sp.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):  # RecursionError: a nesting bomb
        raise CheckpointError(f"{sp}: corrupt or truncated JSON") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{sp}: format: expected {FORMAT!r}, got {state.get('format') if isinstance(state, dict) else type(state).__name__!r}")
    for key in ("step", "model"):
        if key not in state:
            raise CheckpointError(f"{sp}: {key}: missing")
    if type(state["step"]) is not int or state["step"] < 0 or not isinstance(state["model"], dict):
        raise CheckpointError(f"{sp}: step/model: expected a step count >= 0 and a model mapping, got {str(state['step'])[:20]!r}, {type(state['model']).__name__}")
    return state


def load_weights(model: torch.nn.Module, path: str | Path) -> dict:
    """Load weights into ``model`` after checking family, parameter names and shapes.

    Returns the checkpoint state. A checkpoint of another family, another size or with
    missing/unexpected parameters raises one CheckpointError line.
    """
    folder = resolve(path)
    state = read_state(folder)
    fam = getattr(model, "family", None)
    if fam is not None and state["model"].get("family") != fam:
        raise CheckpointError(f"{folder / STATE_FILE}: model.family: expected {fam!r} (the model being loaded), got {state['model'].get('family')!r}")
    weights = read_tensors(folder / MODEL_FILE)
    own = model.state_dict()
    missing = sorted(set(own) - set(weights))
    unexpected = sorted(set(weights) - set(own))
    if missing or unexpected:
        what = f"missing {missing[:3]}" if missing else f"unexpected {unexpected[:3]}"
        raise CheckpointError(f"{folder / MODEL_FILE}: parameters: expected those of {state['model'].get('name')!r} as built, {what}")
    for k, v in own.items():
        if tuple(weights[k].shape) != tuple(v.shape):
            raise CheckpointError(f"{folder / MODEL_FILE}: {k}: expected shape {tuple(v.shape)}, got {tuple(weights[k].shape)} (another model size?)")
    model.load_state_dict(weights)
    return state


def load_training_state(path: str | Path, optimizer, scheduler=None, scaler=None, restore_rng: bool = True) -> dict:
    """Restore optimizer, scheduler, AMP scaler and RNG states from a training checkpoint."""
    folder = resolve(path)
    state = read_state(folder)
    if "optimizer" not in state:
        raise CheckpointError(f"{folder}: an inference-only checkpoint (no {OPTIM_FILE}); cannot resume training from it")
    tensors = read_tensors(folder / OPTIM_FILE)
    # A state.json edited or written by another tool can hold anything where these records
    # belong; whatever does not restore is one CheckpointError line, never a traceback.
    broken = (KeyError, ValueError, RuntimeError, TypeError, AttributeError, IndexError, OverflowError)
    try:
        optimizer.load_state_dict(_optimizer_from(state["optimizer"], tensors))
    except broken as exc:
        raise CheckpointError(f"{folder / OPTIM_FILE}: optimizer state does not fit this model ({(str(exc).splitlines() or [type(exc).__name__])[0][:100]})") from None
    try:
        if scheduler is not None and state.get("scheduler") is not None:
            scheduler.load_state_dict(state["scheduler"])
        if scaler is not None and state.get("scaler") is not None:
            scaler.load_state_dict(state["scaler"])
        if restore_rng:
            _rng_from(state["rng"], tensors)
    except broken as exc:
        raise CheckpointError(f"{folder / STATE_FILE}: scheduler/scaler/rng: expected the records uncad writes ({type(exc).__name__}: {str(exc)[:80]})") from None
    return state


# ----------------------------------------------------------------------------------------------
# A run's checkpoint folders: keep-last / keep-best
# ----------------------------------------------------------------------------------------------


def _complete(folder: Path) -> bool:
    return (folder / STATE_FILE).is_file() and (folder / MODEL_FILE).is_file()


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Complete checkpoint folders of a run, oldest step first (temporary folders ignored)."""
    d = Path(run_dir)
    if not d.is_dir():
        return []
    found = [p for p in d.iterdir() if p.is_dir() and p.name.startswith(STEP_PREFIX) and _complete(p)]
    return sorted(found, key=lambda p: int(p.name[len(STEP_PREFIX):]) if p.name[len(STEP_PREFIX):].isdigit() else -1)


def find_latest(run_dir: str | Path) -> Optional[Path]:
    """The newest complete checkpoint of a run, or None."""
    cks = list_checkpoints(run_dir)
    return cks[-1] if cks else None


def _tracked(run_dir: Path) -> dict:
    p = run_dir / "best.json"
    if p.is_file():
        try:
            info = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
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
        try:
            metrics = json.loads((ck / STATE_FILE).read_text()).get("metrics", {})
            value = metrics.get(metric)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError, AttributeError):  # not a mapping
            continue
        if isinstance(value, (int, float)) and math.isfinite(value):
            scored.append((value if mode == "min" else -value, ck))
    return min(scored, key=lambda x: x[0])[1] if scored else None


class CheckpointManager:
    """Saves ``step-XXXXXXXX`` folders in ``run_dir`` and keeps the last ``keep_last`` plus the
    ``keep_best`` best by ``metric`` (``mode`` "min" or "max"). Only rank 0 should use it."""

    def __init__(self, run_dir: str | Path, keep_last: int, keep_best: int, metric: str, mode: str):
        if mode not in ("min", "max"):
            raise CheckpointError(f"checkpoint.mode: expected 'min' or 'max', got {mode!r}")
        self.run_dir = Path(run_dir)
        self.keep_last, self.keep_best, self.metric, self.mode = keep_last, keep_best, metric, mode
        self.run_dir.mkdir(parents=True, exist_ok=True)
        for stale in self.run_dir.glob(".tmp-*"):  # left by a killed run; never complete
            shutil.rmtree(stale, ignore_errors=True)
        (self.run_dir / "best.json").write_text(json.dumps({"metric": metric, "mode": mode}))

    def save(self, model, identity: ModelIdentity, *, step: int, **kwargs) -> Path:
        folder = save_checkpoint(self.run_dir / f"{STEP_PREFIX}{step:08d}", model, identity, step=step, **kwargs)
        self.prune()
        return folder

    def prune(self) -> None:
        cks = list_checkpoints(self.run_dir)
        keep = set(cks[-self.keep_last:]) if self.keep_last > 0 else set()
        scored = []
        for ck in cks:
            value = json.loads((ck / STATE_FILE).read_text()).get("metrics", {}).get(self.metric)
            if value is not None:
                scored.append((value if self.mode == "min" else -value, ck.name, ck))
        keep |= {ck for _, _, ck in sorted(scored)[: self.keep_best]}
        for ck in cks:
            if ck not in keep:
                shutil.rmtree(ck, ignore_errors=True)


__all__ = [
    "CheckpointManager",
    "ModelIdentity",
    "model_identity",
    "save_checkpoint",
    "load_weights",
    "load_training_state",
    "read_state",
    "read_tensors",
    "resolve",
    "find_latest",
    "best_checkpoint",
    "list_checkpoints",
]
