"""Closed-loop metrics of one rollout, in the style of nuPlan / NAVSIM (``docs/metrics.md``,
"Closed-loop"). One function per term, as NAVSIM's PDM scorer has one method per sub-score,
each returning a small frozen result:

    NC   :func:`no_collision`          1, ``static_multiplier`` (only static objects hit at fault) or 0
    DAC  :func:`drivable_compliance`   1 / 0; NaN when the scene has no drivable area
    EP   :func:`ego_progress`          progress along the expert route relative to the expert's, in [0, 1]
    TTC  :func:`time_to_collision`     1 / 0: no frame with a time to collision within the horizon
    C    :func:`comfort`               1 / 0: smoothed accelerations, jerk and yaw rates within bounds

    score = NC * DAC * (w_EP EP + w_TTC TTC + w_C C) / (w_EP + w_TTC + w_C)   (a NaN DAC counts as 1)

:func:`scene_metrics` runs them all and returns the report row (:data:`METRIC_COLUMNS` plus the
events and frames behind them); :func:`aggregate_closed_loop` averages rows over scenes.

The terms are per-scene scalars, so they do not use :class:`uncad.metrics.results.MetricResult`
(per-sample, per-2 Hz-step values aggregated over 1/2/3 s horizons, which a closed-loop term has
not). A rollout is anything with the arrays of :class:`RolloutArrays`:
:class:`uncad.sim.rollout.Rollout` is one. This module does not import the simulator, which
carries a :class:`MetricConfig` in its run config.

World frame, metres, seconds, radians; the ego footprint is the metric one
(:func:`uncad.sim.vehicle.ego_footprint`); K simulated frames, A agents.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Optional, Protocol, Sequence

import numpy as np
import shapely

from ..geometry import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH, box_corners, world_to_local, wrap_angle
from ..scene import AgentClass, Scene
from ..sim.vehicle import VehicleConfig, ego_footprint
from .planning import _sat_overlap as sat_overlap

METRIC_COLUMNS = (
    "score",
    "no_at_fault_collision",
    "drivable_compliance",
    "progress",
    "ttc_ok",
    "comfort_ok",
    "collisions",
    "at_fault_collisions",
    "offroad_seconds",
    "offroad_metres",
    "ttc_violation_seconds",
    "max_lon_accel",
    "min_lon_accel",
    "max_abs_lon_jerk",
    "max_abs_yaw_rate",
    "max_abs_lat_accel",
    "distance",
    "seconds",
)

# The ego's rear bumper line, ego frame (m): agents behind it are not the ego's fault, nor a TTC case.
_REAR_X = EGO_CENTER_OFFSET - 0.5 * EGO_LENGTH


@dataclass(frozen=True)
class MetricConfig:
    """Closed-loop metric thresholds (defaults from nuPlan's closed-loop score where it has one).

    stopped_speed         the ego counts as stopped below this speed (m/s): collisions then are
                          not at fault and TTC is not checked
    static_speed          an agent whose logged speed never exceeds this is a static object
    static_multiplier     collision multiplier when every at-fault collision is with static objects
    offroad_tolerance     a footprint corner further than this outside the drivable area is off-road
    ttc_horizon/ttc_step  look-ahead of the TTC test (s), at constant speed and turn rate
    ttc_max_yaw_rate      agents' turn rates are clipped to this (rad/s; box yaw noise)
    progress_min_distance below this expert progress (m) the progress ratio is 1
    smooth_window         frames of the Savitzky-Golay filter applied before differentiating
    max_lon_accel / min_lon_accel / max_lat_accel / max_yaw_rate / max_yaw_accel / max_lon_jerk
                          comfort bounds (m/s^2, rad/s, rad/s^2, m/s^3)
    weight_progress / weight_ttc / weight_comfort   weights of the averaged terms of the score
    """

    stopped_speed: float = 0.05
    static_speed: float = 0.2
    static_multiplier: float = 0.5
    offroad_tolerance: float = 0.3
    ttc_horizon: float = 1.0
    ttc_step: float = 0.1
    ttc_max_yaw_rate: float = 1.0
    progress_min_distance: float = 5.0
    smooth_window: int = 7
    max_lon_accel: float = 2.40
    min_lon_accel: float = -4.05
    max_lat_accel: float = 4.89
    max_yaw_rate: float = 0.95
    max_yaw_accel: float = 1.93
    max_lon_jerk: float = 4.13
    weight_progress: float = 5.0
    weight_ttc: float = 5.0
    weight_comfort: float = 2.0


class RolloutArrays(Protocol):
    """What the metrics read of a rollout (see :class:`uncad.sim.rollout.Rollout`).

    frames [K] log frame indices; ego [K, 4] (x, y, yaw, v) world; steer [K] steering applied
    from each frame (rad); agent_xy [A, K, 2], agent_yaw [A, K], agent_vel [A, K, 2],
    agent_valid [A, K]: the agents as simulated; seconds: simulated time (s).
    """

    @property
    def scene_id(self) -> str: ...
    @property
    def frames(self) -> np.ndarray: ...
    @property
    def ego(self) -> np.ndarray: ...
    @property
    def steer(self) -> np.ndarray: ...
    @property
    def agent_xy(self) -> np.ndarray: ...
    @property
    def agent_yaw(self) -> np.ndarray: ...
    @property
    def agent_vel(self) -> np.ndarray: ...
    @property
    def agent_valid(self) -> np.ndarray: ...
    @property
    def seconds(self) -> float: ...


# ----------------------------------------------------------------------------------------------
# Shared geometry
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EgoContacts:
    """The ego footprint over a rollout and where it touches agents (shared by NC, DAC and TTC).

    corners [K, 4, 2] footprint corners; centre [K, 2]; boxes [A, K, 5] agent boxes (x, y, yaw,
    length, width) as simulated; hit [A, K] bool: the agent's box overlaps the footprint.
    """

    corners: np.ndarray
    centre: np.ndarray
    boxes: np.ndarray
    hit: np.ndarray


def ego_contacts(scene: Scene, rollout: RolloutArrays) -> EgoContacts:
    """:class:`EgoContacts` of ``rollout`` (agent sizes from ``scene``)."""
    corners = ego_footprint(rollout.ego)
    centre = corners.mean(1)
    boxes = np.concatenate(
        [rollout.agent_xy, rollout.agent_yaw[..., None], np.broadcast_to(scene.agent_size[:, None], rollout.agent_xy.shape)], -1
    )
    return EgoContacts(corners, centre, boxes, _overlaps(corners, centre, boxes, rollout.agent_valid))


def _overlaps(ego_corners: np.ndarray, ego_centre: np.ndarray, boxes: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``[A, ...]`` whether agent boxes ``[A, ..., 5]`` (valid ``[A, ...]``) overlap the ego footprints
    ``[..., 4, 2]`` (centres ``[..., 2]``); a circle pre-test keeps the exact test sparse."""
    reach = 0.5 * math.hypot(EGO_LENGTH, EGO_WIDTH) + 0.5 * np.hypot(boxes[..., 3], boxes[..., 4])
    near = valid & (np.linalg.norm(boxes[..., :2] - ego_centre, axis=-1) <= reach)
    out = np.zeros(valid.shape, dtype=bool)
    idx = np.nonzero(near)
    if len(idx[0]):
        b = boxes[idx]
        ec = np.broadcast_to(ego_corners, valid.shape + (4, 2))[idx]
        out[idx] = sat_overlap(ec, box_corners(b[:, 0], b[:, 1], b[:, 2], b[:, 3], b[:, 4]))
    return out


def _step_lengths(ego: np.ndarray) -> np.ndarray:
    """Distance ``[K]`` driven into each frame from the previous one (0 at the first), metres."""
    return np.concatenate([[0.0], np.linalg.norm(np.diff(ego[:, :2], axis=0), axis=1)])


def _smooth_derivative(x: np.ndarray, dt: float, deriv: int, window: int) -> np.ndarray:
    from scipy.signal import savgol_filter

    w = min(window, len(x) if len(x) % 2 else len(x) - 1)
    if w < deriv + 2:
        return np.zeros_like(x)
    return savgol_filter(x, w, min(deriv + 1, w - 1), deriv=deriv, delta=dt, mode="interp")


def _ctrv(xy: np.ndarray, heading: np.ndarray, speed: np.ndarray, omega: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``[..., H, 2]`` and headings ``[..., H]`` after ``tau [H]`` seconds at constant speed
    and turn rate, from ``xy [..., 2]``, ``heading``, ``speed`` (m/s) and ``omega`` (rad/s) ``[...]``."""
    ds = speed[..., None] * tau
    dth = omega[..., None] * tau
    chord = ds * np.sinc(dth / (2.0 * np.pi))
    mid = heading[..., None] + 0.5 * dth
    return xy[..., None, :] + np.stack([chord * np.cos(mid), chord * np.sin(mid)], -1), heading[..., None] + dth


# ----------------------------------------------------------------------------------------------
# The terms
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CollisionTerm:
    """NC: ``value`` 1 without at-fault collisions, ``static_multiplier`` when every at-fault one
    is with a static object, else 0. ``events``: one dict per agent touched, at its first contact
    frame: ``frame`` (log frame), ``agent`` (id), ``cls`` (class name), ``at_fault``, ``static``."""

    name: ClassVar[str] = "NC"
    value: float
    events: list

    @property
    def at_fault(self) -> int:
        """Number of at-fault collisions."""
        return len([e for e in self.events if e["at_fault"]])


def no_collision(
    scene: Scene, rollout: RolloutArrays, cfg: MetricConfig = MetricConfig(), contacts: Optional[EgoContacts] = None
) -> CollisionTerm:
    """NC of one rollout. A contact is the ego's fault when it moves (speed >= ``stopped_speed``)
    and the agent's centre is not behind its rear bumper line; ``contacts`` reuses
    :func:`ego_contacts` when given."""
    hit = (ego_contacts(scene, rollout) if contacts is None else contacts).hit  # [A, K]
    ego = rollout.ego
    speed = ego[:, 3]
    logged_speed = np.where(scene.agent_valid, np.linalg.norm(scene.agent_vel, axis=-1), 0.0).max(1) if scene.num_agents else np.zeros(0)
    static = logged_speed <= cfg.static_speed
    events = []
    for a in np.flatnonzero(hit.any(1)):
        j = int(np.argmax(hit[a]))
        rel = world_to_local(rollout.agent_xy[a, j], ego[j, :2], float(ego[j, 2]))
        rear = rel[0] < _REAR_X
        at_fault = bool(speed[j] >= cfg.stopped_speed and not rear)
        events.append(
            dict(
                frame=int(rollout.frames[j]),
                agent=scene.agent_ids[a],
                cls=AgentClass(int(scene.agent_cls[a])).name,
                at_fault=at_fault,
                static=bool(static[a]),
            )
        )
    fault = [e for e in events if e["at_fault"]]
    if not fault:
        nc = 1.0
    elif all(e["static"] for e in fault):
        nc = cfg.static_multiplier
    else:
        nc = 0.0
    return CollisionTerm(nc, events)


@dataclass(frozen=True)
class DrivableTerm:
    """DAC: ``value`` 0 if any frame is off-road, else 1; NaN (not scored) without a drivable
    area. ``offroad [K]`` bool per frame; ``offroad_seconds`` (s) and ``offroad_metres`` (m
    driven during off-road frames)."""

    name: ClassVar[str] = "DAC"
    value: float
    offroad: np.ndarray
    offroad_seconds: float
    offroad_metres: float


def drivable_compliance(
    scene: Scene, rollout: RolloutArrays, cfg: MetricConfig = MetricConfig(), contacts: Optional[EgoContacts] = None
) -> DrivableTerm:
    """DAC of one rollout: a frame is off-road when a footprint corner lies further than
    ``offroad_tolerance`` outside ``scene.drivable``."""
    ego = rollout.ego
    k = len(ego)
    corners = ego_footprint(ego) if contacts is None else contacts.corners
    step = _step_lengths(ego)
    if scene.drivable is not None:
        geom = scene.drivable
        shapely.prepare(geom)
        flat = corners.reshape(-1, 2)
        inside = shapely.contains_xy(geom, flat[:, 0], flat[:, 1])
        dist = np.zeros(len(flat))
        if (~inside).any():
            dist[~inside] = shapely.distance(geom, shapely.points(flat[~inside]))
        off = (dist > cfg.offroad_tolerance).reshape(k, 4).any(1)
        dac = 0.0 if off.any() else 1.0
    else:
        off, dac = np.zeros(k, bool), float("nan")
    return DrivableTerm(dac, off, float(off.sum() * float(scene.dt)), float(step[off].sum()))


@dataclass(frozen=True)
class ProgressTerm:
    """EP: ``value`` = ``ego_metres / expert_metres`` clipped to [0, 1], the arc lengths of the
    projections on the expert route of the ego's last position and of the log ego's at the same
    frame; 1 when the expert moved less than ``progress_min_distance`` or there is no route
    (then both lengths are None)."""

    name: ClassVar[str] = "EP"
    value: float
    expert_metres: Optional[float] = None
    ego_metres: Optional[float] = None


def ego_progress(scene: Scene, rollout: RolloutArrays, cfg: MetricConfig = MetricConfig()) -> ProgressTerm:
    """EP of one rollout; the expert route is the logged ego path from the start frame to the log end."""
    route = shapely.LineString(scene.ego_xy[rollout.frames[0] :]) if scene.num_frames - rollout.frames[0] >= 2 else None
    if route is None or not route.length > 0:
        return ProgressTerm(1.0)
    expert = float(route.project(shapely.Point(scene.ego_xy[rollout.frames[-1]])))
    done = float(route.project(shapely.Point(rollout.ego[-1, :2])))
    progress = 1.0 if expert < cfg.progress_min_distance else float(np.clip(done / expert, 0.0, 1.0))
    return ProgressTerm(progress, expert, done)


@dataclass(frozen=True)
class TTCTerm:
    """TTC: ``value`` 0 if any frame violates, else 1. ``violations [K]`` bool per frame;
    ``seconds`` the violating time (s)."""

    name: ClassVar[str] = "TTC"
    value: float
    violations: np.ndarray
    seconds: float


def time_to_collision(
    scene: Scene,
    rollout: RolloutArrays,
    cfg: MetricConfig = MetricConfig(),
    vehicle: VehicleConfig = VehicleConfig(),
    contacts: Optional[EgoContacts] = None,
) -> TTCTerm:
    """TTC of one rollout: at every frame where the ego moves, ego and agents are extrapolated at
    constant speed and turn rate (the ego with its steering through ``vehicle.wheelbase``, an
    agent with its box yaw rate, clipped to ``ttc_max_yaw_rate``) for ``ttc_step`` ...
    ``ttc_horizon`` seconds; a frame violates when a box overlaps the footprint, leaving out
    agents already in contact and agents behind the rear bumper line."""
    c = ego_contacts(scene, rollout) if contacts is None else contacts
    dt = float(scene.dt)
    ego = rollout.ego
    k = len(ego)
    speed = ego[:, 3]
    # Every object keeps its speed and turn rate, so a car following a curve is not projected across it.
    horizons = np.arange(1, int(round(cfg.ttc_horizon / cfg.ttc_step)) + 1) * cfg.ttc_step  # [H]
    heading = np.stack([np.cos(ego[:, 2]), np.sin(ego[:, 2])], -1)
    ego_omega = speed * np.tan(rollout.steer) / vehicle.wheelbase
    exy, eyaw = _ctrv(ego[:, :2], ego[:, 2], speed, ego_omega, horizons)  # [K, H, 2], [K, H]
    ego_fc = ego_footprint(np.concatenate([exy, eyaw[..., None]], -1).reshape(-1, 3)).reshape(k, len(horizons), 4, 2)
    aspeed = np.linalg.norm(rollout.agent_vel, axis=-1)
    amove = np.arctan2(rollout.agent_vel[..., 1], rollout.agent_vel[..., 0])
    aomega = np.zeros_like(aspeed)
    if k > 1:  # backward differences of the box yaw; the first frame takes the forward one
        rate = np.clip(wrap_angle(np.diff(rollout.agent_yaw, axis=1)) / dt, -cfg.ttc_max_yaw_rate, cfg.ttc_max_yaw_rate)
        rate *= rollout.agent_valid[:, 1:] & rollout.agent_valid[:, :-1]
        aomega[:, 1:], aomega[:, 0] = rate, rate[:, 0]
    axy_f, amove_f = _ctrv(rollout.agent_xy, amove, aspeed, aomega, horizons)  # [A, K, H, 2]
    ayaw_f = rollout.agent_yaw[..., None] + (amove_f - amove[..., None])
    fboxes = np.concatenate([axy_f, ayaw_f[..., None], np.broadcast_to(c.boxes[:, :, None, 3:], axy_f.shape[:3] + (2,))], -1)
    rel_x = ((rollout.agent_xy - ego[None, :, :2]) * heading[None]).sum(-1)  # [A, K] along the ego heading
    ttc_valid = rollout.agent_valid & ~c.hit & (rel_x >= _REAR_X) & (speed[None] >= cfg.stopped_speed)
    ttc_hit = _overlaps(ego_fc, ego_fc.mean(-2), fboxes, np.broadcast_to(ttc_valid[..., None], axy_f.shape[:3]))
    ttc_frames = ttc_hit.any((0, 2))
    return TTCTerm(0.0 if ttc_frames.any() else 1.0, ttc_frames, float(ttc_frames.sum() * dt))


@dataclass(frozen=True)
class ComfortTerm:
    """C: ``value`` 1 if every bound of :class:`MetricConfig` holds, else 0, with the extremes of
    the smoothed signals: longitudinal acceleration (m/s^2), |jerk| (m/s^3), |yaw rate| (rad/s),
    |lateral acceleration| = |v * yaw rate| (m/s^2), |yaw acceleration| (rad/s^2)."""

    name: ClassVar[str] = "C"
    value: float
    max_lon_accel: float
    min_lon_accel: float
    max_abs_lon_jerk: float
    max_abs_yaw_rate: float
    max_abs_lat_accel: float
    max_abs_yaw_accel: float


def comfort(scene: Scene, rollout: RolloutArrays, cfg: MetricConfig = MetricConfig()) -> ComfortTerm:
    """C of one rollout: Savitzky-Golay derivatives (``smooth_window`` frames) of the speed and the
    unwrapped yaw."""
    dt = float(scene.dt)
    speed = rollout.ego[:, 3]
    yaw = np.unwrap(rollout.ego[:, 2])
    lon_acc = _smooth_derivative(speed, dt, 1, cfg.smooth_window)
    jerk = _smooth_derivative(speed, dt, 2, cfg.smooth_window)
    yaw_rate = _smooth_derivative(yaw, dt, 1, cfg.smooth_window)
    yaw_acc = _smooth_derivative(yaw, dt, 2, cfg.smooth_window)
    lat_acc = speed * yaw_rate
    ok = (
        lon_acc.max(initial=0) <= cfg.max_lon_accel
        and lon_acc.min(initial=0) >= cfg.min_lon_accel
        and np.abs(lat_acc).max(initial=0) <= cfg.max_lat_accel
        and np.abs(yaw_rate).max(initial=0) <= cfg.max_yaw_rate
        and np.abs(yaw_acc).max(initial=0) <= cfg.max_yaw_accel
        and np.abs(jerk).max(initial=0) <= cfg.max_lon_jerk
    )
    return ComfortTerm(
        float(ok),
        max_lon_accel=float(lon_acc.max(initial=0)),
        min_lon_accel=float(lon_acc.min(initial=0)),
        max_abs_lon_jerk=float(np.abs(jerk).max(initial=0)),
        max_abs_yaw_rate=float(np.abs(yaw_rate).max(initial=0)),
        max_abs_lat_accel=float(np.abs(lat_acc).max(initial=0)),
        max_abs_yaw_accel=float(np.abs(yaw_acc).max(initial=0)),
    )


def closed_loop_score(nc: float, dac: float, progress: float, ttc: float, comfort_ok: float, cfg: MetricConfig = MetricConfig()) -> float:
    """The scene score from the term values: ``NC * DAC * (weighted mean of EP, TTC, C)``; a NaN
    DAC (no drivable area) counts as 1."""
    w = (cfg.weight_progress, cfg.weight_ttc, cfg.weight_comfort)
    dac_term = 1.0 if math.isnan(dac) else dac
    return nc * dac_term * (w[0] * progress + w[1] * ttc + w[2] * comfort_ok) / sum(w)


# ----------------------------------------------------------------------------------------------
# A report row, and the mean over scenes
# ----------------------------------------------------------------------------------------------


def scene_metrics(
    scene: Scene, rollout: RolloutArrays, cfg: MetricConfig = MetricConfig(), vehicle: VehicleConfig = VehicleConfig()
) -> dict:
    """Closed-loop metrics of one rollout (``docs/metrics.md``, "Closed-loop"). Returns a dict
    with the :data:`METRIC_COLUMNS`, ``scene_id``, ``events`` (frame, agent, cls, at_fault, static)
    of each collision and the log frames that are off-road (``offroad_frames``) or violate TTC
    (``ttc_frames``)."""
    contacts = ego_contacts(scene, rollout)
    nc = no_collision(scene, rollout, cfg, contacts)
    dac = drivable_compliance(scene, rollout, cfg, contacts)
    ep = ego_progress(scene, rollout, cfg)
    ttc = time_to_collision(scene, rollout, cfg, vehicle, contacts)
    c = comfort(scene, rollout, cfg)
    score = closed_loop_score(nc.value, dac.value, ep.value, ttc.value, c.value, cfg)
    return dict(
        scene_id=rollout.scene_id,
        log=scene.metadata.log,  # a paired bootstrap over rollouts blocks by it (paired_closed_loop)
        score=score,
        no_at_fault_collision=nc.value,
        drivable_compliance=dac.value,
        progress=ep.value,
        ttc_ok=ttc.value,
        comfort_ok=c.value,
        collisions=len(nc.events),
        at_fault_collisions=nc.at_fault,
        offroad_seconds=dac.offroad_seconds,
        offroad_metres=dac.offroad_metres,
        ttc_violation_seconds=ttc.seconds,
        max_lon_accel=c.max_lon_accel,
        min_lon_accel=c.min_lon_accel,
        max_abs_lon_jerk=c.max_abs_lon_jerk,
        max_abs_yaw_rate=c.max_abs_yaw_rate,
        max_abs_lat_accel=c.max_abs_lat_accel,
        distance=float(_step_lengths(rollout.ego).sum()),
        seconds=rollout.seconds,
        events=nc.events,
        offroad_frames=rollout.frames[dac.offroad].tolist(),
        ttc_frames=rollout.frames[ttc.violations].tolist(),
    )


def aggregate_closed_loop(rows: Sequence[dict]) -> dict:
    """Mean of every metric column over scenes (rows of :func:`scene_metrics`), and of
    ``override_rate`` when the rows have it (NaN or None entries, e.g. no drivable area, skipped);
    ``scenes``: the number of rows."""
    out = {}
    extra = ("override_rate",) if rows and all("override_rate" in r for r in rows) else ()
    for c in METRIC_COLUMNS + extra:
        vals = np.array([np.nan if r[c] is None else r[c] for r in rows], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        out[c] = float(vals.mean()) if len(vals) else None
    out["scenes"] = len(rows)
    return out


__all__ = [
    "METRIC_COLUMNS",
    "MetricConfig",
    "RolloutArrays",
    "EgoContacts",
    "ego_contacts",
    "CollisionTerm",
    "no_collision",
    "DrivableTerm",
    "drivable_compliance",
    "ProgressTerm",
    "ego_progress",
    "TTCTerm",
    "time_to_collision",
    "ComfortTerm",
    "comfort",
    "closed_loop_score",
    "scene_metrics",
    "aggregate_closed_loop",
]
