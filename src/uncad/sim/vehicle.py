"""The simulated ego car: a kinematic bicycle model, its actuator lag, and the tracking controller
that turns a timed plan into acceleration and steering (vectorised over leading dimensions, so
one call steps every scene of a closed-loop batch).

States are ``[..., 4]`` (x, y, yaw, v): metres in the world frame, yaw in radians
counter-clockwise, speed in m/s; the reference point is the log's (rear-axle) point and the
footprint the metric one (4.084 x 1.85 m, centre 0.5 m ahead, :func:`ego_footprint`). Used by
:mod:`uncad.sim.rollout`; the laws are in ``docs/metrics.md``, "Closed-loop".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..geometry import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH, box_corners, wrap_angle


@dataclass(frozen=True)
class VehicleConfig:
    """Kinematic bicycle model limits (SI units). ``wheelbase`` of a mid-size car (~2.9 m);
    steering angle and rate as a passenger car's; braking down to ``-max_decel``."""

    wheelbase: float = 2.9
    max_steer: float = 0.6  # rad (~34 deg)
    max_steer_rate: float = 0.8  # rad/s
    max_accel: float = 3.0  # m/s^2
    max_decel: float = 6.0  # m/s^2 (positive number)
    max_speed: float = 30.0  # m/s
    # Powertrain / brake response: the applied acceleration follows the command as a first-order
    # lag with this time constant (s), so a new plan every 0.5 s does not jolt the car.
    accel_time_constant: float = 0.3

    def __post_init__(self) -> None:
        for name in ("wheelbase", "max_steer", "max_steer_rate", "max_accel", "max_decel", "max_speed", "accel_time_constant"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"VehicleConfig.{name}: expected > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class ControllerConfig:
    """Tracking controller.

    Steering: pure pursuit towards the plan point ``lookahead`` metres further along the plan
    than the ego's projection on it, ``lookahead = clip(lookahead_min + lookahead_time * v,
    lookahead_min, lookahead_max)``.
    Acceleration: ``a = speed_gain * (v_ref - v) + position_gain * (s_ref - s)`` where ``s_ref(tau)``
    is the arc length the plan reaches ``tau`` seconds after it was made and ``s`` the distance
    the ego has covered along it: a PI law on speed (the position error is the integral of the
    speed error since the plan started). ``v_ref`` is read ``speed_preview`` seconds ahead.
    Plans shorter than ``min_plan_length`` metres give no steering direction: the wheel is held.
    Plans are first cut where they turn back (:func:`forward_plan`).
    """

    lookahead_min: float = 3.0
    lookahead_time: float = 0.6
    lookahead_max: float = 15.0
    speed_gain: float = 1.5
    position_gain: float = 0.6
    speed_preview: float = 0.2
    min_plan_length: float = 0.5
    # The car does not reverse: a plan is cut (it stops there) at the first waypoint whose step
    # points backwards, i.e. whose direction has a cosine below this with the previous step's
    # (the first step: with the heading). -0.5 allows turns of up to 120 degrees per 0.5 s.
    reversal_cos: float = -0.5

    def __post_init__(self) -> None:
        if not 0 < self.lookahead_min <= self.lookahead_max:
            raise ConfigError(
                "ControllerConfig.lookahead_min: expected 0 < lookahead_min <= lookahead_max, "
                f"got {self.lookahead_min}, {self.lookahead_max}"
            )


def bicycle_step(state: np.ndarray, accel: np.ndarray, steer: np.ndarray, dt: float, cfg: VehicleConfig = VehicleConfig()) -> np.ndarray:
    """Advance kinematic bicycle states ``[..., 4]`` (x, y, yaw, v) by ``dt`` seconds.

    ``accel [...]`` m/s^2 and ``steer [...]`` rad are held over the step (clipped to the limits).
    The rear axle moves on an arc of curvature ``tan(steer) / wheelbase``; the arc is integrated
    exactly (so a constant steer traces a circle of radius ``wheelbase / tan(steer)`` whatever
    ``dt``), the speed changes linearly and never goes negative (the car stops, no reverse).
    """
    s = np.asarray(state, dtype=np.float64)
    a = np.clip(accel, -cfg.max_decel, cfg.max_accel)
    delta = np.clip(steer, -cfg.max_steer, cfg.max_steer)
    v0 = s[..., 3]
    v1 = np.clip(v0 + a * dt, 0.0, cfg.max_speed)
    # Distance: the trapezoid, except when braking to a stop inside the step (then v0^2 / 2|a|).
    stops = (v0 + a * dt < 0.0) & (a < 0)
    ds = np.where(stops, v0**2 / (2.0 * np.maximum(-a, 1e-9)), 0.5 * (v0 + v1) * dt)
    dth = np.tan(delta) / cfg.wheelbase * ds
    chord = ds * np.sinc(dth / (2.0 * np.pi))  # 2 R sin(dth / 2), exact and stable as dth -> 0
    heading = s[..., 2] + 0.5 * dth
    return np.stack([s[..., 0] + chord * np.cos(heading), s[..., 1] + chord * np.sin(heading), wrap_angle(s[..., 2] + dth), v1], -1)


def actuate(applied: np.ndarray, command: np.ndarray, dt: float, cfg: VehicleConfig = VehicleConfig()) -> np.ndarray:
    """Acceleration applied over the next step ``[...]``: the previous one moved towards the
    ``command`` by the first-order lag of ``cfg.accel_time_constant`` (m/s^2)."""
    return applied + (np.asarray(command) - applied) * min(1.0, dt / cfg.accel_time_constant)


def forward_plan(traj: np.ndarray, reversal_cos: float = -0.5) -> np.ndarray:
    """Plans ``[..., T, 2]`` (ego frame, starting from the origin heading +x) cut at their first
    backward step: from that waypoint on, every waypoint is replaced by the last one before it,
    so the tracked plan stops there instead of asking a car that cannot reverse to turn back."""
    t = np.asarray(traj, dtype=np.float64)
    prev = np.concatenate([np.zeros_like(t[..., :1, :]), t[..., :-1, :]], -2)
    d = t - prev  # [..., T, 2]
    ref = np.concatenate([np.broadcast_to(np.array([1.0, 0.0]), d[..., :1, :].shape), d[..., :-1, :]], -2)
    norm = np.linalg.norm(d, axis=-1) * np.linalg.norm(ref, axis=-1)
    cos = np.where(norm > 1e-9, (d * ref).sum(-1) / np.maximum(norm, 1e-9), 1.0)
    bad = np.logical_or.accumulate(cos < reversal_cos, axis=-1)
    keep = np.where(bad, -1, np.arange(t.shape[-2]))
    last = np.maximum.accumulate(keep, axis=-1)  # index of the last good waypoint (-1: the origin)
    padded = np.concatenate([np.zeros_like(t[..., :1, :]), t], -2)
    return np.take_along_axis(padded, (last + 1)[..., None].repeat(2, -1), -2)


def _project(path: np.ndarray, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length of the projection of ``point [..., 2]`` on polylines ``path [..., P, 2]`` and
    the cumulative arc length ``[..., P]`` of each path."""
    seg = np.diff(path, axis=-2)  # [..., P-1, 2]
    seg_len = np.linalg.norm(seg, axis=-1)
    cum = np.concatenate([np.zeros(seg_len.shape[:-1] + (1,)), np.cumsum(seg_len, -1)], -1)
    rel = point[..., None, :] - path[..., :-1, :]
    t = np.clip((rel * seg).sum(-1) / np.maximum(seg_len**2, 1e-12), 0.0, 1.0)
    d = np.linalg.norm(rel - t[..., None] * seg, axis=-1)
    i = d.argmin(-1)
    take = lambda x: np.take_along_axis(x, i[..., None], -1)[..., 0]  # noqa: E731
    return take(cum[..., :-1]) + take(t) * take(seg_len), cum


def _point_at(path: np.ndarray, cum: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Points ``[..., 2]`` at arc length ``s [...]`` along ``path [..., P, 2]`` (cumulative ``cum``);
    beyond the end the last segment is extended."""
    p = path.shape[-2]
    i = np.clip((cum <= s[..., None]).sum(-1) - 1, 0, p - 2)
    take = lambda x, j: np.take_along_axis(x, j[..., None, None].repeat(2, -1), -2)[..., 0, :]  # noqa: E731
    a, b = take(path, i), take(path, i + 1)
    c0 = np.take_along_axis(cum, i[..., None], -1)[..., 0]
    length = np.maximum(np.linalg.norm(b - a, axis=-1), 1e-9)
    return a + ((s - c0) / length)[..., None] * (b - a)


def tracking_command(
    state: np.ndarray,
    plan_xy: np.ndarray,
    plan_dt: float,
    elapsed: np.ndarray,
    prev_steer: np.ndarray,
    dt: float,
    vehicle: VehicleConfig = VehicleConfig(),
    cfg: ControllerConfig = ControllerConfig(),
) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration and steering ``([...], [...])`` that track a timed plan.

    state      [..., 4] (x, y, yaw, v) world
    plan_xy    [..., P, 2] world positions at times 0, plan_dt, 2 plan_dt, ... after the plan was
               made (index 0 = the ego position then)
    elapsed    [...] seconds since the plan was made; prev_steer [...] the steering now (rad)
    See :class:`ControllerConfig` for the laws.
    """
    st = np.asarray(state, dtype=np.float64)
    plan = np.asarray(plan_xy, dtype=np.float64)
    s_ego, cum = _project(plan, st[..., :2])
    times = plan_dt * np.arange(plan.shape[-2])
    total = cum[..., -1]
    # Reference arc length and speed along the plan's own timing (speeds at segment midpoints).
    tau = np.broadcast_to(np.asarray(elapsed, dtype=np.float64), total.shape)
    s_ref = _interp_shared(tau, times, cum)
    v_ref = _interp_shared(tau + cfg.speed_preview, times[:-1] + 0.5 * plan_dt, np.diff(cum, axis=-1) / plan_dt)
    v = st[..., 3]
    accel = cfg.speed_gain * (v_ref - v) + cfg.position_gain * (s_ref - s_ego)
    # Pure pursuit on the rear axle.
    ld = np.clip(cfg.lookahead_min + cfg.lookahead_time * v, cfg.lookahead_min, cfg.lookahead_max)
    target = _point_at(plan, cum, s_ego + ld)
    local = world_to_local_batched(target, st[..., :2], st[..., 2])
    dist = np.maximum(np.linalg.norm(local, axis=-1), 1e-6)
    alpha = np.arctan2(local[..., 1], local[..., 0])
    steer = np.arctan(2.0 * vehicle.wheelbase * np.sin(alpha) / dist)
    # A plan that (nearly) stands still has no direction to steer for; its zero reference speed
    # already brakes through the speed law.
    steer = np.where(total < cfg.min_plan_length, prev_steer, steer)
    max_delta = vehicle.max_steer_rate * dt
    steer = prev_steer + np.clip(steer - prev_steer, -max_delta, max_delta)
    return np.clip(accel, -vehicle.max_decel, vehicle.max_accel), np.clip(steer, -vehicle.max_steer, vehicle.max_steer)


def _interp_shared(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """``np.interp`` per leading index: ``x [...]``, shared increasing ``xp [P]``, values ``fp [..., P]``
    (held constant outside ``xp``)."""
    xc = np.clip(x, xp[0], xp[-1])
    i = np.clip(np.searchsorted(xp, xc, side="right") - 1, 0, len(xp) - 2)
    w = (xc - xp[i]) / (xp[i + 1] - xp[i])
    lo = np.take_along_axis(fp, i[..., None], -1)[..., 0]
    hi = np.take_along_axis(fp, (i + 1)[..., None], -1)[..., 0]
    return lo + w * (hi - lo)


def world_to_local_batched(points: np.ndarray, origin_xy: np.ndarray, origin_yaw: np.ndarray) -> np.ndarray:
    """:func:`uncad.geometry.world_to_local` with one pose per leading index: points ``[..., 2]``,
    origins ``[..., 2]`` and yaws ``[...]``."""
    c, s = np.cos(origin_yaw), np.sin(origin_yaw)
    d = np.asarray(points, dtype=np.float64) - origin_xy
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def ego_footprint(ego: np.ndarray) -> np.ndarray:
    """Footprint corners ``[K, 4, 2]`` of ego states ``[K, >=3]`` (metric footprint, heading aligned)."""
    c, s = np.cos(ego[:, 2]), np.sin(ego[:, 2])
    return box_corners(ego[:, 0] + EGO_CENTER_OFFSET * c, ego[:, 1] + EGO_CENTER_OFFSET * s, ego[:, 2], EGO_LENGTH, EGO_WIDTH)


__all__ = [
    "VehicleConfig",
    "ControllerConfig",
    "bicycle_step",
    "actuate",
    "forward_plan",
    "tracking_command",
    "world_to_local_batched",
    "ego_footprint",
]
