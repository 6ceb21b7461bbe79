"""The paper's planning tables, shared by every report (``uncad eval``, ``uncad demo``, the oracle):
which registered metrics a report holds, their column names and scale, the protocol notes, the
subsets (all / turning / straight), the per-protocol tables and the cell formatting, the
perception, map-AP, calibration and agent-motion sections every report prints the same way, and
the tables over several reports: the Table 1 comparison, the calibration coverage beside the
nominal, the agent motion (top-1 FDE beside the no-learning static reference), and the mean and
spread of seeds.

Units, everywhere: ``report.json`` stores every rate (collision, DACR, AP, recall, precision,
coverage) as a fraction 0-1 and says so (``"unit": "fraction"``); every table prints rates in
percent and says so in its column names (:data:`UNITS`)."""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Optional, Sequence

import numpy as np

from ..errors import ContractError
from ..scene import Command
from .compare import per_sample_stp3_avg
from .planning import PlanningMetricConfig, PlanningTargets
from .registry import compute_metrics, get_metric
from .results import RATE, MetricResult, Protocol, aggregate

UNITS = (
    f"rates (collision, DACR, AP, recall, precision, coverage, motion miss rate) are stored as fractions 0-1 (unit {RATE!r}), "
    "distances in metres, velocities in m/s, NLL in nats per coordinate; tables print rates in percent"
)

# Registered planning metrics (uncad.metrics.registry) a report holds -> (column label, display
# scale), both read from the registry (its labels are the one label table).
PLANNING_METRICS = {m: get_metric(m).column for m in ("l2", "collision_grid", "collision_box", "dacr", "dacr_heading")}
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


def fmt_percent(v: Optional[float], spread: Optional[float] = None, digits: int = 1) -> str:
    """A fraction (0-1) printed in percent (one decimal) with its ``± spread``; "–" for a missing value."""
    return "–" if v is None else f"{100 * v:.{digits}f}" + (f" ± {100 * spread:.{digits}f}" if spread is not None else "")


DETECTION_COLUMNS = (
    ("recall_2m", "recall@2m visible"),
    ("recall_2m_all", "recall@2m all"),
    ("precision_2m", "precision@2m"),
    ("mean_ap", "mAP (0.5/1/2/4 m)"),
)


def perception_table(rows: dict[str, dict]) -> str:
    """Markdown: one row per named report with its detection metrics and map mAP (in percent);
    "–" plus the reason for a row without them (the ego-status baselines)."""
    head = "| Method | " + " | ".join(f"{label} (%)" for _, label in DETECTION_COLUMNS)
    head += " | score threshold | GT agents (visible) | map mAP (%) | boundary AP (%) | divider AP (%) | note |"
    lines = [head, "|---|" + "---:|" * (len(DETECTION_COLUMNS) + 5) + "---|"]
    for label, rep in rows.items():
        det, ap = rep.get("detection"), rep.get("map_ap")
        why = rep.get("not_scored", {})
        cells = [fmt_percent(det.get(k), det.get("spread", {}).get(k)) if det else "–" for k, _ in DETECTION_COLUMNS]
        thr = f"{'≥' if det['score_inclusive'] else '>'} {det['score_threshold']:g}" if det else "–"
        counts = f"{det['num_gt']} ({'–' if det['num_gt_visible'] is None else det['num_gt_visible']})" if det else "–"
        note = "; ".join(f"{k}: {v}" for k, v in why.items())
        map_ap_cell = fmt_percent(ap["mean_ap"], ap.get("spread", {}).get("mean_ap")) if ap else "–"
        cls_cells = [
            fmt_percent(ap["ap_class"].get(c), ap.get("spread_class", {}).get(c)) if ap and "ap_class" in ap else "–"
            for c in ("boundary", "divider")
        ]
        lines.append(
            f"| {label} | " + " | ".join(cells) + f" | {thr} | {counts} | {map_ap_cell} | " + " | ".join(cls_cells) + f" | {note} |"
        )
    lines += [
        "",
        "Percent (report.json: fractions 0-1). Detection: centre distance, greedy by score; recall/precision count the "
        "predictions above the selection's agent score threshold; recall visible = GT agents with a pixel in the raster's current "
        "occupancy channel; mAP: nuScenes-style centre-distance AP over 0.5/1/2/4 m, mean over classes with GT (docs/metrics.md).",
    ]
    return "\n".join(lines)


MOTION_SPLITS = ("all", "moving")


def _fmt_m(v: Optional[float], spread: Optional[float] = None) -> str:
    return fmt_scaled(v, 1.0) + (f" ± {spread:.2f}" if spread is not None else "")


def _motion_note(mot: dict) -> str:
    """The sentence that names the splits where the top-1 mode loses to standing still."""
    lose = [
        s for s in MOTION_SPLITS if None not in (mot[s]["top1_fde"], mot[s]["static_fde"]) and mot[s]["top1_fde"] > mot[s]["static_fde"]
    ]
    return (
        f"Top-1 FDE is worse than 'every agent stands still' on: {', '.join(lose)} agents." if lose else "Top-1 FDE beats standing still."
    )


def motion_section(mot: dict, heading: str = "##") -> list[str]:
    """Markdown lines of a report's agent motion (``MotionResult.to_dict()``): per split (all /
    moving) the top-1 mode beside the no-learning static reference, the best of K modes, the
    miss rate (percent), the constant-velocity references and the velocity error."""
    thr = f"{'≥' if mot['score_inclusive'] else '>'} {mot['score_threshold']:g}"
    lines = [
        "",
        f"{heading} Agent motion (metres; displacement from each agent's own current centre; docs/metrics.md)",
        "",
        f"Matched as the detection (centre ≤ {mot['match_distance_m']:g} m, agent score {thr}) and GT future valid at all "
        f"{mot['num_steps']} steps: {mot['num_scored']} of {mot['num_matched']} matched GT agents ({mot['num_gt']} GT); "
        f"moving = GT displacement at the last step > {mot['moving_threshold_m']:g} m; K = {mot['num_modes']} modes.",
        "",
        "| agents | n | top-1 FDE | static FDE (no learning) | top-1 ADE | static ADE | min FDE | min ADE | "
        f"miss rate {mot['miss_threshold_m']:g} m (%) | CV predicted-velocity FDE | CV GT-velocity FDE (oracle) | velocity error (m/s) |",
        "|---|" + "---:|" * 11,
    ]
    for split in MOTION_SPLITS:
        d = mot[split]
        cells = [d["top1_fde"], d["static_fde"], d["top1_ade"], d["static_ade"], d["min_fde"], d["min_ade"]]
        lines.append(
            f"| {split} | {d['num_agents']} | "
            + " | ".join(_fmt_m(v) for v in cells)
            + f" | {fmt_percent(d['miss_rate_2m'])} | {_fmt_m(d['cv_pred_velocity_fde'])} | {_fmt_m(d['cv_gt_velocity_fde'])} | "
            + f"{_fmt_m(d['velocity_error'])} |"
        )
    return lines + ["", _motion_note(mot) + ("" if mot["has_velocity"] else " No velocity head: – in the velocity columns.")]


def motion_table(rows: dict[str, dict]) -> str:
    """Markdown: one row per named report with its agents' top-1 FDE beside the static
    reference's, all and moving agents (metres, mean ± half-range over seeds where given); "–"
    plus the reason for a row without agent motion (the ego-status baselines)."""
    lines = [
        "| Method | agents | top-1 FDE (m) | static FDE (m) | own-velocity CV FDE (m) | min FDE (m) | miss rate (%) | moving agents | "
        "top-1 FDE moving (m) | static FDE moving (m) | own-velocity CV FDE moving (m) | velocity error (m/s) | note |",
        "|---|" + "---:|" * 11 + "---|",
    ]
    for label, rep in rows.items():
        mot = rep.get("motion")
        if not mot:
            why = rep.get("not_scored", {}).get("motion", "no motion section")
            lines.append(f"| {label} | " + " | ".join(["–"] * 11) + f" | {why} |")
            continue
        a, m = mot["all"], mot["moving"]
        sa, sm = a.get("spread", {}), m.get("spread", {})
        cells = [
            str(a["num_agents"]),
            _fmt_m(a["top1_fde"], sa.get("top1_fde")),
            _fmt_m(a["static_fde"], sa.get("static_fde")),
            _fmt_m(a["cv_pred_velocity_fde"], sa.get("cv_pred_velocity_fde")),
            _fmt_m(a["min_fde"], sa.get("min_fde")),
            fmt_percent(a["miss_rate_2m"], sa.get("miss_rate_2m")),
            str(m["num_agents"]),
            _fmt_m(m["top1_fde"], sm.get("top1_fde")),
            _fmt_m(m["static_fde"], sm.get("static_fde")),
            _fmt_m(m["cv_pred_velocity_fde"], sm.get("cv_pred_velocity_fde")),
            _fmt_m(a["velocity_error"], sa.get("velocity_error")),
        ]
        worse = ["static"] if "worse" in _motion_note(mot) else []
        if None not in (a["top1_fde"], a["cv_pred_velocity_fde"]) and a["top1_fde"] > a["cv_pred_velocity_fde"]:
            worse.append("its own velocity's CV")
        note = f"top-1 worse than {' and '.join(worse)}" if worse else ""
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {note} |")
    lines += [
        "",
        "Motion of the agents matched as the detection (2 m, the selection's agent score threshold) whose GT future is valid at "
        "every step; displacements from each agent's own current centre; FDE at 3 s; static = every agent stands still (no "
        "learning); own-velocity CV = each agent moved at the velocity the model itself estimates (no learning beyond it; "
        "velocity heads only); top-1 = the mode with the highest logit, as UCAS reads it; moving = GT displacement at 3 s > 3 m; "
        "miss = min FDE > 2 m (docs/metrics.md).",
    ]
    return "\n".join(lines)


def map_ap_section(ap: dict, heading: str = "##") -> list[str]:
    """Markdown lines of a report's map AP (``MapAPResult.to_dict()``): AP per class in percent."""
    thresholds = ", ".join(next(iter(ap["ap"].values()), {}).keys())
    lines = [
        "",
        f"{heading} Map AP (Chamfer distance, mean over thresholds {thresholds} m)",
        "",
        "| class | AP (%) | GT elements |",
        "|---|---:|---:|",
    ]
    lines += [f"| {c} | {fmt_percent(v)} | {ap['num_gt'].get(c, 0)} |" for c, v in ap["ap_class"].items()]
    return lines + [f"| **mean** | {fmt_percent(ap['mean_ap'])} | |"]


def calibration_section(cal: dict, heading: str = "##") -> list[str]:
    """Markdown lines of a report's calibration of b (``CalibrationResult.to_dict()``): per class
    the NLL and the coverage of ``|error| <= k·b`` in percent, below the nominal ``1 - exp(-k)``
    of a calibrated Laplace (63.2 / 86.5 / 95.0 %)."""
    ks = list(next(iter(cal["coverage"].values()), {}).keys())
    nominal = next(({k: d[k]["nominal"] for k in ks} for d in cal["coverage"].values() if d), {})
    lines = [
        "",
        f"{heading} Uncertainty calibration (matched GT point coordinates within k·b of the prediction, docs/metrics.md)",
        "",
        "| class | points | NLL (nats/coord) | " + " | ".join(f"coverage {float(k):g}·b (%)" for k in ks) + " |",
        "|---|---:|---:|" + "---:|" * len(ks),
        "| nominal (Laplace 1 - exp(-k)) | | | " + " | ".join(fmt_percent(nominal.get(k)) for k in ks) + " |",
    ]
    for c, nll in cal["nll"].items():
        cov = cal["coverage"].get(c, {})
        lines.append(
            f"| {c} | {cal['num_points'].get(c, 0)} | {fmt_scaled(nll, 1.0)} | "
            + " | ".join(fmt_percent(cov[k]["empirical"]) if k in cov else "–" for k in ks)
            + " |"
        )
    return lines


def unscorable_notes(rows: dict[str, dict], protocol: str, subset: str, metrics: Sequence[str]) -> list[str]:
    """One line per metric that some row could not score on some samples: how many, which rows
    and why (the metric's registered reason). A "–" cell is a column no sample could be scored in."""
    notes = []
    for m in metrics:
        hit = {}
        for label, rep in rows.items():
            agg = rep["planning"][protocol][subset][m]
            if agg["num_unscorable"]:
                total = agg["num_scored"] + agg["num_skipped_incomplete"] + agg["num_unscorable"]
                hit[label] = (agg["num_unscorable"], total, agg["num_scored"])
        if not hit:
            continue
        reason = get_metric(m).unscorable or "the metric cannot score them"
        counts = sorted({(u, n) for u, n, _ in hit.values()})
        where = "every row" if len(hit) == len(rows) else ", ".join(hit)
        none = [label for label, (_, _, s) in hit.items() if s == 0]
        notes.append(
            f"{PLANNING_METRICS.get(m, (m,))[0]}: "
            + ", ".join(f"{u} of {n}" for u, n in counts)
            + f" samples not scored in {where} ({reason})"
            + ("; – = no sample left to score" if none else "")
            + "."
        )
    return notes


def subset_result(res: MetricResult, keep: np.ndarray) -> MetricResult:
    """``res`` restricted to the samples where ``keep`` is true."""
    return dataclasses.replace(
        res,
        value=res.value[keep],
        valid=res.valid[keep],
        sample_valid=res.sample_valid[keep],
        complete=res.complete[keep],
        extra={k: v[keep] for k, v in res.extra.items() if isinstance(v, np.ndarray) and len(v) == len(keep)},
    )


def planning_results(
    traj: np.ndarray, targets: PlanningTargets, cfg: PlanningMetricConfig = PlanningMetricConfig()
) -> dict[str, MetricResult]:
    """Per-sample, per-step planning metrics of trajectories ``[N, T, 2]`` (PLANNING_METRICS)."""
    return compute_metrics(traj, targets, tuple(PLANNING_METRICS), cfg)


def per_sample_planning(
    traj: np.ndarray,
    targets: PlanningTargets,
    metrics: Sequence[str] = ("l2", "collision_grid", "dacr"),
    cfg: PlanningMetricConfig = PlanningMetricConfig(),
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each sample's ``stp3`` Avg value of every metric in ``metrics`` (PLANNING_METRICS names)
    for trajectories ``[N, T, 2]``, with the mask of the samples ``stp3`` scores (NaN outside
    it): :func:`planning_results` once, then :func:`~uncad.metrics.compare.per_sample_stp3_avg`
    per metric, so ``values[mask].mean()`` is the table's Avg column."""
    unknown = [m for m in metrics if m not in PLANNING_METRICS]
    if unknown:
        raise ContractError(f"per_sample_planning.metrics: expected names of {sorted(PLANNING_METRICS)}, got {unknown}")
    res = planning_results(np.asarray(traj, np.float32), targets, cfg)
    return {m: per_sample_stp3_avg(res[m]) for m in metrics}


def planning_tables(results: dict[str, MetricResult], command: np.ndarray, protocols: Sequence[str]) -> dict:
    """``{protocol: {subset: {metric: Aggregate.to_dict()}}}`` for subsets all/turning/straight."""
    turning = np.isin(command, [int(Command.LEFT), int(Command.RIGHT)])
    masks = {"all": np.ones_like(turning), "turning": turning, "straight": ~turning}
    return {
        p: {s: {k: aggregate(subset_result(r, m), Protocol(p)).to_dict() for k, r in results.items()} for s, m in masks.items()}
        for p in protocols
    }


# ----------------------------------------------------------------------------------------------
# Tables over several reports: the Table 1 comparison, calibration coverage, mean over seeds
# ----------------------------------------------------------------------------------------------


def comparison_table(rows: dict[str, dict], protocol: str = "stp3", subset: str = "all", metrics: Sequence[str] = TABLE_METRICS) -> str:
    """Markdown in the paper's Table 1 layout: one row per named report, DE/CR/DACR at 1/2/3 s
    and Avg. ``rows`` maps a row label to a report (or to a mean/spread report of seeds)."""
    cols = ["1s", "2s", "3s", "avg"]
    head = "| Method | " + " | ".join(f"{PLANNING_METRICS[m][0]} {c}" for m in metrics for c in cols) + " |"
    sep = "|---|" + "---:|" * (len(metrics) * len(cols))
    lines = [head, sep]
    for label, rep in rows.items():
        table = rep["planning"][protocol][subset]
        cells = []
        for m in metrics:
            agg, scale = table[m], PLANNING_METRICS[m][1]
            spread = agg.get("spread")
            for c in cols:
                v = agg["columns"][c]
                cells.append(fmt_scaled(v, scale) + (f" ± {spread[c] * scale:.2f}" if spread and spread.get(c) is not None else ""))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    n = next(iter(rows.values()))["planning"][protocol][subset][metrics[0]]["num_scored"] if rows else 0
    lines.append("")
    lines.append(f"{PROTOCOL_NOTES[protocol]}; subset {subset}, {n} scored samples; CR = grid variant, DACR = axis-aligned footprint.")
    lines += unscorable_notes(rows, protocol, subset, metrics)
    return "\n".join(lines)


def calibration_table(rows: dict[str, dict]) -> str:
    """Markdown: coverage of ``|error| <= k b`` for dividers and boundaries per model with a
    Laplace map head, beside the nominal ``1 - exp(-k)`` (percent, one decimal); "" when no row
    has a calibration section."""
    ks = ("1.0", "2.0", "3.0")
    lines = []
    for label, rep in rows.items():
        cov = (rep.get("calibration") or {}).get("coverage")
        if not cov:
            continue
        cells = []
        for cls in ("divider", "boundary"):
            for k in ks:
                v = cov.get(cls, {}).get(k, {}).get("empirical")
                cells.append("–" if v is None else f"{100 * v:.1f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    if not lines:
        return ""
    nominal = " | ".join(f"{100 * (1 - math.exp(-float(k))):.1f}" for k in ks)
    head = [
        "| Method | divider 1·b | 2·b | 3·b | boundary 1·b | 2·b | 3·b |",
        "|---|" + "---:|" * 6,
        f"| nominal (Laplace) | {nominal} | {nominal} |",
    ]
    return "\n".join(head + lines + ["", "Share (%) of matched GT point coordinates within k·b of the predicted mean (docs/metrics.md)."])


def mean_spread(reports: Sequence[dict]) -> dict:
    """Mean over seeds of every planning column, with ``spread`` = (max − min) / 2 per column;
    likewise the detection scalars, map mAP (``report["detection"]["spread"]``, ...) and the per-class
    map AP (``report["map_ap"]["spread_class"]``), and the
    motion means of each split (``report["motion"]["all"]["spread"]``, ...; counts of seed 0)."""
    base = json.loads(json.dumps(reports[0]))
    for p, subs in base["planning"].items():
        for s, mets in subs.items():
            for m, agg in mets.items():
                spread = {}
                for c in agg["columns"]:
                    vals = [r["planning"][p][s][m]["columns"][c] for r in reports]
                    vals = [v for v in vals if v is not None]
                    agg["columns"][c] = float(np.mean(vals)) if vals else None
                    spread[c] = float((max(vals) - min(vals)) / 2) if vals else None
                agg["spread"] = spread
    # Detection scalars and map mAP: mean over seeds, with their half-range under "spread".
    for section, keys in (("detection", [k for k, _ in DETECTION_COLUMNS]), ("map_ap", ["mean_ap"])):
        if all(r.get(section) for r in reports):
            spread = {}
            for k in keys:
                vals = [r[section][k] for r in reports if r[section].get(k) is not None]
                base[section][k] = float(np.mean(vals)) if vals else None
                spread[k] = float((max(vals) - min(vals)) / 2) if vals else None
            base[section]["spread"] = spread
    # Map AP per class (the boundary / divider columns): mean over seeds, half-range under "spread_class".
    if all((r.get("map_ap") or {}).get("ap_class") for r in reports):
        spread = {}
        for c in base["map_ap"]["ap_class"]:
            vals = [r["map_ap"]["ap_class"][c] for r in reports if r["map_ap"]["ap_class"].get(c) is not None]
            base["map_ap"]["ap_class"][c] = float(np.mean(vals)) if vals else None
            spread[c] = float((max(vals) - min(vals)) / 2) if vals else None
        base["map_ap"]["spread_class"] = spread
    # Motion: every split's means over seeds, their half-range under the split's "spread".
    if all(r.get("motion") for r in reports):
        for split in MOTION_SPLITS:
            spread = {}
            for k in base["motion"][split]:
                if k == "num_agents":
                    continue
                vals = [r["motion"][split][k] for r in reports if r["motion"][split].get(k) is not None]
                base["motion"][split][k] = float(np.mean(vals)) if vals else None
                spread[k] = float((max(vals) - min(vals)) / 2) if vals else None
            base["motion"][split]["spread"] = spread
    base["num_seeds"] = len(reports)
    return base


__all__ = [
    "UNITS",
    "comparison_table",
    "calibration_table",
    "mean_spread",
    "fmt_percent",
    "map_ap_section",
    "calibration_section",
    "unscorable_notes",
    "PLANNING_METRICS",
    "TABLE_METRICS",
    "SUBSETS",
    "PROTOCOL_NOTES",
    "fmt_scaled",
    "fmt_fraction",
    "subset_result",
    "planning_results",
    "per_sample_planning",
    "planning_tables",
    "DETECTION_COLUMNS",
    "perception_table",
    "motion_section",
    "motion_table",
    "MOTION_SPLITS",
]
