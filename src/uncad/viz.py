"""Bird's-eye-view drawing helpers (matplotlib), all in the ego frame and metres.

The BEV axes show the car driving *up*: the vertical axis is x (forward), the horizontal axis is
y (left) reversed, so the car's left is on the left of the image, the same orientation as the
perception raster (:mod:`uncad.sim.perception`). Every ``draw_*`` takes an ``ax`` prepared by
:func:`setup_bev_axes` and ego-frame arrays.
"""

from __future__ import annotations

import numpy as np

from .geometry import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH, box_corners
from .scene import ROI_X, ROI_Y, AgentClass, MapClass
from . import palette
from .palette import AGENT_COLORS, MAP_COLORS
from .sim.perception import Channel, PerceptionConfig


def _uv(xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego (x, y) -> plot (horizontal, vertical) = (y, x); the horizontal axis is reversed."""
    p = np.asarray(xy, dtype=np.float64)
    return p[..., 1], p[..., 0]


def setup_bev_axes(ax, x_range=ROI_X, y_range=ROI_Y, title: str | None = None) -> None:
    """Square-metre axes over the given ego-frame ranges, forward up, left on the left."""
    ax.set_xlim(y_range[1], y_range[0])
    ax.set_ylim(x_range[0], x_range[1])
    ax.set_aspect("equal")
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, forward)")
    if title:
        ax.set_title(title, fontsize=9)


def draw_drivable(ax, geom, color: str = palette.DRIVABLE, **kw) -> None:
    """Fill a shapely (Multi)Polygon (holes kept) in the ego frame."""
    if geom is None or geom.is_empty:
        return
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path

    polys = geom.geoms if geom.geom_type == "MultiPolygon" else [geom]
    for poly in polys:
        rings = [np.asarray(poly.exterior.coords)] + [np.asarray(r.coords) for r in poly.interiors]
        verts = np.concatenate([np.stack(_uv(r[:, :2]), -1) for r in rings])
        codes = np.concatenate([[Path.MOVETO] + [Path.LINETO] * (len(r) - 2) + [Path.CLOSEPOLY] for r in rings])
        ax.add_patch(PathPatch(Path(verts, codes), facecolor=color, edgecolor="none", zorder=0, **kw))


def draw_map(ax, points: np.ndarray, classes: np.ndarray, linewidth: float = 1.5, markers: bool = False, **kw) -> None:
    """Map elements ``[M, N_p, 2]`` coloured by class ``[M]``; crossings drawn closed."""
    for pts, cls in zip(np.asarray(points), np.asarray(classes)):
        cls = MapClass(int(cls))
        if cls == MapClass.PED_CROSSING:
            pts = np.concatenate([pts, pts[:1]])
        u, v = _uv(pts)
        ax.plot(u, v, color=MAP_COLORS[cls], linewidth=linewidth, marker="." if markers else None, markersize=2, **kw)


def draw_boxes(ax, boxes: np.ndarray, classes: np.ndarray | None = None, color: str | None = None, fill_alpha: float = 0.35, **kw) -> None:
    """Oriented boxes ``[A, 5]`` (x, y, yaw, length, width), coloured by class ``[A]`` or ``color``."""
    from matplotlib.patches import Polygon

    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    corners = box_corners(*boxes.T)
    for i, c in enumerate(corners):
        col = color or (AGENT_COLORS[AgentClass(int(classes[i]))] if classes is not None else "k")
        ax.add_patch(Polygon(np.stack(_uv(c), -1), closed=True, facecolor=col, edgecolor=col, alpha=fill_alpha, zorder=3, **kw))


def draw_trajectory(ax, xy: np.ndarray, mask: np.ndarray | None = None, color: str = "k", label: str | None = None, **kw) -> None:
    """A trajectory ``[T, 2]`` (only ``mask``-valid points) as a line with dots."""
    xy = np.asarray(xy, dtype=np.float64)
    if mask is not None:
        xy = xy[np.asarray(mask, dtype=bool)]
    if not len(xy):
        return
    u, v = _uv(xy)
    ax.plot(u, v, color=color, label=label, **{"marker": "o", "markersize": 3, "zorder": 4, **kw})


def draw_ego(ax, color: str = palette.EGO) -> None:
    """The metric ego footprint at the origin (centre 0.5 m ahead of the reference point)."""
    draw_boxes(ax, np.array([[EGO_CENTER_OFFSET, 0.0, 0.0, EGO_LENGTH, EGO_WIDTH]]), color=color, fill_alpha=0.8)


def draw_raster_channel(ax, image: np.ndarray, x_range=ROI_X, y_range=ROI_Y, title: str | None = None, **kw) -> None:
    """One raster channel ``[H, W]`` (row 0 = front, column 0 = left) on BEV axes, aligned in metres."""
    ax.imshow(
        image,
        extent=(y_range[1], y_range[0], x_range[0], x_range[1]),
        origin="upper",
        vmin=0.0,
        vmax=1.0,
        cmap=kw.pop("cmap", "gray"),
        interpolation="nearest",
        **kw,
    )
    setup_bev_axes(ax, x_range, y_range, title)


def sample_figure(sample, perception_config=None, title: str | None = None):
    """A figure of one Sample: ground truth (map by class, drivable area, agents, obstacles, ego
    history and future) on the left and every raster channel on the right. Returns the figure."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    pc = perception_config or PerceptionConfig()
    t = sample.targets
    fig = plt.figure(figsize=(12, 6.2), dpi=90)
    grid = fig.add_gridspec(2, 6, width_ratios=[2.2, 1, 1, 1, 1, 0.01])
    ax = fig.add_subplot(grid[:, 0])
    setup_bev_axes(ax, title=title or sample.meta.sample_id)
    draw_drivable(ax, t.drivable)
    draw_map(ax, t.map_points, t.map_cls)
    valid = t.obstacle_mask
    if valid.any():
        draw_boxes(ax, t.obstacle_boxes[valid], color=palette.GT_BOX, fill_alpha=0.15)
    draw_boxes(ax, t.agent_boxes, t.agent_cls)
    for fut, m, cls in zip(t.agent_future, t.agent_future_mask, t.agent_cls):
        draw_trajectory(ax, fut, m, color=AGENT_COLORS[AgentClass(int(cls))], linewidth=0.8, markersize=1.5)
    draw_ego(ax, color=palette.EGO)
    draw_trajectory(ax, sample.inputs.ego_history, color=palette.HISTORY, label="ego history")
    draw_trajectory(ax, t.ego_future, t.ego_future_mask, color=palette.GT, ls="--", label="ego future (GT)")
    cmd = ["RIGHT", "LEFT", "STRAIGHT"][int(sample.inputs.command)]
    ax.legend(loc="lower left", fontsize=7, title=f"command {cmd}", title_fontsize=7)
    for k, ch in enumerate(Channel):
        cax = fig.add_subplot(grid[k // 4, 1 + k % 4])
        draw_raster_channel(cax, sample.inputs.raster[ch], pc.roi_x, pc.roi_y, title=ch.name)
        cax.set_xlabel("")
        cax.set_ylabel("")
        cax.tick_params(labelsize=6)
    fig.suptitle(f"{sample.meta.source} {sample.meta.scene_id} frame {sample.meta.frame} — raster preset {pc.preset}", fontsize=10)
    fig.tight_layout()
    return fig


__all__ = [
    "AGENT_COLORS",
    "MAP_COLORS",
    "draw_boxes",
    "draw_drivable",
    "draw_ego",
    "draw_map",
    "draw_raster_channel",
    "draw_trajectory",
    "sample_figure",
    "setup_bev_axes",
]
