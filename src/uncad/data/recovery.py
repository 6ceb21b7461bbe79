"""Recovery views: the ego displaced sideways off its logged path, and its future driving back.

A planner trained only on logged driving never sees itself off its lane, so in closed loop a
small drift is never corrected (docs/findings.md, point 14). The sensor raster renders from any
pose, so a log can also show the ego where it was *not*: :func:`recovery_views` cuts windows of
a scene and moves the ego ``offset`` metres along its left normal, for the whole past of the
window (it drove parallel to its path) and for the current frame; over the future the offset
fades to 0 with a smoothstep over ``recover_seconds``, so the future rejoins the logged path.
The heading follows the displaced path. Everything else (map, agents, drivable area) stays as
logged; the displaced ego is the only thing that changes.

What it teaches: the ego history of a displaced window looks like plain driving (a parallel
path), so only the raster (the ego off the lane centre, kerbs and dividers closer on one side)
says which way to steer back. No ground truth reaches the inputs: the future is the target, as
in every sample.

Each window is its own scene (``"<scene_id>~rec<k>"``, ``metadata.extra`` records
``recovery_of``, ``recovery_frame``, ``recovery_offset`` and ``sample_frames``). It starts
``lead_seconds`` before the displaced frame (at least the history), so a raster memory of up to
that long sees the displaced past too, and it runs on to the end of the fade plus the future, so
the displaced frame and the samples of the fade (every 0.5 s) keep their full future where the
log has one (for the default 3 s horizon). Its samples are those frames only (``sample_frames``, honoured by
:func:`uncad.data.samples.build_samples`). Windows are skipped where the ego moves less than
``min_travel`` metres over the future (a standing car does not steer back), where the logged ego
drops below ``min_speed`` during the fade (a stopping car would slide sideways on the spot), or
where the displaced footprint would touch an agent's oriented box.
Offsets are drawn from a generator seeded by the scene id, so the views do not depend on order.
Views of a whole-log split stay in that split (``recover:real-train`` holds training logs only).
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..geometry import EGO_CENTER_OFFSET, EGO_LENGTH, EGO_WIDTH
from ..scene import FUTURE_STEPS, HISTORY_STEPS, STEP_SECONDS, Scene, SceneMetadata


@dataclass(frozen=True)
class RecoveryConfig:
    """offset_min/max: |lateral offset| range, metres (sign drawn at random); every_seconds:
    spacing of the displaced frames; recover_seconds: time to rejoin the logged path; min_travel:
    metres the ego must drive over the future; min_speed: m/s the logged ego keeps over the
    fade; lead_seconds: displaced past before the displaced frame (raised to the history)."""

    offset_min: float = 0.5
    offset_max: float = 1.5
    every_seconds: float = 2.0
    recover_seconds: float = 3.0
    min_travel: float = 3.0
    min_speed: float = 1.0
    lead_seconds: float = 2.0

    def __post_init__(self) -> None:
        if not 0 < self.offset_min <= self.offset_max:
            raise ConfigError(f"RecoveryConfig: expected 0 < offset_min <= offset_max, got {self.offset_min}, {self.offset_max}")
        for name in ("every_seconds", "recover_seconds"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"RecoveryConfig.{name}: expected > 0 seconds, got {getattr(self, name)}")
        for name in ("min_travel", "min_speed", "lead_seconds"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"RecoveryConfig.{name}: expected >= 0, got {getattr(self, name)}")


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _rng(scene_id: str) -> np.random.Generator:
    return np.random.default_rng(int.from_bytes(hashlib.sha256(scene_id.encode()).digest()[:8], "little"))


def _touches_agent(scene: Scene, xy: np.ndarray, yaw: np.ndarray, frames: np.ndarray) -> bool:
    """Whether the ego footprint at ``xy [F, 2]``, ``yaw [F]`` (scene frames ``frames``) overlaps
    any valid agent's oriented box at the same frame (separating-axis test on the four box axes)."""
    if scene.num_agents == 0:
        return False
    e_dir = np.stack([np.cos(yaw), np.sin(yaw)], -1)[None]  # [1, F, 2] ego heading
    centre = xy + EGO_CENTER_OFFSET * e_dir[0]  # the footprint's centre
    a_yaw = scene.agent_yaw[:, frames]
    a_dir = np.stack([np.cos(a_yaw), np.sin(a_yaw)], -1)  # [A, F, 2]
    d = scene.agent_xy[:, frames] - centre[None]  # [A, F, 2]

    def normal(u: np.ndarray) -> np.ndarray:
        return np.stack([-u[..., 1], u[..., 0]], -1)

    e_axes = (np.broadcast_to(e_dir, a_dir.shape), np.broadcast_to(normal(e_dir), a_dir.shape))
    a_axes = (a_dir, normal(a_dir))
    e_half = (EGO_LENGTH / 2.0, EGO_WIDTH / 2.0)
    a_half = (scene.agent_size[:, None, 0] / 2.0, scene.agent_size[:, None, 1] / 2.0)
    overlap = np.ones(d.shape[:2], bool)
    for n in (*e_axes, *a_axes):
        reach = sum(h * np.abs((u * n).sum(-1)) for h, u in zip(e_half, e_axes))
        reach = reach + sum(h * np.abs((u * n).sum(-1)) for h, u in zip(a_half, a_axes))
        overlap &= np.abs((d * n).sum(-1)) < reach
    return bool((overlap & scene.agent_valid[:, frames]).any())


def recovery_views(scene: Scene, config: RecoveryConfig = RecoveryConfig()) -> list[Scene]:
    """The recovery windows of ``scene`` (module docstring), in time order."""
    fps = int(round(STEP_SECONDS / scene.dt))
    hist, fut = HISTORY_STEPS * fps, FUTURE_STEPS * fps
    lead = max(hist, int(round(config.lead_seconds / scene.dt)))
    fade = int(round(config.recover_seconds / scene.dt))
    every = max(1, int(round(config.every_seconds / scene.dt)))
    rng = _rng(scene.metadata.scene_id)
    speed = np.linalg.norm(np.gradient(scene.ego_xy, scene.dt, axis=0), axis=1) if scene.num_frames > 1 else np.zeros(scene.num_frames)
    out = []
    for k, t0 in enumerate(range(lead, scene.num_frames - fut, every)):
        a = float(rng.uniform(config.offset_min, config.offset_max)) * (1.0 if rng.random() < 0.5 else -1.0)
        lo, hi = t0 - lead, min(scene.num_frames, t0 + fade + fut + 1)
        xy, yaw = scene.ego_xy[lo:hi], scene.ego_yaw[lo:hi].astype(np.float64)
        if np.linalg.norm(scene.ego_xy[t0 + fut] - scene.ego_xy[t0]) < config.min_travel:
            continue
        if speed[t0 : min(hi, t0 + fade + 1)].min() < config.min_speed:
            continue
        t = (np.arange(lo, hi) - t0) * scene.dt
        w = a * (1.0 - _smoothstep(t / config.recover_seconds))  # offset per frame: a up to t0, then fading
        normal = np.stack([-np.sin(yaw), np.cos(yaw)], -1)
        new_xy = xy + w[:, None] * normal
        # The displaced path is a parallel curve of the log plus the fading offset: its heading is
        # the logged one turned by atan(w' / speed), w' the offset's time derivative (0 up to t0).
        u = np.clip(t / config.recover_seconds, 0.0, 1.0)
        w_dot = -a * 6.0 * u * (1.0 - u) / config.recover_seconds
        v = speed[lo:hi]
        new_yaw = yaw + np.where(v > 0.5, np.arctan2(w_dot, np.maximum(v, 1e-6)), 0.0)
        shifted = min(hi, t0 + fade + 1) - lo  # after the fade the ego is back on its logged pose
        if _touches_agent(scene, new_xy[:shifted], new_yaw[:shifted], np.arange(lo, lo + shifted)):
            continue
        out.append(_window(scene, k, lo, hi, t0, a, new_xy, new_yaw, sample_frames=(t0 - lo, min(hi - 1, t0 + fade) - lo)))
    return out


def _window(
    scene: Scene, k: int, lo: int, hi: int, t0: int, offset: float, xy: np.ndarray, yaw: np.ndarray, sample_frames: tuple[int, int]
) -> Scene:
    sl = slice(lo, hi)
    meta = scene.metadata
    extra = dict(meta.extra)
    extra.setdefault("log", str(meta.extra.get("log", meta.scene_id)))
    extra.update(
        recovery_of=meta.scene_id,
        recovery_frame=int(t0),
        recovery_offset=float(offset),
        sample_frames=[int(sample_frames[0]), int(sample_frames[1])],
    )
    return dataclasses.replace(
        scene,
        timestamps=scene.timestamps[sl].copy(),
        ego_xy=xy,
        ego_yaw=yaw,
        agent_xy=scene.agent_xy[:, sl].copy(),
        agent_yaw=scene.agent_yaw[:, sl].copy(),
        agent_vel=scene.agent_vel[:, sl].copy(),
        agent_valid=scene.agent_valid[:, sl].copy(),
        metadata=SceneMetadata(source=meta.source, scene_id=f"{meta.scene_id}~rec{k}", licence=meta.licence, city=meta.city, extra=extra),
    )


__all__ = ["RecoveryConfig", "recovery_views"]
