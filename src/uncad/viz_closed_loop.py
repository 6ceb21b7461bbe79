"""The picture strip of one closed-loop rollout (:mod:`uncad.sim.rollout`), beside the other
figures (:mod:`uncad.viz` helpers, :mod:`uncad.viz_figures` open-loop comparisons): a
world-frame overview and ego-frame panels at the rollout's snapshots, drawn with the
:mod:`uncad.viz` helpers (x forward up, y left to the left).

The overview's marks and title come from the metrics row the caller gives
(:func:`uncad.metrics.closed_loop.scene_metrics` with the run's own configs), so a figure always
agrees with the report it belongs to.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import shapely

from .errors import ContractError
from .geometry import world_to_local, wrap_angle
from .scene import MapClass, Scene
from .sim.rollout import Rollout
from . import palette
from .viz import MAP_COLORS, draw_boxes, draw_drivable, draw_ego, draw_map, draw_trajectory, setup_bev_axes

# What the overview reads of a metrics row.
ROW_KEYS = ("scene_id", "score", "progress", "offroad_seconds", "events", "offroad_frames")


def _check_row(rollout: Rollout, metrics: dict, where: str) -> None:
    missing = [k for k in ROW_KEYS if k not in metrics]
    if missing:
        raise ContractError(f"{where} metrics: expected a scene_metrics row with {', '.join(ROW_KEYS)}, missing {', '.join(missing)}")
    if metrics["scene_id"] != rollout.scene_id:
        raise ContractError(f"{where} metrics: expected the row of scene {rollout.scene_id!r}, got {metrics['scene_id']!r}")


def _strip_axes(rows: int, snaps: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        rows, 1 + snaps, figsize=(3.4 * (2 + snaps), 5.6 * rows), squeeze=False, gridspec_kw=dict(width_ratios=[2.0] + [1.0] * snaps)
    )
    return plt, fig, axes


def _save(plt, fig, path: str | Path) -> Path:
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def rollout_figure(scene: Scene, rollout: Rollout, path: str | Path, title: str = "", score_min: float = 0.4, *, metrics: dict) -> Path:
    """A picture strip of one rollout: a world-frame overview (drivable area, expert route, the
    simulated path coloured by speed, collisions and off-road frames marked) and one ego-frame
    panel per snapshot (the planner's map with its Laplace ellipses, detected agents, the
    candidates, the selected plan, the path actually driven over the next 3 s and the expert
    route). Saved as PNG at ``path``.

    ``metrics`` is this rollout's row of :func:`uncad.metrics.closed_loop.scene_metrics` (computed
    with the run's ``MetricConfig``): the collision marks (red at fault, orange not), the off-road
    frames and the title's score, progress and off-road seconds are read from it, never
    recomputed. ``score_min``: predicted map elements and agents drawn (max class score).
    """
    _check_row(rollout, metrics, "rollout_figure")
    plt, fig, axes = _strip_axes(1, len(rollout.snapshots))
    _draw_overview(fig, axes[0, 0], scene, rollout, title, metrics, _limits([rollout]))
    _draw_snapshots(axes[0, 1:], scene, rollout, score_min)
    return _save(plt, fig, path)


def comparison_figure(
    scene: Scene, runs: Sequence[tuple[str, Rollout, dict]], path: str | Path, title: str = "", score_min: float = 0.4
) -> Path:
    """Several planners' rollouts of one start, one :func:`rollout_figure` strip per row (same
    overview extent, snapshots at the same plan steps when the rollouts have as many plans).
    ``runs``: ``(label, rollout, its scene_metrics row)`` per planner, all from the same scene and
    start (the same :attr:`Rollout.name`). Saved as PNG at ``path``."""
    if not runs:
        raise ContractError("comparison_figure runs: expected at least one (label, rollout, metrics row), got none")
    names = {r.name for _, r, _ in runs}
    if len(names) != 1:
        raise ContractError(f"comparison_figure runs: expected rollouts of one start, got {', '.join(sorted(names))}")
    for label, roll, row in runs:
        _check_row(roll, row, f"comparison_figure[{label}]")
    plt, fig, axes = _strip_axes(len(runs), max(len(r.snapshots) for _, r, _ in runs))
    lims = _limits([r for _, r, _ in runs])
    for i, (label, roll, row) in enumerate(runs):
        _draw_overview(fig, axes[i, 0], scene, roll, f"{title}\n{label}".strip(), row, lims)
        _draw_snapshots(axes[i, 1:], scene, roll, score_min)
        for ax in axes[i, 1 + len(roll.snapshots) :]:
            ax.axis("off")
    return _save(plt, fig, path)


def _limits(rollouts: Sequence[Rollout]) -> tuple[np.ndarray, np.ndarray]:
    xy = np.concatenate([r.ego[:, :2] for r in rollouts])
    return xy.min(0) - 25, xy.max(0) + 25


def _draw_overview(fig, ax, scene: Scene, rollout: Rollout, title: str, m: dict, lims: tuple[np.ndarray, np.ndarray]) -> None:
    ego = rollout.ego
    lo, hi = lims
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
            ax.add_patch(
                PathPatch(
                    MPath(np.concatenate(rings)[:, :2], codes),
                    facecolor=palette.DRIVABLE,
                    edgecolor=palette.DRIVABLE_EDGE,
                    lw=0.5,
                    zorder=0,
                )
            )
    ax.plot(*scene.ego_xy[rollout.frames[0] :].T, color=palette.GT, ls="--", lw=1.5, label="expert (log)", zorder=2)
    sc = ax.scatter(ego[:, 0], ego[:, 1], c=ego[:, 3], s=4, cmap="viridis", zorder=3, label="simulated")
    fig.colorbar(sc, ax=ax, fraction=0.04, label="speed (m/s)")
    for e in m["events"]:
        j = int(e["frame"] - rollout.frames[0])
        ax.plot(*ego[j, :2], marker="x", color=palette.AT_FAULT if e["at_fault"] else palette.NOT_AT_FAULT, ms=9, mew=2, zorder=5)
    offj = np.asarray(m["offroad_frames"], dtype=int) - rollout.frames[0]
    if len(offj):
        ax.scatter(ego[offj, 0], ego[offj, 1], s=10, color=palette.AT_FAULT, zorder=4, label="off-road")
    ax.set_aspect("equal")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.legend(fontsize=6, loc="best")
    ax.set_title(f"{title}\nscore {m['score']:.2f} progress {m['progress']:.2f} off-road {m['offroad_seconds']:.1f}s", fontsize=7)
    ax.tick_params(labelsize=6)


def _draw_snapshots(axes, scene: Scene, rollout: Rollout, score_min: float) -> None:
    from matplotlib.patches import Ellipse

    ego = rollout.ego
    for ax, (pi, step) in zip(axes, rollout.snapshots):
        f = int(rollout.plan_frames[pi])
        j = f - int(rollout.frames[0])
        pose = ego[j, :3]
        to_ego = lambda p: world_to_local(p, pose[:2], float(pose[2]))  # noqa: E731
        setup_bev_axes(
            ax, title=f"t = {(f - rollout.frames[0]) * scene.dt:.1f} s, command {['RIGHT', 'LEFT', 'STRAIGHT'][int(rollout.commands[pi])]}"
        )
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
                        ax.add_patch(
                            Ellipse((py, px), 2 * by, 2 * bx, fill=False, ec=MAP_COLORS[MapClass(int(cls[mi]))], lw=0.4, alpha=0.6)
                        )
        if step.agent_boxes is not None:
            good = step.agent_max_scores()[0] >= score_min
            draw_boxes(ax, step.agent_boxes[0][good], color=palette.DETECTED, fill_alpha=0.25)
        v = rollout.agent_valid[:, j]
        if v.any():
            local = to_ego(rollout.agent_xy[v, j])
            draw_boxes(
                ax,
                np.concatenate([local, wrap_angle(rollout.agent_yaw[v, j] - pose[2])[:, None], scene.agent_size[v]], 1),
                scene.agent_cls[v],
            )
        if step.candidates is not None:
            for cand in step.selection_candidates()[0]:
                draw_trajectory(ax, cand, color=palette.CANDIDATE, lw=0.7, alpha=0.6, markersize=1)
        draw_trajectory(ax, to_ego(scene.ego_xy[f : f + 31]), color=palette.GT, ls="--", marker=None, lw=1.5)
        draw_trajectory(ax, to_ego(ego[j : j + 31, :2]), color=palette.EGO, marker=None, lw=2.0)
        draw_trajectory(ax, step.traj[0], color=palette.SELECTED, lw=1.6)
        draw_ego(ax, color=palette.EGO)
        ax.tick_params(labelsize=6)


__all__ = ["rollout_figure", "comparison_figure"]
