"""``uncad closed-loop``: drive a planner (or the log replay) through scenes in closed loop and
score it in the style of nuPlan / NAVSIM (``docs/metrics.md``, "Closed-loop"). A thin command
over the library:

    uncad.sim.vehicle        VehicleConfig, ControllerConfig, bicycle_step, actuate, forward_plan,
                             tracking_command, ego_footprint: the ego car and its controller
    uncad.sim.agents         ReactiveConfig, ReactiveAgents, idm_desired_gap, idm_accel: the other road users
    uncad.sim.rollout        ClosedLoopConfig, PlanStep, PolicyContext, Policy, PlannerPolicy,
                             LogReplayPolicy, Rollout, simulate, simulate_many: the rollout
    uncad.metrics.closed_loop  MetricConfig, METRIC_COLUMNS, one function per term (no_collision,
                             drivable_compliance, ego_progress, time_to_collision, comfort),
                             scene_metrics, aggregate_closed_loop
    uncad.viz_closed_loop    rollout_figure (draws the metrics row it is given)

This module keeps :func:`evaluate_closed_loop` (a split's rollouts, metrics rows and figures),
:func:`report_markdown` and the CLI, and re-exports the names above so that
``from uncad.closed_loop import simulate, scene_metrics, ...`` keeps working; ``aggregate`` is
:func:`uncad.metrics.closed_loop.aggregate_closed_loop` under its old name (not to be confused
with :func:`uncad.metrics.aggregate`, the open-loop protocols).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from .checkpoint import load_registered_model, run_label
from .data.sources import add_perception_argument, evaluation_perception
from .data.splits import load_scenes
from .metrics.closed_loop import METRIC_COLUMNS, MetricConfig, aggregate_closed_loop, scene_metrics
from .errors import ConfigError
from .outputs import safe_filename
from .scene import Scene
from .selection import SelectionConfig, add_selection_arguments, apply_selection, selection_from_args, selection_label, selection_record
from .sim.agents import IDMParams, ReactiveConfig, idm_accel, idm_desired_gap
from .sim.rollout import ClosedLoopConfig, LogReplayPolicy, PlannerPolicy, PlanStep, Policy, PolicyContext, Rollout, simulate, simulate_many
from .sim.vehicle import (
    ControllerConfig,
    VehicleConfig,
    actuate,
    bicycle_step,
    ego_footprint,
    forward_plan,
    tracking_command,
    world_to_local_batched,
)
from .viz_closed_loop import rollout_figure

# The old name of the closed-loop mean over scenes.
aggregate = aggregate_closed_loop


def evaluate_closed_loop(
    scenes: Sequence[Scene], policy: Policy, config: ClosedLoopConfig = ClosedLoopConfig(), figures: Optional[Path] = None, title: str = ""
) -> dict:
    """Roll ``policy`` out through every scene. Returns ``{"scenes": [per-scene metrics],
    "aggregate": means, "config": the resolved config, "sim_seconds", "wall_seconds"}``; with
    ``figures`` a picture strip per scene is written there, drawn from the scene's row (so from
    ``config.metrics``)."""
    rows, sim_s, wall_s = [], 0.0, 0.0
    t0 = time.perf_counter()
    rolls = simulate_many(scenes, policy, config)
    wall_s = time.perf_counter() - t0
    for scene, roll in zip(scenes, rolls):
        row = scene_metrics(scene, roll, config.metrics, config.vehicle)
        row["plans"] = int(len(roll.plan_frames))
        row["commands"] = np.bincount(roll.commands, minlength=3).tolist()
        row["override_rate"] = _override_rate(roll)
        rows.append(row)
        sim_s += roll.seconds
        if figures is not None:
            rollout_figure(
                scene,
                roll,
                Path(figures) / safe_filename(f"{scene.metadata.scene_id}.png"),
                title=f"{title} {scene.metadata.scene_id}".strip(),
                metrics=row,
            )
    return dict(
        scenes=rows,
        aggregate=aggregate_closed_loop(rows),
        config=json.loads(json.dumps(asdict(config), default=str)),
        sim_seconds=sim_s,
        wall_seconds=wall_s,
    )


def _override_rate(roll: Rollout) -> Optional[float]:
    """Share of plan steps where the selection overrode the top-scored plan (None: no record)."""
    flags = [bool(st.overridden[0]) for st in roll.steps if st.overridden is not None]
    return float(np.mean(flags)) if flags else None


def report_markdown(report: dict, title: str) -> str:
    """The per-scene table and the aggregate row as markdown."""
    cols = (
        "score",
        "no_at_fault_collision",
        "drivable_compliance",
        "progress",
        "ttc_ok",
        "comfort_ok",
        "at_fault_collisions",
        "offroad_seconds",
        "offroad_metres",
        "distance",
        "override_rate",
    )
    heads = ("score", "NC", "DAC", "EP", "TTC", "C", "at-fault", "off-road s", "off-road m", "driven m", "overridden")

    def fmt(v):
        return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else (f"{v:.2f}" if isinstance(v, float) else str(v))

    lines = [f"# {title}", "", "| scene | " + " | ".join(heads) + " |", "|---|" + "---|" * len(heads)]
    for r in report["scenes"]:
        lines.append(f"| {r['scene_id']} | " + " | ".join(fmt(r[c]) for c in cols) + " |")
    agg = report["aggregate"]
    lines.append("| **mean** | " + " | ".join(fmt(agg[c]) for c in cols) + " |")
    rt = report["sim_seconds"] / max(report["wall_seconds"], 1e-9)
    lines += [
        "",
        f"{agg['scenes']} scenes, {report['sim_seconds']:.1f} s simulated in {report['wall_seconds']:.1f} s ({rt:.1f}x real time).",
    ]
    return "\n".join(lines) + "\n"


def _cmd(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    selection = selection_from_args(args)
    selection_info: dict = {}
    if args.checkpoint == "log-replay":
        if selection != SelectionConfig():
            raise ConfigError("--selection: log-replay drives the logged path; expected no selection settings")
        policy, perception, name = LogReplayPolicy(), evaluation_perception(args.perception), "log replay (expert)"
    else:
        model, state = load_registered_model(args.checkpoint)
        apply_selection(model, selection)
        label = selection_label(selection)
        name = run_label(state) + (f" ({label})" if label else "")
        policy, perception, selection_info = PlannerPolicy(model), evaluation_perception(args.perception, [state]), selection_record(model)
    cfg = ClosedLoopConfig(reactive=args.reactive, seconds=args.seconds, seed=args.seed, perception=perception)
    scenes = load_scenes(args.data)
    if args.limit > 0:
        scenes = scenes[: args.limit]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = evaluate_closed_loop(scenes, policy, cfg, figures=None if args.no_figures else out / "rollouts", title=name)
    report.update(checkpoint=str(args.checkpoint), model=name, data=args.data, perception=args.perception, selection=selection_info)
    title = f"Closed loop: {name} on {args.data} ({'reactive' if args.reactive else 'non-reactive'} agents)"
    (out / "report.json").write_text(json.dumps(report, indent=1, default=str))
    md = report_markdown(report, title)
    (out / "report.md").write_text(md)
    print(md)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "closed-loop",
        help="drive a planner through scenes in closed loop and score it (nuPlan/NAVSIM style)",
        description="Closed-loop evaluation: the planner drives its own plans (kinematic bicycle + tracking controller at 10 Hz, "
        "replanning every 0.5 s from perception rendered at the simulated pose); writes report.json, report.md and one picture strip per scene.",
    )
    p.add_argument("checkpoint", help="checkpoint folder (or run folder), or 'log-replay' for the expert reference")
    p.add_argument("--data", required=True, help="scenes: real-train | real-val | procedural:N:SEED | procedural-sharp:N:SEED | a path")
    p.add_argument(
        "--reactive", action="store_true", help="vehicles behind the ego on their path keep distance (IDM) instead of replaying their logs"
    )
    p.add_argument("--out", default="runs/closed_loop", help="output folder (default runs/closed_loop)")
    p.add_argument("--seconds", type=float, default=None, help="simulate at most this many seconds per scene (default: the whole log)")
    add_selection_arguments(p)  # e.g. --selection top: the same weights with the top-scored plan
    add_perception_argument(
        p,
        "degradation preset of the raster rendered at the simulated pose, on the raster geometry the "
        "checkpoint was trained on (as uncad eval)",
    )
    p.add_argument("--seed", type=int, default=0, help="perception degradation seed")
    p.add_argument("--limit", type=int, default=0, help="only the first N scenes (0 = all)")
    # One thread: a batch of a few scenes is too small to split, and on a busy 2-core machine a
    # second thread spins more than it computes (benchmarks/RESULTS.md, "Closed loop").
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--no-figures", action="store_true", help="skip the rollout pictures")
    p.set_defaults(func=_cmd)


__all__ = [
    "VehicleConfig",
    "ControllerConfig",
    "ReactiveConfig",
    "MetricConfig",
    "ClosedLoopConfig",
    "IDMParams",
    "bicycle_step",
    "actuate",
    "forward_plan",
    "tracking_command",
    "world_to_local_batched",
    "idm_accel",
    "idm_desired_gap",
    "PlanStep",
    "PolicyContext",
    "Policy",
    "PlannerPolicy",
    "LogReplayPolicy",
    "Rollout",
    "simulate",
    "simulate_many",
    "scene_metrics",
    "aggregate",
    "aggregate_closed_loop",
    "ego_footprint",
    "rollout_figure",
    "evaluate_closed_loop",
    "report_markdown",
    "METRIC_COLUMNS",
    "register",
]
