"""Other road users in closed loop: IDM car-following and the reactive agents.

Non-reactive agents replay their logs (:mod:`uncad.sim.rollout` copies them); with
``ClosedLoopConfig.reactive`` the agents of :class:`ReactiveConfig` ``classes`` follow their
logged path instead, never further than their log has gone, and brake with IDM (Treiber et al.
2000; parameters :class:`uncad.data.procedural.config.IDMParams`, shared with the procedural
traffic) when the simulated ego is ahead of them on it. SI units, world frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..data.procedural.config import IDMParams
from ..geometry import EGO_CENTER_OFFSET, EGO_LENGTH, wrap_angle
from ..scene import AgentClass, Scene


@dataclass(frozen=True)
class ReactiveConfig:
    """Reactive agents (``ClosedLoopConfig.reactive``): agents of ``classes`` follow their logged
    path, at most as far as their log has gone, and brake for the ego with IDM when its footprint
    is ahead of them on that path (longitudinal gap in (0, ``lookahead``], lateral offset of the
    ego centre within ``lane_half_width``, heading difference below ``max_heading_diff``) *and*
    closer than IDM's desired gap; otherwise they replay their log (catching up, if delayed, at
    IDM's free-road acceleration)."""

    idm: IDMParams = IDMParams()
    classes: tuple = (int(AgentClass.VEHICLE),)
    lane_half_width: float = 1.8
    lookahead: float = 40.0
    max_heading_diff: float = math.pi / 3


def idm_desired_gap(v: np.ndarray, dv: np.ndarray, p: IDMParams = IDMParams()) -> np.ndarray:
    """IDM's desired bumper gap ``s*`` (m) at speed ``v`` closing on its leader at ``dv`` (m/s)."""
    return p.min_gap + np.maximum(0.0, v * p.time_headway + v * dv / (2.0 * math.sqrt(p.max_accel * p.comfort_decel)))


def idm_accel(v: np.ndarray, v0: np.ndarray, gap: np.ndarray, dv: np.ndarray, p: IDMParams = IDMParams()) -> np.ndarray:
    """IDM acceleration ``[...]``: speed ``v``, desired speed ``v0``, bumper gap ``gap`` (inf when no
    leader), approach rate ``dv = v - v_leader`` (SI units). Bounded below by ``-max_decel``."""
    v0 = np.maximum(v0, 0.1)
    s_star = idm_desired_gap(v, dv, p)
    inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.1)) ** 2, 0.0)
    return np.maximum(p.max_accel * (1.0 - (v / v0) ** p.delta - inter), -p.max_decel)


class ReactiveAgents:
    """Agents progressing along their logged paths (arc length ``s``), never beyond their log.
    One per scene; :meth:`step` is called once per simulated frame, in order."""

    def __init__(self, scene: Scene, cfg: ReactiveConfig) -> None:
        self.cfg = cfg
        xy, valid = scene.agent_xy, scene.agent_valid
        step = np.where(valid[:, 1:] & valid[:, :-1], np.linalg.norm(np.diff(xy, axis=1), axis=-1), 0.0)
        self.s_log = np.concatenate([np.zeros((len(xy), 1)), np.cumsum(step, 1)], 1)  # [A, T] non-decreasing
        self.active = np.isin(scene.agent_cls, cfg.classes)
        self.s = None  # set at the first frame
        self.v = None

    def locate(self, scene: Scene, s: np.ndarray, f: int) -> tuple[np.ndarray, np.ndarray]:
        """World positions ``[A, 2]`` and yaws ``[A]`` at arc lengths ``s`` along each logged path,
        searched among the frames up to ``f`` (a delayed agent is where its log was earlier)."""
        a = len(s)
        cum = self.s_log[:, : f + 1]
        # The last frame whose logged arc length is <= s, then interpolate to the next.
        j = np.clip((cum <= s[:, None] + 1e-9).sum(1) - 1, 0, f)
        k = np.minimum(j + 1, f)
        ar = np.arange(a)
        span = cum[ar, k] - cum[ar, j]
        w = np.where(span > 1e-9, (s - cum[ar, j]) / np.maximum(span, 1e-9), 0.0)
        p = scene.agent_xy[ar, j] + w[:, None] * (scene.agent_xy[ar, k] - scene.agent_xy[ar, j])
        yaw = scene.agent_yaw[ar, j] + w * wrap_angle(scene.agent_yaw[ar, k] - scene.agent_yaw[ar, j])
        return p, yaw

    def step(self, scene: Scene, f: int, ego_state: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Positions and yaws of all agents at frame ``f + 1`` given the ego state at ``f``."""
        if self.s is None:
            self.s = self.s_log[:, f].copy()
            self.v = np.linalg.norm(scene.agent_vel[:, f], axis=-1)
        p, yaw = self.locate(scene, self.s, f)
        hx, hy = np.cos(yaw), np.sin(yaw)
        ego_c = ego_state[:2] + EGO_CENTER_OFFSET * np.array([math.cos(ego_state[2]), math.sin(ego_state[2])])
        d = ego_c - p
        lon = d[:, 0] * hx + d[:, 1] * hy
        lat = -d[:, 0] * hy + d[:, 1] * hx
        ego_v_along = ego_state[3] * np.cos(wrap_angle(ego_state[2] - yaw))
        gap = lon - 0.5 * scene.agent_size[:, 0] - 0.5 * EGO_LENGTH
        lead = (
            (lon > 0)
            & (lon <= self.cfg.lookahead)
            & (np.abs(lat) <= self.cfg.lane_half_width)
            & (np.abs(wrap_angle(ego_state[2] - yaw)) <= self.cfg.max_heading_diff)
        )
        v_log = np.linalg.norm(scene.agent_vel[:, min(f + 1, scene.num_frames - 1)], axis=-1)
        dv = self.v - ego_v_along
        # An agent deviates from its log only while IDM's desired gap to the ego is violated;
        # otherwise its log (which the cap below enforces) is safe enough to replay.
        binding = lead & (gap < idm_desired_gap(self.v, dv, self.cfg.idm))
        a = np.where(binding, idm_accel(self.v, np.maximum(v_log, self.v), np.where(lead, gap, np.inf), dv, self.cfg.idm), np.inf)
        v1 = np.maximum(self.v + a * dt, 0.0)
        g = min(f + 1, scene.num_frames - 1)
        s1 = np.minimum(self.s + v1 * dt, self.s_log[:, g])
        s1 = np.where(self.active, s1, self.s_log[:, g])  # the other classes replay their logs
        self.v = np.where(self.active, (s1 - self.s) / dt, v_log)
        self.s = s1
        return self.locate(scene, s1, g)


__all__ = ["IDMParams", "ReactiveConfig", "ReactiveAgents", "idm_desired_gap", "idm_accel"]
