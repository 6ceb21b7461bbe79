"""Closed-loop evaluation: the planner drives its own plans through a scene of a real (or
procedural) log, and is scored in the style of nuPlan / NAVSIM (``docs/metrics.md``,
"Closed-loop").

One rollout, at the scene's 10 Hz::

    ego starts at the log's state at ``start_frame`` (1 s of logged history before it)
    every plan_interval (0.5 s):
        raster      <- the perception simulator rendered from the *simulated* ego pose, with the
                       (simulated) agent boxes of now, 0.5 s and 1.0 s ago
        ego_history <- the simulated past ego positions, in the simulated ego frame
        command     <- the nuScenes rule on the expert route: the logged ego path ahead of the
                       route point nearest the simulated ego, in the simulated ego frame (points
                       behind the simulated ego left out)
        plan        <- the policy (a planner: forward + its UCAS / CAS / top-score selection)
    every frame (10 Hz):
        pure pursuit (steering) + a speed law on the plan's timing (acceleration)
        -> kinematic bicycle model (rear-axle reference, exact arc integration)
        agents      <- their logs (non-reactive), or, with ``reactive``, vehicles behind the ego
                       on their logged path slow down for it with IDM car-following

Positions are metres in the world frame of the scene unless a name says ``ego``; yaw in radians
counter-clockwise; the ego reference point is the log's (rear-axle) point and its footprint is
the metric one (4.084 x 1.85 m, centre 0.5 m ahead).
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
import shapely
import torch

from .checkpoint import load_registered_model, run_label
from .config import from_dict
from .data.splits import load_scenes
from .geometry import wrap_angle, world_to_local
from .metrics.closed_loop import METRIC_COLUMNS, MetricConfig, aggregate_closed_loop, scene_metrics
from .scene import MapClass, Scene
from .sim.agents import IDMParams, ReactiveConfig, idm_accel, idm_desired_gap
from .sim.perception import PerceptionConfig
from .sim.rollout import ClosedLoopConfig, LogReplayPolicy, PlannerPolicy, PlanStep, Policy, PolicyContext, Rollout, simulate, simulate_many
from .sim.vehicle import ControllerConfig, VehicleConfig, actuate, bicycle_step, ego_footprint, forward_plan, tracking_command, world_to_local_batched

# The old name of the closed-loop mean over scenes (not uncad.metrics.aggregate, the open-loop protocols).
aggregate = aggregate_closed_loop


# ----------------------------------------------------------------------------------------------
# Pictures
# ----------------------------------------------------------------------------------------------


def rollout_figure(scene: Scene, rollout: Rollout, path: str | Path, title: str = "", score_min: float = 0.4) -> Path:
    """A picture strip of one rollout: a world-frame overview (drivable area, expert route, the
    simulated path coloured by speed, collisions and off-road frames marked) and one ego-frame
    panel per snapshot (the planner's map with its Laplace ellipses, detected agents, the
    candidates, the selected plan, the path actually driven over the next 3 s and the expert
    route). Saved as PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    from .viz import MAP_COLORS, draw_boxes, draw_drivable, draw_ego, draw_map, draw_trajectory, setup_bev_axes

    snaps = rollout.snapshots
    fig, axes = plt.subplots(1, 1 + len(snaps), figsize=(3.4 * (2 + len(snaps)), 5.6), squeeze=False, gridspec_kw=dict(width_ratios=[2.0] + [1.0] * len(snaps)))
    ax = axes[0, 0]
    ego = rollout.ego
    lo, hi = ego[:, :2].min(0) - 25, ego[:, :2].max(0) + 25
    # The overview is in the world frame: (x, y) plotted directly, equal aspect.
    if scene.drivable is not None:
        from matplotlib.patches import PathPatch
        from matplotlib.path import Path as MPath

        g = shapely.clip_by_rect(scene.drivable, lo[0], lo[1], hi[0], hi[1])
        for poly in getattr(g, "geoms", [g]):
            if poly.is_empty or poly.geom_type != "Polygon":
                continue
            rings = [np.asarray(poly.exterior.coords)] + [np.asarray(r.coords) for r in poly.interiors]
            codes = np.concatenate([[MPath.MOVETO] + [MPath.LINETO] * (len(r) - 2) + [MPath.CLOSEPOLY] for r in rings])
            ax.add_patch(PathPatch(MPath(np.concatenate(rings)[:, :2], codes), facecolor="#e8e8e8", edgecolor="#bbbbbb", lw=0.5, zorder=0))
    ax.plot(*scene.ego_xy[rollout.frames[0]:].T, color="#7f7f7f", ls="--", lw=1.5, label="expert (log)", zorder=2)
    sc = ax.scatter(ego[:, 0], ego[:, 1], c=ego[:, 3], s=4, cmap="viridis", zorder=3, label="simulated")
    fig.colorbar(sc, ax=ax, fraction=0.04, label="speed (m/s)")
    m = scene_metrics(scene, rollout)
    for e in m["events"]:
        j = int(e["frame"] - rollout.frames[0])
        ax.plot(*ego[j, :2], marker="x", color="red" if e["at_fault"] else "orange", ms=9, mew=2, zorder=5)
    offj = np.asarray(m["offroad_frames"], dtype=int) - rollout.frames[0]
    if len(offj):
        ax.scatter(ego[offj, 0], ego[offj, 1], s=10, color="#d62728", zorder=4, label="off-road")
    ax.set_aspect("equal")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.legend(fontsize=6, loc="best")
    ax.set_title(f"{title}\nscore {m['score']:.2f} progress {m['progress']:.2f} off-road {m['offroad_seconds']:.1f}s", fontsize=7)
    ax.tick_params(labelsize=6)

    for ax, (pi, step) in zip(axes[0, 1:], snaps):
        f = int(rollout.plan_frames[pi])
        j = f - int(rollout.frames[0])
        pose = ego[j, :3]
        to_ego = lambda p: world_to_local(p, pose[:2], float(pose[2]))  # noqa: E731
        setup_bev_axes(ax, title=f"t = {(f - rollout.frames[0]) * scene.dt:.1f} s, command {['RIGHT', 'LEFT', 'STRAIGHT'][int(rollout.commands[pi])]}")
        if scene.drivable is not None:
            patch = shapely.Point(pose[:2]).buffer(45.0)
            draw_drivable(ax, shapely.transform(shapely.intersection(scene.drivable, patch), to_ego))
        if step.map_points is not None:
            keep = step.map_scores[0].max(-1) >= score_min
            cls = step.map_scores[0].argmax(-1)
            draw_map(ax, step.map_points[0][keep], cls[keep], linewidth=1.0)
            if step.map_scale is not None:
                for mi in np.flatnonzero(keep & (cls != int(MapClass.PED_CROSSING))):
                    for (px, py), (bx, by) in zip(step.map_points[0, mi], step.map_scale[0, mi]):
                        # Plot axes are (y reversed, x): the ellipse's width is b_y, its height b_x.
                        ax.add_patch(Ellipse((py, px), 2 * by, 2 * bx, fill=False, ec=MAP_COLORS[MapClass(int(cls[mi]))], lw=0.4, alpha=0.6))
        if step.agent_boxes is not None:
            good = step.agent_scores[0] >= score_min
            draw_boxes(ax, step.agent_boxes[0][good], color="#17becf", fill_alpha=0.25)
        v = rollout.agent_valid[:, j]
        if v.any():
            local = to_ego(rollout.agent_xy[v, j])
            draw_boxes(ax, np.concatenate([local, wrap_angle(rollout.agent_yaw[v, j] - pose[2])[:, None], scene.agent_size[v]], 1), scene.agent_cls[v])
        if step.candidates is not None:
            for cand in step.candidates[0]:
                draw_trajectory(ax, cand, color="#1f77b4", lw=0.7, alpha=0.6, markersize=1)
        draw_trajectory(ax, to_ego(scene.ego_xy[f : f + 31]), color="#7f7f7f", ls="--", marker=None, lw=1.5)
        draw_trajectory(ax, to_ego(ego[j : j + 31, :2]), color="#2ca02c", marker=None, lw=2.0)
        draw_trajectory(ax, step.traj[0], color="#d62728", lw=1.6)
        draw_ego(ax, color="#2ca02c")
        ax.tick_params(labelsize=6)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------------
# Running a split and the CLI
# ----------------------------------------------------------------------------------------------


def evaluate_closed_loop(
    scenes: Sequence[Scene], policy: Policy, config: ClosedLoopConfig = ClosedLoopConfig(), figures: Optional[Path] = None, title: str = ""
) -> dict:
    """Roll ``policy`` out through every scene. Returns ``{"scenes": [per-scene metrics],
    "aggregate": means, "config": the resolved config, "sim_seconds", "wall_seconds"}``; with
    ``figures`` a picture strip per scene is written there."""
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
            rollout_figure(scene, roll, Path(figures) / f"{_safe(scene.metadata.scene_id)}.png", title=f"{title} {scene.metadata.scene_id}".strip())
    return dict(scenes=rows, aggregate=aggregate_closed_loop(rows), config=json.loads(json.dumps(asdict(config), default=str)), sim_seconds=sim_s, wall_seconds=wall_s)


def _override_rate(roll: Rollout) -> Optional[float]:
    """Share of plan steps where the selection overrode the top-scored plan (None: no record)."""
    flags = [bool(st.overridden[0]) for st in roll.steps if st.overridden is not None]
    return float(np.mean(flags)) if flags else None


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def report_markdown(report: dict, title: str) -> str:
    """The per-scene table and the aggregate row as markdown."""
    cols = ("score", "no_at_fault_collision", "drivable_compliance", "progress", "ttc_ok", "comfort_ok", "at_fault_collisions", "offroad_seconds", "offroad_metres", "distance", "override_rate")
    heads = ("score", "NC", "DAC", "EP", "TTC", "C", "at-fault", "off-road s", "off-road m", "driven m", "overridden")

    def fmt(v):
        return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else (f"{v:.2f}" if isinstance(v, float) else str(v))

    lines = [f"# {title}", "", "| scene | " + " | ".join(heads) + " |", "|---|" + "---|" * len(heads)]
    for r in report["scenes"]:
        lines.append(f"| {r['scene_id']} | " + " | ".join(fmt(r[c]) for c in cols) + " |")
    agg = report["aggregate"]
    lines.append("| **mean** | " + " | ".join(fmt(agg[c]) for c in cols) + " |")
    rt = report["sim_seconds"] / max(report["wall_seconds"], 1e-9)
    lines += ["", f"{agg['scenes']} scenes, {report['sim_seconds']:.1f} s simulated in {report['wall_seconds']:.1f} s ({rt:.1f}x real time)."]
    return "\n".join(lines) + "\n"


def _perception_from_state(state: dict) -> PerceptionConfig:
    """The perception config the checkpoint was trained with (its run config), else the default."""
    data = (state.get("config") or {}).get("data") or {}
    return from_dict(PerceptionConfig, data.get("perception") or {}, "checkpoint config data.perception")


def _cmd(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    if args.checkpoint == "log-replay":
        policy, perception, name = LogReplayPolicy(), PerceptionConfig(), "log replay (expert)"
    else:
        overrides = {} if args.selection == "own" else dict(ucas=args.selection == "ucas", cas=args.selection == "cas")
        model, state = load_registered_model(args.checkpoint, **overrides)
        name = run_label(state) + ("" if args.selection == "own" else f" (selection: {args.selection})")
        policy, perception = PlannerPolicy(model), _perception_from_state(state)
    cfg = ClosedLoopConfig(reactive=args.reactive, seconds=args.seconds, seed=args.seed, perception=perception)
    scenes = load_scenes(args.data)
    if args.limit > 0:
        scenes = scenes[: args.limit]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = evaluate_closed_loop(scenes, policy, cfg, figures=None if args.no_figures else out / "rollouts", title=name)
    report.update(checkpoint=str(args.checkpoint), model=name, data=args.data)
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
    p.add_argument("--reactive", action="store_true", help="vehicles behind the ego on their path keep distance (IDM) instead of replaying their logs")
    p.add_argument("--out", default="runs/closed_loop", help="output folder (default runs/closed_loop)")
    p.add_argument("--seconds", type=float, default=None, help="simulate at most this many seconds per scene (default: the whole log)")
    p.add_argument("--selection", choices=("own", "top", "cas", "ucas"), default="own",
                   help="plan selection: the checkpoint's own (default), the top score, agent-only CAS or UCAS (needs a MUE model); same weights")
    p.add_argument("--seed", type=int, default=0, help="perception degradation seed")
    p.add_argument("--limit", type=int, default=0, help="only the first N scenes (0 = all)")
    # One thread: a batch of a few scenes is too small to split, and on a busy 2-core machine a
    # second thread spins more than it computes (benchmarks/RESULTS.md, "Closed loop").
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--no-figures", action="store_true", help="skip the rollout pictures")
    p.set_defaults(func=_cmd)


__all__ = [
    "VehicleConfig", "ControllerConfig", "ReactiveConfig", "MetricConfig", "ClosedLoopConfig", "IDMParams", "world_to_local_batched",
    "bicycle_step", "actuate", "forward_plan", "tracking_command", "idm_accel", "idm_desired_gap", "PlanStep", "PolicyContext", "Policy", "PlannerPolicy", "LogReplayPolicy",
    "Rollout", "simulate", "simulate_many", "scene_metrics", "aggregate", "ego_footprint", "rollout_figure", "evaluate_closed_loop", "report_markdown",
    "METRIC_COLUMNS", "register",
]
