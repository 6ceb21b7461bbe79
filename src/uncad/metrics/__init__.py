"""Metrics: planning (L2, collision, DACR), map AP, uncertainty calibration, tables.

Planning metrics take plans ``[N, T, 2]`` (ego frame, metres) and :class:`PlanningTargets` and
return masked per-step :class:`MetricResult` values; :func:`aggregate` turns them into table
columns under a named protocol (``stp3`` or ``uniad``). See docs/metrics.md for every formula.
"""

from .planning import (
    GridVariant,
    PlanningMetricConfig,
    PlanningTargets,
    collision_box,
    collision_grid,
    drivable_conflict,
    l2_error,
    sparsedrive_heading,
)
from .registry import compute_metrics, get_metric, metric_names, register_metric
from .results import Aggregate, MetricResult, Protocol, ProtocolConfig, aggregate
from .tables import aggregate_all, format_table

__all__ = [
    "Aggregate",
    "GridVariant",
    "MetricResult",
    "PlanningMetricConfig",
    "PlanningTargets",
    "Protocol",
    "ProtocolConfig",
    "aggregate",
    "aggregate_all",
    "collision_box",
    "collision_grid",
    "compute_metrics",
    "drivable_conflict",
    "format_table",
    "get_metric",
    "l2_error",
    "metric_names",
    "register_metric",
    "sparsedrive_heading",
]
