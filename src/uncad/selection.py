"""Which selection a planner runs: one config section and one flag form for every command.

A planner's *own* selection follows its switches (``ucas`` -> UCAS, ``cas`` -> agent-only CAS,
neither -> the top-scored plan) with its family's thresholds (:meth:`UCASConfig.vad` /
:meth:`UCASConfig.sparsedrive`). A :class:`SelectionConfig` changes that:

    rule      own | top | cas | ucas   (own: as the planner's switches say)
    <field>   any field of :class:`uncad.select.UCASConfig` (``nll_threshold``,
              ``agent_score_min``, ``ignore_agents_behind``, ``added_contact_only``, ...); null
              keeps the planner's value

The family's thresholds are the authors' presets with :data:`PLANNER_DEFAULTS` on top
(``added_contact_only=True``: the stopped-ego fix of docs/ucas.md; VAD's
``boundary_distance=0.5``; SparseDrive's ``agent_score_min=0.5`` and its map terms on the
probability, ``boundary_score_min=0.4`` with ``boundary_distance=0.5``; lane keeping,
``lane_keep=1.0``, for both; the comment above
:data:`PLANNER_DEFAULTS` gives the items that bring the authors' rules back).

The fields are derived from ``UCASConfig``, so a threshold is declared once, in
:mod:`uncad.select`. Values are typed and checked when the section is built: a bad value fails
with one line naming ``selection.<key>``. The rule sets the three ``use_*`` checks; a ``use_*``
key given as well wins over it.

Where a selection comes from, later wins: the checkpoint (its run config's ``selection:``
section; older checkpoints stored ``ignore_agents_behind`` as a model setting and still load),
then ``--selection-config FILE``, then each ``--selection KEY=VALUE`` (``--selection top`` is short
for ``--selection rule=top``). :func:`apply_selection` is the one way every command (``uncad
eval``, ``demo``, ``ablate``, ``closed-loop`` and training's validation) sets it on a planner.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import typing
from typing import Any, Optional, Sequence

from .config import _coerce, apply_overrides, read_yaml
from .errors import ConfigError
from .select import UCASConfig

SELECTION_RULES = ("own", "top", "cas", "ucas")
CHECKS = ("use_uncertainty", "use_boundary", "use_agents")
# Model settings of older checkpoints that are selection settings (read as such, never built into the model).
LEGACY_MODEL_KEYS = ("ignore_agents_behind",)
_UCAS_TYPES = typing.get_type_hints(UCASConfig)
# Where the planners' selection departs from the authors' settings (the UCASConfig presets, on
# which the reference vectors run), per family. Each was chosen on training data (real-train +
# views:real-train; scripts/selection_sweep.py, scripts/ucas_stopped_ego.py; docs/ucas.md):
# - added_contact_only: a candidate is charged only for the agent contact its own motion adds to
#   standing still, so a stopped ego is not vetoed by the neighbours it already has inside the
#   enlarged box (lower CR and DE for every shipped model with a selection);
# - VAD's boundary_distance 0.5 m instead of 1.65 m: with the predicted boundaries (AP 12-16 %)
#   the 1.65 m test flags plans that keep their lane and moves them to worse modes; on the
#   round-4 VAD+UncAD it cost DE +0.12 m for CR -0.07 points against the top plan, 0.5 m costs
#   DE +0.03 m for CR -0.17 points (a crossing still counts at any distance).
# - SparseDrive's agent_score_min 0.5 instead of 0.35 (round 6): over 3 seeds of both
#   SparseDrive models (6 model-seeds, real-train + views:real-train, scripts/selection_sweep.py)
#   the selection's DE cost against the top plan falls from +0.012 to +0.005 m on average while
#   its CR gain stays (-0.155 -> -0.147 points); the share of vetoes that ground-truth agents
#   confirm rises from 0.24-0.28 to 0.29-0.36 and barely grows above 0.5 (0.30-0.38 at 0.7, where
#   a third of the CR gain is lost).
# - SparseDrive's map terms on the probability: boundary_score_min 0.4 on sigmoid(logit) and
#   boundary_distance 0.5 m, VAD's planner rule, instead of a raw logit >= 0.5 and 1.4 m (round
#   13). uncad's two families share one map head, and at the authors' logit threshold no
#   predicted boundary of the shipped SparseDrive+UncAD passed on any training sample, so its
#   UCAS acted as CAS. Over its 3 seeds (real-train + views:real-train, 1,763 samples each,
#   scripts/selection_sweep.py) the selected plans' DACR falls by 0.10 points on average against
#   the authors' rule (-0.20 / -0.17 / +0.08 per seed) for DE +0.006 m and CR +0.004 points; a
#   logit of 0 with 0.5 m gives -0.02 (docs/ucas.md, "SparseDrive's map terms").
# - lane_keep 1.0 m for both families (round 14; uncad.lane_keep, docs/ucas.md "Lane keeping";
#   not in the authors' code): every candidate is moved into the lane of the model's own
#   predicted map before the checks. Chosen on the training logs in closed loop (round 9,
#   real-train --perturb standard: VAD+UncAD 0.735 -> 0.804, SparseDrive 0.743 -> 0.775) and
#   checked open loop there with the round-13 weights and rules: CR -0.04 to -0.09 points in all
#   four planners, DE +0.00 to +0.02 m (docs/results.md, "Round 13 check").
# boundary_footprint stays False (the presets'): open loop on training data it lowers DACR by
# 0.026 points over six model-seeds, but in closed loop on the training logs it raises off-road
# time and at-fault contacts slightly (round 15; docs/ucas.md "Footprint boundary test").
# `--selection added_contact_only=false,boundary_distance=1.65,lane_keep=0` is the authors' VAD rule,
# `--selection added_contact_only=false,agent_score_min=0.35,boundary_score_is_logit=true,boundary_score_min=0.5,`
# `boundary_distance=1.4,lane_keep=0` (one flag) SparseDrive's.
PLANNER_DEFAULTS = {
    "vad": {"added_contact_only": True, "boundary_distance": 0.5, "lane_keep": 1.0},
    "sparsedrive": {
        "added_contact_only": True,
        "lane_keep": 1.0,
        "agent_score_min": 0.5,
        "boundary_score_is_logit": False,
        "boundary_score_min": 0.4,
        "boundary_distance": 0.5,
    },
}


def _post_init(self) -> None:
    if self.rule not in SELECTION_RULES:
        raise ConfigError(f"selection.rule: expected one of {', '.join(SELECTION_RULES)}, got {self.rule!r}")
    for name, tp in _UCAS_TYPES.items():
        value = getattr(self, name)
        if value is None:
            continue
        value = _coerce(value, tp, f"selection.{name}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"selection.{name}: expected a finite number, got {value!r}")
        object.__setattr__(self, name, value)
    try:
        UCASConfig(**self.changes())  # the thresholds' own checks (ranges, clear_all_flagged, ...)
    except ConfigError as exc:
        raise ConfigError(str(exc).replace("UCASConfig.", "selection.", 1)) from None


def _changes(self) -> dict:
    """The UCASConfig fields this section sets (``rule`` aside)."""
    return {k: getattr(self, k) for k in _UCAS_TYPES if getattr(self, k) is not None}


def _merged(self, later: "SelectionConfig") -> "SelectionConfig":
    """This selection with what ``later`` sets on top (its rule unless ``own``, its set fields)."""
    rule = self.rule if later.rule == "own" else later.rule
    return dataclasses.replace(self, rule=rule, **later.changes())


SelectionConfig = dataclasses.make_dataclass(
    "SelectionConfig",
    [("rule", str, dataclasses.field(default="own"))]
    + [(name, Optional[tp], dataclasses.field(default=None)) for name, tp in _UCAS_TYPES.items()],
    frozen=True,
    namespace={
        "__post_init__": _post_init,
        "changes": _changes,
        "merged": _merged,
        "__doc__": "The ``selection`` section: ``rule`` (own | top | cas | ucas) and any UCASConfig field "
        "(None = keep the planner's value). See :mod:`uncad.selection`.",
    },
)
SelectionConfig.__module__ = __name__  # make_dataclass's ``module=`` needs Python 3.12


def own_rule(planner_config: Any) -> str:
    """The rule a planner's switches ask for: ``ucas``, ``cas`` or ``top``."""
    return "ucas" if getattr(planner_config, "ucas", False) else "cas" if getattr(planner_config, "cas", False) else "top"


def resolve_selection(family: str, rule: str, selection: Optional[SelectionConfig] = None) -> UCASConfig:
    """The :class:`UCASConfig` a planner of ``family`` whose own rule is ``rule`` selects with,
    changed by ``selection``: the family's thresholds with :data:`PLANNER_DEFAULTS`, the rule's
    checks, then the set fields."""
    selection = selection or SelectionConfig()
    rule = rule if selection.rule == "own" else selection.rule
    base = UCASConfig.vad() if family == "vad" else UCASConfig.sparsedrive()
    base = dataclasses.replace(base, **PLANNER_DEFAULTS[family])
    if rule == "cas":
        base = UCASConfig.cas(base)
    elif rule == "top":
        base = dataclasses.replace(base, **{k: False for k in CHECKS})
    return dataclasses.replace(base, **selection.changes())


def effective_rule(planner: Any) -> str:
    """The rule ``planner`` runs now (its selection's, or its switches' for ``own``)."""
    sel = getattr(planner, "selection", None) or SelectionConfig()
    return own_rule(getattr(planner, "config", None)) if sel.rule == "own" else sel.rule


def apply_selection(planner: Any, selection: Optional[SelectionConfig]) -> Optional[UCASConfig]:
    """Set ``selection`` on top of ``planner``'s current one (what it sets wins) and return the
    UCASConfig it now selects with. A planner without a configurable selection (the ego-status
    baselines, your own model) accepts only an empty one (returns None). The uncertain-area check
    needs the MUE Laplace scale b: asking for it on a model without MUE fails here, in one line."""
    selection = selection or SelectionConfig()
    if not hasattr(planner, "selection_config") or not hasattr(planner, "selection"):
        if selection != SelectionConfig():
            raise ConfigError(f"selection: {type(planner).__name__} has no configurable selection; expected no selection settings")
        return None
    merged = planner.selection.merged(selection)
    cfg = resolve_selection(planner.family, own_rule(planner.config), merged)
    if cfg.use_uncertainty and not getattr(planner.config, "mue", False):
        key = "rule" if merged.use_uncertainty is None else "use_uncertainty"
        raise ConfigError(
            f"selection.{key}: the uncertain-area check (UCAS) needs the MUE Laplace scale b; "
            f"{getattr(planner, 'name', 'this model')} has mue=False (use rule=cas or rule=top)"
        )
    planner.selection = merged
    return cfg


def selection_record(planner: Any) -> dict:
    """What a report records of a planner's selection: the rule it ran, the settings given
    (beside its family's) and the resolved UCASConfig; ``{}`` for a planner without one."""
    if not hasattr(planner, "selection_config"):
        return {}
    sel = getattr(planner, "selection", None) or SelectionConfig()
    return {"rule": effective_rule(planner), "settings": sel.changes(), "ucas": dataclasses.asdict(planner.selection_config())}


def selection_label(selection: SelectionConfig) -> str:
    """``"selection: top, nll_threshold=3.0"`` (rule, then the settings) for a non-empty selection, else ``""``."""
    parts = ([selection.rule] if selection.rule != "own" else []) + [f"{k}={v}" for k, v in selection.changes().items()]
    return "selection: " + ", ".join(parts) if parts else ""


def checkpoint_selection(state: dict) -> SelectionConfig:
    """The selection a checkpoint was made to run: its run config's ``selection`` section, and
    the selection settings older checkpoints stored among the model overrides (:data:`LEGACY_MODEL_KEYS`)."""
    config = state.get("config") if isinstance(state.get("config"), dict) else {}
    sel = _coerce(config.get("selection") or {}, SelectionConfig, "config.selection")
    overrides = (state.get("model") or {}).get("overrides") if isinstance(state.get("model"), dict) else None
    legacy = {k: overrides[k] for k in LEGACY_MODEL_KEYS if isinstance(overrides, dict) and k in overrides}
    return _coerce(legacy, SelectionConfig, "model.overrides").merged(sel) if legacy else sel


def load_selection(path: str = "", items: Sequence[str] = ()) -> SelectionConfig:
    """``--selection-config FILE`` (its ``selection:`` section, or the whole mapping) then each
    ``--selection KEY=VALUE`` (a bare rule name means ``rule=NAME``); one item may hold several,
    ``KEY=VALUE,KEY=VALUE`` (no selection value contains a comma)."""
    data: dict = {}
    if path:
        raw = read_yaml(path)
        data = raw["selection"] if "selection" in raw else raw
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: selection: expected a mapping, got {type(data).__name__}")
    texts = []
    for t in items:
        if "=" not in t:
            texts.append(f"rule={t}")
            continue
        for piece in t.split(","):
            if "=" not in piece:
                raise ConfigError(f"--selection {t!r}: expected KEY=VALUE items separated by commas, got {piece!r}")
            texts.append(piece)
    for t in texts:
        if "." in t.partition("=")[0]:
            raise ConfigError(f"--selection {t!r}: expected KEY=VALUE with KEY a selection key (rule or a UCASConfig field)")
    try:
        return _coerce(apply_overrides(data, texts), SelectionConfig, "selection")
    except ConfigError as exc:  # name the file when the bad key may come from it
        raise ConfigError(f"{path}: {exc}" if path else str(exc)) from None


def add_selection_arguments(parser: argparse.ArgumentParser) -> None:
    """The flag form every evaluating command shares: ``--selection KEY=VALUE`` and ``--selection-config FILE``."""
    keys = ", ".join(_UCAS_TYPES)
    parser.add_argument(
        "--selection",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="plan selection, repeatable, several KEY=VALUE items may share one flag separated by commas: "
        "rule=own|top|cas|ucas (own = the checkpoint's; `--selection top` is short "
        f"for rule=top; ucas needs a MUE model) or any UCAS threshold ({keys}); docs/ucas.md",
    )
    parser.add_argument(
        "--selection-config",
        default="",
        metavar="FILE",
        help="YAML with a `selection:` section (e.g. a training config) or a mapping of the same keys; " "--selection flags apply on top",
    )


def selection_from_args(args: argparse.Namespace, extra: Sequence[str] = ()) -> SelectionConfig:
    """The :class:`SelectionConfig` of the flags :func:`add_selection_arguments` added, with the
    ``extra`` items on top (``uncad closed-loop --versus-selection``)."""
    return load_selection(getattr(args, "selection_config", ""), [*(getattr(args, "selection", ()) or ()), *extra])


__all__ = [
    "SELECTION_RULES",
    "CHECKS",
    "LEGACY_MODEL_KEYS",
    "PLANNER_DEFAULTS",
    "SelectionConfig",
    "own_rule",
    "resolve_selection",
    "effective_rule",
    "apply_selection",
    "selection_record",
    "selection_label",
    "checkpoint_selection",
    "load_selection",
    "add_selection_arguments",
    "selection_from_args",
]
