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

This module saves and loads checkpoints (weights, training state, the model a checkpoint names)
and keeps a run's checkpoints (:class:`CheckpointManager`). The safe reading and writing of the
files is :mod:`uncad.checkpoint_io`, a run folder's checkpoints and lock :mod:`uncad.run_folder`;
their public names are importable from here as well.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

# save_checkpoint calls _write_tensors by this module's name (the fault tests replace it here)
from .checkpoint_io import _PICKLE_SUFFIXES, _TORCH_DTYPE, _file_kind, _fsync, _read_json, _refuse_pickle, _tensor_error, _write_tensors
from .checkpoint_io import CONFIG_FILE, MAX_TENSOR_FILE_BYTES, MODEL_FILE, OPTIM_FILE, STATE_FILE, STEP_PREFIX, read_header, read_tensors
from .checkpoint_io import MAX_STATE_BYTES  # noqa: F401 (re-exported: it lived here)
from .config import to_dict
from .errors import CheckpointError, ConfigError
from .model.families import EVAL_ONLY_SWITCHES
from .model.registry import REGISTRY, check_overrides, create_model, model_config
from .run_folder import RunLock, _metric, best_checkpoint, clear_run, find_latest, list_checkpoints, recover_run, run_in_folder
from .run_folder import LOCK_FILE, RUN_FILES  # noqa: F401 (re-exported: they lived here)
from .safe_io import check_regular
from .selection import LEGACY_MODEL_KEYS, SelectionConfig, apply_selection, checkpoint_selection

FORMAT = "uncad-checkpoint/1"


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
    training_tensors: Optional[dict] = None,
) -> Path:
    """Write a checkpoint folder atomically; with ``optimizer`` it can resume training exactly.
    ``training_tensors`` (with ``optimizer``) are written beside the optimizer state, e.g. the
    online weights of a run that saves its weight average (:mod:`uncad.ema`).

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
        # the one model record (checked by model_record); files from before issue 14 also hold
        # an unread "model_config" copy, which readers ignore
        "model": {"name": identity.name, "family": identity.family, "overrides": identity.overrides},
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
            tensors.update(training_tensors or {})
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


def _json_value(v: Any) -> Any:
    """Checked overrides as the plain JSON values state.json holds (dataclasses as mappings)."""
    import dataclasses

    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _json_value(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, dict):
        return {k: _json_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_value(x) for x in v]
    return v


def resolve(path: str | Path) -> Path:
    """Checkpoint folder for ``path``: a checkpoint folder, its ``model.safetensors``, or a run
    folder (its best checkpoint by the tracked metric, else the latest)."""
    p = Path(path)
    if p.is_file():
        check_regular(p, _tensor_error(p), MAX_TENSOR_FILE_BYTES)
        with p.open("rb") as fh:
            _refuse_pickle(p, fh.read(9))
        if p.name == MODEL_FILE:
            return p.parent
        raise CheckpointError(f"{p}: expected a checkpoint folder or its {MODEL_FILE}")
    if not p.exists():
        raise CheckpointError(f"{p}: checkpoint not found")
    if not p.is_dir():  # a FIFO, a device, a socket: never opened
        raise CheckpointError(f"{p}: expected a checkpoint folder or its {MODEL_FILE}, got {_file_kind(p)}")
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
    if not sp.exists():
        raise CheckpointError(f"{sp}: missing (every checkpoint folder has one)")
    state = _read_json(sp)
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(
            f"{sp}: format: expected {FORMAT!r}, got {state.get('format') if isinstance(state, dict) else type(state).__name__!r}"
        )
    for key in ("step", "model"):
        if key not in state:
            raise CheckpointError(f"{sp}: {key}: missing")
    if type(state["step"]) is not int or state["step"] < 0 or not isinstance(state["model"], dict):
        raise CheckpointError(
            f"{sp}: step/model: expected a step count >= 0 and a model mapping, "
            f"got {str(state['step'])[:20]!r}, {type(state['model']).__name__}"
        )
    return state


def _check_against(model: torch.nn.Module, header: dict[str, tuple[str, tuple[int, ...]]], folder: Path, name: Any) -> None:
    """The weight file's names, shapes and dtypes (from its header) are those of ``model``, which
    may live on the meta device: nothing of the file has been read yet."""
    own = model.state_dict()
    missing = sorted(set(own) - set(header))
    unexpected = sorted(set(header) - set(own))
    if missing or unexpected:
        what = f"missing {missing[:3]}" if missing else f"unexpected {unexpected[:3]}"
        raise CheckpointError(f"{folder / MODEL_FILE}: parameters: expected those of {str(name)[:60]!r} as built, {what}")
    for k, v in own.items():
        dtype, shape = header[k]
        if shape != tuple(v.shape):
            raise CheckpointError(f"{folder / MODEL_FILE}: {k}: expected shape {tuple(v.shape)}, got {shape} (another model size?)")
        want = _TORCH_DTYPE.get(v.dtype, str(v.dtype))
        # a float parameter stored in another float precision is still the same weights; a bool
        # or integer file where floats belong is not (an all-bool file scored 3.8e6 m of L2)
        if dtype != want and not (v.dtype.is_floating_point and dtype in ("F16", "BF16", "F32", "F64")):
            raise CheckpointError(f"{folder / MODEL_FILE}: {k}: expected dtype {want}, got {dtype}")


def load_weights(model: torch.nn.Module, path: str | Path) -> dict:
    """Load weights into ``model`` after checking family, parameter names, shapes, dtypes and
    that every floating-point weight is finite.

    Returns the checkpoint state. A checkpoint of another family, another size or with
    missing/unexpected parameters raises one CheckpointError line.
    """
    folder = resolve(path)
    state = read_state(folder)
    fam = getattr(model, "family", None)
    if fam is not None and state["model"].get("family") != fam:
        got = str(state["model"].get("family"))[:40]
        raise CheckpointError(f"{folder / STATE_FILE}: model.family: expected {fam!r} (the model being loaded), got {got!r}")
    _check_against(model, read_header(folder / MODEL_FILE), folder, state["model"].get("name"))
    weights = read_tensors(folder / MODEL_FILE)
    for k, v in weights.items():
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise CheckpointError(f"{folder / MODEL_FILE}: {k}: expected finite weights, got NaN or inf")
    model.load_state_dict(weights)
    return state


def model_record(state: dict, where: str | Path) -> ModelIdentity:
    """The checked ``model`` record of a checkpoint's state: a registered ``name``, a ``family``
    and ``overrides`` typed and bounded by :func:`uncad.model.registry.check_overrides`.

    A checkpoint is data: a name that is not in the registry (``package.module:factory``) is
    refused here, never imported. Raises one CheckpointError line naming ``where``.
    """
    rec = state.get("model")
    if (
        not isinstance(rec, dict)
        or set(rec) - {"name", "family", "overrides"}
        or not isinstance(rec.get("name"), str)
        or not isinstance(rec.get("family"), str)
        or not isinstance(rec.get("overrides", {}), dict)
    ):
        got = sorted(map(str, rec))[:4] if isinstance(rec, dict) else type(rec).__name__
        raise CheckpointError(f"{where}: model: expected a record of a name, a family and an overrides mapping, got {str(got)[:80]}")
    name = rec["name"]
    if name not in REGISTRY:
        custom = " (a checkpoint cannot name code to run; build your own model and use uncad.checkpoint.load_weights)"
        custom = custom if ":" in name else ""
        raise CheckpointError(f"{where}: model.name: expected a registered model (uncad models), got {name[:80]!r}{custom}")
    try:
        overrides = {k: v for k, v in rec.get("overrides", {}).items() if k not in LEGACY_MODEL_KEYS}  # read by checkpoint_selection
        overrides = check_overrides(overrides, "model.overrides")
        family = model_config(name, **overrides).family
    except ConfigError as exc:
        raise CheckpointError(f"{where}: {exc}") from None
    if family != rec["family"]:
        raise CheckpointError(f"{where}: model.family: expected {family!r} (what {name!r} builds), got {rec['family'][:40]!r}")
    return ModelIdentity(name=name, family=family, overrides=overrides)


def load_registered_model(path: str | Path, **overrides) -> tuple[torch.nn.Module, dict]:
    """Build the registered planner a checkpoint names and load its weights.

    Nothing read from the checkpoint chooses code: the name must be a registry name, the stored
    overrides are typed and bounded first, the model is then built on the meta device (no
    memory) and its parameters are compared with the weight file's header; only a checkpoint
    that matches is built for real and loaded (:func:`load_weights`: dtypes, finite values).
    ``overrides`` (from the caller, e.g. ``ucas=True``) change switches that leave the weights'
    shapes alone. The model runs the checkpoint's selection (:func:`uncad.selection.checkpoint_selection`).
    Returns the model in eval mode and the state, whose ``model`` record is the checked one
    (overrides as plain JSON values) and whose ``config.selection`` holds that selection.
    """
    folder = resolve(path)
    state = read_state(folder)
    try:
        selection = checkpoint_selection(state)
    except ConfigError as exc:
        raise CheckpointError(f"{folder / STATE_FILE}: {exc}") from None
    ident = model_record(state, folder / STATE_FILE)
    kwargs = {**ident.overrides, **overrides}
    try:
        with torch.device("meta"):
            skeleton = create_model(ident.name, **kwargs)
    except ConfigError as exc:
        raise CheckpointError(f"{folder / STATE_FILE}: {exc}") from None
    _check_against(skeleton, read_header(folder / MODEL_FILE), folder, ident.name)
    del skeleton
    model = create_model(ident.name, **kwargs)
    load_weights(model, folder)
    model.eval()
    try:
        apply_selection(model, selection)
    except ConfigError as exc:
        raise CheckpointError(f"{folder / STATE_FILE}: {exc}") from None
    config = dict(state.get("config") or {}, selection=to_dict(selection)) if selection != SelectionConfig() else state.get("config")
    state = dict(state, model={"name": ident.name, "family": ident.family, "overrides": _json_value(ident.overrides)}, config=config)
    return model, state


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
        raise CheckpointError(
            f"{folder / OPTIM_FILE}: optimizer state does not fit this model ({(str(exc).splitlines() or [type(exc).__name__])[0][:100]})"
        ) from None
    try:
        if scheduler is not None and state.get("scheduler") is not None:
            scheduler.load_state_dict(state["scheduler"])
        if scaler is not None and state.get("scaler") is not None:
            scaler.load_state_dict(state["scaler"])
        if restore_rng:
            _rng_from(state["rng"], tensors)
    except broken as exc:
        raise CheckpointError(
            f"{folder / STATE_FILE}: scheduler/scaler/rng: expected the records uncad writes ({type(exc).__name__}: {str(exc)[:80]})"
        ) from None
    return state


def read_online_weights(path: str | Path) -> Optional[dict[str, torch.Tensor]]:
    """The online weights a run with a weight average (``optim.ema_decay``) keeps in its training
    state, or None when it holds none (:mod:`uncad.ema`)."""
    from .ema import online_from

    folder = resolve(path)
    if not (folder / OPTIM_FILE).is_file():
        return None
    return online_from(read_tensors(folder / OPTIM_FILE))


# ----------------------------------------------------------------------------------------------
# A run's checkpoint folders: keep-last / keep-best (listing them and the run's lock: uncad.run_folder)
# ----------------------------------------------------------------------------------------------


class CheckpointManager:
    """Saves ``step-XXXXXXXX`` folders in ``run_dir`` and keeps the last ``keep_last`` (>= 1)
    plus the ``keep_best`` (>= 0) best by ``metric`` (``mode`` "min" or "max"). Only rank 0
    should use it, and only while it holds the run's :class:`RunLock`."""

    def __init__(self, run_dir: str | Path, keep_last: int, keep_best: int, metric: str, mode: str):
        if mode not in ("min", "max"):
            raise CheckpointError(f"checkpoint.mode: expected 'min' or 'max', got {mode!r}")
        if isinstance(keep_last, bool) or not isinstance(keep_last, int) or keep_last < 1:
            raise CheckpointError(f"checkpoint.keep_last: expected an integer >= 1 (the last checkpoint is always kept), got {keep_last!r}")
        if isinstance(keep_best, bool) or not isinstance(keep_best, int) or keep_best < 0:
            raise CheckpointError(f"checkpoint.keep_best: expected an integer >= 0, got {keep_best!r}")
        self.run_dir = Path(run_dir)
        self.keep_last, self.keep_best, self.metric, self.mode = keep_last, keep_best, metric, mode
        self.run_dir.mkdir(parents=True, exist_ok=True)
        recover_run(self.run_dir)  # before the .tmp- sweep: a half-done swap's new folder is in there
        for stale in self.run_dir.glob(".tmp-*"):  # left by a killed run; never complete
            shutil.rmtree(stale, ignore_errors=True)
        (self.run_dir / "best.json").write_text(json.dumps({"metric": metric, "mode": mode}))

    def save(self, model, identity: ModelIdentity, *, step: int, **kwargs) -> Path:
        folder = save_checkpoint(self.run_dir / f"{STEP_PREFIX}{step:08d}", model, identity, step=step, **kwargs)
        self.prune()
        return folder

    def prune(self) -> None:
        cks = list_checkpoints(self.run_dir)
        keep = set(cks[-self.keep_last :])
        scored = []
        for ck in cks:
            value = _metric(ck, self.metric)
            if value is not None:
                scored.append((value if self.mode == "min" else -value, ck.name, ck))
        keep |= {ck for _, _, ck in sorted(scored)[: self.keep_best]}
        for ck in cks:
            if ck not in keep:
                shutil.rmtree(ck, ignore_errors=True)


def run_label(state: dict) -> str:
    """The name a checkpoint's rows carry in tables: its registry model name, unless the checkpoint
    changes that model with overrides (``vad_small`` with ``mue: true`` is not ``vad_small``); then
    its run's name (``config.name``) without the ``_seed<N>`` that ``uncad demo --train`` adds
    (``vad_mue``). A checkpoint without a run name keeps the model name."""
    model = state.get("model") or {}
    run = str((state.get("config") or {}).get("name") or "")
    if not model.get("overrides") or not run:
        return str(model.get("name", run))
    return re.sub(r"_seed\d+$", "", run) or run


def rewrite_checkpoint(
    folder: Path,
    model: torch.nn.Module,
    state: dict,
    *,
    dest: str | Path | None = None,
    overrides: Optional[dict] = None,
    extra: Optional[dict] = None,
    config: Optional[dict] = None,
) -> Path:
    """Write a post-hoc change of the checkpoint ``folder`` (loaded as ``model, state``) to
    ``dest`` (default: in place), as every checkpoint is written: the model record's overrides
    updated by ``overrides``, ``extra`` merged into the records already there (an earlier fit's
    record survives a later one), step, epoch and metrics kept, and the run config kept unless
    ``config`` replaces it. What ``uncad calibrate``, ``uncad refit-motion`` and
    :func:`set_eval_switch` share."""
    ident = ModelIdentity(
        name=state["model"]["name"], family=state["model"]["family"], overrides={**state["model"]["overrides"], **(overrides or {})}
    )
    return save_checkpoint(
        Path(dest) if dest else folder,
        model,
        ident,
        step=state["step"],
        epoch=state["epoch"],
        metrics=state.get("metrics", {}),
        config=state.get("config") if config is None else config,
        extra={**(state.get("extra") or {}), **(extra or {})},
    )


def check_eval_switch(key: str, value: bool | str | float) -> None:
    """ConfigError unless ``key`` is an eval-only planner switch
    (:data:`uncad.model.families.EVAL_ONLY_SWITCHES`) and ``value`` one it takes, of that exact type."""
    allowed = EVAL_ONLY_SWITCHES.get(key, ())
    if not any(type(value) is type(v) and value == v for v in allowed):
        if not allowed:
            raise ConfigError(f"{key}={value!r}: expected an eval-only switch ({', '.join(EVAL_ONLY_SWITCHES)})")
        raise ConfigError(f"{key}={value!r}: expected one of {', '.join(str(v).lower() for v in allowed)}")


def set_eval_switches(path: str | Path, switches: dict) -> Path:
    """Set eval-only planner switches (:data:`uncad.model.families.EVAL_ONLY_SWITCHES`) in a
    checkpoint, weights untouched: its model record and its run config's ``model.overrides`` get
    every ``key: value`` (so it still matches a config file that lists them), and the folder is
    rewritten once, as every checkpoint is. Each value must be one its switch takes
    (:func:`check_eval_switch`: true/false, one of ``agent_score_fusion``'s rules, or one of
    ``map_snap_radius``'s radii), of that exact type; all are checked, and the switches applied
    together (so their order does not matter), before anything is written. Any other key or
    value is a ConfigError."""
    if not isinstance(switches, dict) or not switches:
        raise ConfigError(f"set_eval_switches: expected a non-empty mapping of switches, got {switches!r}")
    for key, value in switches.items():
        check_eval_switch(key, value)
    folder = resolve(path)
    model, state = load_registered_model(folder, **switches)
    config = json.loads(json.dumps(state.get("config") or {}))
    if config.get("model") is not None:
        config["model"]["overrides"] = {**(config["model"].get("overrides") or {}), **switches}
    return rewrite_checkpoint(folder, model, state, overrides=dict(switches), config=config)


def set_eval_switch(path: str | Path, key: str, value: bool | str) -> Path:
    """:func:`set_eval_switches` with one switch."""
    return set_eval_switches(path, {key: value})


__all__ = [
    "run_label",
    "CheckpointManager",
    "RunLock",
    "recover_run",
    "run_in_folder",
    "clear_run",
    "ModelIdentity",
    "model_identity",
    "save_checkpoint",
    "load_weights",
    "load_registered_model",
    "set_eval_switch",
    "set_eval_switches",
    "check_eval_switch",
    "rewrite_checkpoint",
    "model_record",
    "read_header",
    "load_training_state",
    "read_online_weights",
    "read_state",
    "read_tensors",
    "resolve",
    "find_latest",
    "best_checkpoint",
    "list_checkpoints",
]
