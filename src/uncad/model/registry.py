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
SIZES["cam_toy"] = dict(SIZES["tiny"], encoder="camera", camera=CameraEncoderConfig(
    backbone="resnet18", stages=2, image_size=(32, 64), depth_min=1.0, depth_max=41.0, depth_step=4.0, context_dim=16,
    bev_cell=1.0, bev_stride=4))
# The paper's setting (VAD / SparseDrive use ResNet-50 on the six nuScenes cameras): stride-16
# features of 256 x 704 images, 59 depth bins of 1 m, a 0.5 m splat grid -> 60 x 30 = 1800 tokens.
SIZES["cam_paper"] = dict(SIZES["paper"], encoder="camera", camera=CameraEncoderConfig(
    backbone="resnet50", stages=3, image_size=(256, 704), depth_min=1.0, depth_max=60.0, depth_step=1.0, context_dim=64,
    bev_cell=0.5, bev_stride=2))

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
    return PlannerConfig(**{**REGISTRY[name], **overrides})


def create_model(name: str, **overrides) -> Planner:
    """Build the registered planner ``name`` (see the module docstring) with config ``overrides``."""
    return Planner(model_config(name, **overrides), name=name)


def variant_of(config: PlannerConfig, variant: str) -> PlannerConfig:
    """The same-size config of the family's ``base`` or ``uncad`` variant (for overhead figures)."""
    return dataclasses.replace(config, **VARIANTS[config.family][variant])


__all__ = ["SIZES", "VARIANTS", "REGISTRY", "list_models", "model_config", "create_model", "variant_of"]
