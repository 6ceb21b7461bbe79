"""Planning metrics by name, so tables, the CLI and training code ask for them the same way.

Each entry maps a name to a function ``(plans [N, T, 2], PlanningTargets, PlanningMetricConfig)
-> MetricResult`` plus the label its column or row carries in every table (the paper's short
names: "DE (m)", "CR (%)", "DACR (%)"; this is the one label table, the reports'
``PLANNING_METRICS`` and the paired table's ``PAIRED_METRICS`` are read from it). Register new
metrics with :func:`register_metric`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterable

from ..errors import ConfigError
from . import planning as P
from .results import MetricResult


@dataclass(frozen=True)
class MetricSpec:
    """A registered metric: ``fn`` computes it, ``label`` names it in tables (with its unit, as
    printed: "%" for a rate); ``unscorable`` says why a sample may be left out of it
    (``MetricResult.sample_valid`` False)."""

    name: str
    fn: Callable[..., MetricResult]
    label: str
    description: str
    percent: bool  # rates are printed as percentages
    unscorable: str = ""

    @property
    def scale(self) -> float:
        """Stored value -> printed value: rates are stored as fractions and printed in percent."""
        return 100.0 if self.percent else 1.0

    @property
    def column(self) -> tuple[str, float]:
        """``(label, scale)``: a table column's name and the factor its values are printed at."""
        return self.label, self.scale


_REGISTRY: dict[str, MetricSpec] = {}


def register_metric(name: str, label: str, description: str, percent: bool = False, unscorable: str = "") -> Callable:
    """Decorator registering ``fn(plans, targets, cfg) -> MetricResult`` under ``name``."""

    def deco(fn: Callable[..., MetricResult]) -> Callable[..., MetricResult]:
        if name in _REGISTRY:
            raise ConfigError(f"metrics registry: name {name!r} is already registered")
        _REGISTRY[name] = MetricSpec(name, fn, label, description, percent, unscorable)
        return fn

    return deco


def metric_names() -> list[str]:
    """Registered metric names, in registration order."""
    return list(_REGISTRY)


def get_metric(name: str) -> MetricSpec:
    if name not in _REGISTRY:
        raise ConfigError(f"metrics registry: unknown metric {name!r}; expected one of {', '.join(_REGISTRY)}")
    return _REGISTRY[name]


def compute_metrics(
    plans: Any, targets: P.PlanningTargets, names: Iterable[str] | None = None, cfg: P.PlanningMetricConfig = P.PlanningMetricConfig()
) -> dict[str, MetricResult]:
    """Compute the named metrics (all registered ones by default) on the same plans and targets."""
    return {n: get_metric(n).fn(plans, targets, cfg) for n in (metric_names() if names is None else list(names))}


# Labels as every table prints them (README and reports: DE, CR, DACR); the description says
# which variant the short name is (CR = the ST-P3/VAD grid, DACR = the authors' axis-aligned footprint).
register_metric("l2", "DE (m)", "displacement error: Euclidean distance to the GT waypoint (often called L2)")(
    lambda p, t, c: P.l2_error(p, t)
)
register_metric("collision_grid", "CR (%)", "ST-P3/VAD occupancy-grid collision, vehicles + pedestrians", True)(
    lambda p, t, c: P.collision_grid(p, t, c, P.GridVariant.VAD)
)
register_metric("collision_grid_uniad", "CR grid/UniAD (%)", "UniAD's occupancy-grid collision, vehicles only", True)(
    lambda p, t, c: P.collision_grid(p, t, c, P.GridVariant.UNIAD)
)
register_metric("collision_box", "CR box (%)", "SparseDrive oriented-box collision, all annotated boxes", True)(P.collision_box)
NO_DRIVABLE = "the source has no drivable-area polygon for it"
register_metric("dacr", "DACR (%)", "UncAD drivable-area conflict, axis-aligned footprint (the authors')", True, NO_DRIVABLE)(
    lambda p, t, c: P.drivable_conflict(p, t, c, heading_aligned=False)
)
register_metric("dacr_heading", "DACR heading (%)", "drivable-area conflict, footprint rotated with the heading", True, NO_DRIVABLE)(
    lambda p, t, c: P.drivable_conflict(p, t, c, heading_aligned=True)
)
