"""Selection with ground-truth perception: an *analysis* of UCAS, not a model.

UCAS (:mod:`uncad.select`) picks one of the planner's candidate trajectories using the
planner's own predicted map and agents. When it fails to beat the top-scored plan, two causes
are possible: the selection rule itself, or the perception it is fed. This module separates
them: the planner runs exactly as in :func:`uncad.scoring.evaluate_planner` (it only ever receives the
:class:`~uncad.batch.InputBatch`; ``require_inputs`` refuses anything else, so ground truth
cannot enter it), and *afterwards* the same candidates are selected again by UCAS with the
ground-truth map and/or agents of :class:`~uncad.batch.TargetBatch` in place of the
predictions:

* :func:`oracle_map`: the GT map elements as a perfectly confident map prediction
  (logit +10 on the GT class, −10 elsewhere; Laplace scale ``b = scale_m`` on every point);
* :func:`oracle_agents`: the GT boxes and classes (logit ±10), with the GT future as the only
  motion mode;
* :func:`oracle_selection`: the planner's own selection, the top-scored plan and UCAS with
  {oracle map, predicted agents}, {predicted map, oracle agents}, {oracle map, oracle agents},
  each scored with the stp3 Table 1 metrics of :mod:`uncad.metrics.report`, plus the share of samples
  whose plan differs from the top score.

With the planners' lane keeping (``UCASConfig.lane_keep``), each row moves the candidates into
the lane of the map it selects with: the GT map in the oracle-map rows, the prediction in the
others; the ``top`` row is the top-scored candidate as the planner's own selection moved it.

The oracle rows are an upper bound of what the selection could gain with perfect perception.
They use ground truth at test time and are **never** a result to put in a results table as if
they were a model. ``uncad eval --oracle`` and ``uncad demo --oracle`` write them in a section
of their own (``docs/ucas.md``, "Selection with ground-truth perception").
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from .batch import TargetBatch
from .data.sources import collate_fn_of
from .errors import ConfigError
from .metrics.planning import PlanningTargets
from .metrics.report import PLANNING_METRICS, PROTOCOL_NOTES, TABLE_METRICS, planning_results, planning_tables
from .metrics.report import fmt_scaled as _fmt
from .predictions import AgentPrediction, MapPrediction
from .scene import AgentClass, MapClass
from .select import UCASConfig, select_plan

# Confident logits of the oracle: sigmoid(10) = 0.99995 passes every preset threshold (VAD's
# probability 0.4, SparseDrive's logit 0.5), sigmoid(-10) passes none.
ORACLE_LOGIT = 10.0
# Distance (metres) at which a GT agent is parked at future steps without ground truth, along
# its current heading: far beyond any plan, so it never collides there (float32-exact).
PARK_DISTANCE = 1e4
# Row names of :func:`oracle_selection`, in report order: (map source, agent source) for the
# UCAS rows; "planner" = the planner's own selection, "top" = the top-scored plan.
ORACLE_ROWS = {
    "oracle_map": ("oracle", "predicted"),
    "oracle_agents": ("predicted", "oracle"),
    "oracle_map_agents": ("oracle", "oracle"),
}
ROW_LABELS = {
    "planner": "planner's own selection",
    "top": "top-scored plan (no rescoring; moved into its lane when the selection keeps lanes)",
    "oracle_map": "UCAS, GT map + predicted agents",
    "oracle_agents": "UCAS, predicted map + GT agents",
    "oracle_map_agents": "UCAS, GT map + GT agents",
}
_SOURCES = {"planner": ("predicted", "predicted"), "top": (None, None), **ORACLE_ROWS}


def _class_logits(cls: Tensor, num_classes: int) -> Tensor:
    """``[..., num_classes]`` logits: +ORACLE_LOGIT on class ``cls`` (padding < 0 -> class 0), −ORACLE_LOGIT elsewhere."""
    logits = torch.full((*cls.shape, num_classes), -ORACLE_LOGIT)
    logits.scatter_(-1, cls.long().clamp(0, num_classes - 1).unsqueeze(-1), ORACLE_LOGIT)
    return logits


def check_scale(scale_m: float) -> None:
    """Refuse a GT map scale ``scale_m`` (metres) that is not a finite number > 0."""
    if not (isinstance(scale_m, (int, float)) and np.isfinite(scale_m) and scale_m > 0):
        raise ConfigError(f"oracle: scale_m: expected a finite number > 0 (metres), got {scale_m!r}")


def oracle_map(targets: TargetBatch, scale_m: float) -> tuple[MapPrediction, Tensor]:
    """The GT map of ``targets`` as a confident :class:`MapPrediction`, and its mask ``[B, M]``.

    points = GT points ``[B, M, P, 2]`` (metres, ego frame); logits ``[B, M, 3]`` +10 on the GT
    class, −10 elsewhere; scale ``b = scale_m`` metres on every point and axis (UCAS's
    uncertain-area check needs a scale; ``b = 0.5`` flags a plan whose waypoint comes within
    0.5 m of a boundary point, NLL ln(4 b²) + ... < 2.5). The mask is ``targets.map_mask``
    (False = padding): pass it to UCAS as ``map_mask``.
    """
    check_scale(scale_m)
    points = targets.map_points.float()
    pred = MapPrediction(
        points=points, logits=_class_logits(targets.map_cls, len(MapClass)).to(points.device), scale=torch.full_like(points, float(scale_m))
    )
    return pred, targets.map_mask.bool()


def oracle_agents(targets: TargetBatch) -> tuple[AgentPrediction, Tensor]:
    """The GT agents of ``targets`` as a confident :class:`AgentPrediction`, and their mask ``[B, A]``.

    boxes = GT boxes ``[B, A, 5]``; logits ``[B, A, 4]`` +10 on the GT class, −10 elsewhere;
    motion ``[B, A, 1, T, 2]`` = the GT future as the single mode (motion_logits 0).
    Future steps without ground truth (``agent_future_mask`` False: the agent left the scene or
    was not annotated) are parked :data:`PARK_DISTANCE` metres ahead of the agent's current
    position along its current heading, so they never collide with a plan. The parking also
    changes the heading UCAS derives (central differences) at the valid step next to a parked
    one, and an agent with a parked step never counts as static; both only affect the steps
    around the missing ground truth. The mask is ``targets.agent_mask`` (False = padding).
    """
    boxes = targets.agent_boxes.float()
    fut = targets.agent_future.float()
    yaw = boxes[..., 2]
    park = boxes[..., :2] + PARK_DISTANCE * torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)  # [B, A, 2]
    motion = torch.where(targets.agent_future_mask.bool()[..., None], fut, park[:, :, None].expand_as(fut))
    B, A = boxes.shape[:2]
    pred = AgentPrediction(
        boxes=boxes,
        logits=_class_logits(targets.agent_cls, len(AgentClass)).to(boxes.device),
        motion=motion[:, :, None],
        motion_logits=boxes.new_zeros((B, A, 1)),
    )
    return pred, targets.agent_mask.bool()


def _checks(cfg: UCASConfig) -> list[str]:
    return [name for name, on in (("uncertainty", cfg.use_uncertainty), ("boundary", cfg.use_boundary), ("agents", cfg.use_agents)) if on]


def not_applicable_reason(planner: torch.nn.Module, num_candidates: Optional[int] = None) -> Optional[str]:
    """Why oracle selection says nothing about ``planner`` (None when it applies): its selection
    is off (top score only), or it has a single candidate per command (nothing to choose from)."""
    cfg = planner.selection_config()
    if num_candidates is not None and num_candidates < 2:
        return f"one candidate per command (N = {num_candidates}): there is nothing to select"
    if not (cfg.use_uncertainty or cfg.use_boundary or cfg.use_agents):
        return "the planner's selection is off (it takes the top-scored plan)"
    return None


# long: the planner runs once per batch and its candidates are re-selected five ways in that loop; the rows share its state
@torch.no_grad()
def oracle_selection(
    planner: torch.nn.Module,
    samples: Sequence,
    scale_m: float = 0.5,
    batch_size: int = 16,
    device: str | torch.device = "cpu",
    protocols: Sequence[str] = ("stp3",),
) -> dict:
    """Re-select the planner's candidates with ground-truth perception (module docstring).

    The planner runs once per batch on the :class:`~uncad.batch.InputBatch` only. Rows: the
    planner's own selection (``planner``), the top-scored plan (``top``) and UCAS with the
    planner's thresholds (``planner.selection_config()``) and all three checks on, fed
    {GT map, predicted agents} (``oracle_map``), {predicted map, GT agents} (``oracle_agents``)
    and {GT map, GT agents} (``oracle_map_agents``). A predicted map without Laplace scales
    (deterministic head) cannot feed the uncertain-area check: that row runs without it, as its
    ``checks`` say. GT map scales are ``scale_m`` metres (:func:`oracle_map`).

    Returns ``{"applicable": bool, "reason": str | None, "scale_m", "num_samples",
    "num_candidates", "rows": {name: {"label", "map", "agents", "checks", "changed_fraction" (share of
    samples whose selected candidate index differs from the top score's), "changed_vs_planner_fraction"
    (from the planner's own selection's; with lane keeping a row of the GT map also moves the
    candidate it keeps, by the GT lanes, which neither share counts),
    "planning": {protocol: {subset: {metric: Aggregate.to_dict()}}}}}}`` with metrics DE, CR
    (grid) and DACR (``uncad.metrics.report.TABLE_METRICS``). Where oracle selection does not apply
    (:func:`not_applicable_reason`) ``rows`` is empty and no ground truth is used.
    """
    check_scale(scale_m)
    planner.eval()
    base = planner.selection_config()
    full = dataclasses.replace(base, use_uncertainty=True, use_boundary=True, use_agents=True)
    reason = not_applicable_reason(planner)
    out = {
        "applicable": reason is None,
        "reason": reason,
        "scale_m": float(scale_m),
        "num_samples": len(samples),
        "num_candidates": None,
        "selection_config": dataclasses.asdict(full),
        "rows": {},
    }
    if reason is not None or not len(samples):
        return out
    collate = collate_fn_of(samples)
    names = ["planner", "top", *ORACLE_ROWS]
    traj: dict[str, list] = {n: [] for n in names}
    changed: dict[str, list] = {n: [] for n in names}
    moved: dict[str, list] = {n: [] for n in names}  # differs from the planner's own selection
    checks: dict[str, list[str]] = {"planner": _checks(base), "top": []}
    commands: list = []
    for start in range(0, len(samples), batch_size):
        inputs, targets = collate(samples[start : start + batch_size])
        inputs = inputs.to(device)
        result = planner(inputs)  # the planner sees its inputs only
        cand, logits = result.plan.for_command(inputs.command)
        if out["num_candidates"] is None:
            out["num_candidates"] = int(cand.shape[1])
            reason = not_applicable_reason(planner, out["num_candidates"])
            if reason is not None:
                return {**out, "applicable": False, "reason": reason}
        top = logits.argmax(-1)
        rows = torch.arange(len(top), device=top.device)
        own = planner.select(result, inputs.command)
        picked = {"planner": own.index, "top": top}
        # the top-scored candidate as the planner's selection scored it (moved into its lane with lane_keep)
        scored = getattr(own, "candidates", None)  # a custom selection may not report its candidates
        chosen = {"planner": own.traj, "top": (cand if scored is None else scored)[rows, top]}
        targets = targets.to(device)
        gt_map, gt_map_mask = oracle_map(targets, scale_m)
        gt_agents, gt_agent_mask = oracle_agents(targets)
        for name, (map_src, agent_src) in ORACLE_ROWS.items():
            cfg = full
            if map_src == "predicted" and result.map.scale is None:
                cfg = dataclasses.replace(cfg, use_uncertainty=False)
            checks[name] = _checks(cfg)
            sel = select_plan(
                result.plan,
                inputs.command,
                gt_map if map_src == "oracle" else result.map,
                gt_agents if agent_src == "oracle" else result.agents,
                cfg,
                map_mask=gt_map_mask if map_src == "oracle" else None,
                agent_mask=gt_agent_mask if agent_src == "oracle" else None,
            )
            picked[name], chosen[name] = sel.index, sel.traj
        for name, idx in picked.items():
            traj[name].append(chosen[name].float().cpu().numpy())
            changed[name].append((idx != top).cpu().numpy())
            moved[name].append((idx != picked["planner"]).cpu().numpy())
        commands.append(inputs.command.cpu().numpy())
    command = np.concatenate(commands)
    plan_targets = PlanningTargets.from_targets([s.targets for s in samples], [s.meta.sample_id for s in samples])
    for name in names:
        results = planning_results(np.concatenate(traj[name]), plan_targets)
        results = {m: results[m] for m in TABLE_METRICS}
        map_src, agent_src = _SOURCES[name]
        if name == "top" and base.lane_keep > 0:
            map_src = "predicted"  # lane keeping moved it by the predicted map
        out["rows"][name] = {
            "label": ROW_LABELS[name],
            "map": map_src,
            "agents": agent_src,
            "checks": checks[name],
            "changed_fraction": float(np.concatenate(changed[name]).mean()),
            "changed_vs_planner_fraction": float(np.concatenate(moved[name]).mean()),
            "planning": planning_tables(results, command, list(protocols)),
        }
    return out


def oracle_markdown(analyses: dict[str, dict], data: str = "", level: int = 2) -> str:
    """Markdown section of one or more :func:`oracle_selection` results (``{model name: result}``):
    per model the stp3 Table 1 rows (all samples) and the shares of plans that differ from the top
    score and from the planner's own selection."""
    h = "#" * level
    cols = ("1s", "2s", "3s", "avg")
    out = [
        f"{h} Selection with ground-truth perception (analysis)",
        "",
        "The planner runs on its inputs only; its candidates are then re-selected by UCAS (the planner's thresholds, all three "
        "checks) with the ground-truth map and/or agents in place of its predictions. An upper bound of what selection could gain "
        "with perfect perception, **not a model result**: do not put these rows in a results table." + (f" Data: {data}." if data else ""),
    ]
    for model, res in analyses.items():
        out += [
            "",
            f"**{model}**"
            + (f" (GT map scale b = {res['scale_m']:g} m, {res['num_candidates']} candidates per command)" if res["applicable"] else "")
            + ":",
            "",
        ]
        if not res["applicable"]:
            out.append(f"oracle selection not applicable: {res['reason']}.")
            continue
        head = (
            "| Selection | checks | "
            + " | ".join(f"{PLANNING_METRICS[m][0]} {c}" for m in TABLE_METRICS for c in cols)
            + " | changed vs top (%) | vs own (%) |"
        )
        out += [head, "|---|---|" + "---:|" * (len(TABLE_METRICS) * len(cols) + 2)]
        for row in res["rows"].values():
            table = row["planning"]["stp3"]["all"]
            cells = [_fmt(table[m]["columns"][c], PLANNING_METRICS[m][1]) for m in TABLE_METRICS for c in cols]
            out.append(
                f"| {row['label']} | {', '.join(row['checks']) or '–'} | "
                + " | ".join(cells)
                + f" | {100 * row['changed_fraction']:.1f} | {100 * row['changed_vs_planner_fraction']:.1f} |"
            )
        n = next(iter(res["rows"].values()))["planning"]["stp3"]["all"]["l2"]["num_scored"]
        out += ["", f"{PROTOCOL_NOTES['stp3']}; all samples, {n} scored."]
    return "\n".join(out) + "\n"


__all__ = [
    "oracle_map",
    "oracle_agents",
    "oracle_selection",
    "oracle_markdown",
    "not_applicable_reason",
    "check_scale",
    "ORACLE_ROWS",
    "PARK_DISTANCE",
]
