"""Figures in the style of the paper's Fig. 4-5: bird's-eye views of one sample, one panel per
planner, so a reader sees where the map is uncertain and which plan each planner picked.

Colours (fixed so figures compare): ego car green, plan candidates blue, the selected plan
red, the GT future gray; predicted map elements by class with one ellipse per boundary and
divider point whose semi-axes are the Laplace scale (b_x, b_y), the region UCAS calls
uncertain. Drawing is in the ego frame with x (forward) pointing up and y (left) to the left.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from . import palette
from .errors import ContractError
from .geometry import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH
from .palette import MAP_COLORS
from .planner_output import PlannerOutput
from .scene import ROI_X, ROI_Y, Command, MapClass, Sample

# The shared palette (uncad.palette), under the names this module always had.
EGO_COLOR, CANDIDATE_COLOR, SELECTED_COLOR, GT_COLOR = palette.EGO, palette.CANDIDATE, palette.SELECTED, palette.GT


@dataclass(frozen=True)
class FigureConfig:
    """``score_min``: predicted map elements drawn (max class score). It is below UCAS's 0.4 on
    purpose: the figure shows what the small heads predict even where UCAS ignores it;
    ``ellipse_classes``: classes whose points get an uncertainty ellipse; ``extent``: metres shown
    (x range, y range); ``dpi`` of the PNG; ``panel_size`` inches per panel (w, h)."""

    score_min: float = 0.25
    ellipse_classes: tuple[int, ...] = (int(MapClass.DIVIDER), int(MapClass.BOUNDARY))
    extent: tuple = (ROI_X, ROI_Y)
    dpi: int = 110
    panel_size: tuple = (3.2, 5.6)


def _uv(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego (x fwd, y left) -> plot (u right, v up): u = -y, v = x."""
    return -xy[..., 1], xy[..., 0]


def _box_outline(box: np.ndarray) -> np.ndarray:
    x, y, yaw, length, width = box
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1], [1, 1]]) * [length / 2, width / 2]
    return local @ np.array([[c, s], [-s, c]]) + [x, y]


def draw_panel(ax, sample: Sample, output: PlannerOutput, title: str, cfg: FigureConfig = FigureConfig()) -> None:
    """Draw one planner's view of ``sample`` (``output`` a batch of one, e.g.
    ``PlannerOutput.take([i])``): GT map faint, predicted map with ellipses, agents, the
    candidates of the sample's command, the selected plan, the ego car."""
    from matplotlib.patches import Ellipse, Polygon

    if len(output) != 1:
        raise ContractError(f"draw_panel: expected the PlannerOutput of one sample, got {len(output)}")

    tg = sample.targets
    for pts in tg.map_points:
        ax.plot(*_uv(pts), color=palette.GT_MAP, lw=2.5, zorder=1)
    for box in tg.agent_boxes:
        ax.plot(*_uv(_box_outline(box)), color=palette.GT_BOX, lw=0.8, zorder=2)
    map_scores = output.map_scores[0] if output.map_scores is not None else np.zeros((0, 3))
    map_scale = None if output.map_scale is None else output.map_scale[0]
    keep = map_scores.max(-1) >= cfg.score_min
    for m in np.flatnonzero(keep):
        cls = int(map_scores[m].argmax())
        pts = output.map_points[0, m]
        ax.plot(*_uv(pts), color=MAP_COLORS[cls], lw=1.0, zorder=3)
        if map_scale is not None and cls in cfg.ellipse_classes:
            u, v = _uv(pts)
            for j in range(len(pts)):
                # semi-axes b_y (drawn horizontally) and b_x (vertically): the UCAS ellipse
                ax.add_patch(
                    Ellipse(
                        (u[j], v[j]),
                        2 * map_scale[m, j, 1],
                        2 * map_scale[m, j, 0],
                        fill=False,
                        ec=MAP_COLORS[cls],
                        lw=0.4,
                        alpha=0.6,
                        zorder=3,
                    )
                )
    if output.agent_boxes is not None:
        for box, score in zip(output.agent_boxes[0], output.agent_max_scores()[0]):
            if score >= cfg.score_min:
                ax.plot(*_uv(_box_outline(box)), color=palette.DETECTED, lw=0.9, zorder=4)
    origin = np.zeros((1, 2))
    candidates = output.selection_candidates()  # as the selection scored them (moved into their lane)
    for cand in candidates[0] if candidates is not None else ():
        ax.plot(*_uv(np.concatenate([origin, cand])), color=CANDIDATE_COLOR, lw=0.9, alpha=0.7, zorder=5)
    fut = tg.ego_future[tg.ego_future_mask]
    ax.plot(*_uv(np.concatenate([origin, fut])), color=GT_COLOR, lw=2.0, ls="--", zorder=6)
    ax.plot(*_uv(np.concatenate([origin, output.traj[0]])), color=SELECTED_COLOR, lw=1.8, marker="o", ms=2, zorder=7)
    ego = np.array([EGO_CENTER_OFFSET, 0.0, 0.0, EGO_LENGTH, EGO_WIDTH])
    ax.add_patch(Polygon(np.stack(_uv(_box_outline(ego)[:4]), -1), closed=True, fc=EGO_COLOR, ec="k", lw=0.5, zorder=8))
    (x0, x1), (y0, y1) = cfg.extent
    ax.set_xlim(-y1, -y0)
    ax.set_ylim(x0, x1)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=8)


def comparison_figure(
    sample: Sample, panels: Sequence[tuple[str, PlannerOutput]], path: str | Path, cfg: FigureConfig = FigureConfig(), note: str = ""
) -> Path:
    """Save one sample drawn by several planners side by side as a PNG at ``path``: ``panels``
    are (title, that planner's PlannerOutput of this sample, a batch of one)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w, h = cfg.panel_size
    fig, axes = plt.subplots(1, len(panels), figsize=(w * len(panels), h), squeeze=False)
    for ax, (title, output) in zip(axes[0], panels):
        draw_panel(ax, sample, output, title, cfg)
    from matplotlib.lines import Line2D

    legend = [
        Line2D([], [], color=c, lw=lw, ls=ls, label=t)
        for c, lw, ls, t in (
            (EGO_COLOR, 4, "-", "ego"),
            (CANDIDATE_COLOR, 1, "-", "candidates"),
            (SELECTED_COLOR, 2, "-", "selected"),
            (GT_COLOR, 2, "--", "GT"),
            (MAP_COLORS[int(MapClass.BOUNDARY)], 1, "-", "boundary ± b"),
            (MAP_COLORS[int(MapClass.DIVIDER)], 1, "-", "divider ± b"),
            (palette.GT_MAP, 2.5, "-", "GT map"),
            (palette.DETECTED, 1, "-", "agents"),
        )
    ]
    fig.legend(handles=legend, loc="lower center", ncol=4, fontsize=6, frameon=False)
    title = f"{sample.meta.sample_id}  command {Command(int(sample.inputs.command)).name}"
    fig.suptitle(title + (f"\n{note}" if note else ""), fontsize=8)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=cfg.dpi)
    plt.close(fig)
    return path


__all__ = ["FigureConfig", "draw_panel", "comparison_figure"]
