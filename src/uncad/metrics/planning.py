"""Open-loop planning metrics: L2, collision (``grid`` and ``box`` variants) and DACR.

Everything here is batched over samples and steps and works in the uncad ego frame (x forward,
y left, metres). The reference implementations work in the nuScenes lidar frame (x right,
y forward); where their arithmetic depends on the frame (the ST-P3 grid's cell indexing), this
module maps ego coordinates onto the same cells exactly (``x_lidar = -y_ego``, ``y_lidar =
x_ego``), so a scene given in either frame scores identically.

Shapes: N samples, T future steps, K obstacles per step. ``docs/metrics.md`` has the formulas.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any, Sequence

import numpy as np
import shapely

from ..errors import ConfigError, ContractError
from ..geometry import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH, box_corners
from ..scene import AgentClass, Targets, check_array
from .raster import cells_filled
from .results import RATE, MetricResult

# ----------------------------------------------------------------------------------------------
# Inputs
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlanningTargets:
    """The ground truth planning metrics need, as numpy arrays (ego frame, metres).

    ego_future      [N, T, 2] float64 GT ego positions at 0.5 ... 3.0 s
    ego_future_mask [N, T] bool
    obstacle_boxes  [N, T, K, 5] float64 (x, y, yaw, length, width) of every annotated box in
                    each future frame; length lies along yaw
    obstacle_cls    [N, T, K] int64 :class:`AgentClass`
    obstacle_mask   [N, T, K] bool (False = padding)
    complete        [N] bool: the full future exists
    drivable        tuple of N shapely (Multi)Polygons in the ego frame, or None where unknown
    sample_ids      tuple of N strings (may be empty strings)
    """

    ego_future: np.ndarray
    ego_future_mask: np.ndarray
    obstacle_boxes: np.ndarray
    obstacle_cls: np.ndarray
    obstacle_mask: np.ndarray
    complete: np.ndarray
    drivable: tuple
    sample_ids: tuple = ()

    def __post_init__(self) -> None:
        o = "PlanningTargets"
        n, t, _ = check_array(o, "ego_future", self.ego_future, (None, None, 2), "float").shape
        check_array(o, "ego_future_mask", self.ego_future_mask, (n, t), "bool")
        k = check_array(o, "obstacle_boxes", self.obstacle_boxes, (n, t, None, 5), "float").shape[2]
        check_array(o, "obstacle_cls", self.obstacle_cls, (n, t, k), "int")
        check_array(o, "obstacle_mask", self.obstacle_mask, (n, t, k), "bool")
        check_array(o, "complete", self.complete, (n,), "bool")
        if len(self.drivable) != n:
            raise ContractError(f"{o}.drivable: expected {n} geometries (or None), got {len(self.drivable)}")
        for i, g in enumerate(self.drivable):
            if g is not None and getattr(g, "geom_type", "") not in ("Polygon", "MultiPolygon"):
                raise ContractError(f"{o}.drivable[{i}]: expected a shapely Polygon or MultiPolygon, got {type(g).__name__}")
        if self.sample_ids and len(self.sample_ids) != n:
            raise ContractError(f"{o}.sample_ids: expected {n} ids, got {len(self.sample_ids)}")
        if bool((self.obstacle_mask & ~(self.obstacle_boxes[..., 3:5] > 0).all(-1)).any()):
            raise ContractError(f"{o}.obstacle_boxes: expected positive length and width for every unmasked box, got a non-positive size")

    @property
    def num_samples(self) -> int:
        return int(self.ego_future.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.ego_future.shape[1])

    @classmethod
    def from_targets(cls, targets: Sequence[Targets], sample_ids: Sequence[str] = ()) -> "PlanningTargets":
        """Stack per-sample :class:`uncad.scene.Targets`, padding obstacles to the largest K."""
        if not targets:
            raise ContractError("PlanningTargets.from_targets: expected at least one Targets, got an empty list")
        k = max(int(tg.obstacle_boxes.shape[1]) for tg in targets)
        n, t = len(targets), int(targets[0].ego_future.shape[0])
        boxes = np.zeros((n, t, k, 5))
        ocls = np.zeros((n, t, k), dtype=np.int64)
        omask = np.zeros((n, t, k), dtype=bool)
        for i, tg in enumerate(targets):
            if tg.ego_future.shape[0] != t:
                raise ContractError(
                    f"PlanningTargets.from_targets: targets[{i}].ego_future: expected {t} steps, got {tg.ego_future.shape[0]}"
                )
            kk = tg.obstacle_boxes.shape[1]
            boxes[i, :, :kk] = tg.obstacle_boxes
            ocls[i, :, :kk] = tg.obstacle_cls
            omask[i, :, :kk] = tg.obstacle_mask
        return cls(
            ego_future=np.stack([tg.ego_future for tg in targets]).astype(np.float64),
            ego_future_mask=np.stack([tg.ego_future_mask for tg in targets]),
            obstacle_boxes=boxes,
            obstacle_cls=ocls,
            obstacle_mask=omask,
            complete=np.array([bool(tg.complete) for tg in targets]),
            drivable=tuple(tg.drivable for tg in targets),
            sample_ids=tuple(sample_ids),
        )

    @classmethod
    def from_batch(cls, batch: Any) -> "PlanningTargets":
        """From a :class:`uncad.batch.TargetBatch` (torch tensors on any device)."""

        def np_(x):
            return x.detach().cpu().numpy()

        return cls(
            ego_future=np_(batch.ego_future).astype(np.float64),
            ego_future_mask=np_(batch.ego_future_mask).astype(bool),
            obstacle_boxes=np_(batch.obstacle_boxes).astype(np.float64),
            obstacle_cls=np_(batch.obstacle_cls).astype(np.int64),
            obstacle_mask=np_(batch.obstacle_mask).astype(bool),
            complete=np_(batch.complete).astype(bool),
            drivable=tuple(batch.drivable),
            sample_ids=tuple(m.sample_id for m in batch.meta),
        )


def check_plans(plans: Any, targets: PlanningTargets, who: str = "plans") -> np.ndarray:
    """Validate planned trajectories ``[N, T, 2]`` (ego frame, metres) against ``targets``."""
    if hasattr(plans, "detach"):
        plans = plans.detach().cpu().numpy()
    plans = np.asarray(plans)
    n, t = targets.num_samples, targets.num_steps
    check_array("planning metrics", who, plans, (n, t, 2), "float")
    return plans.astype(np.float64)


# ----------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PlanningMetricConfig:
    """Every threshold of the planning metrics; defaults follow the published references.

    ego_length, ego_width, ego_center_offset: the ego footprint (metres); its centre lies
        ``ego_center_offset`` ahead of the trajectory point along the heading.
    grid_half_extent, grid_resolution: the ST-P3 occupancy grid (+-50 m at 0.5 m).
    grid_classes: obstacle classes painted into the ``grid`` variant (vehicle, pedestrian and
        cyclist: nuScenes ``vehicle.bicycle``/``motorcycle`` are vehicles in ST-P3's labels).
    grid_vehicle_classes: classes of the UniAD vehicle-only variant (cyclists count as vehicles).
    box_classes: classes used by the ``box`` variant (None = every annotated box).
    box_static_distance: SparseDrive keeps the ego facing forward when its first and last
        waypoints are closer than this (metres).
    box_lidar_zero_motion: reproduce SparseDrive's heading for a standing ego (faces lidar +x,
        see :func:`sparsedrive_heading`); off by default.
    chunk_samples: obstacles are processed this many samples at a time, which bounds memory.
    """

    ego_length: float = EGO_LENGTH
    ego_width: float = EGO_WIDTH
    ego_center_offset: float = EGO_CENTER_OFFSET
    grid_half_extent: float = 50.0
    grid_resolution: float = 0.5
    grid_classes: tuple = (int(AgentClass.VEHICLE), int(AgentClass.PEDESTRIAN), int(AgentClass.CYCLIST))
    grid_vehicle_classes: tuple = (int(AgentClass.VEHICLE), int(AgentClass.CYCLIST))
    box_classes: tuple | None = None
    box_static_distance: float = 0.5
    box_lidar_zero_motion: bool = False
    chunk_samples: int = 1024

    def __post_init__(self) -> None:
        for name in ("ego_length", "ego_width", "grid_half_extent", "grid_resolution", "box_static_distance", "chunk_samples"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"PlanningMetricConfig.{name}: expected a positive number, got {getattr(self, name)}")

    @property
    def grid_size(self) -> int:
        return int(round(2 * self.grid_half_extent / self.grid_resolution))


# ----------------------------------------------------------------------------------------------
# L2
# ----------------------------------------------------------------------------------------------


def l2_error(plans: Any, targets: PlanningTargets) -> MetricResult:
    """Euclidean distance between planned and GT positions per step (metres)."""
    p = check_plans(plans, targets)
    value = np.linalg.norm(p - targets.ego_future, axis=-1)
    return MetricResult("l2", value, targets.ego_future_mask.copy(), np.ones(len(p), bool), targets.complete.copy(), "m")


# ----------------------------------------------------------------------------------------------
# Collision, grid variant (ST-P3 / VAD / UniAD)
# ----------------------------------------------------------------------------------------------


class GridVariant(str, Enum):
    """Whose occupancy grid: VAD/ST-P3 (vehicles + pedestrians, image rows running backward) or
    UniAD (vehicles only, rows running forward; the truncation then lands one cell further back
    whenever the waypoint is not on a cell boundary)."""

    VAD = "vad"
    UNIAD = "uniad"


def _ego_cell_pattern(cfg: PlanningMetricConfig) -> np.ndarray:
    """Cells ``[P, 2]`` (longitudinal, lateral index) of the ego box rasterised once at the origin.

    As ST-P3: the unrotated footprint is expressed in cell units of a grid whose first cell
    centre is at ``-half + res/2``, and every cell whose centre lies inside it belongs to it.
    """
    b = -cfg.grid_half_extent + cfg.grid_resolution / 2.0
    res = cfg.grid_resolution
    lo_l = (-cfg.ego_length / 2.0 + cfg.ego_center_offset - b) / res
    hi_l = (cfg.ego_length / 2.0 + cfg.ego_center_offset - b) / res
    lo_w, hi_w = (-cfg.ego_width / 2.0 - b) / res, (cfg.ego_width / 2.0 - b) / res
    rows = np.arange(int(np.ceil(lo_l)), int(np.floor(hi_l)) + 1)
    cols = np.arange(int(np.ceil(lo_w)), int(np.floor(hi_w)) + 1)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    return np.stack([rr.ravel(), cc.ravel()], -1)


def _ego_cells(traj: np.ndarray, cfg: PlanningMetricConfig, rows_backward: bool) -> np.ndarray:
    """Grid cells ``[..., P, 2]`` (row, col) covered by the ego box at each waypoint ``[..., 2]``.

    ST-P3 adds the waypoint in cell units (lidar y forward, x right) to the pattern and truncates
    to integers, then clips to the grid: ``col = int(x_l/res + c)``; VAD's image rows run
    backward, ``row = int(n - (y_l/res + r))``, UniAD's forward, ``row = int(y_l/res + r)``. With
    ``y_l = x_ego`` and ``x_l = -y_ego`` that is the expression below.
    """
    n = cfg.grid_size
    pat = _ego_cell_pattern(cfg)
    fwd = traj[..., None, 0] / cfg.grid_resolution + pat[:, 0]
    lat = -traj[..., None, 1] / cfg.grid_resolution + pat[:, 1]
    row = np.clip(np.trunc(n - fwd if rows_backward else fwd), 0, n - 1).astype(np.int64)
    col = np.clip(np.trunc(lat), 0, n - 1).astype(np.int64)
    return np.stack([row, col], -1)


def _obstacle_vertices(boxes: np.ndarray, cfg: PlanningMetricConfig, rows_backward: bool) -> np.ndarray:
    """Integer OpenCV vertices ``[..., 4, 2]`` (col, row) of obstacle boxes ``[..., 5]`` (ego frame).

    ST-P3 maps a lidar point to ``col = round((x_l - b + res/2) / res)`` and ``row = round((-y_l -
    b + res/2) / res)`` (VAD, rows backward) or ``round((y_l - b + res/2) / res)`` (UniAD), with
    ``b = -half + res/2`` and numpy's round-half-to-even.
    """
    c = box_corners(boxes[..., 0], boxes[..., 1], boxes[..., 2], boxes[..., 3], boxes[..., 4])
    b = -cfg.grid_half_extent + cfg.grid_resolution / 2.0
    res = cfg.grid_resolution
    x_l, y_l = -c[..., 1], c[..., 0]
    col = np.round((x_l - b + res / 2.0) / res)
    row = np.round(((-y_l if rows_backward else y_l) - b + res / 2.0) / res)
    return np.stack([col, row], -1).astype(np.int64)


def _near_pairs(trajs: np.ndarray, boxes: np.ndarray, active: np.ndarray, reach_x: float, reach_y: float, offset: float) -> np.ndarray:
    """Candidate (sample, trajectory, step, obstacle) pairs ``[N, R, T, K]`` for an exact test.

    A pair is kept when the obstacle's circumscribed circle reaches within ``reach_x`` / ``reach_y``
    (metres) of the footprint centre (``offset`` ahead of the waypoint along x) along each axis;
    the reaches are chosen by the callers to be conservative, so no hit is ever dropped. Float32
    is ample here: the margins are centimetres to metres, far above its rounding.
    """
    b32 = boxes.astype(np.float32)
    r_ob = (np.hypot(b32[..., 3], b32[..., 4]) / 2)[:, None]  # [N, 1, T, K]
    t32 = trajs.astype(np.float32)
    dx = b32[:, None, :, :, 0] - (t32[..., 0] + np.float32(offset))[..., None]
    np.abs(dx, out=dx)
    near = dx <= r_ob + np.float32(reach_x)
    dy = b32[:, None, :, :, 1] - t32[..., 1][..., None]
    np.abs(dy, out=dy)
    near &= dy <= r_ob + np.float32(reach_y)
    near &= active[:, None]
    return near


def _grid_collision(trajs: np.ndarray, targets: PlanningTargets, variant: GridVariant, cfg: PlanningMetricConfig) -> np.ndarray:
    """ST-P3 grid hits ``[N, R, T]`` of the ego box at waypoints ``trajs [N, R, T, 2]``.

    Obstacles are turned into integer polygons only where they come near the ego: the ego cells
    lie within one cell of the footprint and a painted polygon within half a cell of the box, so a
    two-cell margin in metres is exact. Waypoints whose cells were clipped at the grid border
    (the ego beyond +-50 m) test every obstacle. Polygons that leave the grid are painted with
    OpenCV itself, since OpenCV clips their outline at the image border.
    """
    classes = cfg.grid_classes if variant is GridVariant.VAD else cfg.grid_vehicle_classes
    backward = variant is GridVariant.VAD
    res, n_grid = cfg.grid_resolution, cfg.grid_size
    hit = np.zeros(trajs.shape[:3], dtype=bool)
    for s in range(0, len(trajs), cfg.chunk_samples):
        sl = slice(s, s + cfg.chunk_samples)
        tr, ob = trajs[sl], targets.obstacle_boxes[sl]
        active = targets.obstacle_mask[sl] & np.isin(targets.obstacle_cls[sl], classes)
        cells = _ego_cells(tr, cfg, backward)  # [n, R, T, P, 2]
        margin = 2.0 * res + abs(cfg.ego_center_offset)
        near = _near_pairs(tr, ob, active, cfg.ego_length / 2.0 + margin, cfg.ego_width / 2.0 + margin, cfg.ego_center_offset)
        border = (cells == 0).any((-1, -2)) | (cells == n_grid - 1).any((-1, -2))  # maybe clipped
        near |= active[:, None] & border[..., None]
        ni, ri, ti, ki = np.nonzero(near)
        if not len(ni):
            continue
        verts = _obstacle_vertices(ob[ni, ti, ki], cfg, backward)  # [C, 4, 2] (col, row)
        c = cells[ni, ri, ti]  # [C, P, 2] (row, col)
        overlap = (
            (verts[..., 1].min(-1) <= c[..., 0].max(-1))
            & (verts[..., 1].max(-1) >= c[..., 0].min(-1))
            & (verts[..., 0].min(-1) <= c[..., 1].max(-1))
            & (verts[..., 0].max(-1) >= c[..., 1].min(-1))
        )
        in_img = ((verts >= 0) & (verts < n_grid)).all(axis=(-1, -2))
        fast = overlap & in_img
        filled = cells_filled(verts[fast], c[fast]).any(-1)
        sub = hit[sl]
        sub[ni[fast][filled], ri[fast][filled], ti[fast][filled]] = True
        for j in np.flatnonzero(overlap & ~in_img):
            sub[ni[j], ri[j], ti[j]] |= _cv2_cells_filled(verts[j], c[j], n_grid)
    return hit


def _cv2_cells_filled(verts: np.ndarray, cells: np.ndarray, n_grid: int) -> bool:
    """OpenCV's own answer for one polygon that crosses the grid border (rare)."""
    import cv2

    img = np.zeros((n_grid, n_grid), np.uint8)
    cv2.fillPoly(img, [verts.astype(np.int32)], 1)
    return bool(img[cells[:, 0], cells[:, 1]].any())


def collision_grid(
    plans: Any, targets: PlanningTargets, cfg: PlanningMetricConfig = PlanningMetricConfig(), variant: GridVariant | str = GridVariant.VAD
) -> MetricResult:
    """ST-P3 occupancy-grid collision per step (1 = collision), GT-colliding steps excluded.

    The planned box counts at a step when it covers an occupied cell and the GT ego box at that
    step does not; such excluded steps score 0 and stay in the denominator, as in the references.
    ``variant`` picks VAD's grid (default) or UniAD's vehicle-only grid. ``extra["gt_collision"]``
    holds the GT hits.
    """
    variant = GridVariant(variant)
    p = check_plans(plans, targets)
    hit, gt = np.moveaxis(_grid_collision(np.stack([p, targets.ego_future], 1), targets, variant, cfg), 1, 0)
    name = "collision_grid" if variant is GridVariant.VAD else "collision_grid_uniad"
    return MetricResult(
        name,
        (hit & ~gt).astype(np.float64),
        targets.ego_future_mask.copy(),
        np.ones(len(p), bool),
        targets.complete.copy(),
        RATE,
        {"gt_collision": gt},
    )


# ----------------------------------------------------------------------------------------------
# Collision, box variant (SparseDrive)
# ----------------------------------------------------------------------------------------------


def sparsedrive_heading(traj: np.ndarray, static_distance: float = 0.5, lidar_zero_motion: bool = False) -> np.ndarray:
    """Ego heading per waypoint ``[N, T]`` (ego frame, radians) as SparseDrive derives it.

    Step i faces from waypoint i-1 (the origin for i = 0) to waypoint i+1 (central difference);
    the last step faces from waypoint T-2 to T-1. When the first and last waypoints are closer
    than ``static_distance`` the ego faces forward (yaw 0) at every step.

    A difference of exactly zero (the ego stands still) has no direction. uncad keeps the previous
    step's heading (forward for the first step). SparseDrive's ``atan2(0, 0) = 0`` in the lidar
    frame turns the car to face lidar +x, i.e. ego yaw -pi/2; ``lidar_zero_motion=True``
    reproduces that for compatibility.
    """
    t = np.asarray(traj, dtype=np.float64)
    padded = np.concatenate([np.zeros_like(t[:, :1]), t], axis=1)  # [N, T+1, 2]
    d = np.empty_like(t)
    d[:, :-1] = padded[:, 2:] - padded[:, :-2]
    d[:, -1] = padded[:, -1] - padded[:, -2]
    yaw = np.arctan2(d[..., 1], d[..., 0])
    moving = (d != 0).any(-1)
    if lidar_zero_motion:
        yaw = np.where(moving, yaw, -np.pi / 2)
    else:
        last = np.maximum.accumulate(np.where(moving, np.arange(t.shape[1]), -1), axis=1)
        yaw = np.where(last >= 0, np.take_along_axis(yaw, np.maximum(last, 0), axis=1), 0.0)
    static = np.linalg.norm(t[:, -1] - t[:, 0], axis=-1) < static_distance
    return np.where(static[:, None], 0.0, yaw)


def _ego_boxes(traj: np.ndarray, yaw: np.ndarray, cfg: PlanningMetricConfig) -> np.ndarray:
    """Ego footprint corners ``[N, T, 4, 2]`` with the centre shifted forward along ``yaw``."""
    cx = traj[..., 0] + cfg.ego_center_offset * np.cos(yaw)
    cy = traj[..., 1] + cfg.ego_center_offset * np.sin(yaw)
    return box_corners(cx, cy, yaw, cfg.ego_length, cfg.ego_width)


def _sat_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether convex quads ``a [..., 4, 2]`` and ``b [..., 4, 2]`` intersect (touching counts).

    Separating-axis test over the edge normals of both boxes (two per rectangle suffice).
    """
    axes = np.concatenate([a[..., 1:3, :] - a[..., 0:2, :], b[..., 1:3, :] - b[..., 0:2, :]], axis=-2)  # [..., 4, 2]
    axes = np.stack([-axes[..., 1], axes[..., 0]], -1)
    pa = np.einsum("...ad,...pd->...ap", axes, a)  # [..., 4 axes, 4 points]
    pb = np.einsum("...ad,...pd->...ap", axes, b)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~separated.any(-1)


def _box_collision(trajs: np.ndarray, targets: PlanningTargets, cfg: PlanningMetricConfig) -> np.ndarray:
    """SparseDrive oriented-box hits ``[N, R, T]`` of the ego at ``trajs [N, R, T, 2]``."""
    n, r, t, _ = trajs.shape
    hit = np.zeros((n, r, t), dtype=bool)
    # Circle pre-test around the shifted footprint centre; only pairs that pass get the exact test.
    reach = np.hypot(cfg.ego_length, cfg.ego_width) / 2.0 + abs(cfg.ego_center_offset)
    for s in range(0, n, cfg.chunk_samples):
        sl = slice(s, s + cfg.chunk_samples)
        tr, ob = trajs[sl], targets.obstacle_boxes[sl]
        yaw = sparsedrive_heading(tr.reshape(-1, t, 2), cfg.box_static_distance, cfg.box_lidar_zero_motion)
        ego = _ego_boxes(tr.reshape(-1, t, 2), yaw, cfg).reshape(tr.shape[:3] + (4, 2))
        active = targets.obstacle_mask[sl]
        if cfg.box_classes is not None:
            active = active & np.isin(targets.obstacle_cls[sl], cfg.box_classes)
        ni, ri, ti, ki = np.nonzero(_near_pairs(tr, ob, active, reach, reach, 0.0))
        if len(ni):
            o = ob[ni, ti, ki]
            inter = _sat_overlap(ego[ni, ri, ti], box_corners(o[:, 0], o[:, 1], o[:, 2], o[:, 3], o[:, 4]))
            hit[sl][ni[inter], ri[inter], ti[inter]] = True
    return hit


def collision_box(plans: Any, targets: PlanningTargets, cfg: PlanningMetricConfig = PlanningMetricConfig()) -> MetricResult:
    """SparseDrive oriented-box collision per step, GT-colliding steps excluded (score 0).

    ``extra["gt_collision"]`` holds the same test applied to the GT trajectory.
    """
    p = check_plans(plans, targets)
    hit, gt = np.moveaxis(_box_collision(np.stack([p, targets.ego_future], 1), targets, cfg), 1, 0)
    return MetricResult(
        "collision_box",
        (hit & ~gt).astype(np.float64),
        targets.ego_future_mask.copy(),
        np.ones(len(p), bool),
        targets.complete.copy(),
        RATE,
        {"gt_collision": gt},
    )


# ----------------------------------------------------------------------------------------------
# Drivable-area conflict rate (UncAD)
# ----------------------------------------------------------------------------------------------


def _footprint_corners(traj: np.ndarray, heading_aligned: bool, cfg: PlanningMetricConfig) -> np.ndarray:
    """Ego footprint corners ``[N, T, 4, 2]``: axis-aligned (the authors') or heading-aligned."""
    if heading_aligned:
        return _ego_boxes(traj, sparsedrive_heading(traj, cfg.box_static_distance, cfg.box_lidar_zero_motion), cfg)
    return box_corners(traj[..., 0] + cfg.ego_center_offset, traj[..., 1], 0.0, cfg.ego_length, cfg.ego_width)


def _outside(corners: np.ndarray, drivable: tuple) -> np.ndarray:
    """Whether any corner ``[N, T, 4, 2]`` lies outside (or on the edge of) each sample's polygon."""
    n = corners.shape[0]
    geoms = np.empty(n, dtype=object)
    geoms[:] = [g if g is not None else shapely.Polygon() for g in drivable]
    shapely.prepare(geoms)  # caches a spatial index on the geometry; its value is unchanged
    flat = corners.reshape(n, -1, 2)
    inside = shapely.contains_xy(geoms[:, None], flat[..., 0], flat[..., 1])
    return ~inside.reshape(corners.shape[:3]).all(-1)


def drivable_conflict(
    plans: Any, targets: PlanningTargets, cfg: PlanningMetricConfig = PlanningMetricConfig(), heading_aligned: bool = False
) -> MetricResult:
    """UncAD's DACR per step: a footprint corner leaves the drivable area and the GT's does not.

    ``heading_aligned=False`` is the authors' axis-aligned footprint (centre ``offset`` ahead in x);
    ``True`` rotates it with the SparseDrive heading. Samples without a drivable polygon are
    unscorable (``sample_valid`` False). ``extra["gt_conflict"]`` holds the GT conflicts.
    """
    p = check_plans(plans, targets)
    has = np.array([g is not None and not g.is_empty for g in targets.drivable], dtype=bool)
    gt = _outside(_footprint_corners(targets.ego_future, heading_aligned, cfg), targets.drivable) & has[:, None]
    hit = _outside(_footprint_corners(p, heading_aligned, cfg), targets.drivable) & has[:, None]
    name = "dacr_heading" if heading_aligned else "dacr"
    return MetricResult(
        name, (hit & ~gt).astype(np.float64), targets.ego_future_mask.copy(), has, targets.complete.copy(), RATE, {"gt_conflict": gt}
    )
