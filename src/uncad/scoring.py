"""Scoring a planner on samples: the report dict of ``uncad eval`` and its Markdown.

``evaluate_planner(planner, samples)`` runs the planner batched (:func:`predict`), selects one
trajectory per sample (UCAS, CAS or the top score: the checkpoint's selection, see
:mod:`uncad.selection`) and scores it (:func:`score`):

* Table 1 layout: DE (L2, m), CR (%), DACR (%) at 1 s / 2 s / 3 s and Avg, under each protocol
  named in the table (``stp3``: the VAD/SparseDrive/UncAD convention; ``uniad``);
  CR is the ``grid`` variant (ST-P3/VAD) and DACR the authors' axis-aligned footprint; the
  ``box`` collision and heading-aligned DACR are in the JSON too;
* Table 2 / Fig. 3: each metric again over turning (command LEFT/RIGHT) and straight samples;
* map AP and uncertainty calibration of the map head (where the metrics package has them);
* agent detection (:mod:`uncad.metrics.detection`) and the detected agents' motion
  (:mod:`uncad.metrics.motion`: top-1 / min-of-K ADE and FDE beside the no-learning "every agent
  stands still" reference on the same agents).

Reports are plain dicts (rates as fractions 0-1 with ``"unit": "fraction"``, tables in percent;
``report["selection"]`` records the rule and thresholds that ran), written by
:func:`write_report` as ``report.json`` + ``report.md`` (:func:`report_markdown`, one
checkpoint's report; the tables over several reports are in :mod:`uncad.metrics.report`).
``report["oracle"]`` (:func:`uncad.oracle.oracle_selection`, an analysis of the selection, not a
model result) gets its own section of ``report.md``. :func:`load_planner` is the planner of a
checkpoint, :func:`checkpoint_states` the checked states of several.

The commands over these: ``uncad eval`` (:mod:`uncad.eval`), ``uncad ablate``, ``uncad
calibrate`` and ``uncad demo``.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from . import checkpoint as ck
from .data.sources import collate_fn_of, evaluation_perception, load_data
from .errors import ConfigError
from .metrics.calibration import CalibrationConfig, calibration, match_points
from .metrics.detection import DetectionConfig, detection_metrics, gt_visibility
from .metrics.map import MapAPConfig, map_ap
from .metrics.motion import MotionConfig, gt_motion, motion_metrics
from .metrics.planning import PlanningMetricConfig, PlanningTargets
from .metrics.report import PLANNING_METRICS, SUBSETS, TABLE_METRICS, UNITS, calibration_section, comparison_table, fmt_percent
from .metrics.report import fmt_scaled as _fmt, map_ap_section, motion_section, perception_table, planning_results, planning_tables
from .metrics.results import Aggregate, Protocol
from .metrics.tables import format_table
from .oracle import oracle_markdown
from .planner_output import PlannerOutput, planner_output
from .scene import Command


@dataclass(frozen=True)
class EvalConfig:
    """``batch_size`` of inference; ``protocols`` to aggregate under; ``seed`` of the data's
    perception degradations; thresholds of the planning metrics, map AP, calibration and
    detection (its score threshold is replaced by the planner's, see :func:`detection_quality`; the
    motion metrics match agents the same way) and the motion split / miss thresholds."""

    batch_size: int = 16
    protocols: tuple[str, ...] = ("stp3", "uniad")
    seed: int = 0
    metrics: PlanningMetricConfig = PlanningMetricConfig()
    map_ap: MapAPConfig = MapAPConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    detection: DetectionConfig = DetectionConfig()
    motion: MotionConfig = MotionConfig()

    def __post_init__(self) -> None:
        if isinstance(self.batch_size, bool) or not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise ConfigError(f"--batch-size: expected an integer >= 1, got {self.batch_size!r}")


@torch.no_grad()
def predict(planner: torch.nn.Module, samples: Sequence, batch_size: int = 16, device: str | torch.device = "cpu") -> PlannerOutput:
    """Run ``planner`` over ``samples`` in batches and select one trajectory per sample."""
    planner.eval()
    parts = []
    for start in range(0, len(samples), batch_size):
        chunk = samples[start : start + batch_size]
        inputs, _ = collate_fn_of(samples)(chunk)
        parts.append(planner_output(planner, inputs.to(device), [s.meta.sample_id for s in chunk]))
    return PlannerOutput.concat(parts)


def score(
    pred: PlannerOutput,
    samples: Sequence,
    cfg: EvalConfig = EvalConfig(),
    targets: Optional[PlanningTargets] = None,
    results_out: Optional[dict] = None,
) -> dict:
    """The report dict of predictions on ``samples`` (see the module docstring).

    ``targets``: the samples' :class:`PlanningTargets` when the caller already built them (several
    checkpoints scored on the same samples); ``results_out``: a dict that receives the
    per-sample :class:`MetricResult` of every planning metric (what the tables aggregate).
    """
    if targets is None:
        targets = PlanningTargets.from_targets([s.targets for s in samples], [s.meta.sample_id for s in samples])
    results = planning_results(pred.traj, targets, cfg.metrics)
    if results_out is not None:
        results_out.update(results)
    turning = np.isin(pred.command, [int(Command.LEFT), int(Command.RIGHT)])
    report = {
        "units": UNITS,
        "num_samples": len(samples),
        "num_turning": int(turning.sum()),
        "num_straight": int((~turning).sum()),
        "planning": planning_tables(results, pred.command, cfg.protocols),
        "selection": selection_effect(pred, targets, command_all=pred.command, cfg=cfg),
    }
    for part in (map_quality(pred, samples, cfg), detection_quality(pred, samples, cfg), motion_quality(pred, samples, cfg)):
        for k, v in part.items():
            if k == "not_scored":  # the reason of each section left out
                report.setdefault(k, {}).update(v)
            else:
                report[k] = v
    return report


def selection_effect(pred: PlannerOutput, targets: PlanningTargets, command_all: np.ndarray, cfg: EvalConfig = EvalConfig()) -> dict:
    """How selection changed the outcome: share of samples whose plan it changed, the stp3
    Table 1 metrics of the top-scored plan (no rescoring) to compare with the selected one, and
    the mean share of candidates each check flagged."""
    top = planning_tables(planning_results(pred.top, targets, cfg.metrics), command_all, ["stp3"])["stp3"]["all"]
    return {
        "changed_fraction": float(pred.changed.mean()) if len(pred.changed) else 0.0,
        "top_plan_stp3": {m: top[m] for m in TABLE_METRICS},
        "flagged_share": {k: float(v.mean()) for k, v in pred.flags.items()},
    }


def map_quality(pred: PlannerOutput, samples: Sequence, cfg: EvalConfig = EvalConfig()) -> dict:
    """Chamfer map AP of the predicted map and, for a Laplace head, the calibration of b
    (``{"not_scored": {"map": reason}}`` for a planner without a map output)."""
    if pred.map_points is None:
        return {"not_scored": {"map": "no map output (ego-status baseline)"}}
    gt_pts = [s.targets.map_points for s in samples]
    gt_cls = [s.targets.map_cls for s in samples]
    out = {"map_ap": map_ap(pred.map_points, pred.map_scores, gt_pts, gt_cls, cfg.map_ap).to_dict()}
    if pred.map_scale is not None:
        matched = match_points(pred.map_points, pred.map_scale, pred.map_scores, gt_pts, gt_cls, cfg.calibration)
        out["calibration"] = calibration(matched, cfg.calibration).to_dict()
    return out


def detection_quality(pred: PlannerOutput, samples: Sequence, cfg: EvalConfig = EvalConfig()) -> dict:
    """``{"detection": ...}``: recall / precision at 2 m and centre-distance mAP of the planner's
    agent detections (:mod:`uncad.metrics.detection`), counted at the planner's own agent score
    threshold (``pred.agent_score_threshold``); ``{"not_scored": {"detection": reason}}`` for a
    planner without detections."""
    if pred.agent_boxes is None:
        return {"not_scored": {"detection": "no agent detections (ego-status baseline)"}}
    dcfg = _planner_detection_config(pred, cfg)
    visible = gt_visibility(samples)
    res = detection_metrics(
        pred.agent_boxes, pred.agent_scores, [s.targets.agent_boxes for s in samples], [s.targets.agent_cls for s in samples], visible, dcfg
    ).to_dict()
    if visible is None:  # no raster to tell visible agents from hidden ones
        res["recall_2m"], res["num_gt_visible"] = None, None
    return {"detection": res}


def _planner_detection_config(pred: PlannerOutput, cfg: EvalConfig) -> DetectionConfig:
    """``cfg.detection`` at the planner's own agent score threshold."""
    return dataclasses.replace(
        cfg.detection, score_threshold=float(pred.agent_score_threshold), score_inclusive=bool(pred.agent_score_inclusive)
    )


def motion_quality(pred: PlannerOutput, samples: Sequence, cfg: EvalConfig = EvalConfig()) -> dict:
    """``{"motion": ...}``: ADE / FDE of the matched agents' motion modes beside the no-learning
    references on the same agents (:mod:`uncad.metrics.motion`), matched as the detection section
    (2 m, the planner's agent score threshold); ``{"not_scored": {"motion": reason}}`` for a planner
    without agent motion."""
    if pred.agent_boxes is None or pred.agent_motion is None:
        why = "no agent detections (ego-status baseline)" if pred.agent_boxes is None else "no agent motion output"
        return {"not_scored": {"motion": why}}
    res = motion_metrics(
        pred.agent_boxes,
        pred.agent_scores,
        pred.agent_motion,
        pred.agent_motion_logits,
        *gt_motion(samples),
        pred_velocity=pred.agent_velocity,
        detection=_planner_detection_config(pred, cfg),
        config=cfg.motion,
    )
    return {"motion": res.to_dict()}


def evaluate_planner(planner: torch.nn.Module, samples: Sequence, cfg: EvalConfig = EvalConfig(), device: str = "cpu") -> dict:
    """Run ``planner`` on ``samples`` and score it: the report dict (module docstring)."""
    t0 = time.perf_counter()
    pred = predict(planner, samples, cfg.batch_size, device)
    report = score(pred, samples, cfg)
    report["inference_seconds"] = time.perf_counter() - t0
    return report


# ----------------------------------------------------------------------------------------------
# A single checkpoint's report (tables over several reports: uncad.metrics.report)
# ----------------------------------------------------------------------------------------------


def report_markdown(report: dict, title: str) -> str:
    """A single checkpoint's report: Table 1 rows per protocol and subset, plus extras."""
    out = [f"# {title}", ""]
    meta = {k: report[k] for k in ("checkpoint", "model", "data") if k in report}
    if meta:
        out += [f"- {k}: `{json.dumps(v) if isinstance(v, dict) else v}`" for k, v in meta.items()] + [""]
    out.append(
        f"{report['num_samples']} samples ({report['num_turning']} turning, {report['num_straight']} straight); "
        f"selection changed the top-scored plan on {100 * report['selection']['changed_fraction']:.1f}% of them."
    )
    top = report["selection"].get("top_plan_stp3")
    if top:
        out.append(
            "Top-scored plan, not rescored (moved into its lane with lane keeping; stp3, all, Avg): "
            + ", ".join(f"{PLANNING_METRICS[m][0]} {_fmt(top[m]['columns']['avg'], PLANNING_METRICS[m][1])}" for m in TABLE_METRICS)
            + "; candidates flagged by selection (mean share): "
            + (", ".join(f"{k} {100 * v:.1f}%" for k, v in report["selection"]["flagged_share"].items()) or "none (no checks)")
            + "."
        )
    for subset in SUBSETS:
        aggs = [
            Aggregate(
                a["metric"],
                Protocol(p),
                {k: (float("nan") if v is None else v) for k, v in a["columns"].items()},
                a["num_scored"],
                a["num_skipped_incomplete"],
                a["num_unscorable"],
                a["unit"],
            )
            for p, subs in report["planning"].items()
            for a in subs[subset].values()
        ]
        out += ["", f"## {subset} samples", "", format_table(aggs)]
    ap = report.get("map_ap")
    if ap:
        out += map_ap_section(ap)
    det = report.get("detection")
    if det:
        pct = fmt_percent
        out += [
            "",
            f"## Agent detection (centre distance; percent; counted at agent score "
            f"{'≥' if det['score_inclusive'] else '>'} {det['score_threshold']:g})",
            "",
            f"recall@2m over visible GT agents {pct(det['recall_2m'])} % ({det['num_gt_visible']} visible), "
            "over all GT agents in the ROI "
            f"{pct(det['recall_2m_all'])} % ({det['num_gt']}); precision@2m {pct(det['precision_2m'])} % ({det['num_tp']} of "
            f"{det['num_pred_kept']} kept predictions); mAP {pct(det['mean_ap'])} %.",
            "",
            "| class | AP (%) 0.5 m | 1 m | 2 m | 4 m | mean | GT agents |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        out += [
            f"| {c} | " + " | ".join(pct(v) for v in det["ap"][c].values()) + f" | {pct(v)} | {det['num_gt_class'][c]} |"
            for c, v in det["ap_class"].items()
        ]
    if report.get("motion"):
        out += motion_section(report["motion"])
    for k, why in report.get("not_scored", {}).items():
        out += ["", f"{k}: not scored ({why})."]
    if report.get("baselines"):  # uncad eval --baselines: the ego-status rows beside this model's
        rows = {title: report, **{b["baseline"]: b for b in report["baselines"].values()}}
        out += ["", "## Against the ego-status baselines (uncad.baselines)", "", comparison_table(rows), "", perception_table(rows)]
    cal = report.get("calibration")
    if cal:
        out += calibration_section(cal)
    if "oracle" in report:  # uncad eval --oracle: an analysis section, not part of the model's tables
        out += ["", oracle_markdown({title: report["oracle"]}, str(report.get("data", ""))).rstrip()]
    return "\n".join(out) + "\n"


def write_report(report: dict, out: Path, title: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=1))
    (out / "report.md").write_text(report_markdown(report, title))


# ----------------------------------------------------------------------------------------------
# Planners from checkpoints
# ----------------------------------------------------------------------------------------------


def load_planner(path: str | Path, **overrides) -> tuple[torch.nn.Module, dict]:
    """Build the planner a checkpoint names and load its weights (checked; no pickle); it runs
    the checkpoint's selection (change it with :func:`uncad.selection.apply_selection`).

    ``overrides`` change constructor switches that leave the weights' shapes alone."""
    return ck.load_registered_model(path, **overrides)  # registry names only: a checkpoint is data


def checkpoint_states(paths: Sequence[str | Path]) -> list[dict]:
    """The states of the checkpoints at ``paths`` (each once, in order), each model record checked
    (:func:`uncad.checkpoint.model_record`): what :func:`uncad.data.sources.evaluation_perception` reads, and a bad
    checkpoint named before any data is built."""
    states = []
    for path in dict.fromkeys(map(str, paths)):
        folder = ck.resolve(path)
        state = ck.read_state(folder)
        ck.model_record(state, folder / ck.STATE_FILE)
        states.append(state)
    return states


def load_data_for(paths: Sequence[str | Path], spec: str, limit: int = 0, preset: str = "clear") -> list:
    """Samples of ``spec`` as the checkpoints at ``paths`` are evaluated on them: the raster their
    training used (geometry, temporal memory; :func:`uncad.data.sources.evaluation_perception`)
    with the degradations of ``preset``. What a script needs beside :func:`load_planner`."""
    return load_data(spec, limit=limit, perception=evaluation_perception(preset, checkpoint_states(paths)))


__all__ = [
    "load_data_for",
    "EvalConfig",
    "predict",
    "score",
    "selection_effect",
    "map_quality",
    "detection_quality",
    "motion_quality",
    "evaluate_planner",
    "report_markdown",
    "write_report",
    "load_planner",
    "checkpoint_states",
]
