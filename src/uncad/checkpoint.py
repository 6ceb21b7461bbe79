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
import re
import shutil
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from .errors import CheckpointError, ConfigError
from .model.registry import REGISTRY, check_overrides, create_model, model_config
from .safe_io import check_regular, read_text
from .config import to_dict
from .selection import LEGACY_MODEL_KEYS, SelectionConfig, apply_selection, checkpoint_selection

FORMAT = "uncad-checkpoint/1"
MODEL_FILE = "model.safetensors"
OPTIM_FILE = "optim.safetensors"
STATE_FILE = "state.json"
CONFIG_FILE = "config.yaml"
STEP_PREFIX = "step-"
# A safetensors header is JSON; anything far beyond this is garbage, not a header.
_MAX_HEADER_BYTES = 100 * 1024 * 1024
_PICKLE_SUFFIXES = (".pt", ".pth", ".ckpt", ".pkl", ".pickle", ".bin")
# state.json holds scalars and the run config; a few MB at most in any real run.
MAX_STATE_BYTES = 32 * 1024 * 1024
MAX_TENSOR_FILE_BYTES = 64 * 1024**3
_DTYPE_BYTES = {
    "BOOL": 1,
    "U8": 1,
    "I8": 1,
    "F8_E5M2": 1,
    "F8_E4M3": 1,
    "I16": 2,
    "U16": 2,
    "F16": 2,
    "BF16": 2,
    "I32": 4,
    "U32": 4,
    "F32": 4,
    "I64": 8,
    "U64": 8,
    "F64": 8,
}
_TORCH_DTYPE = {
    torch.bool: "BOOL",
    torch.uint8: "U8",
    torch.int8: "I8",
    torch.int16: "I16",
    torch.float16: "F16",
    torch.bfloat16: "BF16",
    torch.int32: "I32",
    torch.float32: "F32",
    torch.int64: "I64",
    torch.float64: "F64",
}


# ----------------------------------------------------------------------------------------------
# Safe reading of tensor files
# ----------------------------------------------------------------------------------------------


def _refuse_pickle(path: Path, head: bytes) -> None:
    if head[:4] == b"PK\x03\x04":
        raise CheckpointError(f"{path}: a torch.save/zip pickle archive; refused without unpickling (uncad reads only safetensors)")
    # A pickle starts with PROTO (0x80); so does a safetensors file whose header length has 0x80
    # as its low byte, but there the ninth byte opens the JSON header ('{', not a pickle opcode).
    if (head[:1] == b"\x80" and head[8:9] != b"{") or path.suffix in _PICKLE_SUFFIXES:
        raise CheckpointError(f"{path}: a pickle file; refused without unpickling (uncad reads only safetensors)")


def _tensor_error(p: Path):
    return lambda expected, got: CheckpointError(f"{p}: expected {expected}, got {got}")


def read_header(path: str | Path) -> dict[str, tuple[str, tuple[int, ...]]]:
    """``{name: (dtype, shape)}`` of a safetensors file from its header alone, after checking the
    file is a regular, complete safetensors file (no pickle, no tensor data read)."""
    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"{p}: file not found")
    size = check_regular(p, _tensor_error(p), MAX_TENSOR_FILE_BYTES)
    with p.open("rb") as fh:
        head = fh.read(9)
        _refuse_pickle(p, head)
        if len(head) < 8:
            raise CheckpointError(f"{p}: truncated (expected a safetensors header, file has {size} bytes)")
        (n,) = struct.unpack("<Q", head[:8])
        if n > _MAX_HEADER_BYTES:
            raise CheckpointError(f"{p}: not a safetensors file (header length {n} is not plausible)")
        if size < 8 + n:
            raise CheckpointError(f"{p}: truncated (header says {n} bytes, file has {size})")
        fh.seek(8)
        raw = fh.read(n)
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError):  # RecursionError: a nesting bomb
        raise CheckpointError(f"{p}: corrupt safetensors header (not JSON)") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{p}: corrupt safetensors header (expected a mapping)")
    ends, out = [], {}
    for k, v in header.items():
        if k == "__metadata__" or not isinstance(v, dict):
            continue
        off = v.get("data_offsets", [0, 0])
        if not (isinstance(off, list) and len(off) == 2 and all(type(x) is int and x >= 0 for x in off)):
            raise CheckpointError(
                f"{p}: corrupt safetensors header ({str(k)[:40]}.data_offsets: expected [begin, end] byte offsets, got {str(off)[:40]})"
            )
        shape, dtype = v.get("shape"), v.get("dtype")
        if (
            not (isinstance(shape, list) and len(shape) <= 16 and all(type(x) is int and 0 <= x < 2**48 for x in shape))
            or not isinstance(dtype, str)
            or dtype not in _DTYPE_BYTES
        ):
            raise CheckpointError(
                f"{p}: corrupt safetensors header ({str(k)[:40]}: expected a known dtype and a shape, "
                f"got {str(dtype)[:12]} {str(shape)[:40]})"
            )
        if off[1] - off[0] != math.prod(shape) * _DTYPE_BYTES[dtype]:
            raise CheckpointError(f"{p}: corrupt safetensors header ({str(k)[:40]}: {dtype} {shape} does not fill data_offsets {off})")
        ends.append(off[1])
        out[k] = (dtype, tuple(shape))
    need = 8 + n + max(ends, default=0)
    if size < need:
        raise CheckpointError(f"{p}: truncated (expected {need} bytes, file has {size})")
    return out


def read_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    """Load a safetensors file after checking it is one and complete (never unpickles)."""
    p = Path(path)
    read_header(p)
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


def _plain(cfg: Any) -> Any:
    import dataclasses

    if cfg is None:
        return None
    if dataclasses.is_dataclass(cfg):
        return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))
    return json.loads(json.dumps(cfg, default=str))


def _file_kind(p: Path) -> str:
    import stat

    mode = p.stat().st_mode
    kinds = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))
    for test, name in kinds:
        if test(mode):
            return name
    return "not a regular file"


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


def _read_json(sp: Path) -> Any:
    """A checkpoint's JSON file: regular, at most MAX_STATE_BYTES, no nesting bomb, and numbers
    uncad writes (an integer beyond int64 or ``1e999`` is refused, not turned into inf)."""
    text = read_text(sp, lambda expected, got: CheckpointError(f"{sp}: expected {expected}, got {got}"), MAX_STATE_BYTES)

    def finite(x: str) -> float:
        v = float(x)
        if not math.isfinite(v):
            raise ValueError(f"number out of range: {x[:20]}")
        return v

    def small_int(x: str) -> int:
        if len(x.lstrip("-")) > 19:  # beyond int64 (and float64 exactness): not a value uncad writes
            raise ValueError(f"integer out of range: {x[:20]}...")
        return int(x)

    try:
        return json.loads(text, parse_float=finite, parse_int=small_int)  # NaN/Infinity literals: metrics uncad wrote
    except (json.JSONDecodeError, ValueError, RecursionError) as exc:  # RecursionError: a nesting bomb
        why = f" ({str(exc)[:60]})" if not isinstance(exc, (json.JSONDecodeError, RecursionError)) else ""
        raise CheckpointError(f"{sp}: corrupt or truncated JSON{why}") from None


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
            f"{sp}: step/model: expected a step count >= 0 and a model mapping, got {str(state['step'])[:20]!r}, {type(state['model']).__name__}"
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
    "model_record",
    "read_header",
    "load_training_state",
    "read_state",
    "read_tensors",
    "resolve",
    "find_latest",
    "best_checkpoint",
    "list_checkpoints",
]
