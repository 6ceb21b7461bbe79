"""``uncad closed-loop``: drive a planner (or the log replay) through scenes in closed loop and
score it in the style of nuPlan / NAVSIM (``docs/metrics.md``, "Closed-loop"). A thin command
over the library:

    uncad.sim.vehicle        VehicleConfig, ControllerConfig, bicycle_step, actuate, forward_plan,
                             tracking_command, ego_footprint: the ego car and its controller
    uncad.sim.agents         ReactiveConfig, ReactiveAgents, idm_desired_gap, idm_accel: the other road users
    uncad.sim.rollout        ClosedLoopConfig, PlannerOutput, PolicyContext, Policy, PlannerPolicy,
                             LogReplayPolicy, Rollout, simulate, simulate_many: the rollout
    uncad.metrics.closed_loop  MetricConfig, METRIC_COLUMNS, one function per term (no_collision,
                             drivable_compliance, ego_progress, time_to_collision, comfort),
                             scene_metrics, aggregate_closed_loop
    uncad.sim.perturb        StartPerturbation, RolloutStart, PerturbationSpec, parse_perturbation:
                             perturbed starts (``--perturb``; docs/closed_loop.md)
    uncad.metrics.compare    paired_closed_loop: two reports paired rollout by rollout (``--versus``, ``--compare``)
    uncad.viz_closed_loop    rollout_figure (draws the metrics row it is given), comparison_figure

This module keeps :func:`evaluate_closed_loop` (a split's rollouts, metrics rows and figures),
:func:`closed_loop_markdown` and the CLI, and re-exports the names above so that
``from uncad.closed_loop import simulate, scene_metrics, ...`` keeps working; ``aggregate`` is
:func:`uncad.metrics.closed_loop.aggregate_closed_loop` under its old name (not to be confused
with :func:`uncad.metrics.aggregate`, the open-loop protocols).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from .checkpoint import load_registered_model, run_label
from .data.sources import add_perception_argument, evaluation_perception
from .data.splits import load_scenes
from .metrics.closed_loop import METRIC_COLUMNS, MetricConfig, aggregate_closed_loop, scene_metrics
from .metrics.compare import CLOSED_LOOP_PAIRED, paired_closed_loop
from .errors import ConfigError
from .outputs import safe_filename
from .scene import Scene
from .selection import (
    SelectionConfig,
    add_selection_arguments,
    apply_selection,
    selection_from_args,
    selection_label,
    selection_record,
)
from .sim.agents import IDMParams, ReactiveConfig, idm_accel, idm_desired_gap
from .sim.perturb import PRESETS, PerturbationSpec, RolloutStart, StartPerturbation, parse_perturbation
from .sim.rollout import (
    ClosedLoopConfig,
    LogReplayPolicy,
    PlannerPolicy,
    PlannerOutput,
    Policy,
    PolicyContext,
    Rollout,
    benchmark_starts,
    simulate,
    simulate_many,
)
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
from .viz_closed_loop import comparison_figure, rollout_figure

# The old name of the closed-loop mean over scenes.
aggregate = aggregate_closed_loop


def evaluate_closed_loop(
    scenes: Sequence[Scene],
    policy: Policy,
    config: ClosedLoopConfig = ClosedLoopConfig(),
    figures: Optional[Path] = None,
    title: str = "",
    perturb: Optional[PerturbationSpec] = None,
    keep: Optional[list] = None,
    batch: int = 16,
) -> dict:
    """Roll ``policy`` out through every scene. Returns ``{"scenes": [per-rollout metrics],
    "aggregate": means, "config": the resolved config, "sim_seconds", "wall_seconds"}``; with
    ``figures`` a picture strip per rollout is written there, drawn from the rollout's row (so
    from ``config.metrics``).

    ``perturb``: a perturbed-start benchmark (:mod:`uncad.sim.perturb`): every scene is rolled
    out from each of its starts; each row then also holds ``rollout`` (the start's name),
    ``start_s``, ``draw`` and ``perturbation`` (lateral_m, heading_deg, speed_scale), and the
    report ``benchmark`` (the spec, the rollouts, the start times left out), ``by_scene`` and
    ``by_perturbation`` (means over the rollouts of each). ``keep``: a list the
    :class:`Rollout` objects are appended to (for :func:`comparison_figure`; without their
    ``steps``, the snapshots kept). ``batch``: rollouts driven in one lockstep batch (bounds the
    memory; the rollouts depend on it only through the float rounding of a batched forward)."""
    if int(batch) != batch or batch < 1:
        raise ConfigError(f"--batch: expected a positive integer, got {batch!r}")
    rows, sim_s = [], 0.0
    starts, left_out = None, []
    if perturb is not None:
        scenes, starts, left_out = benchmark_starts(scenes, perturb, config)
        if not scenes:
            raise ConfigError(f"--perturb: expected at least one rollout, got none ({'; '.join(left_out) or 'no scenes'})")
    wall_s = 0.0
    for i in range(0, len(scenes), batch):
        t0 = time.perf_counter()
        chunk = simulate_many(scenes[i : i + batch], policy, config, None if starts is None else starts[i : i + batch])
        wall_s += time.perf_counter() - t0
        for scene, roll in zip(scenes[i : i + batch], chunk):
            row = scene_metrics(scene, roll, config.metrics, config.vehicle)
            if roll.start is not None:
                rec = roll.start.record()
                row.update(rollout=rec.pop("rollout"), start_s=rec.pop("start_s"), draw=rec.pop("draw"))
                row["perturbation"] = {k: rec[k] for k in ("lateral_m", "heading_deg", "speed_scale")}
            row["plans"] = int(len(roll.plan_frames))
            row["commands"] = np.bincount(roll.commands, minlength=3).tolist()
            row["override_rate"] = _override_rate(roll)
            rows.append(row)
            sim_s += roll.seconds
            if figures is not None:
                rollout_figure(
                    scene, roll, Path(figures) / safe_filename(f"{roll.name}.png"), title=f"{title} {roll.name}".strip(), metrics=row
                )
            if keep is not None:  # the pictures need the snapshots only
                keep.append(replace(roll, steps=[]))
    report = dict(
        scenes=rows,
        aggregate=aggregate_closed_loop(rows),
        config=json.loads(json.dumps(asdict(config), default=str)),
        sim_seconds=sim_s,
        wall_seconds=wall_s,
    )
    if perturb is not None:
        report["benchmark"] = dict(perturb.record(), rollouts=len(rows), left_out=left_out)
        report["by_scene"] = _group(rows, lambda r: r["scene_id"])
        report["by_perturbation"] = _group(rows, lambda r: StartPerturbation(**r["perturbation"]).label if r["draw"] is None else "draws")
    return report


def _group(rows: Sequence[dict], key) -> dict:
    groups: dict = {}
    for r in rows:
        groups.setdefault(key(r), []).append(r)
    return {k: aggregate_closed_loop(v) for k, v in groups.items()}


def _override_rate(roll: Rollout) -> Optional[float]:
    """Share of plan steps where the selection overrode the top-scored plan (None: no record)."""
    flags = [bool(st.changed[0]) for st in roll.steps if st.changed is not None]
    return float(np.mean(flags)) if flags else None


_MD_COLS = (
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
_MD_HEADS = ("score", "NC", "DAC", "EP", "TTC", "C", "at-fault", "off-road s", "off-road m", "driven m", "overridden")


def _fmt(v) -> str:
    return "–" if v is None or (isinstance(v, float) and math.isnan(v)) else (f"{v:.2f}" if isinstance(v, float) else str(v))


def _md_table(first: str, rows: Sequence[tuple[str, dict]]) -> list[str]:
    lines = [f"| {first} | " + " | ".join(_MD_HEADS) + " |", "|---|" + "---|" * len(_MD_HEADS)]
    return lines + [f"| {name} | " + " | ".join(_fmt(r.get(c)) for c in _MD_COLS) + " |" for name, r in rows]


def closed_loop_markdown(report: dict, title: str) -> str:
    """The per-scene (per-rollout, with a perturbed-start benchmark) table and the aggregate row
    as markdown; with a benchmark also the means per perturbation and per scene."""
    bench = report.get("benchmark")
    rows = [(r.get("rollout", r["scene_id"]), r) for r in report["scenes"]]
    lines = [f"# {title}", ""] + _md_table("rollout" if bench else "scene", rows + [("**mean**", report["aggregate"])])
    agg = report["aggregate"]
    rt = report["sim_seconds"] / max(report["wall_seconds"], 1e-9)
    what = f"{agg['scenes']} rollouts" if bench else f"{agg['scenes']} scenes"
    lines += ["", f"{what}, {report['sim_seconds']:.1f} s simulated in {report['wall_seconds']:.1f} s ({rt:.1f}x real time)."]
    if bench:
        lines += ["", f"Benchmark {bench['name'] or 'custom'}: `--perturb {bench['spec']}`."]
        lines += [f"Left out: {x}." for x in bench["left_out"]]
        lines += ["", "## Mean per perturbation", ""] + _md_table("perturbation", list(report["by_perturbation"].items()))
        lines += ["", "## Mean per scene", ""] + _md_table("scene", list(report["by_scene"].items()))
    return "\n".join(lines) + "\n"


def paired_markdown(paired: dict, base: str, other: str) -> str:
    """Markdown of :func:`uncad.metrics.compare.paired_closed_loop`: one row per metric."""
    lines = [
        f"| metric | {base} | {other} | difference | 95 % CI | P(diff < 0) | P(diff > 0) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for m, r in paired["metrics"].items():
        if r.get("left_out"):
            lines.append(f"| {m} | – | – | – | {r['left_out']} | – | – |")
            continue
        lo, hi = r["ci95"]
        lines.append(
            f"| {m} | {r['base']:.3f} | {r['other']:.3f} | {r['diff']:+.3f} | [{lo:+.3f}, {hi:+.3f}] | {r['p_lower']:.3f} | "
            f"{r['p_higher']:.3f} |"
        )
    lines += [
        "",
        f"Difference = {other} − {base}, paired over {paired['rollouts']} rollouts (the same starts) of {paired['logs']} logs; "
        f"95 % CI = percentile interval of a block bootstrap with {paired['blocks']} blocks (one per log); P = share of the "
        "draws. Higher is better for score, lower for off-road seconds and at-fault collisions.",
    ]
    return "\n".join(lines) + "\n"


def _policy(checkpoint: str, selection: SelectionConfig) -> tuple[Policy, Optional[dict], str, dict]:
    """``(policy, checkpoint state or None, name, selection record)`` of a checkpoint or ``log-replay``."""
    if checkpoint == "log-replay":
        if selection != SelectionConfig():
            raise ConfigError("--selection: log-replay drives the logged path; expected no selection settings")
        return LogReplayPolicy(), None, "log replay (expert)", {}
    model, state = load_registered_model(checkpoint)
    apply_selection(model, selection)
    label = selection_label(selection)
    return PlannerPolicy(model), state, run_label(state) + (f" ({label})" if label else ""), selection_record(model)


def _write_report(out: Path, report: dict, title: str) -> str:
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=1, default=str))
    md = closed_loop_markdown(report, title)
    (out / "report.md").write_text(md)
    return md


def _strips(out: Path, scenes: Sequence[Scene], runs: Sequence[tuple[str, list, dict]], count: int) -> list[Path]:
    """Comparison strips of the rollouts two runs share: every one (``count`` < 0) or the
    ``count`` whose scores differ most. ``runs``: (label, rollouts, report) per planner."""
    (la, ra, pa), (lb, rb, pb) = runs
    by_id = {s.metadata.scene_id: s for s in scenes}
    rows_a = {r.get("rollout", r["scene_id"]): r for r in pa["scenes"]}
    rows_b = {r.get("rollout", r["scene_id"]): r for r in pb["scenes"]}
    rolls_b = {r.name: r for r in rb}
    pairs = [(a, rolls_b[a.name]) for a in ra if a.name in rolls_b]
    if count >= 0:
        pairs = sorted(pairs, key=lambda p: -abs(rows_a[p[0].name]["score"] - rows_b[p[0].name]["score"]))[:count]
    return [
        comparison_figure(
            by_id[a.scene_id], [(la, a, rows_a[a.name]), (lb, b, rows_b[a.name])], out / safe_filename(f"{a.name}.png"), title=a.name
        )
        for a, b in pairs
    ]


def _read_report(path: str) -> dict:
    try:
        report = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(
            f"--compare {path}: expected a closed-loop report.json, got invalid JSON ({exc.msg}, line {exc.lineno})"
        ) from None
    if not isinstance(report, dict) or "scenes" not in report:
        raise ConfigError(f"--compare {path}: expected a closed-loop report.json (with 'scenes'), got another file")
    return report


def _cmd(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    spec = parse_perturbation(args.perturb)
    if args.versus and args.compare:
        raise ConfigError("--compare: expected either --versus CHECKPOINT or --compare REPORT, got both")
    seconds = args.seconds
    if spec is not None and spec.seconds is not None:
        if seconds is not None and seconds != spec.seconds:
            raise ConfigError(
                f"--seconds: the --perturb spec sets seconds={spec.seconds:g}; expected no --seconds or the same, got {seconds:g}"
            )
        seconds = spec.seconds
    other = _read_report(args.compare) if args.compare else None
    selection = selection_from_args(args)
    policy, state, name, selection_info = _policy(args.checkpoint, selection)
    if args.versus_selection and not args.versus:
        raise ConfigError("--versus-selection: expected --versus CHECKPOINT with it")
    # both planners get the --selection settings (each its own rule unless one is set), as `uncad
    # demo` gives every model; --versus-selection items go on top for the second alone
    versus_selection = selection_from_args(args, extra=args.versus_selection) if args.versus_selection else selection
    if args.versus == "log-replay":
        versus_selection = SelectionConfig()
    versus = _policy(args.versus, versus_selection) if args.versus else None
    states = [st for st in (state, versus[1] if versus else None) if st is not None]
    cfg = ClosedLoopConfig(
        reactive=args.reactive, seconds=seconds, seed=args.seed, perception=evaluation_perception(args.perception, states)
    )
    scenes = load_scenes(args.data)
    if args.limit > 0:
        scenes = scenes[: args.limit]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    agents = "reactive" if args.reactive else "non-reactive"
    bench = "" if spec is None else f", perturbed starts {spec.name or 'custom'}"
    runs = []
    for ckpt, (pol, _, label, sel), folder in [(args.checkpoint, (policy, state, name, selection_info), out)] + (
        [(args.versus, versus, out / "versus")] if versus else []
    ):
        keep: list = []
        figures = None if args.no_figures or versus else folder / "rollouts"
        report = evaluate_closed_loop(
            scenes, pol, cfg, figures=figures, title=label, perturb=spec, keep=keep if versus else None, batch=args.batch
        )
        report.update(checkpoint=str(ckpt), model=label, data=args.data, perception=args.perception, selection=sel)
        md = _write_report(folder, report, f"Closed loop: {label} on {args.data} ({agents} agents{bench})")
        runs.append((label, keep, report))
        print(md)
    if versus or other is not None:
        base_label, base = runs[0][0], runs[0][2]
        other_label, other = (runs[1][0], runs[1][2]) if versus else (str(other.get("model", args.compare)), other)
        paired = paired_closed_loop(base, other, CLOSED_LOOP_PAIRED, seed=args.seed)
        paired.update(base=base_label, other=other_label)
        (out / "paired.json").write_text(json.dumps(paired, indent=1))
        md = paired_markdown(paired, base_label, other_label)
        (out / "paired.md").write_text(md)
        print(md)
    if versus:
        count = args.strips if args.strips >= 0 else (0 if args.no_figures else -1)
        if count:
            _strips(out / "strips", scenes, runs, count)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    presets = ", ".join(f"{k} ({v.canonical})" for k, v in PRESETS.items())
    p = sub.add_parser(
        "closed-loop",
        help="drive a planner through scenes in closed loop and score it (nuPlan/NAVSIM style)",
        description="Closed-loop evaluation: the planner drives its own plans (kinematic bicycle + tracking controller at 10 Hz, "
        "replanning every 0.5 s from perception rendered at the simulated pose); writes report.json, report.md and one picture strip "
        "per rollout. --perturb runs every scene from several perturbed starts (lateral offset, heading, speed; the same starts for "
        "every planner); --versus runs a second checkpoint on the same starts and pairs the two (paired.md, strips/); "
        "docs/closed_loop.md.",
    )
    p.add_argument("checkpoint", help="checkpoint folder (or run folder), or 'log-replay' for the expert reference")
    p.add_argument("--data", required=True, help="scenes: real-train | real-val | procedural:N:SEED | procedural-sharp:N:SEED | a path")
    p.add_argument(
        "--reactive", action="store_true", help="vehicles behind the ego on their path keep distance (IDM) instead of replaying their logs"
    )
    p.add_argument("--out", default="runs/closed_loop", help="output folder (default runs/closed_loop)")
    p.add_argument("--seconds", type=float, default=None, help="simulate at most this many seconds per scene (default: the whole log)")
    p.add_argument(
        "--perturb",
        action="append",
        default=[],
        metavar="SPEC",
        help="perturbed starts, repeatable: a preset first, then KEY=V[,V...] items: lateral= metres left (+) in [-3, 3], "
        "heading= degrees left (+) in [-30, 30], speed= scale in [0, 2], design=grid|axes|draws, draws=N, seed=S, "
        f"start= seconds of log, seconds= rollout length. Presets: {presets}",
    )
    p.add_argument(
        "--versus",
        default="",
        metavar="CHECKPOINT",
        help="also drive this checkpoint on the same starts, with the same --selection settings (its own rule unless "
        "--selection sets one; --versus-selection changes them for it alone): OUT/versus/report.*, OUT/paired.md "
        "(difference versus - checkpoint, 95 %% CI blocked by log), comparison strips OUT/strips/",
    )
    p.add_argument(
        "--versus-selection",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="with --versus: selection items for the --versus checkpoint alone, on top of --selection "
        "(e.g. --versus CKPT --versus-selection lane_keep=0: the same weights with and without lane keeping)",
    )
    p.add_argument(
        "--compare", default="", metavar="REPORT", help="pair this run with an earlier report.json of the same benchmark (OUT/paired.md)"
    )
    p.add_argument(
        "--strips",
        type=int,
        default=-1,
        help="with --versus: draw the N starts whose scores differ most (default: all, none with --no-figures)",
    )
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
    p.add_argument("--batch", type=int, default=16, help="rollouts driven in one lockstep batch (default 16; bounds the memory)")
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
    "PlannerOutput",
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
    "comparison_figure",
    "StartPerturbation",
    "RolloutStart",
    "PerturbationSpec",
    "parse_perturbation",
    "benchmark_starts",
    "paired_closed_loop",
    "evaluate_closed_loop",
    "closed_loop_markdown",
    "paired_markdown",
    "METRIC_COLUMNS",
    "register",
]
