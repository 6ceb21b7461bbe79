"""Registered planners: ``create_model(name, **overrides) -> Planner``.

Names are ``{family}_{variant}_{size}``:

family   ``vad`` | ``sparsedrive``
variant  ``base`` (the family's baseline: ID-1 of Table 3 for VAD) | ``uncad`` (MUE + UGPnP + UCAS,
         ID-5); the bare ``{family}_{size}`` is the baseline too, meant for ablation overrides such
         as ``create_model("vad_small", mue=True, ugpnp=True, cas=True)`` (ID-4)
size     ``tiny`` (tests) | ``small`` (CPU demo; the default when omitted) | ``paper`` (full size);
         ``cam_toy`` (camera tests, CPU) | ``cam_paper`` (the paper's camera setting: ResNet-50,
         six 256 x 704 images, lift-splat BEV) take multi-view images instead of the raster
         (``InputBatch.cameras``; README "nuScenes with cameras")

Overrides are :class:`~uncad.model.families.PlannerConfig` fields; unknown ones raise ConfigError.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import typing
from typing import Any, Optional

import torch

from ..config import _coerce
from ..errors import ConfigError
from .camera import CameraEncoderConfig
from .families import FAMILIES, Planner, PlannerConfig

SIZES = {
    # Fast enough for unit tests: every branch present, few queries.
    "tiny": dict(dim=32, layers=1, heads=2, ffn=64, map_queries=8, agent_queries=6, unc_hidden=16),
    # DESIGN.md §10 CPU budget: D=64, 2 layers, 2 heads, FFN 128, 50 map x 20 points, 30 agents.
    "small": dict(dim=64, layers=2, heads=2, ffn=128, map_queries=50, agent_queries=30, unc_hidden=32),
    # Paper-sized heads: D=256, 6 layers, 8 heads; 100 map queries, 300 agent queries as VAD.
    "paper": dict(dim=256, layers=6, heads=8, ffn=512, map_queries=100, agent_queries=300, unc_hidden=64),
}
# Camera input: the same heads behind a lift-splat encoder. The toy one trains a batch-6 step in
# ~0.5 s on one CPU thread (ResNet-18 stem + 2 stages, 64 x 32 images, 1 m cells -> 15 x 8 tokens).
SIZES["cam_toy"] = dict(
    SIZES["tiny"],
    encoder="camera",
    camera=CameraEncoderConfig(
        backbone="resnet18",
        stages=2,
        image_size=(32, 64),
        depth_min=1.0,
        depth_max=41.0,
        depth_step=4.0,
        context_dim=16,
        bev_cell=1.0,
        bev_stride=4,
    ),
)
# The paper's setting (VAD / SparseDrive use ResNet-50 on the six nuScenes cameras): stride-16
# features of 256 x 704 images, 59 depth bins of 1 m, a 0.5 m splat grid -> 60 x 30 = 1800 tokens.
SIZES["cam_paper"] = dict(
    SIZES["paper"],
    encoder="camera",
    camera=CameraEncoderConfig(
        backbone="resnet50",
        stages=3,
        image_size=(256, 704),
        depth_min=1.0,
        depth_max=60.0,
        depth_step=1.0,
        context_dim=64,
        bev_cell=0.5,
        bev_stride=2,
    ),
)

VARIANTS = {
    "vad": {
        "base": dict(mue=False, ugpnp=False, cas=False, ucas=False),
        "uncad": dict(mue=True, ugpnp=True, cas=False, ucas=True),
    },
    "sparsedrive": {
        "base": dict(mue=False, ugpnp=False, cas=True, ucas=False),
        "uncad": dict(mue=True, ugpnp=True, cas=False, ucas=True),
    },
}


def _registry() -> dict[str, dict]:
    names = {}
    for fam in FAMILIES:
        for size, dims in SIZES.items():
            names[f"{fam}_{size}"] = dict(family=fam, **dims, **VARIANTS[fam]["base"])
            for variant, switches in VARIANTS[fam].items():
                names[f"{fam}_{variant}_{size}"] = dict(family=fam, **dims, **switches)
                if size == "small":
                    names[f"{fam}_{variant}"] = names[f"{fam}_{variant}_{size}"]
    return names


REGISTRY = _registry()


def list_models() -> list[str]:
    """Registered names, sorted."""
    return sorted(REGISTRY)


def model_config(name: str, **overrides) -> PlannerConfig:
    """The resolved :class:`PlannerConfig` of ``name`` with ``overrides`` applied."""
    if name not in REGISTRY:
        raise ConfigError(f"create_model.name: expected one of {', '.join(list_models())}, got {name!r}")
    valid = {f.name for f in dataclasses.fields(PlannerConfig)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ConfigError(f"create_model.{unknown[0]}: unknown PlannerConfig field; expected one of {', '.join(sorted(valid))}")
    hints = typing.get_type_hints(PlannerConfig)
    # typed like a config file: mappings become the nested dataclasses, lists tuples
    typed = {k: _coerce(v, hints[k], f"create_model.{k}") for k, v in overrides.items()}
    return PlannerConfig(**{**REGISTRY[name], **typed})


# The camera encoder's default input size ``(H, W)`` (the paper's 256 x 704): what a model without a
# camera setting of its own gets (the same as :data:`uncad.data.sources.DEFAULT_IMAGE_SIZE`).
DEFAULT_IMAGE_SIZE = tuple(CameraEncoderConfig().image_size)


def image_size_of(model_name: str, overrides: Optional[dict] = None) -> tuple[int, int]:
    """The camera input size ``(H, W)`` pixels of a registered model (its ``camera.image_size``);
    :data:`DEFAULT_IMAGE_SIZE` for a model without a camera setting, a user factory or no name."""
    if not model_name or ":" in model_name:  # package.module:factory — its config is not known before it is built
        return DEFAULT_IMAGE_SIZE
    camera = getattr(model_config(model_name, **dict(overrides or {})), "camera", None)
    return tuple(camera.image_size) if camera is not None else DEFAULT_IMAGE_SIZE


# ----------------------------------------------------------------------------------------------
# Overrides read from a file (a checkpoint's state.json): checked before anything is built
# ----------------------------------------------------------------------------------------------

# A number read from a file may be at most this many times the largest magnitude its field takes
# in the registry (or its default), and a positive one at least that many times smaller than the
# smallest: sizes up to 4x the paper's heads, steps no finer than 1/4 of the finest registered.
MAX_SIZE_FACTOR = 4
# Magnitudes these small are not a reference for a bound (a switch at 0 or 1 may still be 4x16).
_MIN_REF_INT, _MIN_REF_FLOAT = 16, 32.0
MAX_TEXT = 200


def _numbers(value: Any, prefix: str, out: dict[str, list[float]]) -> None:
    """Every number (not bool) of ``value``, by dotted path (tuple items as ``path[i]``)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            _numbers(getattr(value, f.name), f"{prefix}.{f.name}" if prefix else f.name, out)
    elif isinstance(value, (tuple, list)):
        for i, v in enumerate(value):
            _numbers(v, f"{prefix}[{i}]", out)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        out.setdefault(prefix, []).append(float(value))


def _nested_defaults(tp: Any) -> list:
    """Default instances of the dataclasses a field type names (``Optional[X]`` included)."""
    found = []
    for t in (tp, *typing.get_args(tp)):
        if dataclasses.is_dataclass(t):
            try:
                found.append(t())
            except (TypeError, ConfigError):  # a dataclass without defaults is no reference
                pass
    return found


def _reference_numbers() -> dict[str, list[float]]:
    """Numbers each PlannerConfig path takes in the defaults and every registered model; derived
    from the dataclasses, so fields other engineers add are bounded without a table to edit."""
    ref: dict[str, list[float]] = {}
    _numbers(PlannerConfig(), "", ref)
    for name, f in typing.get_type_hints(PlannerConfig).items():
        for default in _nested_defaults(f):
            _numbers(default, name, ref)
    for entry in REGISTRY.values():
        for k, v in entry.items():
            _numbers(v, k, ref)
    return ref


def _bounds(path: str, ref: dict[str, list[float]], is_int: bool) -> tuple[float, float]:
    vals = ref.get(path, [])
    big = max([abs(v) for v in vals] + [_MIN_REF_INT if is_int else _MIN_REF_FLOAT]) * MAX_SIZE_FACTOR
    low = -big if not vals or min(vals) < 0 else 0.0
    if vals and min(vals) > 0 and not is_int:  # steps, cells, depths: not arbitrarily fine
        low = min(vals) / MAX_SIZE_FACTOR
    return low, big


def _check_numbers(value: Any, where: str, path: str, ref: dict[str, list[float]]) -> None:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            _check_numbers(getattr(value, f.name), f"{where}.{f.name}", f"{path}.{f.name}", ref)
    elif isinstance(value, (tuple, list)):
        for i, v in enumerate(value):
            _check_numbers(v, f"{where}[{i}]", f"{path}[{i}]", ref)
    elif isinstance(value, str):
        if len(value) > MAX_TEXT:
            raise ConfigError(f"{where}: expected a text of at most {MAX_TEXT} characters, got {len(value)}")
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        low, high = _bounds(path, ref, isinstance(value, int))
        if not (low <= value <= high) and not (value == 0 and low > 0):
            raise ConfigError(f"{where}: expected a value in [{low:g}, {high:g}] ({MAX_SIZE_FACTOR}x the registered range), got {value!r}")


def check_overrides(overrides: Any, where: str = "model.overrides") -> dict:
    """PlannerConfig overrides read from a file, typed and bounded before any model is built.

    Keys must be PlannerConfig fields; values are coerced to the annotated types (nested
    dataclasses from mappings); every number must be finite and within ``MAX_SIZE_FACTOR`` of
    the range the registry uses for that field (a ``dim`` of 65 536 would allocate 38 GB; a
    ``depth_step`` of 1e-9 billions of depth bins); texts are short. Fields ending in ``_path``
    (files read while building, e.g. ``camera.weights_path``) are dropped: the weights come from
    the checkpoint, and a file must not name other files to open. Raises ConfigError.
    """
    if not isinstance(overrides, dict):
        raise ConfigError(f"{where}: expected a mapping of PlannerConfig fields, got {type(overrides).__name__}")
    hints = typing.get_type_hints(PlannerConfig)
    ref = _reference_numbers()
    out = {}
    for k, v in overrides.items():
        if not isinstance(k, str) or k not in hints:
            raise ConfigError(f"{where}.{str(k)[:40]}: unknown PlannerConfig field; expected one of {', '.join(sorted(hints))}")
        value = _coerce(v, hints[k], f"{where}.{k}")
        value = _drop_paths(value)
        _check_numbers(value, f"{where}.{k}", k, ref)
        out[k] = value
    return out


def _drop_paths(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        changes = {f.name: None for f in dataclasses.fields(value) if f.name.endswith("_path") and getattr(value, f.name) is not None}
        changes.update(
            {
                f.name: _drop_paths(getattr(value, f.name))
                for f in dataclasses.fields(value)
                if dataclasses.is_dataclass(getattr(value, f.name)) and f.name not in changes
            }
        )
        return dataclasses.replace(value, **changes) if changes else value
    return value


def create_model(name: str, **overrides) -> Planner:
    """Build the registered planner ``name`` (see the module docstring) with config ``overrides``."""
    return Planner(model_config(name, **overrides), name=name)


def build_model(name: str, overrides: Optional[dict] = None, *, allow_custom: bool = False) -> torch.nn.Module:
    """A registered model by name, or, with ``allow_custom`` (the user's own config or command
    line, never a checkpoint), ``package.module:factory`` called with ``overrides``."""
    overrides = dict(overrides or {})
    if ":" in name:
        if not allow_custom:
            raise ConfigError(
                f"model.name: {name!r} names code to import; set model.allow_custom: true "
                "(uncad train --allow-custom-model) to run your own factory, or use a registered model"
            )
        mod, _, fn = name.partition(":")
        try:
            factory = getattr(importlib.import_module(mod), fn)
        except (ImportError, AttributeError):
            raise ConfigError(f"model.name: cannot import factory {name!r}") from None
        return factory(**overrides)
    return create_model(name, **overrides)


def variant_of(config: PlannerConfig, variant: str) -> PlannerConfig:
    """The same-size config of the family's ``base`` or ``uncad`` variant (for overhead figures)."""
    return dataclasses.replace(config, **VARIANTS[config.family][variant])


__all__ = [
    "SIZES",
    "VARIANTS",
    "REGISTRY",
    "MAX_SIZE_FACTOR",
    "list_models",
    "model_config",
    "check_overrides",
    "create_model",
    "build_model",
    "variant_of",
    "image_size_of",
    "DEFAULT_IMAGE_SIZE",
]
