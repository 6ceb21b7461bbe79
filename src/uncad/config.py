"""Typed configuration: frozen dataclasses are the source of truth, YAML is a thin layer on top.

``load_config(path, TrainConfig, ["optim.lr=3e-4"])`` reads a YAML mapping, applies dotted
``key.sub=value`` overrides (values parsed as YAML scalars/lists), and builds the nested frozen
dataclass. Unknown keys and values of the wrong type raise :class:`ConfigError` with one line
that names the file, the dotted key and what was expected (for unknown keys: the valid ones).
``to_dict``/``dump_yaml`` give back the resolved config that is written next to every run and
checkpoint, and ``from_dict`` reads it again.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Sequence, TypeVar

import yaml

from .errors import ConfigError
from .safe_io import atomic_write

T = TypeVar("T")
# YAML aliases share one object, so a small file can describe billions of values ("billion
# laughs"); anything that walks the config (validation, the copy written next to every run)
# would expand them. A real config has a few hundred values.
MAX_CONFIG_VALUES = 100_000


def _check_expanded_size(data: Any, where: str) -> None:
    """ConfigError when ``data`` holds more than MAX_CONFIG_VALUES values once aliases expand."""
    stack, seen = [data], 0
    while stack:
        v = stack.pop()
        seen += 1
        if seen > MAX_CONFIG_VALUES:
            raise ConfigError(f"{where}: expected at most {MAX_CONFIG_VALUES} values (YAML aliases expanded), got more")
        if isinstance(v, dict):
            stack.extend(v.keys())
            stack.extend(v.values())
        elif isinstance(v, (list, tuple, set)):
            stack.extend(v)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check/convert ``value`` to the annotated type ``tp``; ``where`` names it in errors."""
    origin = typing.get_origin(tp) or (tp if tp in (tuple, list) else None)  # a bare ``tuple`` reads a YAML list too
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{where}: expected {_type_name(tp)}, got {value!r}")
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {value!r}")
        return _build(tp, value, where)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected a list of {len(args)} items, got {list(value)!r}")
            items = [_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        else:
            item_tp = args[0] if args else Any
            items = [_coerce(v, item_tp, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        if not -(2**63) <= value < 2**63:  # seeds, sizes and steps are 64-bit everywhere they go
            raise ConfigError(f"{where}: expected an integer within 64 bits, got one of {len(str(abs(value)))} digits")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"{where}: expected {tp.__name__}, got {value!r}")
    return value


def _build(cls: type, data: dict, where: str) -> Any:
    hints = typing.get_type_hints(cls)
    valid = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(data) - set(valid))
    if unknown:
        key = f"{where}.{unknown[0]}" if where else unknown[0]
        raise ConfigError(f"{key}: unknown key; valid keys of {cls.__name__}: {', '.join(valid)}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}" if where else k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError as exc:  # "PerceptionConfig.preset: ..." is named by its dotted key, "data.perception.preset: ..."
        msg = str(exc)
        if where and msg.startswith(cls.__name__ + "."):
            raise ConfigError(where + msg[len(cls.__name__) :]) from None
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where or cls.__name__}: {exc}") from None


def from_dict(cls: type[T], data: dict, source: str = "") -> T:
    """Build the frozen dataclass ``cls`` from a (nested) mapping; ``source`` prefixes errors."""
    try:
        return _coerce(data, cls, "")
    except ConfigError as exc:
        if source:
            raise ConfigError(f"{source}: {exc}") from None
        raise


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"optim.lr=3e-4"`` -> (["optim", "lr"], 3e-4). Values are YAML (``[1, 2]``, ``true``)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip() or any(not part for part in key.strip().split(".")):
        raise ConfigError(f"override {text!r}: expected key.sub=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    except RecursionError:  # PyYAML composes nested values recursively: a nesting bomb
        raise ConfigError(f"override {key.strip()!r}: value nested too deeply") from None
    _check_expanded_size(value, f"override {key.strip()!r}")
    # YAML reads 1e-3 as a string (it wants a dot); numbers people type must stay numbers.
    if isinstance(value, str):
        try:
            value = float(value) if any(c in value for c in ".eE") else int(value)
        except ValueError:
            pass
    return key.strip().split("."), value


def apply_overrides(data: dict, overrides: Sequence[str]) -> dict:
    """Return a copy of the nested mapping ``data`` with dotted overrides applied."""
    import copy

    out = copy.deepcopy(data)
    for text in overrides:
        path, value = parse_override(text)
        node = out
        for part in path[:-1]:
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                raise ConfigError(f"override {text!r}: {part} is not a section")
            node = child
        node[path[-1]] = value
    return out


def read_yaml(path: str | Path) -> dict:
    """Read a YAML mapping; missing file, bad YAML or a non-mapping top level -> ConfigError."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{p}: not valid YAML{at}") from None
    except RecursionError:  # PyYAML composes nested values recursively: a nesting bomb
        raise ConfigError(f"{p}: not valid YAML (nested too deeply)") from None
    _check_expanded_size(data, str(p))
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def load_config(path: str | Path, cls: type[T], overrides: Sequence[str] = ()) -> T:
    """YAML file + dotted overrides -> frozen dataclass ``cls`` (errors name the file and key)."""
    return from_dict(cls, apply_overrides(read_yaml(path), overrides), source=str(path))


def to_dict(cfg: Any) -> dict:
    """Plain nested dict (tuples as lists) that ``from_dict`` reads back to an equal config."""

    def plain(v):
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    return plain(dataclasses.asdict(cfg))


def dump_yaml(cfg: Any, path: str | Path) -> None:
    """Write the resolved config as YAML (atomically: a reader never sees half a file)."""
    p = Path(path)
    text = yaml.safe_dump(to_dict(cfg), sort_keys=False)
    atomic_write(p, lambda tmp: tmp.write_text(text), p.with_name(p.name + ".tmp"))


def repo_root() -> Path:
    """The folder holding ``configs/`` and ``checkpoints/`` (the source checkout)."""
    return Path(__file__).resolve().parents[2]


__all__ = ["from_dict", "load_config", "apply_overrides", "parse_override", "read_yaml", "to_dict", "dump_yaml", "repo_root"]
