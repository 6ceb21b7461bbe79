"""The paper's planning tables, shared by every report (``uncad eval``, ``uncad demo``, the oracle):
which registered metrics a report holds, their column names and scale, the protocol notes, the
subsets (all / turning / straight), the per-protocol tables and the cell formatting."""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import numpy as np

from ..scene import Command
from .planning import PlanningMetricConfig, PlanningTargets
from .registry import compute_metrics
from .results import MetricResult, Protocol, aggregate

# Registered planning metrics (uncad.metrics.registry) a report holds, with the paper's short
# column names and display scale.
PLANNING_METRICS = {
    "l2": ("DE (m)", 1.0),
    "collision_grid": ("CR (%)", 100.0),
    "collision_box": ("CR box (%)", 100.0),
    "dacr": ("DACR (%)", 100.0),
    "dacr_heading": ("DACR heading (%)", 100.0),
}
TABLE_METRICS = ("l2", "collision_grid", "dacr")  # the paper's Table 1 columns
SUBSETS = ("all", "turning", "straight")


def fmt_scaled(v: Optional[float], scale: float) -> str:
    """``v * scale`` with two decimals; "–" for a missing value."""
    return "–" if v is None else f"{v * scale:.2f}"


PROTOCOL_NOTES = {
    "stp3": "protocol stp3 (ST-P3/VAD/SparseDrive/UncAD): column k s = mean over steps 1..2k, "
            "samples without a complete 6-step future skipped",
    "uniad": "protocol uniad: value at exactly step 2k, masked steps count 0, every sample in the denominator",
}


def fmt_fraction(v: Optional[float], spread: Optional[float] = None) -> str:
    """A fraction (0-1) with three decimals and its ``± spread``; "–" for a missing value."""
    return "–" if v is None else f"{v:.3f}" + (f" ± {spread:.3f}" if spread is not None else "")


DETECTION_COLUMNS = (("recall_2m", "recall@2m visible"), ("recall_2m_all", "recall@2m all"), ("precision_2m", "precision@2m"),
                     ("mean_ap", "mAP (0.5/1/2/4 m)"))


def perception_table(rows: dict[str, dict]) -> str:
    """Markdown: one row per named report with its detection metrics (fractions, 0-1) and map
    mAP; "–" plus the reason for a row without them (the ego-status baselines)."""
    head = "| Method | " + " | ".join(label for _, label in DETECTION_COLUMNS)
    head += " | score threshold | GT agents (visible) | map mAP | boundary AP | divider AP | note |"
    lines = [head, "|---|" + "---:|" * (len(DETECTION_COLUMNS) + 5) + "---|"]
    for label, rep in rows.items():
        det, ap = rep.get("detection"), rep.get("map_ap")
        why = rep.get("not_scored", {})
        cells = [fmt_fraction(det.get(k), det.get("spread", {}).get(k)) if det else "–" for k, _ in DETECTION_COLUMNS]
        thr = f"{'≥' if det['score_inclusive'] else '>'} {det['score_threshold']:g}" if det else "–"
        counts = f"{det['num_gt']} ({'–' if det['num_gt_visible'] is None else det['num_gt_visible']})" if det else "–"
        note = "; ".join(f"{k}: {v}" for k, v in why.items())
        map_ap_cell = fmt_fraction(ap["mean_ap"], ap.get("spread", {}).get("mean_ap")) if ap else "–"
        cls_cells = [fmt_fraction(ap["ap_class"].get(c)) if ap and "ap_class" in ap else "–" for c in ("boundary", "divider")]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {thr} | {counts} | {map_ap_cell} | "
                     + " | ".join(cls_cells) + f" | {note} |")
    lines += ["", "Fractions (0-1). Detection: centre distance, greedy by score; recall/precision count the predictions above the "
              "selection's agent score threshold; recall visible = GT agents with a pixel in the raster's current occupancy channel; "
              "mAP: nuScenes-style centre-distance AP over 0.5/1/2/4 m, mean over classes with GT (docs/metrics.md)."]
    return "\n".join(lines)


def subset_result(res: MetricResult, keep: np.ndarray) -> MetricResult:
    """``res`` restricted to the samples where ``keep`` is true."""
    return dataclasses.replace(
        res, value=res.value[keep], valid=res.valid[keep], sample_valid=res.sample_valid[keep], complete=res.complete[keep],
        extra={k: v[keep] for k, v in res.extra.items() if isinstance(v, np.ndarray) and len(v) == len(keep)},
    )


def planning_results(traj: np.ndarray, targets: PlanningTargets,
                     cfg: PlanningMetricConfig = PlanningMetricConfig()) -> dict[str, MetricResult]:
    """Per-sample, per-step planning metrics of trajectories ``[N, T, 2]`` (PLANNING_METRICS)."""
    return compute_metrics(traj, targets, tuple(PLANNING_METRICS), cfg)


def planning_tables(results: dict[str, MetricResult], command: np.ndarray, protocols: Sequence[str]) -> dict:
    """``{protocol: {subset: {metric: Aggregate.to_dict()}}}`` for subsets all/turning/straight."""
    turning = np.isin(command, [int(Command.LEFT), int(Command.RIGHT)])
    masks = {"all": np.ones_like(turning), "turning": turning, "straight": ~turning}
    return {
        p: {s: {k: aggregate(subset_result(r, m), Protocol(p)).to_dict() for k, r in results.items()} for s, m in masks.items()}
        for p in protocols
    }


__all__ = ["PLANNING_METRICS", "TABLE_METRICS", "SUBSETS", "PROTOCOL_NOTES", "fmt_scaled", "fmt_fraction", "subset_result",
           "planning_results", "planning_tables", "DETECTION_COLUMNS", "perception_table"]
