"""The sample builder: Scene (world frame, 10 Hz) -> planning Samples (ego frame, 2 Hz steps).

A sample is taken every ``step_seconds`` (every 5 frames at 10 Hz) starting at
``start_offset``. At the current frame the ego is at the origin with yaw 0 (x forward, y left):

- ego history: the ``history_steps`` past positions, oldest first (-1.0 s, -0.5 s);
- ego future: ``future_steps`` positions, yaws and a mask (False past the end of the log);
  samples with a partial future are kept with ``complete=False`` so metrics can skip them;
- command: :func:`uncad.scene.command_from_future` on that future;
- map: every element clipped to the 60 x 30 m ROI by shapely intersection, split where it leaves
  the ROI, resampled to ``map_points`` points by arc length. Crossings are clipped as polygons
  and each piece's exterior ring is resampled as a closed outline of ``map_points`` *distinct*
  points (the first point is not repeated, so any cyclic shift is an equivalent ordering).
  Boundaries are the scene's BOUNDARY elements, or the rings of its drivable area when it has
  none; they are clipped as lines;
- agents valid now whose centre is inside the ROI: box, class, velocity, futures + masks;
- obstacles: every valid box of each future frame within ``obstacle_half_extent`` (padded);
- drivable: the scene's drivable area clipped to +-``drivable_half_extent`` m;
- ``gt_conflict[t]``: a corner of the heading-aligned GT ego footprint (4.084 x 1.85 m, centre
  0.5 m ahead of the trajectory point, heading = GT ego yaw) lies outside the scene's *full*
  drivable area (not the clipped patch, so a fast ego leaving the patch is not a conflict).

Samples that cannot be built are skipped and counted by reason in a :class:`SkipReport`.
Clipping, resampling and box transforms are vectorised over elements, agents and frames.
"""

from __future__ import annotations

import zlib
from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np
import shapely

from ..errors import ConfigError, DataError
from ..geometry import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH, box_corners, local_to_world, wrap_angle, world_to_local
from ..scene import (
    DRIVABLE_HALF_EXTENT,
    FUTURE_STEPS,
    HISTORY_STEPS,
    MAP_POINTS,
    ROI_X,
    ROI_Y,
    STEP_SECONDS,
    Inputs,
    MapClass,
    Sample,
    SampleMeta,
    Scene,
    Targets,
    command_from_future,
)
from ..sim.perception import AGENT_CHANNEL_SECONDS, PerceptionConfig, SceneLayers, agent_boxes_at, memory_views, render_with_memory

# Skip reasons counted by SkipReport.
SKIP_HISTORY = "not enough history"
SKIP_NO_FUTURE = "too few valid future steps"


@dataclass(frozen=True)
class SampleConfig:
    """How planning samples are cut from a scene.

    future_steps / history_steps  horizon lengths in steps of ``step_seconds``
    source_hz            frame rate the scene must have (scenes at another rate are refused)
    start_offset         first candidate frame, 0 .. frames_per_step - 1
    roi_x, roi_y         map region in the ego frame (metres)
    map_points           points per map element (N_p)
    drivable_half_extent half side of the drivable patch (metres)
    obstacle_half_extent obstacles farther than this (|x| or |y|, ego frame now) are left out
    min_element_length   clipped polylines shorter than this (metres) are dropped (ROI-corner slivers)
    min_crossing_area    clipped crossing pieces smaller than this (m^2) are dropped
    min_future_steps     samples with fewer valid future steps are skipped (0 keeps every sample)
    """

    future_steps: int = FUTURE_STEPS
    history_steps: int = HISTORY_STEPS
    step_seconds: float = STEP_SECONDS
    source_hz: float = 10.0
    start_offset: int = 0
    roi_x: tuple = ROI_X
    roi_y: tuple = ROI_Y
    map_points: int = MAP_POINTS
    drivable_half_extent: float = DRIVABLE_HALF_EXTENT
    obstacle_half_extent: float = DRIVABLE_HALF_EXTENT
    min_element_length: float = 1.0
    min_crossing_area: float = 1.0
    min_future_steps: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "roi_x", tuple(float(v) for v in self.roi_x))
        object.__setattr__(self, "roi_y", tuple(float(v) for v in self.roi_y))
        if self.future_steps < 1 or self.history_steps < 0 or self.map_points < 2:
            raise ConfigError(
                "SampleConfig: expected future_steps >= 1, history_steps >= 0, map_points >= 2, "
                f"got {self.future_steps}, {self.history_steps}, {self.map_points}"
            )
        if not 0 <= self.start_offset < self.frames_per_step:
            raise ConfigError(f"SampleConfig.start_offset: expected 0 .. {self.frames_per_step - 1} frames, got {self.start_offset}")
        if not 0 <= self.min_future_steps <= self.future_steps:
            raise ConfigError(f"SampleConfig.min_future_steps: expected 0 .. {self.future_steps}, got {self.min_future_steps}")

    @property
    def frames_per_step(self) -> int:
        n = int(round(self.step_seconds * self.source_hz))
        if n < 1 or abs(n - self.step_seconds * self.source_hz) > 1e-6:
            raise ConfigError(
                f"SampleConfig.step_seconds: expected a whole number of {self.source_hz} Hz frames, got {self.step_seconds} s"
            )
        return n

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class SkipReport:
    """Samples skipped while building, counted by reason, with (scene_id, frame, reason) entries."""

    counts: Counter = field(default_factory=Counter)
    entries: list = field(default_factory=list)

    def add(self, scene_id: str, frame: int, reason: str) -> None:
        self.counts[reason] += 1
        self.entries.append((scene_id, int(frame), reason))

    def merge(self, other: "SkipReport") -> "SkipReport":
        self.counts.update(other.counts)
        self.entries.extend(other.entries)
        return self

    @property
    def total(self) -> int:
        return int(sum(self.counts.values()))


# ----------------------------------------------------------------------------------------------
# Per-scene preparation (shapely geometry built once, queried per sample)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _SceneGeometry:
    lines: np.ndarray  # [L] shapely LineStrings (dividers, boundaries), world frame
    line_cls: np.ndarray  # [L] MapClass
    line_tree: shapely.STRtree
    crossings: np.ndarray  # [P] shapely Polygons, world frame (made valid)
    crossing_tree: shapely.STRtree
    drivable: object  # shapely geometry (prepared) or None
    layers: SceneLayers


def _valid_surface(geom):
    """An invalid (Multi)Polygon made valid, keeping only its surfaces; None when none is left.

    Repaired part by part: GEOS refuses to repair a MultiPolygon whose collapsed (zero-area)
    part would mix dimensions, and a repaired bow-tie may come back with stray lines.
    """
    repaired = shapely.get_parts(shapely.make_valid(shapely.get_parts(geom)))
    polys = [p for p in repaired if p.geom_type == "Polygon" and not p.is_empty]
    return shapely.union_all(polys) if polys else None


def _prepare(scene: Scene) -> _SceneGeometry:
    lines, line_cls, polys = [], [], []
    has_boundary = False
    for el in scene.map_elements:
        pts = np.asarray(el.points, dtype=np.float64)
        if el.cls == MapClass.PED_CROSSING:
            if len(pts) >= 3:
                polys.append(shapely.make_valid(shapely.Polygon(pts)))
            continue
        if el.closed:
            pts = np.concatenate([pts, pts[:1]])
        has_boundary |= el.cls == MapClass.BOUNDARY
        lines.append(shapely.LineString(pts))
        line_cls.append(int(el.cls))
    drivable = scene.drivable
    if drivable is not None and not drivable.is_valid:
        drivable = _valid_surface(drivable)
    if not has_boundary and drivable is not None:
        rings = shapely.get_rings(shapely.get_parts(drivable))
        lines.extend(rings.tolist())
        line_cls.extend([int(MapClass.BOUNDARY)] * len(rings))
    if drivable is not None:
        shapely.prepare(drivable)
    lines_a = np.array(lines, dtype=object)
    polys_a = np.array(polys, dtype=object)
    return _SceneGeometry(
        lines_a,
        np.array(line_cls, dtype=np.int64),
        shapely.STRtree(lines_a),
        polys_a,
        shapely.STRtree(polys_a),
        drivable,
        SceneLayers.from_scene(scene),
    )


def _roi_polygon(x_range, y_range, origin_xy, origin_yaw) -> shapely.Polygon:
    corners = np.array([[x_range[0], y_range[0]], [x_range[1], y_range[0]], [x_range[1], y_range[1]], [x_range[0], y_range[1]]])
    return shapely.Polygon(local_to_world(corners, origin_xy, origin_yaw))


def _resample_lines(lines: np.ndarray, num: int, closed: bool) -> np.ndarray:
    """``[P]`` LineStrings -> ``[P, num, 2]`` points evenly spaced by arc length.

    ``closed``: the lines are rings; ``num`` distinct points are spread over the whole ring.
    Vectorised over all lines at once on their flat coordinates (no per-point shapely objects).
    """
    coords, owner = shapely.get_coordinates(lines, return_index=True)
    n = len(lines)
    first = np.searchsorted(owner, np.arange(n))
    last = np.searchsorted(owner, np.arange(n), side="right") - 1
    seg = np.linalg.norm(np.diff(coords, axis=0), axis=1)
    seg[owner[1:] != owner[:-1]] = 0.0  # no length across the gap between two lines
    cum = np.concatenate([[0.0], np.cumsum(seg)])  # arc length along the concatenation
    total = cum[last] - cum[first]
    frac = np.linspace(0.0, 1.0, num + 1)[:-1] if closed else np.linspace(0.0, 1.0, num)
    target = cum[first][:, None] + frac[None, :] * total[:, None]  # [P, num] global arc position
    j = np.clip(np.searchsorted(cum, target, side="right"), first[:, None] + 1, last[:, None])  # segment end point
    span = cum[j] - cum[j - 1]
    t = np.where(span > 0, (target - cum[j - 1]) / np.where(span > 0, span, 1.0), 0.0)
    return coords[j - 1] + t[..., None] * (coords[j] - coords[j - 1])


def _clip_map(geo: _SceneGeometry, origin_xy, origin_yaw, cfg: SampleConfig) -> tuple[np.ndarray, np.ndarray]:
    """Map elements in the ego frame: points ``[M, N_p, 2]`` float32, classes ``[M]`` int64."""
    roi = _roi_polygon(cfg.roi_x, cfg.roi_y, origin_xy, origin_yaw)
    pieces, classes = [], []
    idx = geo.line_tree.query(roi)
    if len(idx):
        parts, src = shapely.get_parts(shapely.intersection(geo.lines[idx], roi), return_index=True)
        keep = (shapely.get_type_id(parts) == shapely.GeometryType.LINESTRING) & (shapely.length(parts) >= cfg.min_element_length)
        if keep.any():
            pieces.append(_resample_lines(parts[keep], cfg.map_points, closed=False))
            classes.append(geo.line_cls[idx[src[keep]]])
    idx = geo.crossing_tree.query(roi)
    if len(idx):
        parts = shapely.get_parts(shapely.intersection(geo.crossings[idx], roi))
        keep = (shapely.get_type_id(parts) == shapely.GeometryType.POLYGON) & (shapely.area(parts) >= cfg.min_crossing_area)
        if keep.any():
            pieces.append(_resample_lines(shapely.get_exterior_ring(parts[keep]), cfg.map_points, closed=True))
            classes.append(np.full(int(keep.sum()), int(MapClass.PED_CROSSING), dtype=np.int64))
    if not pieces:
        return np.zeros((0, cfg.map_points, 2), np.float32), np.zeros(0, np.int64)
    c, s_ = np.cos(origin_yaw), np.sin(origin_yaw)
    local = (np.concatenate(pieces) - origin_xy) @ np.array([[c, -s_], [s_, c]])
    # Clipped points lie on the ROI edge up to rounding; keep them inside exactly.
    local[..., 0] = np.clip(local[..., 0], *cfg.roi_x)
    local[..., 1] = np.clip(local[..., 1], *cfg.roi_y)
    return local.astype(np.float32), np.concatenate(classes)


def _clip_drivable(geo: _SceneGeometry, origin_xy, origin_yaw, half: float):
    if geo.drivable is None:
        return None
    patch = _roi_polygon((-half, half), (-half, half), origin_xy, origin_yaw)
    clipped = shapely.intersection(geo.drivable, patch)
    local = shapely.transform(clipped, lambda c: world_to_local(c, origin_xy, origin_yaw))
    polys = [p for p in shapely.get_parts(local) if p.geom_type == "Polygon" and not p.is_empty]
    if not polys:
        return shapely.MultiPolygon()
    return polys[0] if len(polys) == 1 else shapely.MultiPolygon(polys)


def _sample_rng(seed: int, scene_id: str, frame: int) -> np.random.Generator:
    """Per-sample generator: the same sample gets the same raster whatever order samples are built in."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(scene_id.encode()), int(frame)])


def _check_rate(scene: Scene, cfg: SampleConfig) -> None:
    if abs(scene.dt * cfg.source_hz - 1.0) > 1e-3:
        raise DataError(scene.metadata.scene_id, "dt", f"{1.0 / cfg.source_hz:g} s frames ({cfg.source_hz:g} Hz)", f"{scene.dt:g} s")


def build_samples(
    scene: Scene,
    config: SampleConfig = SampleConfig(),
    perception_config: PerceptionConfig = PerceptionConfig(),
    seed: int = 0,
) -> tuple[list[Sample], SkipReport]:
    """Cut planning samples from ``scene`` (see the module docstring for what each field holds).

    Returns the samples in time order and a :class:`SkipReport` of frames that gave none.
    ``seed`` drives the raster degradations; each sample's generator is derived from
    ``(seed, scene_id, frame)``.
    """
    cfg = config
    _check_rate(scene, cfg)
    sid = scene.metadata.scene_id
    s = cfg.frames_per_step
    n = scene.num_frames
    report = SkipReport()
    frames = np.arange(cfg.start_offset, n, s)
    window = scene.metadata.extra.get("sample_frames")
    if window is not None:  # a derived view that is a sample only at some of its frames (uncad.data.recovery); start_offset does not apply
        if not (
            isinstance(window, (list, tuple)) and len(window) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in window)
        ):
            raise DataError(sid, "metadata.extra.sample_frames", "[first, last] frame indices", repr(window))
        frames = np.arange(window[0], min(n - 1, window[1]) + 1, s)
    geo = _prepare(scene)
    tf = cfg.future_steps
    fut_off = s * np.arange(1, tf + 1)
    hist_off = -s * np.arange(cfg.history_steps, 0, -1)
    out: list[Sample] = []
    for f in frames:
        if f - s * cfg.history_steps < 0:
            report.add(sid, f, SKIP_HISTORY)
            continue
        fidx = f + fut_off
        fmask = fidx < n
        if int(fmask.sum()) < cfg.min_future_steps:
            report.add(sid, f, SKIP_NO_FUTURE)
            continue
        out.append(_build_one(scene, geo, int(f), fidx, fmask, hist_off, cfg, perception_config, seed))
    return out, report


# long: one sample in build order (ego, agents in the ROI and their futures, obstacles, GT conflict), all in the frame's ego transform
def _build_one(
    scene: Scene, geo: _SceneGeometry, f: int, fidx, fmask, hist_off, cfg: SampleConfig, pcfg: PerceptionConfig, seed: int
) -> Sample:
    o, yaw = scene.ego_xy[f], float(scene.ego_yaw[f])
    fi = np.minimum(fidx, scene.num_frames - 1)
    tf = len(fidx)
    c, s_ = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s_], [s_, c]])
    to_ego = lambda p: (p - o) @ rot  # noqa: E731  world -> ego frame now (one matmul: this is the hot loop)

    history = to_ego(scene.ego_xy[f + hist_off]).astype(np.float32)
    future = np.where(fmask[:, None], to_ego(scene.ego_xy[fi]), 0.0).astype(np.float32)
    future_yaw = np.where(fmask, wrap_angle(scene.ego_yaw[fi] - yaw), 0.0).astype(np.float32)
    command = command_from_future(future, fmask)

    # Agents inside the ROI now, with their futures.
    valid_now = scene.agent_valid[:, f]
    xy_now = to_ego(scene.agent_xy[:, f])
    in_roi = (
        valid_now
        & (xy_now[:, 0] >= cfg.roi_x[0])
        & (xy_now[:, 0] <= cfg.roi_x[1])
        & (xy_now[:, 1] >= cfg.roi_y[0])
        & (xy_now[:, 1] <= cfg.roi_y[1])
    )
    a = np.flatnonzero(in_roi)
    vel = scene.agent_vel[a, f]
    boxes = np.concatenate([xy_now[a], wrap_angle(scene.agent_yaw[a, f] - yaw)[:, None], scene.agent_size[a]], 1).astype(np.float32)
    agent_vel = (vel @ rot).astype(np.float32)
    afm = scene.agent_valid[a][:, fi] & fmask[None]
    afut = np.where(afm[..., None], to_ego(scene.agent_xy[a][:, fi]), 0.0).astype(np.float32)

    # Obstacles: every valid box of each future frame near the ego, packed to the front per step.
    ov = scene.agent_valid[:, fi] & fmask[None]  # [A_all, T_f]
    oxy = to_ego(scene.agent_xy[:, fi])  # [A_all, T_f, 2]
    ov &= (np.abs(oxy) <= cfg.obstacle_half_extent).all(-1)
    k = int(ov.sum(0).max()) if ov.size else 0
    order = np.argsort(~ov, axis=0, kind="stable")[:k].T  # [T_f, K] agent indices, valid first
    tt = np.arange(tf)[:, None]
    omask = ov[order, tt] if k else np.zeros((tf, 0), bool)
    oyaw = wrap_angle(scene.agent_yaw[order, fi[tt]] - yaw)
    obox = np.concatenate([oxy[order, tt], oyaw[..., None], scene.agent_size[order]], -1) if k else np.zeros((tf, 0, 5))
    obox = np.where(omask[..., None], obox, 0.0).astype(np.float32)
    ocls = np.where(omask, scene.agent_cls[order], 0).astype(np.int64) if k else np.zeros((tf, 0), np.int64)

    map_points, map_cls = _clip_map(geo, o, yaw, cfg)
    drivable = _clip_drivable(geo, o, yaw, cfg.drivable_half_extent)

    # GT footprint conflict, checked in the world frame against the full drivable area.
    if geo.drivable is not None:
        wyaw = scene.ego_yaw[fi]
        cx = scene.ego_xy[fi, 0] + EGO_CENTER_OFFSET * np.cos(wyaw)
        cy = scene.ego_xy[fi, 1] + EGO_CENTER_OFFSET * np.sin(wyaw)
        corners = box_corners(cx, cy, wyaw, EGO_LENGTH, EGO_WIDTH)  # [T_f, 4, 2]
        inside = shapely.intersects_xy(geo.drivable, corners[..., 0], corners[..., 1])
        gt_conflict = ~inside.all(-1) & fmask
    else:
        gt_conflict = np.zeros(tf, dtype=bool)

    rng = _sample_rng(seed, scene.metadata.scene_id, f)
    past_boxes = [agent_boxes_at(scene, f, sec) for _, sec in AGENT_CHANNEL_SECONDS]
    raster = render_with_memory(geo.layers, o, yaw, past_boxes, pcfg, rng, memory_views(scene, f, pcfg))

    meta = scene.metadata
    return Sample(
        inputs=Inputs(raster=raster, ego_history=history, command=int(command)),
        targets=Targets(
            ego_future=future,
            ego_future_yaw=future_yaw,
            ego_future_mask=fmask.copy(),
            agent_boxes=boxes,
            agent_cls=scene.agent_cls[a].astype(np.int64),
            agent_vel=agent_vel,
            agent_future=afut,
            agent_future_mask=afm,
            map_points=map_points,
            map_cls=map_cls,
            drivable=drivable,
            gt_conflict=gt_conflict,
            obstacle_boxes=obox,
            obstacle_cls=ocls,
            obstacle_mask=omask,
            complete=bool(fmask.all()),
        ),
        meta=SampleMeta(
            sample_id=f"{meta.scene_id}:{f:05d}",
            scene_id=meta.scene_id,
            source=meta.source,
            frame=f,
            timestamp=float(scene.timestamps[f]),
            licence=meta.licence,
        ),
    )


__all__ = ["SampleConfig", "SkipReport", "build_samples", "SKIP_HISTORY", "SKIP_NO_FUTURE"]
